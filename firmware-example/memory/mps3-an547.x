/* QEMU's MPS3 AN547 FPGA image (Cortex-M55 with Helium, Corstone SSE-300), as QEMU 7.2 models
 * it (hw/arm/mps3r.c / mps2-tz.c; `info mtree -f` in the QEMU monitor, CPU address space):
 *   0x00000000 .. 0x0007ffff  ITCM, 512 KiB        vectors and code (the CPU boots from 0)
 *   0x01000000 .. 0x011fffff  FPGA SRAM, 2 MiB     unused
 *   0x20000000 .. 0x2007ffff  DTCM, 512 KiB        .data, .bss and the stack (top down)
 *   0x21000000 .. 0x213fffff  SSE-300 SRAM, 4 MiB  the activation arena (.arena), the frame (.frame)
 *   0x28000000 .. 0x287fffff  QSPI flash, 8 MiB    read-only data: the model blob and the embedded
 *                                                  camera frame (.assets), the other rodata
 * All are reached through the SSE-300 MPCs, whose reset state lets the (secure) CPU at them.
 * `-kernel` loads the ELF's segments into ITCM and QSPI. */
MEMORY
{
  FLASH  : ORIGIN = 0x00000000, LENGTH = 512K
  QSPI   : ORIGIN = 0x28000000, LENGTH = 8M
  SRAM   : ORIGIN = 0x21000000, LENGTH = 4M
  RAM    : ORIGIN = 0x20000000, LENGTH = 512K
}

SECTIONS
{
  .assets : ALIGN(16) { *(.assets .assets.*); } > QSPI
} INSERT AFTER .rodata;

SECTIONS
{
  .arena (NOLOAD) : ALIGN(16) { *(.arena .arena.*); } > SRAM
  .frame (NOLOAD) : ALIGN(16) { *(.frame .frame.*); } > SRAM
} INSERT BEFORE .bss;

/* The hot kernels (section .itcm: eca-grasp's feature `itcm`) stay with the other code, which
 * already runs from the ITCM here; __pre_init (src/main.rs) copies them onto themselves. */
SECTIONS
{
  .itcm : ALIGN(8)
  {
    . = ALIGN(8);
    __sitcm = .;
    *(.itcm .itcm.*);
    . = ALIGN(8);
    __eitcm = .;
  } > FLASH
  __siitcm = LOADADDR(.itcm);
} INSERT AFTER .text;
