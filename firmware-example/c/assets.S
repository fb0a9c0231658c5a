/* The embedded model blob and camera frame (section .assets, 16-aligned), from the paths the
 * build passes as BLOB_PATH and FRAME_PATH (run-qemu.sh: what `quantize` made). */
    .section .assets, "a"
    .balign 16
    .global eg_blob_start, eg_blob_end, eg_frame_start, eg_frame_end
eg_blob_start:
    .incbin BLOB_PATH
eg_blob_end:
    .balign 16
eg_frame_start:
    .incbin FRAME_PATH
eg_frame_end:

    .section .note.GNU-stack, "", %progbits
