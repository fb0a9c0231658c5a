//! NumPy's pairwise summation (`np.add.reduce`'s inner loop), the one summation order the
//! pre-processing means ([`crate::preprocess`]) and the Gaussian kernel of the grasp
//! decoding ([`crate::grasp::smooth`]) use, so that both reproduce NumPy's rounding to the
//! bit on every target (IEEE-754 additions in one fixed order, nothing else).
//!
//! ```
//! use eca_grasp::pairwise::{numpy_pairwise_sum, numpy_pairwise_sum_by};
//! let a: Vec<f32> = (0..1000).map(|i| 0.1 * i as f32).collect();
//! assert_eq!(numpy_pairwise_sum(&a), numpy_pairwise_sum_by(a.len(), |i| a[i]));
//! ```

#![forbid(unsafe_code)]

use core::ops::{Add, AddAssign};

/// NumPy's pairwise summation of a contiguous array with the identity 0 as initial value,
/// accumulating in `T`: blocks of up to 128 summed with eight accumulators, longer arrays
/// split recursively where NumPy splits them.
pub fn numpy_pairwise_sum<T>(a: &[T]) -> T
where
    T: Copy + Default + Add<Output = T> + AddAssign,
{
    numpy_pairwise_sum_by(a.len(), |i| a[i])
}

/// [`numpy_pairwise_sum`] of the `n` values `at(0), at(1), ..., at(n - 1)`, read on demand
/// (so a strided or converted sequence, such as a crop window of a camera frame, is summed
/// without being copied). `at` is called exactly once per index.
pub fn numpy_pairwise_sum_by<T, F>(n: usize, at: F) -> T
where
    T: Copy + Default + Add<Output = T> + AddAssign,
    F: Fn(usize) -> T,
{
    sum_range(0, n, &at)
}

fn sum_range<T, F>(off: usize, n: usize, at: &F) -> T
where
    T: Copy + Default + Add<Output = T> + AddAssign,
    F: Fn(usize) -> T,
{
    if n < 8 {
        let mut res = T::default();
        for i in off..off + n {
            res += at(i);
        }
        res
    } else if n <= 128 {
        let mut r = [T::default(); 8];
        for (j, rj) in r.iter_mut().enumerate() {
            *rj = at(off + j);
        }
        let mut i = 8;
        while i < n - (n % 8) {
            for (j, rj) in r.iter_mut().enumerate() {
                *rj += at(off + i + j);
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        while i < n {
            res += at(off + i);
            i += 1;
        }
        res
    } else {
        let mut n2 = n / 2;
        n2 -= n2 % 8;
        sum_range(off, n2, at) + sum_range(off + n2, n - n2, at)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The plain left-to-right sum, for the short cases where NumPy does exactly that.
    fn naive(a: &[f32]) -> f32 {
        a.iter().fold(0.0, |s, &v| s + v)
    }

    #[test]
    fn short_arrays_sum_left_to_right() {
        let a = [1e8f32, 1.0, -1e8, 1.0, 0.5, 0.25, 3.0];
        assert_eq!(numpy_pairwise_sum(&a), naive(&a));
        assert_eq!(numpy_pairwise_sum::<f32>(&[]), 0.0);
    }

    #[test]
    fn eight_accumulators_then_the_tail() {
        // 8 accumulators: r[j] = a[j] + a[j + 8]; then the tail a[16], a[17] added in order.
        let a: Vec<f32> = (0..18).map(|i| (i as f32).powi(3) * 1e-3 + 0.1).collect();
        let r: Vec<f32> = (0..8).map(|j| a[j] + a[j + 8]).collect();
        let want =
            ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7])) + a[16] + a[17];
        assert_eq!(numpy_pairwise_sum(&a), want);
    }

    #[test]
    fn long_arrays_split_at_a_multiple_of_eight() {
        let a: Vec<f32> = (0..1001).map(|i| 1.0 / (1.0 + i as f32)).collect();
        let n2 = 1001 / 2 - (1001 / 2) % 8; // 496
        let want = numpy_pairwise_sum(&a[..n2]) + numpy_pairwise_sum(&a[n2..]);
        assert_eq!(numpy_pairwise_sum(&a), want);
        assert_ne!(n2, 500);
        // Not the naive order: the two differ on this sequence.
        assert_ne!(numpy_pairwise_sum(&a).to_bits(), naive(&a).to_bits());
    }
}
