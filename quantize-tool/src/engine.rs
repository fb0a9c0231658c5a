//! The int8 runtime driven from the host ([`Int8Engine`]): a validated blob, an execution
//! [`Schedule`] and an owned arena; what one frame produces ([`Int8Frame`]); the conversions
//! between the float reference's CHW tensors and the runtime's HWC int8 frames
//! ([`quantize_input`], [`dequantize_hwc`]); and the checks every command applies to the
//! grasps it reports ([`MAX_GRASPS`], [`check_finite`]).
//!
//! `detect`, `eval`, `demo` and the SQNR measurement all run the runtime through this module;
//! it depends on none of them.

use anyhow::{bail, Result};
use eca_grasp::arena::align_arena;
use eca_grasp::blob::{Model, TensorQuant};
use eca_grasp::float_ref::Tensor;
use eca_grasp::graph::{Head, Shape, TensorId};
use eca_grasp::grasp::{DecodeConfig, Grasp};
use eca_grasp::kernels::{Backend, Precision};
use eca_grasp::quant::QuantParams;
use eca_grasp::runner::Runner;
use eca_grasp::stream::{stream_plan_mixed, stream_plan_mixed_within, StreamPlan, StreamRunner};

use crate::cornell::Prepared;
use crate::schedule::Schedule;

/// Most grasps reported per image or frame (`eval`'s metric scores the first; `detect
/// --grasps` is at most this).
pub const MAX_GRASPS: usize = 8;

/// Refuses grasps with a non-finite field (a blob whose output scales overflow would
/// otherwise print `inf` lengths as a success): the error names `origin`.
pub fn check_finite(grasps: &[Grasp], origin: &str) -> Result<()> {
    for (i, g) in grasps.iter().enumerate() {
        let fields = [
            ("row", g.row),
            ("col", g.col),
            ("angle", g.angle),
            ("length", g.length),
            ("width", g.width),
            ("quality", g.quality),
        ];
        if let Some((name, v)) = fields.iter().find(|(_, v)| !v.is_finite()) {
            bail!(
                "{origin}: grasp {} has a non-finite {name} ({v}); the blob's output scales are not usable",
                i + 1
            );
        }
    }
    Ok(())
}

/// Quantizes a CHW float tensor into the runtime's HWC int8 layout.
pub fn quantize_input(t: &Tensor, q: QuantParams, out: &mut [i8]) -> Result<()> {
    eca_grasp::preprocess::quantize_chw(&t.data, t.shape, q, out)?;
    Ok(())
}

/// Dequantizes an HWC int8 tensor into CHW floats (the float reference's layout).
pub fn dequantize_hwc(data: &[i8], shape: Shape, q: QuantParams) -> Vec<f32> {
    let mut out = vec![0f32; shape.len()];
    for c in 0..shape.c {
        for y in 0..shape.h {
            for x in 0..shape.w {
                out[(c * shape.h + y) * shape.w + x] =
                    q.dequantize(data[(y * shape.w + x) * shape.c + c]);
            }
        }
    }
    out
}

/// Dequantizes an HWC tensor of precision `p` held in `data` (int16 little-endian) into CHW
/// floats.
pub fn dequantize_hwc_bytes(data: &[u8], p: Precision, shape: Shape, q: QuantParams) -> Vec<f32> {
    let mut out = vec![0f32; shape.len()];
    for c in 0..shape.c {
        for y in 0..shape.h {
            for x in 0..shape.w {
                let v = eca_grasp::kernels::wide::value(data, p, (y * shape.w + x) * shape.c + c);
                out[(c * shape.h + y) * shape.w + x] = q.scale * (v - q.zero_point) as f32;
            }
        }
    }
    out
}

/// [`dequantize_hwc_bytes`] of a tensor as the runners' observers show it (its bytes as
/// `i8`).
pub fn dequantize_raw(data: &[i8], p: Precision, shape: Shape, q: QuantParams) -> Vec<f32> {
    dequantize_hwc_bytes(bytemuck::cast_slice(data), p, shape, q)
}

/// What one int8 frame produced.
#[derive(Clone, Debug)]
pub struct Int8Frame {
    /// The four maps' bytes in [`Head::ALL`] order (row-major `H x W`): one byte a value
    /// for int8 heads, two (little-endian) for int16 ([`Int8Frame::precision`]).
    pub maps: [Vec<i8>; 4],
    /// The heads' precision.
    pub precision: Precision,
    /// Decoded grasps, best first.
    pub grasps: Vec<Grasp>,
}

impl Int8Frame {
    /// Map `head`'s values.
    pub fn values(&self, head: Head) -> Vec<i32> {
        let b: &[u8] = bytemuck::cast_slice(&self.maps[head as usize]);
        (0..b.len() / self.precision.bytes())
            .map(|i| eca_grasp::kernels::wide::value(b, self.precision, i))
            .collect()
    }

    /// Map `head`'s values dequantized with `q` (the head's quantization parameters).
    pub fn dequantized(&self, head: Head, q: QuantParams) -> Vec<f32> {
        self.values(head)
            .iter()
            .map(|&v| q.scale * (v - q.zero_point) as f32)
            .collect()
    }

    /// CRC-32 (ISO-HDLC) of the four int8 maps concatenated in [`Head::ALL`] order: the
    /// figure the firmware prints as `maps-crc32`.
    pub fn maps_crc32(&self) -> u32 {
        // The runtime's one definition, each map given as a single row.
        eca_grasp::runner::maps_crc32_rows(|head, _| &self.maps[head as usize], 1)
    }
}

/// Runs the int8 runtime on the host: a validated blob, an execution [`Schedule`] and an
/// owned arena sized for it.
pub struct Int8Engine<'b> {
    model: Model<'b>,
    /// The streamed plan: present exactly when the schedule is [`Schedule::Streamed`].
    stream: Option<Box<StreamPlan>>,
    arena: Vec<u8>,
}

impl<'b> Int8Engine<'b> {
    /// Parses `blob` and allocates the arena of the tensor schedule ([`Schedule::Tensors`],
    /// which every observer-based use needs).
    pub fn new(blob: &'b [u8]) -> Result<Self> {
        Self::with_schedule(blob, Schedule::Tensors)
    }

    /// Parses `blob` ([`Model::from_bytes`], which refuses a blob the runtime cannot use, a
    /// tensor scale outside [`SCALE_MIN`](eca_grasp::quant::SCALE_MIN)`..=`
    /// [`SCALE_MAX`](eca_grasp::quant::SCALE_MAX) included) and allocates the arena of
    /// `schedule`. With [`Schedule::Streamed`], fails where the blob's graph has no streamed
    /// plan, and [`Int8Engine::run_raw`] / [`Int8Engine::run`] never call their observer.
    pub fn with_schedule(blob: &'b [u8], schedule: Schedule) -> Result<Self> {
        Self::with_stream_budget(blob, schedule, None)
    }

    /// [`Int8Engine::with_schedule`]; with [`Schedule::Streamed`] and a `stream_budget`, the
    /// streamed plan that executes the fewest MACs in at most that many arena bytes
    /// ([`stream_plan_mixed_within`]: it keeps more tensors whole instead of recomputing them; the
    /// same maps). `None`: the smallest plan ([`stream_plan_mixed`], the boards' default). A budget
    /// with the tensor schedule is an error.
    pub fn with_stream_budget(
        blob: &'b [u8],
        schedule: Schedule,
        stream_budget: Option<usize>,
    ) -> Result<Self> {
        if stream_budget.is_some() && schedule != Schedule::Streamed {
            bail!("a streamed-plan budget needs the streamed schedule (--schedule streamed)");
        }
        // The reader validates everything the runtime relies on, tensor scales included
        // (`SCALE_MIN..=SCALE_MAX`: every figure derived from them stays finite).
        let model = Model::from_bytes(blob)?;
        let (stream, bytes) = match schedule {
            Schedule::Tensors => (
                None,
                crate::precision::arena_bytes(
                    model.graph(),
                    &(0..model.graph().tensor_count())
                        .map(|t| model.precision(t))
                        .collect::<Vec<_>>(),
                ),
            ),
            Schedule::Streamed => {
                // Sized for the blob's int16 tensors (none for an int8 blob).
                let wide = model.wide_mask();
                let sp = match stream_budget {
                    None => stream_plan_mixed(model.graph(), 0, wide),
                    Some(b) => stream_plan_mixed_within(model.graph(), wide, b),
                }
                .map_err(|e| {
                    anyhow::anyhow!(
                        "the streamed schedule is unavailable for {:?}: {e}",
                        model.spec()
                    )
                })?;
                let bytes = sp.bytes();
                (Some(Box::new(sp)), bytes)
            }
        };
        Ok(Int8Engine {
            model,
            stream,
            arena: vec![0u8; bytes + 16],
        })
    }

    /// The model.
    pub fn model(&self) -> &Model<'b> {
        &self.model
    }

    /// The execution schedule.
    pub fn schedule(&self) -> Schedule {
        if self.stream.is_some() {
            Schedule::Streamed
        } else {
            Schedule::Tensors
        }
    }

    /// The streamed plan in use (`None` with the tensor schedule).
    pub fn stream_plan(&self) -> Option<&StreamPlan> {
        self.stream.as_deref()
    }

    /// Arena bytes the schedule needs (the owned buffer has 16 more, for alignment).
    pub fn arena_bytes(&self) -> usize {
        self.arena.len() - 16
    }

    /// Quantization of tensor `t`.
    pub fn quant(&self, t: TensorId) -> QuantParams {
        let tq = self.model.tensor_quant(t).unwrap_or(TensorQuant {
            scale: 1.0,
            zero_point: 0,
        });
        QuantParams::new(tq.scale, tq.zero_point)
    }

    /// Runs one already-quantized HWC frame with backend `B` and decodes the grasps.
    ///
    /// With [`Schedule::Tensors`], every node output is shown to `observer` as it is
    /// computed. With [`Schedule::Streamed`], `observer` is **never called**: only the final
    /// maps exist, so calibration, SQNR and per-layer reports must use the tensor schedule.
    pub fn run_raw<B: Backend>(
        &mut self,
        frame: &[i8],
        observer: impl FnMut(TensorId, &[i8]),
    ) -> Result<Int8Frame> {
        let graph = *self.model.graph();
        let in_shape = graph.input_shape();
        let in_bytes = in_shape.len() * self.model.precision(0).bytes();
        if frame.len() != in_bytes {
            bail!(
                "frame has {} bytes, the model's input {} ({})",
                frame.len(),
                in_bytes,
                in_shape
            );
        }
        let precision = self.model.precision(graph.outputs()[0]);
        let (maps, grasps) = match self.stream.as_deref() {
            None => {
                let mut runner = Runner::new(self.model, align_arena(&mut self.arena))?;
                runner.input_mut().copy_from_slice(frame);
                runner.run_with::<B>(observer)?;
                let maps = Head::ALL.map(|h| runner.output(h).to_vec());
                let grasps = runner
                    .detect::<MAX_GRASPS>(&DecodeConfig::DEFAULT)?
                    .into_iter()
                    .collect();
                (maps, grasps)
            }
            Some(sp) => {
                let mut runner = StreamRunner::new(self.model, sp, align_arena(&mut self.arena))?;
                let out = graph.output_shape();
                let mut maps = Head::ALL.map(|_| Vec::with_capacity(out.h * out.w));
                let det = runner.run_detect_tapped::<B, MAX_GRASPS>(
                    frame,
                    &DecodeConfig::DEFAULT,
                    |_, rows| {
                        for (m, row) in maps.iter_mut().zip(rows) {
                            m.extend_from_slice(row);
                        }
                    },
                )?;
                (maps, det.grasps.into_iter().collect())
            }
        };
        Ok(Int8Frame {
            maps,
            precision,
            grasps,
        })
    }

    /// Quantizes a float CHW input and runs it with the compile-time backend (`observer` as
    /// in [`Int8Engine::run_raw`]: never called with [`Schedule::Streamed`]).
    pub fn run(
        &mut self,
        input: &Tensor,
        observer: impl FnMut(TensorId, &[i8]),
    ) -> Result<Int8Frame> {
        let frame = self.quantize_frame(input)?;
        self.run_raw::<eca_grasp::kernels::Active>(&frame, observer)
    }

    /// Pre-processes `prep`'s raw frame straight to int8 ([`Prepared::int8`], the crate's
    /// [`eca_grasp::preprocess::to_int8`], the firmware's code) and runs it with the
    /// compile-time backend.
    pub fn run_prepared(&mut self, prep: &Prepared) -> Result<Int8Frame> {
        if prep.input.shape != self.model.graph().input_shape() {
            bail!(
                "input is {}, the model expects {}",
                prep.input.shape,
                self.model.graph().input_shape()
            );
        }
        let frame = self.frame_of(prep)?;
        self.run_raw::<eca_grasp::kernels::Active>(&frame, |_, _| {})
    }

    /// The input frame of `prep` as the model reads it: int8 straight from the raw frame
    /// ([`Prepared::int8`]); for a model with an int16 input, the pre-processed float input
    /// quantized to int16 (its little-endian bytes as `i8`).
    pub fn frame_of(&self, prep: &Prepared) -> Result<Vec<i8>> {
        if self.model.precision(0) == Precision::Int8 {
            return Ok(prep.int8(self.quant(0))?);
        }
        self.quantize_frame(&prep.input)
    }

    /// The quantized HWC frame of a float CHW input.
    pub fn quantize_frame(&self, input: &Tensor) -> Result<Vec<i8>> {
        let mut frame = vec![0i8; input.shape.len()];
        if input.shape != self.model.graph().input_shape() {
            bail!(
                "input is {}, the model expects {}",
                input.shape,
                self.model.graph().input_shape()
            );
        }
        if self.model.precision(0) == Precision::Int16 {
            // HWC int16, little-endian bytes.
            let q = self.quant(0);
            let q = eca_grasp::quant::QuantParams::new(q.scale, q.zero_point);
            let s = input.shape;
            let mut bytes = Vec::with_capacity(2 * s.len());
            for y in 0..s.h {
                for x in 0..s.w {
                    for c in 0..s.c {
                        let v = q.quantize16(input.at(c, y, x));
                        bytes.extend_from_slice(&v.to_le_bytes());
                    }
                }
            }
            return Ok(bytes.into_iter().map(|b| b as i8).collect());
        }
        quantize_input(input, self.quant(0), &mut frame)?;
        Ok(frame)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use eca_grasp::float_ref::{FloatModel, StateDict};
    use eca_grasp::graph::{Arch, Graph, NetSpec};

    #[test]
    fn both_schedules_give_the_same_frame_and_streamed_observes_nothing() {
        let graph = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 4, 32, 32)).unwrap();
        let model = FloatModel::new(graph, &StateDict::random(&graph, 9)).unwrap();
        let shape = graph.input_shape();
        let input = Tensor::new(
            shape,
            (0..shape.len())
                .map(|i| ((i % 23) as f32 / 11.0) - 1.0)
                .collect(),
        )
        .unwrap();
        let method = crate::calibrate::Method::MinMax;
        let (blob, _) =
            crate::pipeline::quantize_model(&model, std::slice::from_ref(&input), method, "t")
                .expect("blob");
        let mut tensors = Int8Engine::new(&blob).unwrap();
        let mut streamed = Int8Engine::with_schedule(&blob, Schedule::Streamed).unwrap();
        assert_eq!(tensors.schedule(), Schedule::Tensors);
        assert_eq!(streamed.schedule(), Schedule::Streamed);
        assert_eq!(
            streamed.arena_bytes(),
            Schedule::Streamed.cost(&graph).unwrap().arena_bytes
        );
        let (mut seen_t, mut seen_s) = (0, 0);
        let a = tensors.run(&input, |_, _| seen_t += 1).unwrap();
        let b = streamed.run(&input, |_, _| seen_s += 1).unwrap();
        assert_eq!(seen_t, graph.len());
        assert_eq!(seen_s, 0);
        assert_eq!(a.maps, b.maps);
        assert_eq!(a.maps_crc32(), b.maps_crc32());
        assert_eq!(a.grasps, b.grasps);
        // A frame of the wrong length is refused by both.
        assert!(streamed
            .run_raw::<eca_grasp::kernels::Active>(&[0; 3], |_, _| {})
            .is_err());
    }

    #[test]
    fn a_blob_with_an_out_of_range_tensor_scale_is_refused_by_the_reader() {
        use eca_grasp::blob::{crc32, BlobError, CRC_LEN, HEADER_LEN, TENSOR_QUANT_LEN};
        use eca_grasp::quant::{SCALE_MAX, SCALE_MIN};
        let graph = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 4, 16, 16)).unwrap();
        let model = FloatModel::new(graph, &StateDict::random(&graph, 3)).unwrap();
        let input = Tensor::random(graph.input_shape(), 1, -1.0, 1.0);
        let method = crate::calibrate::Method::MinMax;
        let (blob, _) =
            crate::pipeline::quantize_model(&model, std::slice::from_ref(&input), method, "t")
                .expect("blob");
        assert!(Int8Engine::new(&blob).is_ok());
        // Below the reader's minimum (a normal f32 the tool's old range accepted), above its
        // maximum, and infinite: each refused with the reader's error, naming the tensor.
        for scale in [SCALE_MIN / 2.0, SCALE_MAX * 2.0, f32::INFINITY] {
            let mut forged = blob.clone();
            let t = graph.outputs()[0];
            let at = HEADER_LEN + TENSOR_QUANT_LEN * t;
            forged[at..at + 4].copy_from_slice(&scale.to_le_bytes());
            let n = forged.len() - CRC_LEN;
            let crc = crc32(&forged[..n]);
            forged[n..].copy_from_slice(&crc.to_le_bytes());
            let e = Int8Engine::with_schedule(&forged, Schedule::Tensors)
                .err()
                .expect("refused");
            assert!(
                matches!(e.downcast_ref::<BlobError>(), Some(BlobError::BadScale { tensor, .. }) if *tensor == t),
                "{scale}: {e}"
            );
        }
    }

    #[test]
    fn non_finite_grasps_are_refused_naming_the_origin() {
        let g = Grasp {
            row: 1.0,
            col: 2.0,
            angle: 0.0,
            length: f32::INFINITY,
            width: 3.0,
            quality: 0.5,
        };
        let e = check_finite(&[g], "m.egq").unwrap_err().to_string();
        assert!(
            e.starts_with("m.egq: grasp 1 has a non-finite length"),
            "{e}"
        );
        let ok = Grasp { length: 4.0, ..g };
        assert!(check_finite(&[ok], "m.egq").is_ok());
    }
}
