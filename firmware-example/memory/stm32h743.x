/* STM32H743 (e.g. NUCLEO-H743ZI2): 2 MiB flash, 512 KiB AXI SRAM, 128 KiB DTCM.
 * Flash: vectors, code, rodata (the model blob and the input frame).
 * AXI SRAM (D1 domain, on at reset): .data and .bss, i.e. the activation arena
 *   (501,760 bytes for C = 16 at 112 x 112, which leaves 22,528 bytes for the other statics).
 * DTCM (on at reset, zero wait state): the whole stack.
 * SRAM1..3 (288 KiB at 0x30000000, D2 domain) need their clocks enabled first; unused. */
MEMORY
{
  FLASH : ORIGIN = 0x08000000, LENGTH = 2M
  RAM   : ORIGIN = 0x24000000, LENGTH = 512K
  DTCM  : ORIGIN = 0x20000000, LENGTH = 128K
}

_stack_start = ORIGIN(DTCM) + LENGTH(DTCM);
/* cortex-m-rt's paint-stack paints [_stack_end, _stack_start): keep it inside DTCM. */
_stack_end = ORIGIN(DTCM);
