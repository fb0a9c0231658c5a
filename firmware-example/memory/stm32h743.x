/* STM32H743 (e.g. NUCLEO-H743ZI2): 2 MiB flash, 512 KiB AXI SRAM, 288 KiB SRAM1..3 (D2),
 * 128 KiB DTCM.
 * Flash: vectors, code, rodata (the model blob and the embedded camera frame).
 * ITCM (64 KiB at 0, zero wait state, on at reset): the hot conv kernels (section .itcm).
 * AXI SRAM (D1 domain, on at reset): the activation arena (section .arena).
 * SRAM1..3 (D2 domain, clocks enabled by Board::init before use): the input frame (.frame).
 * DTCM (on at reset, zero wait state): .data, .bss and the stack. The arena (512 KiB) does not
 * fit in it. */
MEMORY
{
  FLASH   : ORIGIN = 0x08000000, LENGTH = 2M
  ITCM    : ORIGIN = 0x00000000, LENGTH = 64K
  AXISRAM : ORIGIN = 0x24000000, LENGTH = 512K
  D2SRAM  : ORIGIN = 0x30000000, LENGTH = 288K
  RAM     : ORIGIN = 0x20000000, LENGTH = 128K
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
