/* What main.c needs of the board (startup.c): semihosting output and exit, and the stack's
 * high-water mark. */
#ifndef BOARD_H
#define BOARD_H
#include <stdint.h>

/* The word the stack is painted with at reset (cortex-m-rt's STACK_PAINT_VALUE). */
#define STACK_PAINT 0xCCCCCCCCu

/* Writes a NUL-terminated string to the host's stdout (semihosting SYS_WRITE0). */
void board_puts(const char *s);
/* Ends the QEMU process with exit status `code`. */
void board_exit(int code) __attribute__((noreturn));
/* Bytes of the stack used at most so far (the lowest word no longer painted); `*reserved`:
 * the stack's size. */
uint32_t board_stack_used(uint32_t *reserved);
#endif
