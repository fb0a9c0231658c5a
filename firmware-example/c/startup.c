/* Start-up for the QEMU Cortex-M boards (the C counterpart of cortex-m-rt and
 * firmware-example/src/qemu.rs): the vector table, the reset handler (FPU and MVE on, .data
 * copied, .bss zeroed, the stack painted), semihosting output and exit, and a hard-fault
 * handler that reports and exits. */
#include <stdint.h>

#include "board.h"

extern uint32_t __data_load[], __data_start[], __data_end[], __bss_start[], __bss_end[];
extern uint32_t __stack_bottom[], __stack_top[];

int main(void);
void Reset_Handler(void);
void HardFault_Handler(void);
static void Default_Handler(void);

__attribute__((section(".vectors"), used)) static void (*const vectors[16])(void) = {
    (void (*)(void))__stack_top, Reset_Handler, Default_Handler, HardFault_Handler,
    Default_Handler, Default_Handler, Default_Handler, 0, 0, 0, 0,
    Default_Handler, Default_Handler, 0, Default_Handler, Default_Handler,
};

/* Semihosting call `op` with argument block `arg` (QEMU services BKPT 0xAB with
 * -semihosting-config enable=on). */
static int semihost(int op, const void *arg) {
    register int r0 __asm__("r0") = op;
    register const void *r1 __asm__("r1") = arg;
    __asm__ volatile("bkpt 0xab" : "+r"(r0) : "r"(r1) : "memory");
    return r0;
}

void board_puts(const char *s) { semihost(0x04 /* SYS_WRITE0 */, s); }

void board_exit(int code) {
    /* SYS_EXIT_EXTENDED: ADP_Stopped_ApplicationExit with the exit status as subcode. */
    const uint32_t block[2] = {0x20026u, (uint32_t)code};
    semihost(0x20, block);
    /* A host without the extension: plain SYS_EXIT (status 0 or 1). */
    semihost(0x18, (const void *)(uintptr_t)(code == 0 ? 0x20026u : 0x20023u));
    for (;;) __asm__ volatile("wfi");
}

uint32_t board_stack_used(uint32_t *reserved) {
    const uint32_t *p = __stack_bottom;
    while (p < __stack_top && *p == STACK_PAINT) p++;
    *reserved = (uint32_t)((uintptr_t)__stack_top - (uintptr_t)__stack_bottom);
    return (uint32_t)((uintptr_t)__stack_top - (uintptr_t)p);
}

/* Runs before any floating-point or MVE instruction: CP10 and CP11 (FPU, and Helium on the
 * M55) full access, then C's run-time set-up. */
__attribute__((naked, noreturn)) void Reset_Handler(void) {
    __asm__ volatile(
        "ldr r0, =0xE000ED88\n" /* SCB->CPACR */
        "ldr r1, [r0]\n"
        "orr r1, r1, #(0xF << 20)\n"
        "str r1, [r0]\n"
        "dsb\n"
        "isb\n"
        "b start_c\n");
}

__attribute__((noreturn, used)) void start_c(void) {
    for (uint32_t *s = __data_load, *d = __data_start; d < __data_end;) *d++ = *s++;
    for (uint32_t *d = __bss_start; d < __bss_end;) *d++ = 0;
    /* Paint the stack below this frame (what cortex-m-rt's paint-stack does); 64 bytes of
     * margin for this function's own frame. */
    uint32_t *sp;
    __asm__ volatile("mov %0, sp" : "=r"(sp));
    for (uint32_t *p = __stack_bottom; p < sp - 16;) *p++ = STACK_PAINT;
    board_exit(main());
}

void HardFault_Handler(void) {
    board_puts("hard fault\n");
    board_exit(102);
}

static void Default_Handler(void) {
    board_puts("unexpected exception\n");
    board_exit(103);
}
