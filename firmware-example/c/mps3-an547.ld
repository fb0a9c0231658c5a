/* QEMU's MPS3 AN547 (Cortex-M55, Corstone SSE-300), the memories
 * firmware-example/memory/mps3-an547.x uses: code in the ITCM (512 KiB at 0, the CPU boots
 * from it), blob and frame in the QSPI flash (8 MiB at 0x28000000), .data, .bss and the
 * stack in the DTCM (512 KiB at 0x20000000), the arena in the SSE-300 SRAM (4 MiB at
 * 0x21000000). */
MEMORY
{
  ITCM : ORIGIN = 0x00000000, LENGTH = 512K
  QSPI : ORIGIN = 0x28000000, LENGTH = 8M
  DTCM : ORIGIN = 0x20000000, LENGTH = 512K
  SRAM : ORIGIN = 0x21000000, LENGTH = 4M
}
REGION_ALIAS("CODE", ITCM);
REGION_ALIAS("ASSETS", QSPI);
REGION_ALIAS("RAM", DTCM);
REGION_ALIAS("ARENA", SRAM);
STACK_MIN = 128K;
INCLUDE sections.ld
