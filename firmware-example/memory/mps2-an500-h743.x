/* QEMU's MPS2 AN500 (Cortex-M7) with the link limited to an STM32H743's memories
 * (DESIGN 10), so that the link fails whenever the network would not fit the board:
 *   FLASH    2 MiB    vectors, code, rodata (model blob, the camera frame as it arrives)
 *   AXISRAM  512 KiB  the activation arena of the streamed schedule (section .arena)
 *   D2SRAM   288 KiB  the input frame buffer the network reads (section .frame)
 *   RAM      128 KiB  the DTCM: .data, .bss and the stack (top of RAM, growing down)
 * All four are carved out of QEMU's memories: SSRAM1 (4 MiB at 0) plays the flash,
 * SSRAM2&3 (4 MiB at 0x20000000) the three RAM regions, at the H743's sizes. */
MEMORY
{
  FLASH   : ORIGIN = 0x00000000, LENGTH = 2M
  AXISRAM : ORIGIN = 0x20000000, LENGTH = 512K
  D2SRAM  : ORIGIN = 0x20080000, LENGTH = 288K
  RAM     : ORIGIN = 0x200C8000, LENGTH = 128K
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
