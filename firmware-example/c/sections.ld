/* The sections of the C firmware (firmware-example/c), shared by the two QEMU boards; each
 * board's script (mps2-an500.ld, mps3-an547.ld) defines the memories and aliases:
 *   CODE    vectors, code, read-only data, the .data load image
 *   ASSETS  the embedded blob and camera frame (section .assets)
 *   RAM     .data, .bss (the eg_model / eg_runner storage) and the stack (top down)
 *   ARENA   the activation arena and the streamed schedule's input buffer (.arena, .frame) */
ENTRY(Reset_Handler)

SECTIONS
{
  .vectors : ALIGN(4) { KEEP(*(.vectors)) } > CODE
  .text : ALIGN(4) { *(.text .text.*) } > CODE
  .rodata : ALIGN(4) { *(.rodata .rodata.*) } > CODE
  .ARM.exidx : { *(.ARM.exidx* .gnu.linkonce.armexidx.*) } > CODE
  .assets : ALIGN(16) { KEEP(*(.assets .assets.*)) } > ASSETS

  .data : ALIGN(4)
  {
    __data_start = .;
    *(.data .data.*)
    . = ALIGN(4);
    __data_end = .;
  } > RAM AT > CODE
  __data_load = LOADADDR(.data);

  .bss (NOLOAD) : ALIGN(8)
  {
    __bss_start = .;
    *(.bss .bss.* COMMON)
    . = ALIGN(4);
    __bss_end = .;
  } > RAM

  .arena (NOLOAD) : ALIGN(16) { *(.arena .arena.*) } > ARENA
  .frame (NOLOAD) : ALIGN(16) { *(.frame .frame.*) } > ARENA

  /* The stack: what is left of RAM, at least STACK_MIN bytes; painted at reset and scanned
   * at the end for its high-water mark (main.c). */
  .stack (NOLOAD) : ALIGN(8)
  {
    __stack_bottom = .;
    . = ORIGIN(RAM) + LENGTH(RAM);
    __stack_top = .;
  } > RAM
  ASSERT(__stack_top - __stack_bottom >= STACK_MIN, "less than STACK_MIN bytes left for the stack")

  /DISCARD/ : { *(.ARM.attributes.*) }
}
