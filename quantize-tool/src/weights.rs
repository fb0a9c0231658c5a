//! Loading (and writing) PyTorch state_dicts stored as safetensors.
//!
//! F32 tensors are read as they are; `*.num_batches_tracked` (I64 scalars in PyTorch) are
//! kept as their value converted to f32, with shape `[]`. Any other dtype is refused with the
//! key that has it.
//!
//! ```no_run
//! use eca_grasp::graph::Graph;
//! let sd = quantize_tool::weights::load_state_dict("model.safetensors".as_ref())?;
//! let spec = sd.infer_spec(224, 224)?;
//! sd.check(&Graph::new(spec)?)?;
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

use std::path::{Path, PathBuf};

use eca_grasp::float_ref::{ParamError, StateDict};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

/// Why a state dict could not be read or written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum WeightsError {
    /// The file could not be opened, read or written.
    #[error("cannot access {}: {source}", path.display())]
    Io {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        #[source]
        source: std::io::Error,
    },
    /// The bytes are not a safetensors file (bad header, bad offsets, ...).
    #[error("{} is not a valid safetensors file: {source}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        #[source]
        source: safetensors::SafeTensorError,
    },
    /// A tensor has a dtype other than F32 (or I64 for `num_batches_tracked`).
    #[error(
        "{}: tensor `{key}` has dtype {dtype}, expected F32 (I64 only for num_batches_tracked)",
        path.display()
    )]
    Dtype {
        /// The file.
        path: PathBuf,
        /// The tensor's key.
        key: String,
        /// Its dtype, as safetensors names it.
        dtype: String,
    },
    /// An I64 `num_batches_tracked` entry that is not a single value.
    #[error("{}: tensor `{key}` (I64) has {len} elements, expected 1", path.display())]
    Counter {
        /// The file.
        path: PathBuf,
        /// The tensor's key.
        key: String,
        /// Its element count.
        len: usize,
    },
    /// The tensor could not be stored (its data does not match its shape).
    #[error("{}: {source}", path.display())]
    Param {
        /// The file.
        path: PathBuf,
        /// The state-dict error.
        #[source]
        source: ParamError,
    },
}

/// The largest state-dict file read (1 GiB; the shipped C = 16 weights are well under 1 MiB,
/// a model a microcontroller can hold is far below this).
pub const MAX_WEIGHTS_FILE: u64 = 1 << 30;

/// The largest safetensors header (the format's own limit).
const MAX_HEADER: u64 = 100_000_000;

/// Reads the safetensors stream `f` from its start, in one pass (so that a pipe works):
/// the 8-byte header length, the header, then the rest up to the length the header
/// declares (8 + header + the end of the last tensor's data) and one byte more, so that a
/// longer file is the parser's error. Where the header cannot be read, just the bytes that
/// show it, for the parser to name what is wrong. A declared length over
/// [`MAX_WEIGHTS_FILE`] is an error before anything more is read.
fn read_declared(f: &mut impl std::io::Read) -> std::io::Result<Vec<u8>> {
    use std::io::Read;
    let mut bytes = Vec::with_capacity(8);
    (&mut *f).take(8).read_to_end(&mut bytes)?;
    let Ok(n8) = <[u8; 8]>::try_from(bytes.as_slice()) else {
        return Ok(bytes);
    };
    let n = u64::from_le_bytes(n8);
    if n > MAX_HEADER {
        return Ok(bytes);
    }
    (&mut *f).take(n).read_to_end(&mut bytes)?;
    let header = &bytes[8..];
    let end = serde_json::from_slice::<serde_json::Value>(header)
        .ok()
        .and_then(|v| {
            let o = v.as_object()?;
            Some(
                o.iter()
                    .filter(|(k, _)| *k != "__metadata__")
                    .filter_map(|(_, t)| t.get("data_offsets")?.get(1)?.as_u64())
                    .max()
                    .unwrap_or(0),
            )
        });
    let Some(end) = end else {
        return Ok(bytes);
    };
    let declared = (8 + n).saturating_add(end);
    if declared > MAX_WEIGHTS_FILE {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!("its header declares {declared} bytes, more than {MAX_WEIGHTS_FILE}"),
        ));
    }
    let have = bytes.len() as u64;
    f.take(declared - have + 1).read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// Reads a safetensors state dict from `path`, opened once ([`crate::fsutil::read_once`]: a
/// pipe or `<(...)` works): the bytes its header declares (one more, so that a longer file
/// is the parser's error), at most [`MAX_WEIGHTS_FILE`]; an endless file such as
/// `/dev/zero` is never read without bound.
pub fn load_state_dict(path: &Path) -> Result<StateDict, WeightsError> {
    let bytes = read_weights_file(path)?;
    parse_state_dict(&bytes, path)
}

/// The bytes of the safetensors file `path` as [`load_state_dict`] reads them (once,
/// bounded), e.g. for its checksum.
pub fn read_weights_file(path: &Path) -> Result<Vec<u8>, WeightsError> {
    crate::fsutil::read_once(path, read_declared).map_err(|source| WeightsError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// Parses safetensors `bytes`; `origin` names the source in errors.
pub fn parse_state_dict(bytes: &[u8], origin: &Path) -> Result<StateDict, WeightsError> {
    let st = SafeTensors::deserialize(bytes).map_err(|source| WeightsError::Format {
        path: origin.to_path_buf(),
        source,
    })?;
    let mut sd = StateDict::new();
    for (key, view) in st.tensors() {
        let shape = view.shape().to_vec();
        let raw = view.data();
        let data: Vec<f32> = match view.dtype() {
            Dtype::F32 => raw
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect(),
            Dtype::I64 if key.ends_with("num_batches_tracked") => {
                let vals: Vec<i64> = raw
                    .chunks_exact(8)
                    .map(|b| i64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]))
                    .collect();
                if vals.len() != 1 {
                    return Err(WeightsError::Counter {
                        path: origin.to_path_buf(),
                        key,
                        len: vals.len(),
                    });
                }
                vec![vals[0] as f32]
            }
            other => {
                return Err(WeightsError::Dtype {
                    path: origin.to_path_buf(),
                    key,
                    dtype: format!("{other:?}"),
                })
            }
        };
        sd.insert(key, shape, data)
            .map_err(|source| WeightsError::Param {
                path: origin.to_path_buf(),
                source,
            })?;
    }
    Ok(sd)
}

/// Serializes `sd` as safetensors bytes: F32 tensors, and `*.num_batches_tracked` scalars as
/// I64 like PyTorch writes them (so files round-trip through [`parse_state_dict`]).
pub fn state_dict_to_bytes(sd: &StateDict) -> Result<Vec<u8>, safetensors::SafeTensorError> {
    let mut buffers: Vec<(String, Vec<usize>, Dtype, Vec<u8>)> = Vec::with_capacity(sd.len());
    for (key, e) in sd.iter() {
        let counter = key.ends_with("num_batches_tracked") && e.shape.is_empty();
        let (dtype, bytes) = if counter {
            let v = e.data.first().copied().unwrap_or(0.0) as i64;
            (Dtype::I64, v.to_le_bytes().to_vec())
        } else {
            (
                Dtype::F32,
                e.data.iter().flat_map(|v| v.to_le_bytes()).collect(),
            )
        };
        buffers.push((key.to_string(), e.shape.clone(), dtype, bytes));
    }
    let views = buffers
        .iter()
        .map(|(k, shape, dtype, bytes)| {
            TensorView::new(*dtype, shape.clone(), bytes).map(|v| (k.clone(), v))
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::serialize(views, &None)
}

/// Writes `sd` to `path` as safetensors (see [`state_dict_to_bytes`]).
pub fn save_state_dict(sd: &StateDict, path: &Path) -> Result<(), WeightsError> {
    let bytes = state_dict_to_bytes(sd).map_err(|source| WeightsError::Format {
        path: path.to_path_buf(),
        source,
    })?;
    std::fs::write(path, bytes).map_err(|source| WeightsError::Io {
        path: path.to_path_buf(),
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use eca_grasp::graph::{Arch, Graph, NetSpec};

    #[test]
    fn round_trip_random_state_dict() {
        let g = Graph::new(NetSpec::new(Arch::EcaGraspNet, 4, 8, 32, 32)).unwrap();
        let mut sd = StateDict::random(&g, 5);
        sd.get_mut("bn1.num_batches_tracked").unwrap().data[0] = 1234.0;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("m.safetensors");
        save_state_dict(&sd, &path).unwrap();
        let back = load_state_dict(&path).unwrap();
        assert_eq!(back, sd);
        back.check(&g).unwrap();
    }

    #[test]
    fn errors_name_the_file_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("absent.safetensors");
        let e = load_state_dict(&missing).unwrap_err();
        assert!(matches!(e, WeightsError::Io { .. }), "{e}");
        assert!(e.to_string().contains("absent.safetensors"));

        let garbage = dir.path().join("garbage.safetensors");
        std::fs::write(&garbage, b"this is not a safetensors file at all").unwrap();
        let e = load_state_dict(&garbage).unwrap_err();
        assert!(matches!(e, WeightsError::Format { .. }), "{e}");
        assert!(e.to_string().contains("garbage.safetensors"));

        let bytes = [1u8, 0, 2, 0];
        let view = TensorView::new(Dtype::F16, vec![2], &bytes).unwrap();
        let f16 = safetensors::serialize([("conv1.weight", view)], &None).unwrap();
        let e = parse_state_dict(&f16, Path::new("half.safetensors")).unwrap_err();
        match &e {
            WeightsError::Dtype { key, dtype, .. } => {
                assert_eq!(key, "conv1.weight");
                assert_eq!(dtype, "F16");
            }
            other => panic!("expected a dtype error, got {other}"),
        }
        assert!(e.to_string().contains("conv1.weight") && e.to_string().contains("half"));

        let ints = 7i64.to_le_bytes();
        let view = TensorView::new(Dtype::I64, vec![], &ints).unwrap();
        let not_counter = safetensors::serialize([("conv1.bias", view)], &None).unwrap();
        assert!(matches!(
            parse_state_dict(&not_counter, Path::new("x")),
            Err(WeightsError::Dtype { .. })
        ));
    }
}
