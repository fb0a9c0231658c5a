//! The one description of the network family (DESIGN section 2).
//!
//! Every other part of the project (the f32 reference, the int8 runtime, the memory planner, the
//! quantizer and the blob format) walks this graph; the architecture is written down nowhere
//! else. The graph is built by `const fn`, so firmware can size its arena at compile time.
//!
//! Four architectures are described: ECA-GraspNet and GR-ConvNet3 (RGB-D, 224 x 224 in the
//! papers) and the depth-only baselines GG-CNN and GG-CNN2 (300 x 300), which add stride-3
//! (transposed) convolutions with output padding, dilated convolutions, 2 x 2 max-pooling and
//! bilinear x2 upsampling (`align_corners = true`).
//!
//! A graph is a topologically ordered list of [`Node`]s. Tensor 0 is the network input; node
//! `i` writes tensor `i + 1`. Batch normalisation and ReLU are attributes of the convolution
//! they follow (they are folded / fused by every engine), ECA and element-wise additions are
//! nodes of their own.
//!
//! ```
//! use eca_grasp::graph::{Arch, Graph, NetSpec};
//! let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 32, 224, 224)).unwrap();
//! assert_eq!(g.macs(), 10_031_988_736);
//! assert_eq!(g.param_count(), 1_604_914);
//! ```

use core::fmt;

/// Most nodes any supported graph has (GR-ConvNet3: 25, ECA-GraspNet: 28, GG-CNN: 10,
/// GG-CNN2: 16).
pub const MAX_NODES: usize = 32;
/// Most tensors any supported graph has (the input plus one per node).
pub const MAX_TENSORS: usize = MAX_NODES + 1;

/// Index of a tensor in a [`Graph`]: 0 is the network input, `i + 1` the output of node `i`.
pub type TensorId = usize;

/// The architecture family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Arch {
    /// ECA-GraspNet: encoder with ECA, four residual blocks, FPN-style skip additions.
    EcaGraspNet,
    /// GR-ConvNet3 (GenerativeResnet): five residual blocks, 2 x 2 valid heads, no skips.
    GrConvNet3,
    /// GG-CNN (Morrison et al.): three strided convolutions, three transposed convolutions
    /// with output padding, ReLU after each, 2 x 2 valid heads. Widths C, C/2, C/4, C/4,
    /// C/2, C (the published model: C = 32).
    GgCnn,
    /// GG-CNN2: convolutions, two 2 x 2 max-pools, two dilated convolutions (2, 4), two
    /// bilinear x2 upsamplings (`align_corners = true`), 1 x 1 heads. Widths C four times,
    /// 2C twice, C twice (the published model: C = 16).
    GgCnn2,
}

impl Arch {
    /// The name used on the command line and in blobs (`eca-graspnet`, `grconvnet3`).
    pub const fn name(self) -> &'static str {
        match self {
            Arch::EcaGraspNet => "eca-graspnet",
            Arch::GrConvNet3 => "grconvnet3",
            Arch::GgCnn => "ggcnn",
            Arch::GgCnn2 => "ggcnn2",
        }
    }

    /// Every architecture, in code order.
    pub const ALL: [Arch; 4] = [
        Arch::EcaGraspNet,
        Arch::GrConvNet3,
        Arch::GgCnn,
        Arch::GgCnn2,
    ];

    /// Parses [`Arch::name`].
    pub fn from_name(s: &str) -> Option<Self> {
        match s {
            "eca-graspnet" => Some(Arch::EcaGraspNet),
            "grconvnet3" => Some(Arch::GrConvNet3),
            "ggcnn" => Some(Arch::GgCnn),
            "ggcnn2" => Some(Arch::GgCnn2),
            _ => None,
        }
    }

    /// Stable numeric code (used in the blob header).
    pub const fn code(self) -> u8 {
        match self {
            Arch::EcaGraspNet => 1,
            Arch::GrConvNet3 => 2,
            Arch::GgCnn => 3,
            Arch::GgCnn2 => 4,
        }
    }

    /// Inverse of [`Arch::code`].
    pub const fn from_code(code: u8) -> Option<Self> {
        match code {
            1 => Some(Arch::EcaGraspNet),
            2 => Some(Arch::GrConvNet3),
            3 => Some(Arch::GgCnn),
            4 => Some(Arch::GgCnn2),
            _ => None,
        }
    }

    /// Number of residual blocks (0 for the GG-CNNs).
    pub const fn residual_blocks(self) -> usize {
        match self {
            Arch::EcaGraspNet => 4,
            Arch::GrConvNet3 => 5,
            Arch::GgCnn | Arch::GgCnn2 => 0,
        }
    }

    /// The input resolution of the published models (224 for the RGB-D networks, 300 for the
    /// GG-CNNs): the crop pre-processing takes.
    pub const fn default_size(self) -> usize {
        match self {
            Arch::EcaGraspNet | Arch::GrConvNet3 => 224,
            Arch::GgCnn | Arch::GgCnn2 => 300,
        }
    }
}

impl fmt::Display for Arch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What fixes a concrete graph: architecture, input channels, channel size C and resolution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct NetSpec {
    /// Architecture family.
    pub arch: Arch,
    /// Input channels: 1 (depth), 3 (RGB) or 4 (depth, R, G, B).
    pub in_channels: usize,
    /// Channel size C (32 in the paper, 16 for the small variant).
    pub channels: usize,
    /// Input height in pixels (a multiple of 4).
    pub height: usize,
    /// Input width in pixels (a multiple of 4).
    pub width: usize,
}

impl NetSpec {
    /// Bundles the five numbers; [`Graph::new`] validates them.
    pub const fn new(
        arch: Arch,
        in_channels: usize,
        channels: usize,
        height: usize,
        width: usize,
    ) -> Self {
        NetSpec {
            arch,
            in_channels,
            channels,
            height,
            width,
        }
    }
}

/// Why a [`NetSpec`] does not describe a supported graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[non_exhaustive]
pub enum SpecError {
    /// Input channels must be 1, 3 or 4.
    InChannels {
        /// What was given.
        found: usize,
    },
    /// C must be between 1 and 1024.
    Channels {
        /// What was given.
        found: usize,
    },
    /// H and W must be positive multiples of 4 (at most 4096).
    Resolution {
        /// Given height.
        height: usize,
        /// Given width.
        width: usize,
    },
    /// The architecture does not map this resolution back onto itself (GG-CNN: H and W must
    /// be multiples of 12).
    OutputSize {
        /// Given height.
        height: usize,
        /// Given width.
        width: usize,
        /// Height of the output maps.
        out_h: usize,
        /// Width of the output maps.
        out_w: usize,
    },
    /// The architecture's layer widths need C to be a multiple of `multiple` (GG-CNN: 4).
    ChannelMultiple {
        /// What was given.
        found: usize,
        /// The multiple required.
        multiple: usize,
    },
}

impl fmt::Display for SpecError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SpecError::InChannels { found } => {
                write!(f, "input channels must be 1, 3 or 4, found {found}")
            }
            SpecError::Channels { found } => {
                write!(f, "channel size must be in 1..=1024, found {found}")
            }
            SpecError::Resolution { height, width } => write!(
                f,
                "resolution must be positive multiples of 4 up to 4096, found {height} x {width}"
            ),
            SpecError::OutputSize {
                height,
                width,
                out_h,
                out_w,
            } => write!(
                f,
                "at {height} x {width} this architecture's output maps are {out_h} x {out_w}, \
                 not the input size (GG-CNN needs multiples of 12)"
            ),
            SpecError::ChannelMultiple { found, multiple } => write!(
                f,
                "this architecture needs a channel size that is a multiple of {multiple}, found {found}"
            ),
        }
    }
}

impl core::error::Error for SpecError {}

/// A tensor shape, channels x height x width (batch 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Shape {
    /// Channels.
    pub c: usize,
    /// Height.
    pub h: usize,
    /// Width.
    pub w: usize,
}

impl Shape {
    /// A `c x h x w` shape.
    pub const fn new(c: usize, h: usize, w: usize) -> Self {
        Shape { c, h, w }
    }
    /// Number of elements.
    pub const fn len(&self) -> usize {
        self.c * self.h * self.w
    }
    /// True when the shape holds no element.
    pub const fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{} x {} x {}", self.c, self.h, self.w)
    }
}

/// Geometry of a 2-D convolution or transposed convolution (square kernels, equal strides;
/// dilation only for convolutions).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ConvSpec {
    /// `ConvTranspose2d` when true, `Conv2d` otherwise.
    pub transposed: bool,
    /// Input channels.
    pub in_c: usize,
    /// Output channels.
    pub out_c: usize,
    /// Kernel size (k x k).
    pub k: usize,
    /// Stride.
    pub stride: usize,
    /// Zero padding on every side.
    pub pad: usize,
    /// Extra rows/columns on the bottom/right of a transposed convolution's output.
    pub out_pad: usize,
    /// Spacing of the kernel taps (1 = dense; only convolutions, not transposed ones, may
    /// have more): tap `j` reads input `o * stride - pad + j * dilation`.
    pub dilation: usize,
}

impl ConvSpec {
    /// Output height/width for an input of `h x w`, or `None` when it would be empty.
    pub const fn out_hw(&self, h: usize, w: usize) -> Option<(usize, usize)> {
        match (self.out_len(h), self.out_len(w)) {
            (Some(a), Some(b)) => Some((a, b)),
            _ => None,
        }
    }

    const fn out_len(&self, n: usize) -> Option<usize> {
        if n == 0 {
            return None;
        }
        if self.transposed {
            // (in - 1) * s - 2p + k + output_padding
            let full = (n - 1) * self.stride + self.k + self.out_pad;
            if full <= 2 * self.pad {
                None
            } else {
                Some(full - 2 * self.pad)
            }
        } else {
            let padded = n + 2 * self.pad;
            let span = self.span();
            if padded < span {
                None
            } else {
                Some((padded - span) / self.stride + 1)
            }
        }
    }

    /// Input rows (columns) one output row (column) of a convolution spans:
    /// `(k - 1) * dilation + 1` (`k` when dense).
    pub const fn span(&self) -> usize {
        if self.k == 0 {
            0
        } else {
            (self.k - 1) * self.dilation + 1
        }
    }

    /// A dense (dilation 1) convolution or transposed convolution.
    pub const fn dense(
        transposed: bool,
        in_c: usize,
        out_c: usize,
        k: usize,
        stride: usize,
        pad: usize,
        out_pad: usize,
    ) -> Self {
        ConvSpec {
            transposed,
            in_c,
            out_c,
            k,
            stride,
            pad,
            out_pad,
            dilation: 1,
        }
    }

    /// PyTorch weight shape: `[out, in, k, k]`, or `[in, out, k, k]` when transposed.
    pub const fn weight_shape(&self) -> [usize; 4] {
        if self.transposed {
            [self.in_c, self.out_c, self.k, self.k]
        } else {
            [self.out_c, self.in_c, self.k, self.k]
        }
    }

    /// Number of weights.
    pub const fn weight_len(&self) -> usize {
        self.in_c * self.out_c * self.k * self.k
    }

    /// Multiply-accumulates for an input of `h x w` (transposed: every input pixel times the
    /// whole kernel, as frameworks count it).
    pub const fn macs(&self, in_h: usize, in_w: usize, out_h: usize, out_w: usize) -> u64 {
        let per = (self.in_c * self.out_c * self.k * self.k) as u64;
        if self.transposed {
            per * (in_h * in_w) as u64
        } else {
            per * (out_h * out_w) as u64
        }
    }
}

/// What a node computes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Op {
    /// A convolution with bias, optionally followed by BatchNorm (folded) and ReLU (fused).
    Conv {
        /// State-dict prefix of the convolution (`conv1`, `res2.conv1`, `pos_output`).
        name: &'static str,
        /// State-dict prefix of the BatchNorm that follows, if any (`bn1`, `res2.bn1`).
        bn: Option<&'static str>,
        /// ReLU after the (folded) BatchNorm.
        relu: bool,
        /// Geometry.
        spec: ConvSpec,
    },
    /// Efficient Channel Attention: channel means, Conv1d over channels (no bias), sigmoid,
    /// per-channel scaling of the input. Shape-preserving.
    Eca {
        /// State-dict prefix (`eca2`); the weight is `<name>.conv.weight`, `[1, 1, k]`.
        name: &'static str,
        /// Conv1d kernel size.
        k: usize,
    },
    /// Element-wise addition of two same-shaped tensors (residual or skip), no activation.
    Add,
    /// `k x k` max-pooling, stride `k`, no padding, floor mode (PyTorch `MaxPool2d(k)`):
    /// output `floor(h / k) x floor(w / k)`. Its output has its input's quantization.
    MaxPool {
        /// Window and stride.
        k: usize,
    },
    /// Bilinear upsampling by an integer `factor` with `align_corners = true` (PyTorch
    /// `UpsamplingBilinear2d(scale_factor)`): output pixel `o` samples input coordinate
    /// `o * (n - 1) / (factor * n - 1)`. Its output has its input's quantization.
    Upsample {
        /// Scale factor (2 in GG-CNN2).
        factor: usize,
    },
}

/// The role of an element-wise addition (for reports and the blob).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Role {
    /// An ordinary layer.
    Layer,
    /// One of the four output heads, in [`Head`] order.
    Head(Head),
}

/// The four output maps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Head {
    /// Grasp quality.
    Pos,
    /// cos(2 theta).
    Cos,
    /// sin(2 theta).
    Sin,
    /// Gripper width / 150.
    Width,
}

impl Head {
    /// The heads in output order.
    pub const ALL: [Head; 4] = [Head::Pos, Head::Cos, Head::Sin, Head::Width];
    /// State-dict prefix of the head's convolution.
    pub const fn name(self) -> &'static str {
        match self {
            Head::Pos => "pos_output",
            Head::Cos => "cos_output",
            Head::Sin => "sin_output",
            Head::Width => "width_output",
        }
    }
}

/// One step of the graph.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Node {
    /// What it computes.
    pub op: Op,
    /// Input tensors; only the first `n_inputs` are meaningful (Add has two, others one).
    pub inputs: [TensorId; 2],
    /// How many of `inputs` are used.
    pub n_inputs: usize,
    /// Shape of the tensor it writes (tensor `index + 1`).
    pub out_shape: Shape,
    /// Name of the tensor it writes, as PyTorch hooks would see it: the BatchNorm name for a
    /// conv with BN (`bn1`, `res1.bn2`), the conv name otherwise (`conv6`), `ecaN` for ECA,
    /// `resN` for a residual block's output, `skip5` / `skip6` for the FPN additions; the
    /// module name for the GG-CNNs (`convt2`, `features.4`).
    pub label: &'static str,
    /// Layer or output head.
    pub role: Role,
}

impl Node {
    /// The used inputs.
    pub fn inputs(&self) -> &[TensorId] {
        &self.inputs[..self.n_inputs]
    }
}

const PLACEHOLDER: Node = Node {
    op: Op::Add,
    inputs: [0, 0],
    n_inputs: 0,
    out_shape: Shape::new(0, 0, 0),
    label: "",
    role: Role::Layer,
};

const RES_CONV1: [&str; 5] = [
    "res1.conv1",
    "res2.conv1",
    "res3.conv1",
    "res4.conv1",
    "res5.conv1",
];
const RES_CONV2: [&str; 5] = [
    "res1.conv2",
    "res2.conv2",
    "res3.conv2",
    "res4.conv2",
    "res5.conv2",
];
const RES_BN1: [&str; 5] = ["res1.bn1", "res2.bn1", "res3.bn1", "res4.bn1", "res5.bn1"];
const RES_BN2: [&str; 5] = ["res1.bn2", "res2.bn2", "res3.bn2", "res4.bn2", "res5.bn2"];
const RES_OUT: [&str; 5] = ["res1", "res2", "res3", "res4", "res5"];

/// ECA's Conv1d kernel size for `channels` channels: `t = int(|(log2(C) + 1) / 2|)`, `k = t`
/// if odd else `t + 1` (3 for 16, 32 and 64 channels, 5 for 128).
///
/// `(log2 C + 1) / 2 >= n` exactly when `C >= 2^(2n - 1)`, so `t` is found in integers.
pub const fn eca_kernel_size(channels: usize) -> usize {
    let mut t = 0;
    while 2 * t + 1 < usize::BITS as usize && channels >= (1usize << (2 * t + 1)) {
        t += 1;
    }
    if t % 2 == 1 {
        t
    } else {
        t + 1
    }
}

/// A concrete network graph: nodes in execution order plus the shapes of all tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Graph {
    spec: NetSpec,
    nodes: [Node; MAX_NODES],
    len: usize,
    outputs: [TensorId; 4],
}

struct Builder {
    nodes: [Node; MAX_NODES],
    len: usize,
    in_shape: Shape,
}

impl Builder {
    const fn shape(&self, t: TensorId) -> Shape {
        if t == 0 {
            self.in_shape
        } else {
            self.nodes[t - 1].out_shape
        }
    }

    const fn push(&mut self, node: Node) -> TensorId {
        self.nodes[self.len] = node;
        self.len += 1;
        self.len
    }

    #[allow(clippy::too_many_arguments)]
    const fn conv(
        &mut self,
        input: TensorId,
        name: &'static str,
        bn: Option<&'static str>,
        relu: bool,
        out_c: usize,
        geom: (usize, usize, usize, usize, bool),
        label: &'static str,
        role: Role,
    ) -> TensorId {
        self.conv_d(input, name, bn, relu, out_c, geom, 1, label, role)
    }

    #[allow(clippy::too_many_arguments)]
    const fn conv_d(
        &mut self,
        input: TensorId,
        name: &'static str,
        bn: Option<&'static str>,
        relu: bool,
        out_c: usize,
        geom: (usize, usize, usize, usize, bool),
        dilation: usize,
        label: &'static str,
        role: Role,
    ) -> TensorId {
        let s = self.shape(input);
        let (k, stride, pad, out_pad, transposed) = geom;
        let spec = ConvSpec {
            transposed,
            in_c: s.c,
            out_c,
            k,
            stride,
            pad,
            out_pad,
            dilation,
        };
        let (h, w) = match spec.out_hw(s.h, s.w) {
            Some(hw) => hw,
            None => (0, 0),
        };
        self.push(Node {
            op: Op::Conv {
                name,
                bn,
                relu,
                spec,
            },
            inputs: [input, 0],
            n_inputs: 1,
            out_shape: Shape::new(out_c, h, w),
            label,
            role,
        })
    }

    const fn eca(&mut self, input: TensorId, name: &'static str) -> TensorId {
        let s = self.shape(input);
        self.push(Node {
            op: Op::Eca {
                name,
                k: eca_kernel_size(s.c),
            },
            inputs: [input, 0],
            n_inputs: 1,
            out_shape: s,
            label: name,
            role: Role::Layer,
        })
    }

    /// A plain convolution with ReLU, labelled by its name (the GG-CNNs' layers).
    const fn relu_conv(
        &mut self,
        input: TensorId,
        name: &'static str,
        out_c: usize,
        geom: (usize, usize, usize, usize, bool),
        dilation: usize,
    ) -> TensorId {
        self.conv_d(
            input,
            name,
            None,
            true,
            out_c,
            geom,
            dilation,
            name,
            Role::Layer,
        )
    }

    const fn max_pool(&mut self, input: TensorId, k: usize, label: &'static str) -> TensorId {
        let s = self.shape(input);
        self.push(Node {
            op: Op::MaxPool { k },
            inputs: [input, 0],
            n_inputs: 1,
            out_shape: Shape::new(s.c, s.h / k, s.w / k),
            label,
            role: Role::Layer,
        })
    }

    const fn upsample(&mut self, input: TensorId, factor: usize, label: &'static str) -> TensorId {
        let s = self.shape(input);
        self.push(Node {
            op: Op::Upsample { factor },
            inputs: [input, 0],
            n_inputs: 1,
            out_shape: Shape::new(s.c, s.h * factor, s.w * factor),
            label,
            role: Role::Layer,
        })
    }

    /// The four heads on `x`, each a `k x k` valid convolution to one channel.
    const fn heads(&mut self, x: TensorId, k: usize) -> [TensorId; 4] {
        let mut outputs = [0; 4];
        let mut h = 0;
        while h < 4 {
            let head = Head::ALL[h];
            outputs[h] = self.conv(
                x,
                head.name(),
                None,
                false,
                1,
                (k, 1, 0, 0, false),
                head.name(),
                Role::Head(head),
            );
            h += 1;
        }
        outputs
    }

    /// ECA-GraspNet or GR-ConvNet3: encoder, residual blocks, decoder, heads (DESIGN 2).
    const fn resnet(&mut self, arch: Arch, c: usize) -> [TensorId; 4] {
        let eca = matches!(arch, Arch::EcaGraspNet);
        let l = Role::Layer;
        let e1 = self.conv(
            0,
            "conv1",
            Some("bn1"),
            true,
            c,
            (9, 1, 4, 0, false),
            "bn1",
            l,
        );
        let mut e2 = self.conv(
            e1,
            "conv2",
            Some("bn2"),
            true,
            2 * c,
            (4, 2, 1, 0, false),
            "bn2",
            l,
        );
        if eca {
            e2 = self.eca(e2, "eca2");
        }
        let mut x = self.conv(
            e2,
            "conv3",
            Some("bn3"),
            true,
            4 * c,
            (4, 2, 1, 0, false),
            "bn3",
            l,
        );
        if eca {
            x = self.eca(x, "eca3");
        }
        let mut r = 0;
        while r < arch.residual_blocks() {
            let t = self.conv(
                x,
                RES_CONV1[r],
                Some(RES_BN1[r]),
                true,
                4 * c,
                (3, 1, 1, 0, false),
                RES_BN1[r],
                l,
            );
            let t = self.conv(
                t,
                RES_CONV2[r],
                Some(RES_BN2[r]),
                false,
                4 * c,
                (3, 1, 1, 0, false),
                RES_BN2[r],
                l,
            );
            x = self.add(t, x, RES_OUT[r]);
            r += 1;
        }
        let d6 = if eca {
            let d4 = self.conv(
                x,
                "conv4",
                Some("bn4"),
                true,
                2 * c,
                (4, 2, 1, 0, true),
                "bn4",
                l,
            );
            let d4 = self.eca(d4, "eca4");
            let s5 = self.add(d4, e2, "skip5");
            let d5 = self.conv(
                s5,
                "conv5",
                Some("bn5"),
                true,
                c,
                (4, 2, 1, 0, true),
                "bn5",
                l,
            );
            let d5 = self.eca(d5, "eca5");
            let s6 = self.add(d5, e1, "skip6");
            self.conv(
                s6,
                "conv6",
                Some("bn6"),
                true,
                c,
                (9, 1, 4, 0, true),
                "bn6",
                l,
            )
        } else {
            let d4 = self.conv(
                x,
                "conv4",
                Some("bn4"),
                true,
                2 * c,
                (4, 2, 1, 1, true),
                "bn4",
                l,
            );
            let d5 = self.conv(
                d4,
                "conv5",
                Some("bn5"),
                true,
                c,
                (4, 2, 2, 1, true),
                "bn5",
                l,
            );
            self.conv(d5, "conv6", None, false, c, (9, 1, 4, 0, true), "conv6", l)
        };
        let head_k = if eca { 1 } else { 2 };
        self.heads(d6, head_k)
    }

    /// GG-CNN (`models/ggcnn.py`): conv 9/s3/p3, 5/s2/p2, 3/s2/p1; ConvT 3/s2/p1/op1,
    /// 5/s2/p2/op1, 9/s3/p3/op1; ReLU after each; 2 x 2 heads.
    const fn ggcnn(&mut self, c: usize) -> [TensorId; 4] {
        let x = self.relu_conv(0, "conv1", c, (9, 3, 3, 0, false), 1);
        let x = self.relu_conv(x, "conv2", c / 2, (5, 2, 2, 0, false), 1);
        let x = self.relu_conv(x, "conv3", c / 4, (3, 2, 1, 0, false), 1);
        let x = self.relu_conv(x, "convt1", c / 4, (3, 2, 1, 1, true), 1);
        let x = self.relu_conv(x, "convt2", c / 2, (5, 2, 2, 1, true), 1);
        let x = self.relu_conv(x, "convt3", c, (9, 3, 3, 1, true), 1);
        self.heads(x, 2)
    }

    /// GG-CNN2 (`models/ggcnn2.py`, the `features` Sequential): conv 11/p5, 5/p2, pool,
    /// 5/p2, 5/p2, pool, 5/p4 dilation 2, 5/p8 dilation 4, up x2, 3/p1, up x2, 3/p1, ReLU
    /// after each conv; 1 x 1 heads.
    const fn ggcnn2(&mut self, c: usize) -> [TensorId; 4] {
        let x = self.relu_conv(0, "features.0", c, (11, 1, 5, 0, false), 1);
        let x = self.relu_conv(x, "features.2", c, (5, 1, 2, 0, false), 1);
        let x = self.max_pool(x, 2, "features.4");
        let x = self.relu_conv(x, "features.5", c, (5, 1, 2, 0, false), 1);
        let x = self.relu_conv(x, "features.7", c, (5, 1, 2, 0, false), 1);
        let x = self.max_pool(x, 2, "features.9");
        let x = self.relu_conv(x, "features.10", 2 * c, (5, 1, 4, 0, false), 2);
        let x = self.relu_conv(x, "features.12", 2 * c, (5, 1, 8, 0, false), 4);
        let x = self.upsample(x, 2, "features.14");
        let x = self.relu_conv(x, "features.15", c, (3, 1, 1, 0, false), 1);
        let x = self.upsample(x, 2, "features.17");
        let x = self.relu_conv(x, "features.18", c, (3, 1, 1, 0, false), 1);
        self.heads(x, 1)
    }

    const fn add(&mut self, a: TensorId, b: TensorId, label: &'static str) -> TensorId {
        let s = self.shape(a);
        self.push(Node {
            op: Op::Add,
            inputs: [a, b],
            n_inputs: 2,
            out_shape: s,
            label,
            role: Role::Layer,
        })
    }
}

impl Graph {
    /// Builds the graph for `spec`, checking that it is supported.
    pub const fn new(spec: NetSpec) -> Result<Graph, SpecError> {
        if !(spec.in_channels == 1 || spec.in_channels == 3 || spec.in_channels == 4) {
            return Err(SpecError::InChannels {
                found: spec.in_channels,
            });
        }
        if spec.channels == 0 || spec.channels > 1024 {
            return Err(SpecError::Channels {
                found: spec.channels,
            });
        }
        if spec.height == 0
            || spec.width == 0
            || !spec.height.is_multiple_of(4)
            || !spec.width.is_multiple_of(4)
            || spec.height > 4096
            || spec.width > 4096
        {
            return Err(SpecError::Resolution {
                height: spec.height,
                width: spec.width,
            });
        }
        let c = spec.channels;
        if matches!(spec.arch, Arch::GgCnn) && !c.is_multiple_of(4) {
            return Err(SpecError::ChannelMultiple {
                found: c,
                multiple: 4,
            });
        }
        let mut b = Builder {
            nodes: [PLACEHOLDER; MAX_NODES],
            len: 0,
            in_shape: Shape::new(spec.in_channels, spec.height, spec.width),
        };
        let outputs = match spec.arch {
            Arch::EcaGraspNet | Arch::GrConvNet3 => b.resnet(spec.arch, c),
            Arch::GgCnn => b.ggcnn(c),
            Arch::GgCnn2 => b.ggcnn2(c),
        };
        let out = b.shape(outputs[0]);
        if out.h != spec.height || out.w != spec.width {
            return Err(SpecError::OutputSize {
                height: spec.height,
                width: spec.width,
                out_h: out.h,
                out_w: out.w,
            });
        }
        Ok(Graph {
            spec,
            nodes: b.nodes,
            len: b.len,
            outputs,
        })
    }

    /// The spec the graph was built from.
    pub const fn spec(&self) -> NetSpec {
        self.spec
    }

    /// The nodes in execution order.
    pub fn nodes(&self) -> &[Node] {
        &self.nodes[..self.len]
    }

    /// Number of nodes.
    pub const fn len(&self) -> usize {
        self.len
    }

    /// True for a graph without nodes (never, for a built graph).
    pub const fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Node `i` (const-callable; panics when out of range, like indexing).
    pub const fn node(&self, i: usize) -> &Node {
        assert!(i < self.len);
        &self.nodes[i]
    }

    /// Number of tensors (input plus one per node).
    pub const fn tensor_count(&self) -> usize {
        self.len + 1
    }

    /// Shape of tensor `t`.
    pub const fn shape(&self, t: TensorId) -> Shape {
        if t == 0 {
            Shape::new(self.spec.in_channels, self.spec.height, self.spec.width)
        } else {
            self.nodes[t - 1].out_shape
        }
    }

    /// The input tensor's shape.
    pub const fn input_shape(&self) -> Shape {
        self.shape(0)
    }

    /// The four output tensors, in [`Head::ALL`] order.
    pub const fn outputs(&self) -> [TensorId; 4] {
        self.outputs
    }

    /// Shape of each output map (all four are `1 x H x W`).
    pub const fn output_shape(&self) -> Shape {
        self.shape(self.outputs[0])
    }

    /// The node that writes tensor `t` (`None` for the input).
    pub const fn producer(&self, t: TensorId) -> Option<&Node> {
        if t == 0 || t > self.len {
            None
        } else {
            Some(&self.nodes[t - 1])
        }
    }

    /// Index of the last node that reads tensor `t`; `None` when nothing reads it (outputs).
    pub const fn last_use(&self, t: TensorId) -> Option<usize> {
        let mut i = self.len;
        while i > 0 {
            i -= 1;
            let n = &self.nodes[i];
            let mut j = 0;
            while j < n.n_inputs {
                if n.inputs[j] == t {
                    return Some(i);
                }
                j += 1;
            }
        }
        None
    }

    /// The tensor labelled `label` (see [`Node::label`]).
    pub fn tensor_by_label(&self, label: &str) -> Option<TensorId> {
        self.nodes()
            .iter()
            .position(|n| n.label == label)
            .map(|i| i + 1)
    }

    /// Multiply-accumulates of one frame (convolutions only; ECA and additions are negligible).
    pub const fn macs(&self) -> u64 {
        let mut total = 0;
        let mut i = 0;
        while i < self.len {
            total += self.node_macs(i);
            i += 1;
        }
        total
    }

    /// Multiply-accumulates of node `i` (0 for ECA and additions).
    pub const fn node_macs(&self, i: usize) -> u64 {
        let n = &self.nodes[i];
        match n.op {
            Op::Conv { spec, .. } => {
                let s = self.shape(n.inputs[0]);
                spec.macs(s.h, s.w, n.out_shape.h, n.out_shape.w)
            }
            _ => 0,
        }
    }

    /// Visits every state-dict tensor the graph expects, with its PyTorch shape (scalars as
    /// an empty shape), in execution order. `num_batches_tracked` (int64) is included.
    pub fn for_each_param(&self, mut f: impl FnMut(Param<'_>)) {
        for n in self.nodes() {
            match n.op {
                Op::Conv { name, bn, spec, .. } => {
                    let ws = spec.weight_shape();
                    f(Param::new(name, "weight", &ws, ParamKind::F32));
                    f(Param::new(name, "bias", &[spec.out_c], ParamKind::F32));
                    if let Some(bn) = bn {
                        for field in ["weight", "bias", "running_mean", "running_var"] {
                            f(Param::new(bn, field, &[spec.out_c], ParamKind::F32));
                        }
                        f(Param::new(
                            bn,
                            "num_batches_tracked",
                            &[],
                            ParamKind::Counter,
                        ));
                    }
                }
                Op::Eca { name, k } => {
                    f(Param::new(name, "conv.weight", &[1, 1, k], ParamKind::F32))
                }
                Op::Add | Op::MaxPool { .. } | Op::Upsample { .. } => {}
            }
        }
    }

    /// Number of trainable parameters (BatchNorm running statistics excluded), as PyTorch's
    /// `sum(p.numel() for p in model.parameters())` counts them.
    pub fn param_count(&self) -> usize {
        let mut total = 0;
        self.for_each_param(|p| {
            if p.trainable() {
                total += p.numel();
            }
        });
        total
    }
}

/// The element type of a state-dict entry.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamKind {
    /// A float32 tensor.
    F32,
    /// BatchNorm's `num_batches_tracked` (an int64 scalar, ignored at inference).
    Counter,
}

/// One expected state-dict entry: `prefix.field` with its shape.
#[derive(Clone, Copy, Debug)]
pub struct Param<'a> {
    /// Module prefix (`res1.bn2`).
    pub prefix: &'static str,
    /// Field (`weight`, `running_var`, `conv.weight`).
    pub field: &'static str,
    /// PyTorch shape.
    pub shape: &'a [usize],
    /// Element type.
    pub kind: ParamKind,
}

impl<'a> Param<'a> {
    fn new(prefix: &'static str, field: &'static str, shape: &'a [usize], kind: ParamKind) -> Self {
        Param {
            prefix,
            field,
            shape,
            kind,
        }
    }

    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// True for entries PyTorch counts as parameters (not running statistics or counters).
    pub fn trainable(&self) -> bool {
        self.kind == ParamKind::F32 && !self.field.starts_with("running_")
    }

    /// Writes the full key (`res1.bn2.running_var`) into `out` (host convenience).
    #[cfg(feature = "std")]
    pub fn key(&self) -> std::string::String {
        std::format!("{}.{}", self.prefix, self.field)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eca_kernel_sizes() {
        assert_eq!(eca_kernel_size(16), 3);
        assert_eq!(eca_kernel_size(32), 3);
        assert_eq!(eca_kernel_size(64), 3);
        assert_eq!(eca_kernel_size(128), 5);
        assert_eq!(eca_kernel_size(8), 3); // t = int(2) = 2 -> 3
        assert_eq!(eca_kernel_size(2), 1); // t = int(1) = 1 -> 1
        assert_eq!(eca_kernel_size(1), 1); // t = int(0.5) = 0 -> 1
        assert_eq!(eca_kernel_size(512), 5); // t = int(5) = 5 -> 5
        assert_eq!(eca_kernel_size(2048), 7); // t = int(6) = 6 -> 7
                                              // against the float formula for every C up to 4096
        for c in 1..4096usize {
            let t = (((c as f64).log2() + 1.0) / 2.0).abs() as usize;
            let k = if t % 2 == 1 { t } else { t + 1 };
            assert_eq!(eca_kernel_size(c), k, "C = {c}");
        }
    }

    #[test]
    fn sizes_match_design() {
        let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 32, 224, 224)).unwrap();
        assert_eq!(g.param_count(), 1_604_914);
        assert_eq!(g.len(), 28);
        let g16 = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 16, 224, 224)).unwrap();
        assert_eq!(g16.param_count(), 404_896);
        assert!(
            (g16.macs() as f64 / 1e9 - 2.64).abs() < 0.01,
            "{}",
            g16.macs()
        );
        let g112 = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 16, 112, 112)).unwrap();
        assert!((g112.macs() as f64 / 1e9 - 0.66).abs() < 0.01);
        assert!((g.macs() as f64 / 1e9 - 10.03).abs() < 0.01);
        let gr = Graph::new(NetSpec::new(Arch::GrConvNet3, 4, 16, 224, 224)).unwrap();
        assert_eq!(gr.param_count(), 479_156);
        assert_eq!(gr.len(), 25);
        let mut keys = 0;
        gr.for_each_param(|_| keys += 1);
        assert_eq!(keys, 115);
        let mut keys = 0;
        g.for_each_param(|_| keys += 1);
        assert_eq!(keys, 110);
    }

    #[test]
    fn ggcnn_sizes_match_the_published_models() {
        // DESIGN 8: 62,420 and 66,676 parameters (ggcnn-architectures.json's layer lists).
        let g = Graph::new(NetSpec::new(Arch::GgCnn, 1, 32, 300, 300)).unwrap();
        assert_eq!(g.param_count(), 62_420);
        assert_eq!(g.len(), 10);
        let at = |g: &Graph, l: &str| g.shape(g.tensor_by_label(l).unwrap());
        assert_eq!(at(&g, "conv1"), Shape::new(32, 100, 100));
        assert_eq!(at(&g, "conv3"), Shape::new(8, 25, 25));
        assert_eq!(at(&g, "convt1"), Shape::new(8, 50, 50));
        assert_eq!(at(&g, "convt3"), Shape::new(32, 301, 301));
        assert_eq!(g.output_shape(), Shape::new(1, 300, 300));
        let g2 = Graph::new(NetSpec::new(Arch::GgCnn2, 1, 16, 300, 300)).unwrap();
        assert_eq!(g2.param_count(), 66_676);
        assert_eq!(g2.len(), 16);
        assert_eq!(at(&g2, "features.4"), Shape::new(16, 150, 150));
        assert_eq!(at(&g2, "features.9"), Shape::new(16, 75, 75));
        assert_eq!(at(&g2, "features.12"), Shape::new(32, 75, 75));
        assert_eq!(at(&g2, "features.14"), Shape::new(32, 150, 150));
        assert_eq!(at(&g2, "features.17"), Shape::new(16, 300, 300));
        assert_eq!(g2.output_shape(), Shape::new(1, 300, 300));
        let Op::Conv { spec, .. } = g2.node(g2.tensor_by_label("features.12").unwrap() - 1).op
        else {
            panic!("features.12 is a convolution")
        };
        assert_eq!(
            (spec.k, spec.pad, spec.dilation, spec.span()),
            (5, 8, 4, 17)
        );
        let mut keys = 0;
        g.for_each_param(|_| keys += 1);
        assert_eq!(keys, 20);
        let mut keys = 0;
        g2.for_each_param(|_| keys += 1);
        assert_eq!(keys, 24);
        // GG-CNN maps only multiples of 12 onto themselves; C must split in quarters.
        assert!(matches!(
            Graph::new(NetSpec::new(Arch::GgCnn, 1, 32, 296, 296)),
            Err(SpecError::OutputSize { out_h: 300, .. })
        ));
        assert!(Graph::new(NetSpec::new(Arch::GgCnn, 1, 32, 24, 48)).is_ok());
        assert_eq!(
            Graph::new(NetSpec::new(Arch::GgCnn, 1, 30, 300, 300)).unwrap_err(),
            SpecError::ChannelMultiple {
                found: 30,
                multiple: 4
            }
        );
        for arch in Arch::ALL {
            assert_eq!(Arch::from_code(arch.code()), Some(arch));
            assert_eq!(Arch::from_name(arch.name()), Some(arch));
        }
    }

    #[test]
    fn shapes() {
        let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 32, 224, 224)).unwrap();
        let at = |l: &str| g.shape(g.tensor_by_label(l).unwrap());
        assert_eq!(at("bn1"), Shape::new(32, 224, 224));
        assert_eq!(at("eca2"), Shape::new(64, 112, 112));
        assert_eq!(at("eca3"), Shape::new(128, 56, 56));
        assert_eq!(at("res4"), Shape::new(128, 56, 56));
        assert_eq!(at("eca4"), Shape::new(64, 112, 112));
        assert_eq!(at("eca5"), Shape::new(32, 224, 224));
        assert_eq!(at("bn6"), Shape::new(32, 224, 224));
        assert_eq!(g.output_shape(), Shape::new(1, 224, 224));
        let gr = Graph::new(NetSpec::new(Arch::GrConvNet3, 4, 16, 224, 224)).unwrap();
        let at = |l: &str| gr.shape(gr.tensor_by_label(l).unwrap());
        assert_eq!(at("bn4"), Shape::new(32, 113, 113));
        assert_eq!(at("bn5"), Shape::new(16, 225, 225));
        assert_eq!(at("conv6"), Shape::new(16, 225, 225));
        assert_eq!(gr.output_shape(), Shape::new(1, 224, 224));
        // skips read e1 / e2
        let s6 = g.tensor_by_label("skip6").unwrap();
        assert_eq!(g.producer(s6).unwrap().inputs()[1], 1);
        assert_eq!(g.last_use(1), Some(s6 - 1));
    }

    #[test]
    fn rejects_bad_specs() {
        assert_eq!(
            Graph::new(NetSpec::new(Arch::EcaGraspNet, 2, 32, 224, 224)).unwrap_err(),
            SpecError::InChannels { found: 2 }
        );
        assert!(Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 32, 222, 224)).is_err());
        assert!(Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 0, 224, 224)).is_err());
        for h in [4usize, 8, 12, 64, 100] {
            let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 1, 8, h, 2 * h)).unwrap();
            assert_eq!(g.output_shape(), Shape::new(1, h, 2 * h));
            let g = Graph::new(NetSpec::new(Arch::GrConvNet3, 3, 8, h, h)).unwrap();
            assert_eq!(g.output_shape(), Shape::new(1, h, h));
        }
    }

    const _CONST_BUILD: Graph = match Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 16, 112, 112)) {
        Ok(g) => g,
        Err(_) => panic!("spec"),
    };
}
