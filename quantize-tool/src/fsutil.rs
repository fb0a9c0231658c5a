//! File-system helpers shared by the commands: all-or-nothing writes that never destroy the
//! files that were there before, bounded reads, and the guard against an output overwriting
//! an input.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use tempfile::{NamedTempFile, TempPath};

/// Writes `bytes` to `path` atomically: a temporary file in the same folder, written and
/// flushed to disk (`fsync`), then renamed over `path` ([`tempfile`]'s persist), and the
/// folder synced. A failure never leaves a half-written file at `path`, and a file that was
/// at `path` before is left as it was.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_all_atomic(&[(path, bytes)])
}

/// The folder a file path lies in (`.` for a bare name).
fn parent_dir(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// `bytes` in a temporary file beside `path`, on disk (not yet at `path`).
fn stage(path: &Path, bytes: &[u8]) -> Result<NamedTempFile> {
    let name = path
        .file_name()
        .with_context(|| format!("{}: not a file path", path.display()))?;
    let mut tmp = tempfile::Builder::new()
        .prefix(&format!(".{}.", name.to_string_lossy()))
        .suffix(".tmp")
        .tempfile_in(parent_dir(path))?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    Ok(tmp)
}

/// A copy of the file at `path` (a hard link where the file system allows it), beside it,
/// removed when dropped; `None` when there is no file at `path`.
fn backup(path: &Path) -> Result<Option<TempPath>> {
    match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e.into()),
        Ok(_) => {}
    }
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    // A fresh name, reserved by creating the file; the link then takes its place.
    let bak = tempfile::Builder::new()
        .prefix(&format!(".{name}."))
        .suffix(".bak")
        .tempfile_in(parent_dir(path))?
        .into_temp_path();
    std::fs::remove_file(&bak)?;
    if std::fs::hard_link(path, &bak).is_err() {
        std::fs::copy(path, &bak)?;
    }
    Ok(Some(bak))
}

fn sync_dir(dir: &Path) {
    // Best effort: makes the renames durable where the platform allows opening a folder.
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Writes every `(path, bytes)`, all or nothing: every file is first written to a temporary
/// file beside its target and synced; only when all are on disk are they renamed into
/// place, in order. When anything fails, the targets already replaced get their previous
/// content back (or are removed, where there was no file before), the temporary files are
/// removed, and the error names the file concerned. A file that was at a target before is
/// therefore never lost.
pub fn write_all_atomic(files: &[(&Path, &[u8])]) -> Result<()> {
    let mut staged = Vec::with_capacity(files.len());
    for (path, bytes) in files {
        staged.push(stage(path, bytes).with_context(|| format!("writing {}", path.display()))?);
    }
    // (target, its previous file) of the targets already replaced.
    let mut done: Vec<(&Path, Option<TempPath>)> = Vec::with_capacity(files.len());
    for ((path, _), tmp) in files.iter().zip(staged) {
        let result = backup(path).and_then(|bak| {
            tmp.persist(path)
                .map_err(|e| anyhow::Error::from(e.error))?;
            Ok(bak)
        });
        match result {
            Ok(bak) => done.push((path, bak)),
            Err(e) => {
                for (p, bak) in done.into_iter().rev() {
                    let _ = match bak {
                        Some(b) => b.persist(p).map_err(|e| e.error),
                        None => std::fs::remove_file(p),
                    };
                }
                return Err(e.context(format!("writing {}", path.display())));
            }
        }
    }
    let mut dirs: Vec<&Path> = files.iter().map(|(p, _)| parent_dir(p)).collect();
    dirs.dedup();
    for d in dirs {
        sync_dir(d);
    }
    Ok(())
}

/// Reads at most `max` bytes of `path`; a longer file (or an endless one such as
/// `/dev/zero`) is an error after reading `max + 1` bytes, never an unbounded read.
pub fn read_bounded(path: &Path, max: u64) -> Result<Vec<u8>> {
    let f = std::fs::File::open(path).with_context(|| format!("reading {}", path.display()))?;
    let mut bytes = Vec::new();
    f.take(max + 1)
        .read_to_end(&mut bytes)
        .with_context(|| format!("reading {}", path.display()))?;
    if bytes.len() as u64 > max {
        bail!("{} is larger than {max} bytes", path.display());
    }
    Ok(bytes)
}

/// The largest blob file the tool reads (the format allows 4 GiB; the largest graph the
/// runtime supports at a useful size is far below this).
pub const MAX_BLOB_BYTES: u64 = 256 << 20;

/// Reads a model blob file, bounded by the length its header declares (and by
/// [`MAX_BLOB_BYTES`]); a file that does not start with a blob header is returned as its
/// first bytes, for the blob parser to name what is wrong. Never an unbounded read.
pub fn read_blob_file(path: &Path) -> Result<Vec<u8>> {
    use eca_grasp::blob::{header, HEADER_LEN, MAGIC};
    let ctx = || format!("reading blob {}", path.display());
    let mut f = std::fs::File::open(path).with_context(ctx)?;
    let mut bytes = Vec::with_capacity(HEADER_LEN);
    (&mut f)
        .take(HEADER_LEN as u64)
        .read_to_end(&mut bytes)
        .with_context(ctx)?;
    if bytes.len() < HEADER_LEN || bytes[..MAGIC.len()] != MAGIC {
        return Ok(bytes);
    }
    let t = header::TOTAL_LEN;
    let total = u32::from_le_bytes([bytes[t], bytes[t + 1], bytes[t + 2], bytes[t + 3]]) as u64;
    if total > MAX_BLOB_BYTES {
        bail!(
            "{}: the header declares {total} bytes, more than the {MAX_BLOB_BYTES} this tool reads",
            path.display()
        );
    }
    // The rest, and one byte more to tell a longer file.
    let rest = total.saturating_sub(HEADER_LEN as u64) + 1;
    f.take(rest).read_to_end(&mut bytes).with_context(ctx)?;
    if bytes.len() as u64 > total.max(HEADER_LEN as u64) {
        bail!(
            "{}: longer than the {total} bytes its header declares",
            path.display()
        );
    }
    Ok(bytes)
}

/// Whether `a` and `b` name the same file: the same path, the same canonical path, or (on
/// Unix) the same device and inode (hard links). Paths that do not exist compare by name.
pub fn same_file(a: &Path, b: &Path) -> bool {
    if a == b {
        return true;
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::MetadataExt;
        if let (Ok(x), Ok(y)) = (std::fs::metadata(a), std::fs::metadata(b)) {
            return x.dev() == y.dev() && x.ino() == y.ino();
        }
    }
    matches!(
        (std::fs::canonicalize(a), std::fs::canonicalize(b)),
        (Ok(x), Ok(y)) if x == y
    )
}

/// Refuses `outputs` that would overwrite one of `inputs` ([`same_file`]) or name the same
/// file twice: the one-line error names the output.
pub fn refuse_overwrite(outputs: &[&Path], inputs: &[PathBuf]) -> Result<()> {
    for o in outputs {
        if let Some(i) = inputs.iter().find(|i| same_file(i, o)) {
            bail!(
                "output {} would overwrite the input {}",
                o.display(),
                i.display()
            );
        }
    }
    for (i, a) in outputs.iter().enumerate() {
        if outputs[i + 1..].iter().any(|b| same_file(a, b)) {
            bail!("two outputs name the same file {}", a.display());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_keeps_the_old_files_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a.bin");
        let b = dir.path().join("b");
        std::fs::write(&a, b"old a").unwrap();
        std::fs::create_dir(&b).unwrap();
        let e = write_all_atomic(&[(&a, b"new a"), (&b, b"new b")]).unwrap_err();
        assert!(format!("{e:#}").contains("b"), "{e:#}");
        assert_eq!(std::fs::read(&a).unwrap(), b"old a");
        // A failure before any rename (a folder that does not exist) changes nothing.
        let c = dir.path().join("c.bin");
        let missing = dir.path().join("nowhere").join("d.bin");
        let e = write_all_atomic(&[(&a, b"new a"), (&c, b"new c"), (&missing, b"d")]);
        assert!(e.is_err());
        assert_eq!(std::fs::read(&a).unwrap(), b"old a");
        assert!(!c.exists());
        let mut names: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        names.sort();
        assert_eq!(names, ["a.bin", "b"]);
        write_all_atomic(&[(&a, b"new a"), (&c, b"new c")]).unwrap();
        assert_eq!(std::fs::read(&a).unwrap(), b"new a");
        assert_eq!(std::fs::read(&c).unwrap(), b"new c");
    }

    #[test]
    fn same_file_sees_links_and_missing_paths() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("a");
        std::fs::write(&a, b"x").unwrap();
        let l = dir.path().join("l");
        std::fs::hard_link(&a, &l).unwrap();
        assert!(same_file(&a, &l));
        assert!(same_file(&a, &dir.path().join(".").join("a")));
        assert!(!same_file(&a, &dir.path().join("b")));
    }
}
