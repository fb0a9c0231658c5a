//! A PyTorch state_dict held in memory: names to f32 tensors, checked against a [`Graph`].

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;
use std::string::{String, ToString};
use std::vec::Vec;

use crate::graph::{Arch, ConvSpec, Graph, NetSpec, Op, ParamKind, SpecError};

/// One state-dict entry: a PyTorch shape (empty for a scalar) and its elements in row-major
/// order. Integer entries (`num_batches_tracked`) are kept as their value converted to f32.
#[derive(Clone, Debug, PartialEq)]
pub struct Entry {
    /// PyTorch shape; `[]` for a scalar.
    pub shape: Vec<usize>,
    /// The elements, row-major; `shape.iter().product()` of them (1 for a scalar).
    pub data: Vec<f32>,
}

/// Why a state dict does not fit a graph (or cannot be turned into one).
#[derive(Clone, Debug, PartialEq)]
#[non_exhaustive]
pub enum ParamError {
    /// The graph needs `key` but the state dict lacks it.
    Missing {
        /// Full key (`res1.bn2.running_var`).
        key: String,
        /// The shape the graph expects.
        expected: Vec<usize>,
    },
    /// The state dict has `key`, which the graph does not use.
    Unexpected {
        /// Full key.
        key: String,
    },
    /// `key` has the wrong shape.
    Shape {
        /// Full key.
        key: String,
        /// The shape the graph expects.
        expected: Vec<usize>,
        /// The shape in the state dict.
        found: Vec<usize>,
    },
    /// `key` holds a NaN or an infinity.
    NonFinite {
        /// Full key.
        key: String,
        /// Index (row-major) of the first offending element.
        index: usize,
        /// Its value.
        value: f32,
    },
    /// The number of elements of `key` does not match its shape.
    DataLength {
        /// Full key.
        key: String,
        /// The entry's shape.
        shape: Vec<usize>,
        /// How many elements it holds.
        len: usize,
    },
    /// A BatchNorm `running_var` entry is so negative that `var + eps <= 0`.
    Variance {
        /// Full key.
        key: String,
        /// Index of the offending channel.
        index: usize,
        /// Its value.
        value: f32,
    },
    /// The keys do not describe a supported architecture ([`StateDict::infer_spec`]).
    UnknownArch {
        /// What was found.
        detail: String,
    },
    /// The inferred numbers do not form a supported graph.
    Spec(SpecError),
}

/// Formats a shape as `[a, b, c]`.
struct ShapeFmt<'a>(&'a [usize]);

impl fmt::Display for ShapeFmt<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("[")?;
        for (i, d) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str(", ")?;
            }
            write!(f, "{d}")?;
        }
        f.write_str("]")
    }
}

impl fmt::Display for ParamError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ParamError::Missing { key, expected } => write!(
                f,
                "state dict lacks `{key}` (expected shape {})",
                ShapeFmt(expected)
            ),
            ParamError::Unexpected { key } => {
                write!(f, "state dict has `{key}`, which the graph does not use")
            }
            ParamError::Shape {
                key,
                expected,
                found,
            } => write!(
                f,
                "`{key}` has shape {}, expected {}",
                ShapeFmt(found),
                ShapeFmt(expected)
            ),
            ParamError::NonFinite { key, index, value } => {
                write!(
                    f,
                    "`{key}` holds a non-finite value {value} at index {index}"
                )
            }
            ParamError::DataLength { key, shape, len } => write!(
                f,
                "`{key}` has shape {} but holds {len} elements",
                ShapeFmt(shape)
            ),
            ParamError::Variance { key, index, value } => write!(
                f,
                "`{key}` channel {index} is {value}: variance + eps must be positive"
            ),
            ParamError::UnknownArch { detail } => {
                write!(f, "state dict is no supported architecture: {detail}")
            }
            ParamError::Spec(e) => write!(f, "inferred network is not supported: {e}"),
        }
    }
}

impl std::error::Error for ParamError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            ParamError::Spec(e) => Some(e),
            _ => None,
        }
    }
}

/// A PyTorch state_dict: key -> [`Entry`], ordered by key.
///
/// ```
/// use eca_grasp::float_ref::StateDict;
/// use eca_grasp::graph::{Arch, Graph, NetSpec};
/// let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 8, 32, 32))?;
/// let sd = StateDict::random(&g, 1);
/// sd.check(&g)?;
/// assert_eq!(sd.infer_spec(32, 32)?, g.spec());
/// # Ok::<(), Box<dyn std::error::Error>>(())
/// ```
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StateDict {
    entries: BTreeMap<String, Entry>,
}

impl StateDict {
    /// An empty state dict.
    pub fn new() -> Self {
        StateDict::default()
    }

    /// Adds (or replaces) `key`; returns the entry it replaced. Fails with
    /// [`ParamError::DataLength`] when `data` does not hold `shape`'s element count.
    pub fn insert(
        &mut self,
        key: impl Into<String>,
        shape: Vec<usize>,
        data: Vec<f32>,
    ) -> Result<Option<Entry>, ParamError> {
        let key = key.into();
        let numel: usize = shape.iter().product();
        if numel != data.len() {
            return Err(ParamError::DataLength {
                key,
                shape,
                len: data.len(),
            });
        }
        Ok(self.entries.insert(key, Entry { shape, data }))
    }

    /// The entry for `key`.
    pub fn get(&self, key: &str) -> Option<&Entry> {
        self.entries.get(key)
    }

    /// The entry for `key`, mutably (for tests that corrupt a state dict; [`StateDict::check`]
    /// re-validates lengths).
    pub fn get_mut(&mut self, key: &str) -> Option<&mut Entry> {
        self.entries.get_mut(key)
    }

    /// Removes `key`, returning its entry.
    pub fn remove(&mut self, key: &str) -> Option<Entry> {
        self.entries.remove(key)
    }

    /// True when `key` is present.
    pub fn contains(&self, key: &str) -> bool {
        self.entries.contains_key(key)
    }

    /// Number of entries.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when there is no entry.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Keys in sorted order.
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.entries.keys().map(|k| k.as_str())
    }

    /// Entries in key order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Entry)> {
        self.entries.iter().map(|(k, v)| (k.as_str(), v))
    }

    /// Checks that the state dict holds exactly the tensors `graph` expects (every key, every
    /// shape, element counts, no NaN or infinity in f32 entries, no unused key). Returns the
    /// first problem, in [`Graph::for_each_param`] order, then unexpected keys in key order;
    /// [`StateDict::problems`] lists all of them.
    pub fn check(&self, graph: &Graph) -> Result<(), ParamError> {
        match self.problems(graph).into_iter().next() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// Every problem [`StateDict::check`] would report (empty when the state dict fits).
    pub fn problems(&self, graph: &Graph) -> Vec<ParamError> {
        let mut errors = Vec::new();
        let mut expected = BTreeSet::new();
        graph.for_each_param(|p| {
            let key = p.key();
            expected.insert(key.clone());
            let Some(e) = self.entries.get(&key) else {
                errors.push(ParamError::Missing {
                    key,
                    expected: p.shape.to_vec(),
                });
                return;
            };
            if e.shape != p.shape {
                errors.push(ParamError::Shape {
                    key,
                    expected: p.shape.to_vec(),
                    found: e.shape.clone(),
                });
                return;
            }
            if e.data.len() != p.numel().max(1) {
                errors.push(ParamError::DataLength {
                    key,
                    shape: e.shape.clone(),
                    len: e.data.len(),
                });
                return;
            }
            if p.kind == ParamKind::F32 {
                if let Some((index, &value)) =
                    e.data.iter().enumerate().find(|(_, v)| !v.is_finite())
                {
                    errors.push(ParamError::NonFinite { key, index, value });
                }
            }
        });
        for k in self.entries.keys() {
            if !expected.contains(k) {
                errors.push(ParamError::Unexpected { key: k.clone() });
            }
        }
        errors
    }

    /// Infers the network from the keys: `convt1.weight` present means GG-CNN,
    /// `features.0.weight` GG-CNN2 (C and the input channels are that tensor's dimensions 0
    /// and 1); otherwise `eca2.conv.weight` present means ECA-GraspNet, `res5.*` present
    /// GR-ConvNet3; C is `conv1.weight`'s dimension 0 and the input channel count its
    /// dimension 1. `height` and `width` are the resolution to run at. The result is
    /// validated with [`Graph::new`]; it does not check the other tensors (use
    /// [`StateDict::check`]).
    pub fn infer_spec(&self, height: usize, width: usize) -> Result<NetSpec, ParamError> {
        for (key, arch) in [
            ("convt1.weight", Arch::GgCnn),
            ("features.0.weight", Arch::GgCnn2),
        ] {
            if !self.entries.contains_key(key) {
                continue;
            }
            let first = if arch == Arch::GgCnn {
                "conv1.weight"
            } else {
                key
            };
            let shape = self.entries.get(first).map(|e| &e.shape[..]);
            let (c, n) = match shape {
                Some(&[c, n, _, _]) => (c, n),
                _ => {
                    return Err(ParamError::UnknownArch {
                        detail: std::format!(
                            "`{key}` names {arch}, but `{first}` is missing or not 4-D"
                        ),
                    })
                }
            };
            let spec = NetSpec::new(arch, n, c, height, width);
            Graph::new(spec).map_err(ParamError::Spec)?;
            return Ok(spec);
        }
        let Some(w) = self.entries.get("conv1.weight") else {
            return Err(ParamError::UnknownArch {
                detail: "no `conv1.weight` key".to_string(),
            });
        };
        let (c, n) = match w.shape[..] {
            [c, n, 9, 9] => (c, n),
            _ => {
                return Err(ParamError::UnknownArch {
                    detail: std::format!(
                        "`conv1.weight` has shape {}, expected [C, N, 9, 9]",
                        ShapeFmt(&w.shape)
                    ),
                })
            }
        };
        let eca = self.entries.contains_key("eca2.conv.weight");
        let res5 = self.entries.keys().any(|k| k.starts_with("res5."));
        let arch = match (eca, res5) {
            (true, false) => Arch::EcaGraspNet,
            (false, true) => Arch::GrConvNet3,
            (true, true) => {
                return Err(ParamError::UnknownArch {
                    detail: "both `eca2.conv.weight` (ECA-GraspNet) and `res5.*` (GR-ConvNet3)"
                        .to_string(),
                })
            }
            (false, false) => {
                return Err(ParamError::UnknownArch {
                    detail: "none of `eca2.conv.weight` (ECA-GraspNet), `res5.*` (GR-ConvNet3), \
                             `convt1.weight` (GG-CNN), `features.0.weight` (GG-CNN2)"
                        .to_string(),
                })
            }
        };
        let spec = NetSpec::new(arch, n, c, height, width);
        Graph::new(spec).map_err(ParamError::Spec)?;
        Ok(spec)
    }

    /// A deterministic random state dict for `graph` (same `seed`, same values): convolution
    /// weights Kaiming-uniform (bound `sqrt(6 / fan_in)`, fan-in counted per output pixel, so
    /// `in * ceil(k / s)^2` for a transposed convolution), biases in [-0.1, 0.1], BatchNorm
    /// gamma in [0.8, 1.2], beta and running mean in [-0.1, 0.1], running variance in
    /// [0.5, 1.5], ECA weights in [-1, 1], `num_batches_tracked` 0. It passes
    /// [`StateDict::check`] for `graph`.
    pub fn random(graph: &Graph, seed: u64) -> StateDict {
        let mut rng = Rng::new(seed);
        let mut sd = StateDict::new();
        // Fan-in per conv prefix, for the weight bound.
        let mut fan_in: BTreeMap<&'static str, usize> = BTreeMap::new();
        for n in graph.nodes() {
            if let Op::Conv { name, spec, .. } = n.op {
                fan_in.insert(name, effective_fan_in(&spec));
            }
        }
        graph.for_each_param(|p| {
            let numel = p.numel().max(1);
            let (lo, hi) = match (p.kind, p.field) {
                (ParamKind::Counter, _) => (0.0, 0.0),
                (_, "weight") if p.shape.len() == 4 => {
                    let fan = fan_in.get(p.prefix).copied().unwrap_or(1).max(1);
                    let b = (6.0 / fan as f64).sqrt() as f32;
                    (-b, b)
                }
                (_, "weight") if p.shape.len() == 1 => (0.8, 1.2),
                (_, "running_var") => (0.5, 1.5),
                (_, "conv.weight") => (-1.0, 1.0),
                _ => (-0.1, 0.1),
            };
            let data = (0..numel).map(|_| rng.uniform(lo, hi)).collect();
            sd.entries.insert(
                p.key(),
                Entry {
                    shape: p.shape.to_vec(),
                    data,
                },
            );
        });
        sd
    }
}

/// Inputs feeding one output pixel.
fn effective_fan_in(spec: &ConvSpec) -> usize {
    if spec.transposed {
        let t = spec.k.div_ceil(spec.stride.max(1));
        spec.in_c * t * t
    } else {
        spec.in_c * spec.k * spec.k
    }
}

/// The workspace's one deterministic generator ([`crate::rng::Rng`]).
pub use crate::rng::Rng;
