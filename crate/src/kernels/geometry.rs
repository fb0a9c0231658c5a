//! Convolution geometry: a [`ConvGeometry`] is a spec validated against its input shape, with
//! the output shape it derives; [`row_span`] is how many input rows one output row reads.
//! (The resampling operations' counterpart is [`ResampleGeometry`](super::ResampleGeometry).)

use super::error::KernelError;
use crate::graph::{ConvSpec, Graph, Op, Shape};

const fn shape_len(s: Shape) -> Option<usize> {
    match s.c.checked_mul(s.h) {
        Some(ch) => ch.checked_mul(s.w),
        None => None,
    }
}

/// A convolution's spec with its validated input and output shapes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ConvGeometry {
    /// Kernel size, stride, padding, channels, transposed or not.
    pub spec: ConvSpec,
    /// Input shape (`c == spec.in_c`).
    pub input: Shape,
    /// Output shape (`c == spec.out_c`).
    pub output: Shape,
}

impl ConvGeometry {
    /// Validates `spec` against `input` and derives the output shape.
    pub const fn new(spec: ConvSpec, input: Shape) -> Result<Self, KernelError> {
        let bad = Err(KernelError::Geometry { spec, input });
        if spec.k == 0 || spec.stride == 0 || spec.in_c == 0 || spec.out_c == 0 {
            return bad;
        }
        // Dilation: at least 1; transposed convolutions are dense.
        if spec.dilation == 0 || (spec.transposed && spec.dilation != 1) {
            return bad;
        }
        if input.c != spec.in_c || input.h == 0 || input.w == 0 {
            return bad;
        }
        // out_hw computes (n - 1) * s + k + out_pad and n + 2p unchecked: bound the inputs so
        // that cannot overflow.
        const LIMIT: usize = 1 << 24;
        if input.h > LIMIT
            || input.w > LIMIT
            || spec.k > LIMIT
            || spec.stride > LIMIT
            || spec.pad > LIMIT
            || spec.out_pad > LIMIT
            || spec.dilation > LIMIT / spec.k
        {
            return bad;
        }
        let (h, w) = match spec.out_hw(input.h, input.w) {
            Some(hw) => hw,
            None => return bad,
        };
        let output = Shape::new(spec.out_c, h, w);
        // Every length the kernels index with must fit in usize.
        let weights = match spec.out_c.checked_mul(spec.k) {
            Some(a) => match a.checked_mul(spec.k) {
                Some(b) => b.checked_mul(spec.in_c),
                None => None,
            },
            None => None,
        };
        if shape_len(input).is_none() || shape_len(output).is_none() || weights.is_none() {
            return bad;
        }
        Ok(ConvGeometry {
            spec,
            input,
            output,
        })
    }

    /// The geometry of node `node` of `graph` (which must be a convolution).
    pub const fn for_node(graph: &Graph, node: usize) -> Option<Result<Self, KernelError>> {
        if node >= graph.len() {
            return None;
        }
        let n = graph.node(node);
        match n.op {
            Op::Conv { spec, .. } => Some(Self::new(spec, graph.shape(n.inputs[0]))),
            _ => None,
        }
    }

    /// Elements of the input.
    pub const fn input_len(&self) -> usize {
        self.input.c * self.input.h * self.input.w
    }

    /// Elements of the output.
    pub const fn output_len(&self) -> usize {
        self.output.c * self.output.h * self.output.w
    }

    /// Number of weights (`out_c * k * k * in_c`).
    pub const fn weight_len(&self) -> usize {
        self.spec.out_c * self.spec.k * self.spec.k * self.spec.in_c
    }
}

/// The input rows `(lo, hi)` (inclusive, not clipped to the input; `lo > hi` when none) that
/// output row `y` of a (transposed) convolution reads: rows `y s - p ..= y s - p + (k - 1) d`
/// for a convolution, the taps of row `y`'s stride phase for a transposed one. The streamed
/// schedule's pull order ([`crate::stream`]) and its ring sizes follow this rule; at most
/// [`row_span`] rows.
pub const fn input_rows(spec: ConvSpec, y: usize) -> (isize, isize) {
    let (k, s, p) = (spec.k as isize, spec.stride as isize, spec.pad as isize);
    let y = y as isize;
    if spec.transposed {
        let t = y + p;
        let phase = t % s;
        let taps = if phase < k {
            (k - phase + s - 1) / s
        } else {
            0
        };
        let hi = t / s;
        (hi - taps + 1, hi)
    } else {
        let lo = y * s - p;
        (lo, lo + spec.span() as isize - 1)
    }
}

/// Most input rows one output row of a (transposed) convolution reads ([`input_rows`]):
/// `(k - 1) d + 1` for a convolution of dilation `d`, `ceil(k / s)` for a transposed one (the
/// taps of its largest stride phase). What every row kernel checks its view holds.
pub const fn row_span(spec: ConvSpec) -> usize {
    if spec.transposed {
        spec.k.div_ceil(spec.stride)
    } else {
        spec.span()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::{Arch, NetSpec};
    use crate::kernels::{ResampleGeometry, ECA_MAX_CHANNELS};

    #[test]
    fn every_graph_node_has_geometry() {
        for arch in Arch::ALL {
            let size = 12 * arch.default_size().div_ceil(12);
            let g = Graph::new(NetSpec::new(arch, 4, 32, size, size)).unwrap();
            for (i, n) in g.nodes().iter().enumerate() {
                match n.op {
                    Op::Conv { .. } => {
                        let geom = ConvGeometry::for_node(&g, i).unwrap().unwrap();
                        assert_eq!(geom.output, n.out_shape, "{}", n.label);
                    }
                    Op::Eca { .. } => assert!(n.out_shape.c <= ECA_MAX_CHANNELS),
                    Op::Add => assert!(ConvGeometry::for_node(&g, i).is_none()),
                    Op::MaxPool { .. } | Op::Upsample { .. } => {
                        let r = ResampleGeometry::for_node(&g, i).unwrap().unwrap();
                        assert_eq!(r.output, n.out_shape, "{}", n.label);
                    }
                }
            }
        }
    }

    #[test]
    fn geometry_rejects_bad_shapes() {
        let spec = ConvSpec {
            transposed: false,
            in_c: 3,
            out_c: 2,
            k: 9,
            stride: 1,
            pad: 0,
            out_pad: 0,
            dilation: 1,
        };
        // wrong channel count
        assert!(ConvGeometry::new(spec, Shape::new(2, 10, 10)).is_err());
        // valid conv larger than the input
        assert!(ConvGeometry::new(spec, Shape::new(3, 8, 8)).is_err());
        assert!(ConvGeometry::new(spec, Shape::new(3, 9, 9)).is_ok());
        let zero_k = ConvSpec { k: 0, ..spec };
        assert!(ConvGeometry::new(zero_k, Shape::new(3, 9, 9)).is_err());
        let huge = ConvSpec {
            out_c: usize::MAX / 2,
            ..spec
        };
        assert!(ConvGeometry::new(huge, Shape::new(3, 9, 9)).is_err());
        assert!(ConvGeometry::new(spec, Shape::new(3, usize::MAX, 9)).is_err());
    }
}

#[cfg(test)]
mod row_rule_tests {
    use super::*;

    /// [`row_span`] is the most rows [`input_rows`] gives, over every output row of a range
    /// of specs (the rule the rings are sized by and the one the kernels check).
    #[test]
    fn row_span_bounds_input_rows() {
        for transposed in [false, true] {
            for k in 1..=9 {
                for stride in 1..=4 {
                    for dilation in [1, 2, 4] {
                        if transposed && dilation > 1 {
                            continue;
                        }
                        let spec = ConvSpec {
                            transposed,
                            in_c: 1,
                            out_c: 1,
                            k,
                            stride,
                            pad: k / 2,
                            out_pad: 0,
                            dilation,
                        };
                        let most = (0..64)
                            .map(|y| {
                                let (lo, hi) = input_rows(spec, y);
                                (hi - lo + 1).max(0) as usize
                            })
                            .max()
                            .unwrap_or(0);
                        assert_eq!(most, row_span(spec), "{spec:?}");
                    }
                }
            }
        }
    }
}
