/* QEMU's MPS2 AN500 (Cortex-M7), the memories firmware-example/memory/mps2-an500.x uses:
 * ZBT SSRAM1 (4 MiB at 0) plays the flash: vectors, code, rodata, blob and frame;
 * SSRAM2&3 (4 MiB at 0x20000000): .data, .bss, the arena and the stack. */
MEMORY
{
  FLASH : ORIGIN = 0x00000000, LENGTH = 4M
  SRAM  : ORIGIN = 0x20000000, LENGTH = 4M
}
REGION_ALIAS("CODE", FLASH);
REGION_ALIAS("ASSETS", FLASH);
REGION_ALIAS("RAM", SRAM);
REGION_ALIAS("ARENA", SRAM);
STACK_MIN = 128K;
INCLUDE sections.ld
