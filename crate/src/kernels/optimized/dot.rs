//! Widening int8 dot products over contiguous runs, with the input zero point subtracted.
//!
//! `x - zp` is in `-255..=255` (int16) and a weight in `-128..=127`, so each product fits in
//! 16 x 8 bits and pairs of them in int32: on x86 LLVM vectorizes these loops into
//! `pmovsx` + `pmaddwd`; on Cortex-M7 the same pairs are what `SMLAD` consumes. Accumulation
//! wraps like the reference, so the summation order does not change the result.

/// `acc[j] += sum_i (x[i] - zp) * w[j][i]` for four weight rows at once (each `x` value is
/// loaded and widened once for four output channels). Every `w[j]` holds at least `x.len()`
/// values.
#[inline(always)]
pub(super) fn dot4(acc: &mut [i32; 4], x: &[i8], zp: i16, w: [&[i8]; 4]) {
    let n = x.len();
    let (w0, w1, w2, w3) = (&w[0][..n], &w[1][..n], &w[2][..n], &w[3][..n]);
    let (mut a0, mut a1, mut a2, mut a3) = (0i32, 0i32, 0i32, 0i32);
    for i in 0..n {
        let xv = i32::from(i16::from(x[i]) - zp);
        a0 = a0.wrapping_add(xv * i32::from(w0[i]));
        a1 = a1.wrapping_add(xv * i32::from(w1[i]));
        a2 = a2.wrapping_add(xv * i32::from(w2[i]));
        a3 = a3.wrapping_add(xv * i32::from(w3[i]));
    }
    acc[0] = acc[0].wrapping_add(a0);
    acc[1] = acc[1].wrapping_add(a1);
    acc[2] = acc[2].wrapping_add(a2);
    acc[3] = acc[3].wrapping_add(a3);
}

/// `sum_i (x[i] - zp) * w[i]`; `w` holds at least `x.len()` values.
#[inline(always)]
pub(super) fn dot1(x: &[i8], zp: i16, w: &[i8]) -> i32 {
    let w = &w[..x.len()];
    let mut a = 0i32;
    for (&xv, &wv) in x.iter().zip(w) {
        a = a.wrapping_add(i32::from(i16::from(xv) - zp) * i32::from(wv));
    }
    a
}
