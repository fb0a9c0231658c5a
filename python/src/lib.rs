//! Python bindings of the int8 grasp-detection runtime and its host tool: the module
//! `eca_grasp` (built with maturin, `python/pyproject.toml`).
//!
//! ```python
//! import eca_grasp, numpy as np
//! blob = eca_grasp.quantize("models/eca-graspnet-c16.safetensors", calib_synthetic=2, size=112)
//! model = eca_grasp.Model(blob)
//! out = model.run(rgb, depth)      # rgb: uint8 H x W x 3, depth: float32 H x W (metres)
//! out["pos"], out["maps_crc32"]    # int8 maps, the CRC `quantize detect` prints
//! model.grasps(5)                  # the best grasps of that run
//! eca_grasp.evaluate("w.safetensors", blob, "data/")   # `quantize eval --json` as a dict
//! ```
//!
//! The functions are thin wrappers over `quantize_tool`'s library ([`ops`]), the calls the
//! `quantize` CLI makes: the same inputs give the same blob bytes, `maps_crc32` and report.
//! The GIL is released while they work. Every failure raises [`Error`]
//! (`eca_grasp.Error`, a subclass of `ValueError`) whose message is the line the CLI prints
//! after `error: ` ([`quantize_tool::cli::error_line`]); a Python argument of the wrong type
//! (a `str` for the blob) raises PyO3's `TypeError`.

#![deny(missing_docs)]

pub mod ops;

use std::path::PathBuf;
use std::sync::Mutex;

use numpy::ndarray::Array2;
use numpy::{
    IntoPyArray, PyArrayDescrMethods, PyArrayDyn, PyArrayMethods, PyUntypedArray,
    PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyDict, PyList};

pyo3::create_exception!(
    eca_grasp,
    Error,
    PyValueError,
    "Every failure of eca_grasp: the message is the one-line error the quantize CLI prints."
);

/// `anyhow::Error` -> `eca_grasp.Error` with the CLI's one-line message.
fn py_err(e: anyhow::Error) -> PyErr {
    Error::new_err(quantize_tool::cli::error_line(&e))
}

/// `eca_grasp.Error` with `msg`.
fn bad(msg: String) -> PyErr {
    Error::new_err(msg)
}

/// Checks that `obj` is a C-contiguous numpy array of dtype `T` with shape `want` (`None`:
/// any extent) and copies its elements out, with its shape. `what` describes the expected
/// array in the error message.
fn array_data<T: numpy::Element + Copy>(
    obj: &Bound<'_, PyAny>,
    name: &str,
    dtype: &str,
    want: &[Option<usize>],
    what: &str,
) -> PyResult<(Vec<usize>, Vec<T>)> {
    let py = obj.py();
    let Ok(arr) = obj.cast::<PyUntypedArray>() else {
        let ty = obj.get_type().name()?;
        return Err(bad(format!(
            "{name} must be a numpy array ({what}), got a {ty}"
        )));
    };
    let shape = arr.shape().to_vec();
    let dt = arr.dtype();
    let shape_ok = shape.len() == want.len()
        && shape
            .iter()
            .zip(want)
            .all(|(s, w)| w.is_none_or(|w| w == *s));
    if !dt.is_equiv_to(&numpy::dtype::<T>(py)) || !shape_ok {
        return Err(bad(format!(
            "{name} must be a {dtype} array of shape {what}, got a {} array of shape {shape:?}",
            dt.str()?
        )));
    }
    if shape.contains(&0) {
        return Err(bad(format!("{name} is empty (shape {shape:?})")));
    }
    if !arr.is_c_contiguous() {
        return Err(bad(format!(
            "{name} is not C-contiguous (a slice or a transpose?): pass numpy.ascontiguousarray({name})"
        )));
    }
    let typed = arr
        .cast::<PyArrayDyn<T>>()
        .map_err(|e| bad(format!("{name}: {e}")))?;
    let ro = typed
        .try_readonly()
        .map_err(|e| bad(format!("{name}: {e}")))?;
    let data = ro
        .as_slice()
        .map_err(|e| bad(format!("{name}: {e}")))?
        .to_vec();
    Ok((shape, data))
}

/// Quantizes a PyTorch state dict (`.safetensors`) into an int8 model blob and returns the
/// blob's bytes, the bytes `quantize --weights W ... --out M.egq` writes (no file is
/// written). Calibration is `calib_dir` (a Cornell-format folder) or `calib_synthetic`
/// generated scenes of set `seed`, exactly one of the two; `size` (a multiple of 4), `arch`
/// (`eca-graspnet`, `grconvnet3`, `ggcnn`, `ggcnn2`), `method` (`minmax`, `percentile`,
/// `mse`), `percentile`, `pack` (`portable`, `m55`), `precision` (`int8`, `int16`, `auto`),
/// `arena_budget` (bytes as an int, or a str such as `"2x"`: a multiple of the all-int8
/// arena), `arena_schedule` (`tensors`, `streamed`) and `weight_rounding` (`nearest`, `gptq`,
/// `gptq-sequential`) are the CLI's options of those names, with its defaults but one:
/// `precision` is `int8` unless given (the CLI's default is `auto`), since `Model` runs int8
/// blobs.
#[pyfunction]
#[pyo3(signature = (weights_path, calib_dir=None, *, calib_synthetic=None, seed=1, size=None,
    arch=None, method="mse", percentile=99.99, pack="portable", precision="int8",
    arena_budget=None, arena_schedule=None, weight_rounding="nearest"))]
#[allow(clippy::too_many_arguments)]
fn quantize<'py>(
    py: Python<'py>,
    weights_path: PathBuf,
    calib_dir: Option<PathBuf>,
    calib_synthetic: Option<usize>,
    seed: u64,
    size: Option<usize>,
    arch: Option<String>,
    method: &str,
    percentile: f64,
    pack: &str,
    precision: &str,
    arena_budget: Option<Bound<'py, PyAny>>,
    arena_schedule: Option<String>,
    weight_rounding: &str,
) -> PyResult<Bound<'py, PyBytes>> {
    let arena_budget = match arena_budget {
        None => None,
        Some(b) => Some(match b.extract::<u64>() {
            Ok(n) => n.to_string(),
            Err(_) => b.extract::<String>().map_err(|_| {
                bad("arena_budget is bytes (an int) or a str such as \"2x\"".to_string())
            })?,
        }),
    };
    let opts = ops::QuantizeOptions {
        weights: weights_path,
        calib: calib_dir,
        calib_synthetic,
        seed,
        size,
        arch,
        method: method.to_string(),
        percentile,
        pack: pack.to_string(),
        precision: precision.to_string(),
        arena_budget,
        arena_schedule,
        weight_rounding: weight_rounding.to_string(),
    };
    let blob = py.detach(|| ops::quantize(&opts)).map_err(py_err)?;
    Ok(PyBytes::new(py, &blob))
}

/// Evaluates the float reference and, with `blob` (the blob's bytes, or the path of a blob
/// file; `None`: float only), the int8 runtime on the Cornell-format (`format="jacquard"`:
/// Jacquard) folder `data_dir`, and returns the report `quantize eval --json` writes, as a
/// dict (`float`, `int8`, `agreement`, `schedule`, `schedule_default`, `images`). `arch` and
/// `size` are the CLI's options (without `size`: the blob's input size).
#[pyfunction]
#[pyo3(signature = (weights, blob, data_dir, *, arch=None, size=None, format="cornell"))]
fn evaluate<'py>(
    py: Python<'py>,
    weights: PathBuf,
    blob: Option<&Bound<'py, PyAny>>,
    data_dir: PathBuf,
    arch: Option<String>,
    size: Option<usize>,
    format: &str,
) -> PyResult<Bound<'py, PyAny>> {
    // Bytes go through a temporary file: the tool's evaluation reads its blob from one.
    let mut _tmp = None;
    let blob_path: Option<PathBuf> = match blob {
        None => None,
        Some(b) if b.is_none() => None,
        Some(b) => match b.cast::<PyBytes>() {
            Ok(bytes) => {
                let f = tempfile::Builder::new()
                    .prefix("eca-grasp-")
                    .suffix(".egq")
                    .tempfile()
                    .and_then(|mut f| {
                        std::io::Write::write_all(&mut f, bytes.as_bytes())?;
                        Ok(f)
                    })
                    .map_err(|e| bad(format!("writing the blob to a temporary file: {e}")))?;
                let p = f.path().to_path_buf();
                _tmp = Some(f);
                Some(p)
            }
            Err(_) => Some(b.extract::<PathBuf>()?),
        },
    };
    let json = py
        .detach(|| {
            ops::evaluate(
                &weights,
                blob_path.as_deref(),
                &data_dir,
                arch.as_deref(),
                size,
                format,
            )
        })
        .map_err(py_err)?;
    py.import("json")?.call_method1("loads", (json,))
}

/// The maps of the last run, kept for [`Model::grasps`].
struct LastRun {
    maps: [Vec<i8>; 4],
}

/// An int8 model blob, validated as `quantize detect --blob` validates one, ready to run
/// camera frames.
#[pyclass(module = "eca_grasp")]
struct Model {
    loaded: ops::Loaded,
    last: Mutex<Option<LastRun>>,
}

#[pymethods]
impl Model {
    /// Validates `blob` (the bytes of a `.egq` file, e.g. from [`quantize`]); `schedule`
    /// (`tensors` or `streamed`; default `tensors`) is `detect --schedule` (the same maps
    /// either way).
    #[new]
    #[pyo3(signature = (blob, *, schedule=None))]
    fn new(py: Python<'_>, blob: &[u8], schedule: Option<&str>) -> PyResult<Self> {
        let blob = blob.to_vec();
        let loaded = py
            .detach(|| ops::Loaded::new(&blob, schedule))
            .map_err(py_err)?;
        Ok(Model {
            loaded,
            last: Mutex::new(None),
        })
    }

    /// Reads and validates the blob file `path` as `quantize detect --blob PATH` does (the
    /// error messages name the file as the CLI's do).
    #[staticmethod]
    #[pyo3(signature = (path, *, schedule=None))]
    fn from_file(py: Python<'_>, path: PathBuf, schedule: Option<&str>) -> PyResult<Self> {
        let loaded = py
            .detach(|| ops::Loaded::from_file(&path, schedule))
            .map_err(py_err)?;
        Ok(Model {
            loaded,
            last: Mutex::new(None),
        })
    }

    /// Architecture name (`eca-graspnet`, `grconvnet3`, `ggcnn`, `ggcnn2`).
    #[getter]
    fn arch(&self) -> &'static str {
        self.loaded.graph().spec().arch.name()
    }

    /// Input channels: 1 (depth), 3 (RGB) or 4 (depth, R, G, B).
    #[getter]
    fn in_channels(&self) -> usize {
        self.loaded.graph().spec().in_channels
    }

    /// The network's input side in pixels (the crop taken from the image's centre).
    #[getter]
    fn size(&self) -> usize {
        self.loaded.graph().spec().height
    }

    /// The execution schedule (`tensors` or `streamed`).
    #[getter]
    fn schedule(&self) -> &'static str {
        self.loaded.schedule().name()
    }

    /// Runs one camera frame, as `quantize detect --rgb R.png --depth D.tiff`:
    /// `rgb` is the camera's colour image, a C-contiguous `uint8` array of shape `(H, W, 3)`
    /// (R, G, B); `depth` its depth image, a C-contiguous `float32` array of shape `(H, W)`
    /// in metres, NaN or infinity where there is no reading. Only the images the model's
    /// input channels need are required (`None` for the other). The `size x size` crop
    /// centred on the image is pre-processed by the runtime's code and run in int8.
    /// Returns `{"pos", "cos", "sin", "width"}` (int8 arrays, the output maps, `size x
    /// size`), `"maps_crc32"` (int, the CRC `detect` prints as `maps-crc32`) and `"crop"`
    /// (`(top, left)` in the image). A crop without any depth reading is an error.
    #[pyo3(signature = (rgb, depth))]
    fn run<'py>(
        &self,
        py: Python<'py>,
        rgb: Option<&Bound<'py, PyAny>>,
        depth: Option<&Bound<'py, PyAny>>,
    ) -> PyResult<Bound<'py, PyDict>> {
        let rgb = match rgb.filter(|a| !a.is_none()) {
            None => None,
            Some(a) => {
                let (s, data) =
                    array_data::<u8>(a, "rgb", "uint8", &[None, None, Some(3)], "(H, W, 3)")?;
                Some(ops::RgbIn {
                    height: s[0],
                    width: s[1],
                    data,
                })
            }
        };
        let depth = match depth.filter(|a| !a.is_none()) {
            None => None,
            Some(a) => {
                let (s, data) = array_data::<f32>(a, "depth", "float32", &[None, None], "(H, W)")?;
                Some(ops::DepthIn {
                    height: s[0],
                    width: s[1],
                    data,
                })
            }
        };
        let out = py
            .detach(|| self.loaded.run(rgb.as_ref(), depth.as_ref()))
            .map_err(py_err)?;
        let d = PyDict::new(py);
        let (h, w) = out.shape;
        for (name, m) in ["pos", "cos", "sin", "width"].iter().zip(&out.maps) {
            let a = Array2::from_shape_vec((h, w), m.clone())
                .map_err(|e| bad(format!("{name} map: {e}")))?;
            d.set_item(*name, a.into_pyarray(py))?;
        }
        d.set_item("maps_crc32", out.maps_crc32)?;
        d.set_item("crop", out.crop)?;
        *self.last.lock().unwrap_or_else(|p| p.into_inner()) = Some(LastRun { maps: out.maps });
        Ok(d)
    }

    /// The best `n` grasps (1 to 8, as `detect --grasps`) of the last [`Model::run`], best
    /// first, as `detect --json` lists them: dicts of `row`, `col` (int, in crop
    /// coordinates), `angle` (radians), `length`, `width` (pixels) and `quality`.
    #[pyo3(signature = (n=5))]
    fn grasps<'py>(&self, py: Python<'py>, n: usize) -> PyResult<Bound<'py, PyList>> {
        let maps = {
            let last = self.last.lock().unwrap_or_else(|p| p.into_inner());
            match last.as_ref() {
                Some(l) => l.maps.clone(),
                None => return Err(bad("no frame has been run yet: call run() first".into())),
            }
        };
        let grasps = py.detach(|| self.loaded.grasps(&maps, n)).map_err(py_err)?;
        let list = PyList::empty(py);
        for g in &grasps {
            let j = quantize_tool::detect::DetectGraspJson::from(g);
            let d = PyDict::new(py);
            d.set_item("row", j.grasp.row)?;
            d.set_item("col", j.grasp.col)?;
            d.set_item("angle", j.grasp.angle)?;
            d.set_item("length", j.grasp.length)?;
            d.set_item("width", j.grasp.width)?;
            d.set_item("quality", j.quality)?;
            list.append(d)?;
        }
        Ok(list)
    }

    fn __repr__(&self) -> String {
        let s = self.loaded.graph().spec();
        format!(
            "eca_grasp.Model({} C={} in={} {}x{}, schedule {})",
            s.arch.name(),
            s.channels,
            s.in_channels,
            s.height,
            s.width,
            self.loaded.schedule().name()
        )
    }
}

/// The `eca_grasp` Python module.
#[pymodule]
#[pyo3(name = "eca_grasp")]
fn eca_grasp_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("Error", m.py().get_type::<Error>())?;
    m.add_function(wrap_pyfunction!(quantize, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_class::<Model>()?;
    Ok(())
}
