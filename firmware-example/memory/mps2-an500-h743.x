/* QEMU's MPS2 AN500 (Cortex-M7) with the link limited to an STM32H743's memories
 * (DESIGN 10), so that the link fails whenever the network would not fit the board:
 *   FLASH    2 MiB    vectors, code, rodata (model blob, the camera frame as it arrives)
 *   AXISRAM  512 KiB  the activation arena of the streamed schedule (section .arena)
 *   D2SRAM   288 KiB  the input frame buffer the network reads (section .frame)
 *   RAM      128 KiB  the DTCM: .data, .bss and the stack (top of RAM, growing down)
 *   ITCM     64 KiB   the hot conv kernels (section .itcm), copied from flash at boot
 * All five are carved out of QEMU's memories: SSRAM1 (4 MiB at 0) plays the flash,
 * SSRAM2&3 (4 MiB at 0x20000000) the four RAM regions, at the H743's sizes. The ITCM is
 * not at 0 as on the board (the flash is there), but like the board's it is out of branch
 * range of the flash code (more than 16 MiB away), so the link goes through the same
 * range-extension thunks and the boot through the same copy. */
MEMORY
{
  FLASH   : ORIGIN = 0x00000000, LENGTH = 2M
  AXISRAM : ORIGIN = 0x20000000, LENGTH = 512K
  D2SRAM  : ORIGIN = 0x20080000, LENGTH = 288K
  RAM     : ORIGIN = 0x200C8000, LENGTH = 128K
  ITCM    : ORIGIN = 0x20100000, LENGTH = 64K
}

SECTIONS
{
  .arena (NOLOAD) : ALIGN(16) { *(.arena .arena.*); } > AXISRAM
  .frame (NOLOAD) : ALIGN(16) { *(.frame .frame.*); } > D2SRAM
} INSERT BEFORE .bss;

/* The embedded model blob and frame (section .assets) stay in flash with the other rodata. */
SECTIONS
{
  .assets : ALIGN(16) { *(.assets .assets.*); } > FLASH
} INSERT AFTER .rodata;

/* The hot kernels (section .itcm: eca-grasp's feature `itcm`): linked at the ITCM, loaded in
 * flash after the other read-only data, copied by __pre_init (src/main.rs) before main.
 * Calls between them and the flash code go through the linker's range-extension thunks. */
SECTIONS
{
  .itcm : ALIGN(8)
  {
    . = ALIGN(8);
    __sitcm = .;
    *(.itcm .itcm.*);
    . = ALIGN(8);
    __eitcm = .;
  } > ITCM AT> FLASH
  __siitcm = LOADADDR(.itcm);
} INSERT AFTER .rodata;
