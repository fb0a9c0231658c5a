//! Stack high-water mark: cortex-m-rt's `paint-stack` fills `[_stack_end, _stack_start)`
//! with [`cortex_m_rt::STACK_PAINT_VALUE`] before `main`; the lowest word that no longer
//! holds it is the deepest the stack has been.

extern "C" {
    static _stack_start: u32;
    static _stack_end: u32;
}

/// `(bytes used at most so far, bytes reserved)` of the stack.
pub fn usage() -> (usize, usize) {
    let top = core::ptr::addr_of!(_stack_start) as usize;
    let bottom = core::ptr::addr_of!(_stack_end) as usize;
    let mut p = bottom;
    while p < top {
        // SAFETY: [bottom, top) is the stack region the linker script reserved, word
        // aligned (cortex-m-rt asserts it); reading it has no side effects.
        let word = unsafe { core::ptr::read_volatile(p as *const u32) };
        if word != cortex_m_rt::STACK_PAINT_VALUE {
            break;
        }
        p += 4;
    }
    (top - p, top - bottom)
}
