//! Helpers shared by the integration tests: where the shared data lives, `.npy` loading and
//! error measures.
#![forbid(unsafe_code)]
#![deny(missing_docs)]

use std::path::{Path, PathBuf};

/// Environment variable that points at the shared data folder (the one holding `cornell/`,
/// `models/` and `golden/`).
pub const SHARED_ENV: &str = "ECA_GRASP_SHARED";

/// The workspace root (parent of this crate's folder).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// The shared data folder: `$ECA_GRASP_SHARED`, else `../shared` beside the workspace.
///
/// When it is absent, this panics under CI (`CI` set: CI always has the data, so its absence
/// is a failure) and otherwise prints a loud notice and returns `None`, so the caller returns
/// early and the run's output says which checks did not run.
pub fn shared_dir(test: &str) -> Option<PathBuf> {
    let dir = std::env::var_os(SHARED_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| workspace_root().join("../shared"));
    if dir.join("golden").is_dir() && dir.join("models").is_dir() {
        return Some(dir);
    }
    let msg = format!(
        "{test}: shared data not found at {} (set {SHARED_ENV} to the folder with cornell/, models/, golden/)",
        dir.display()
    );
    if std::env::var_os("CI").is_some() {
        panic!("{msg}; CI must have it");
    }
    eprintln!("NOT RUN: {msg}");
    None
}

/// Reads a float32 `.npy` file into its shape and data.
pub fn read_npy_f32(path: &Path) -> anyhow::Result<(Vec<usize>, Vec<f32>)> {
    let bytes = std::fs::read(path).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let npy = npyz::NpyFile::new(&bytes[..])?;
    let shape = npy.shape().iter().map(|&d| d as usize).collect();
    let data = npy.into_vec::<f32>()?;
    Ok((shape, data))
}

/// Relative L2 error `|a - b| / |b|` (b is the reference).
pub fn rel_l2(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    let (mut num, mut den) = (0f64, 0f64);
    for (&x, &y) in a.iter().zip(b) {
        num += (x as f64 - y as f64).powi(2);
        den += (y as f64).powi(2);
    }
    (num / den.max(1e-30)).sqrt()
}

/// Largest absolute difference.
pub fn max_abs(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len(), "length mismatch");
    a.iter()
        .zip(b)
        .map(|(&x, &y)| (x as f64 - y as f64).abs())
        .fold(0.0, f64::max)
}
