/* QEMU's MPS2 AN500 FPGA image (Cortex-M7), as QEMU 7.2 models it (hw/arm/mps2.c; check with
 * `info mtree` in the QEMU monitor):
 *   0x00000000 .. 0x003fffff  ZBT SSRAM1, 4 MiB    (mirrored at 0x00400000)
 *   0x20000000 .. 0x203fffff  ZBT SSRAM2&3, 4 MiB  (mirrored at 0x20400000)
 *   0x60000000 .. 0x60ffffff  PSRAM, 16 MiB
 * There is no flash: `-kernel` loads the ELF into SSRAM1 and boots from the vector table at 0.
 * SSRAM1 plays the flash: vectors, code, rodata (the model blob and the input frame).
 * SSRAM2&3 holds .data, .bss, the activation arena (.arena: 501,760 bytes for C = 16 at
 * 112 x 112 under the tensor schedule), the input frame buffer (.frame) and the stack, which
 * starts at the top of RAM and grows down.
 * The last 64 KiB of SSRAM1 play an ITCM: the hot conv kernels (section .itcm), copied from
 * flash at boot as on the board.
 * PSRAM is unused by this build. `MEMORY=h743` (mps2-an500-h743.x) links the same firmware
 * into an STM32H743's region sizes instead. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M - 64K
  ITCM  : ORIGIN = 0x003F0000, LENGTH = 64K
  RAM   : ORIGIN = 0x20000000, LENGTH = 4M
  PSRAM : ORIGIN = 0x60000000, LENGTH = 16M
}

SECTIONS
{
  .arena (NOLOAD) : ALIGN(16) { *(.arena .arena.*); } > RAM
  .frame (NOLOAD) : ALIGN(16) { *(.frame .frame.*); } > RAM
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
