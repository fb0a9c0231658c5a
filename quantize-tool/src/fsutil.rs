//! File-system helpers shared by the commands: all-or-nothing writes that never destroy the
//! files that were there before (and never replace a device node or a FIFO), inputs read
//! once and bounded (so that pipes work), and the guard against an output overwriting an
//! input.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use anyhow::{bail, Context, Result};
use tempfile::{NamedTempFile, TempPath};

/// Writes `bytes` to `path` atomically: a temporary file in the same folder, written and
/// flushed to disk (`fsync`), then renamed over `path` ([`tempfile`]'s persist), and the
/// folder synced. A failure never leaves a half-written file at `path`, and a file that was
/// at `path` before is left as it was. What [`write_all_atomic`] says about modes, links,
/// device nodes and FIFOs holds here too.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    write_all_atomic(&[(path, bytes)])
}

/// The folder a file path lies in (`.` for a bare name).
fn parent_dir(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// How an output path is written.
#[derive(Debug)]
enum Target {
    /// A regular file (or none yet) at this path, replaced by a rename; the mode of the file
    /// that was there, if any.
    Replace(PathBuf, Option<std::fs::Permissions>),
    /// A character device or a FIFO (`/dev/null`, `/dev/stdout` on a pipe, `<(...)`'s
    /// counterpart): opened and written, never replaced.
    Through,
}

/// What kind of [`Target`] `path` is: a symlink is followed (a link to a regular file
/// replaces that file, at its real path, and the link stays a link; a dangling link is
/// replaced as a missing file would be created); a block device and a folder reached
/// through a link are refused.
fn target(path: &Path) -> Result<Target> {
    let here = match std::fs::symlink_metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Ok(Target::Replace(path.to_path_buf(), None))
        }
        Err(e) => return Err(e.into()),
        Ok(m) => m,
    };
    let (real, meta) = if here.file_type().is_symlink() {
        match std::fs::metadata(path) {
            // Dangling: the link is replaced, as before.
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                return Ok(Target::Replace(path.to_path_buf(), None))
            }
            Err(e) => return Err(e.into()),
            Ok(m) => (std::fs::canonicalize(path)?, m),
        }
    } else {
        (path.to_path_buf(), here)
    };
    let ft = meta.file_type();
    if ft.is_file() {
        return Ok(Target::Replace(real, Some(meta.permissions())));
    }
    if ft.is_dir() {
        if real != path {
            bail!("{} leads to a folder, not a file", path.display());
        }
        // Renaming a file over a folder fails, naming the target.
        return Ok(Target::Replace(real, None));
    }
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if ft.is_block_device() {
            bail!("{} is a block device; not written", path.display());
        }
    }
    Ok(Target::Through)
}

/// Whether `path` names an existing character device or FIFO (also through a symlink):
/// an output that [`write_all_atomic`] writes through instead of replacing, and beside which
/// no companion file (a blob's report) should be created.
pub fn is_device_or_fifo(path: &Path) -> bool {
    matches!(target(path), Ok(Target::Through))
}

/// `bytes` in a temporary file beside `path`, on disk (not yet at `path`), with the mode
/// `mode` (the replaced file's), else the mode a new file gets (0666 less the umask).
fn stage(path: &Path, bytes: &[u8], mode: Option<&std::fs::Permissions>) -> Result<NamedTempFile> {
    let name = path
        .file_name()
        .with_context(|| format!("{}: not a file path", path.display()))?;
    let prefix = format!(".{}.", name.to_string_lossy());
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix).suffix(".tmp");
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        // Created with 0666: the kernel applies the umask, as for any new file.
        builder.permissions(std::fs::Permissions::from_mode(0o666));
    }
    let mut tmp = builder.tempfile_in(parent_dir(path))?;
    if let Some(m) = mode {
        tmp.as_file().set_permissions(m.clone())?;
    }
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    Ok(tmp)
}

/// Writes `bytes` through to the character device or FIFO at `path` (no rename; opening a
/// FIFO waits for its reader).
fn write_through(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::OpenOptions::new().write(true).open(path)?;
    f.write_all(bytes)?;
    f.flush()?;
    Ok(())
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
///
/// A new file gets the mode 0666 less the umask, as any program's new file; a replaced file
/// keeps its mode. A symlink is followed: a link to a regular file has that file replaced
/// (the link stays), a dangling link is replaced by the file. Only regular files are ever
/// replaced: a character device or a FIFO (`/dev/null`, `/dev/stdout`, a named pipe) is
/// written through, after every regular file is staged and before any is renamed, so a
/// failed device write (`/dev/full`: no space left) replaces nothing; a block device is
/// refused.
pub fn write_all_atomic(files: &[(&Path, &[u8])]) -> Result<()> {
    let mut staged = Vec::with_capacity(files.len());
    let mut through = Vec::new();
    for (path, bytes) in files {
        let ctx = || format!("writing {}", path.display());
        match target(path).with_context(ctx)? {
            Target::Replace(real, mode) => {
                let tmp = stage(&real, bytes, mode.as_ref()).with_context(ctx)?;
                staged.push((*path, real, tmp));
            }
            Target::Through => through.push((*path, *bytes)),
        }
    }
    for (path, bytes) in through {
        write_through(path, bytes).with_context(|| format!("writing {}", path.display()))?;
    }
    // (target, its previous file) of the targets already replaced.
    let mut done: Vec<(PathBuf, Option<TempPath>)> = Vec::with_capacity(staged.len());
    for (path, real, tmp) in staged {
        let result = backup(&real).and_then(|bak| {
            tmp.persist(&real)
                .map_err(|e| anyhow::Error::from(e.error))?;
            Ok(bak)
        });
        match result {
            Ok(bak) => done.push((real, bak)),
            Err(e) => {
                for (p, bak) in done.into_iter().rev() {
                    let _ = match bak {
                        Some(b) => b.persist(&p).map_err(|e| e.error),
                        None => std::fs::remove_file(&p),
                    };
                }
                return Err(e.context(format!("writing {}", path.display())));
            }
        }
    }
    let mut dirs: Vec<&Path> = done.iter().map(|(p, _)| parent_dir(p)).collect();
    dirs.sort();
    dirs.dedup();
    for d in dirs {
        sync_dir(d);
    }
    Ok(())
}

/// Inputs that are not regular files (pipes, `/dev/stdin`, `<(...)`), by path, with the
/// bytes read from them: such an input can be read only once, so a second read of the same
/// path in this run gets these bytes back ([`read_once`]).
static READ_ONCE: Mutex<Vec<(PathBuf, Arc<Vec<u8>>)>> = Mutex::new(Vec::new());

/// Opens `path` once and reads it with `read` (which bounds what it reads); the format of
/// the input is then told from these bytes, never by opening it again. When `path` is not a
/// regular file (a pipe, `/dev/stdin`, a FIFO), its bytes are kept, and a later call for
/// the same path returns them without reading (a pipe cannot be read twice; regular files
/// are simply read again).
pub fn read_once(
    path: &Path,
    read: impl FnOnce(&mut std::fs::File) -> std::io::Result<Vec<u8>>,
) -> std::io::Result<Vec<u8>> {
    let memo = || READ_ONCE.lock().unwrap_or_else(|e| e.into_inner());
    if let Some((_, b)) = memo().iter().find(|(p, _)| p == path) {
        return Ok(b.to_vec());
    }
    let mut f = std::fs::File::open(path)?;
    let regular = f.metadata()?.is_file();
    let bytes = read(&mut f)?;
    if !regular {
        memo().push((path.to_path_buf(), Arc::new(bytes.clone())));
    }
    Ok(bytes)
}

/// At most `max + 1` bytes of `f`: enough to tell a longer file.
pub fn read_up_to(f: &mut impl Read, max: u64) -> std::io::Result<Vec<u8>> {
    let mut bytes = Vec::new();
    f.take(max.saturating_add(1)).read_to_end(&mut bytes)?;
    Ok(bytes)
}

/// Reads at most `max` bytes of `path`, opened once ([`read_once`]: a pipe works); a longer
/// file (or an endless one such as `/dev/zero`) is an error after reading `max + 1` bytes,
/// never an unbounded read.
pub fn read_bounded(path: &Path, max: u64) -> Result<Vec<u8>> {
    let bytes = read_once(path, |f| read_up_to(f, max))
        .with_context(|| format!("reading {}", path.display()))?;
    if bytes.len() as u64 > max {
        bail!("{} is larger than {max} bytes", path.display());
    }
    Ok(bytes)
}

/// The largest blob file the tool reads (the format allows 4 GiB; the largest graph the
/// runtime supports at a useful size is far below this).
pub const MAX_BLOB_BYTES: u64 = 256 << 20;

/// The length a blob header in `bytes` declares; `None` when `bytes` do not start with a
/// whole blob header.
fn declared_blob_len(bytes: &[u8]) -> Option<u64> {
    use eca_grasp::blob::{header, HEADER_LEN, MAGIC};
    if bytes.len() < HEADER_LEN || bytes[..MAGIC.len()] != MAGIC {
        return None;
    }
    let t = header::TOTAL_LEN;
    Some(u32::from_le_bytes([bytes[t], bytes[t + 1], bytes[t + 2], bytes[t + 3]]) as u64)
}

/// Reads a model blob file, opened once ([`read_once`]: a pipe works), bounded by the
/// length its header declares (and by [`MAX_BLOB_BYTES`]); a file that does not start with
/// a blob header is returned as its first bytes, for the blob parser to name what is wrong.
/// Never an unbounded read.
pub fn read_blob_file(path: &Path) -> Result<Vec<u8>> {
    use eca_grasp::blob::HEADER_LEN;
    let bytes = read_once(path, |f| {
        let mut bytes = Vec::with_capacity(HEADER_LEN);
        (&mut *f).take(HEADER_LEN as u64).read_to_end(&mut bytes)?;
        match declared_blob_len(&bytes) {
            Some(total) if total <= MAX_BLOB_BYTES => {
                // The rest, and one byte more to tell a longer file.
                let rest = total.saturating_sub(HEADER_LEN as u64) + 1;
                f.take(rest).read_to_end(&mut bytes)?;
            }
            _ => {}
        }
        Ok(bytes)
    })
    .with_context(|| format!("reading blob {}", path.display()))?;
    if let Some(total) = declared_blob_len(&bytes) {
        if total > MAX_BLOB_BYTES {
            bail!(
                "{}: the header declares {total} bytes, more than the {MAX_BLOB_BYTES} this tool reads",
                path.display()
            );
        }
        if bytes.len() as u64 > total.max(HEADER_LEN as u64) {
            bail!(
                "{}: longer than the {total} bytes its header declares",
                path.display()
            );
        }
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

/// Whether `path` leads to a character device or a FIFO, which [`write_all_atomic`] writes
/// through rather than replaces.
fn written_through(path: &Path) -> bool {
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if let Ok(m) = std::fs::metadata(path) {
            let ft = m.file_type();
            return ft.is_char_device() || ft.is_fifo();
        }
    }
    false
}

/// Refuses `outputs` that would overwrite one of `inputs` ([`same_file`]) or name the same
/// file twice: the one-line error names the output. Outputs that are written through (a
/// character device such as `/dev/null`, a FIFO) replace nothing and are not refused.
pub fn refuse_overwrite(outputs: &[&Path], inputs: &[PathBuf]) -> Result<()> {
    let outputs: Vec<&Path> = outputs
        .iter()
        .copied()
        .filter(|o| !written_through(o))
        .collect();
    for o in &outputs {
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

/// Visits every file under `root` (recursively, following links to folders) whose name is
/// UTF-8, as `visit(folder, path, name)`. Each real folder is walked once, so links that lead
/// back to a folder already walked (`d/loop -> .`) neither loop nor visit a file twice. An I/O
/// error on a folder or entry is `io_err(path, error)`; `visit`'s errors end the walk.
pub fn walk_files<E>(
    root: &Path,
    io_err: impl Fn(&Path, std::io::Error) -> E,
    mut visit: impl FnMut(&Path, &Path, &str) -> Result<(), E>,
) -> Result<(), E> {
    let mut stack = vec![root.to_path_buf()];
    let mut walked = std::collections::HashSet::new();
    while let Some(dir) = stack.pop() {
        let real = std::fs::canonicalize(&dir).map_err(|e| io_err(&dir, e))?;
        if !walked.insert(real) {
            continue;
        }
        for entry in std::fs::read_dir(&dir).map_err(|e| io_err(&dir, e))? {
            let entry = entry.map_err(|e| io_err(&dir, e))?;
            let path = entry.path();
            let ft = entry.file_type().map_err(|e| io_err(&path, e))?;
            if ft.is_dir() || (ft.is_symlink() && path.is_dir()) {
                stack.push(path);
                continue;
            }
            if let Some(name) = path.file_name().and_then(|n| n.to_str()) {
                visit(&dir, &path, name)?;
            }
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

    #[cfg(unix)]
    #[test]
    fn a_pipe_is_read_once_and_its_bytes_kept() {
        let dir = tempfile::tempdir().unwrap();
        let fifo = dir.path().join("fifo");
        let made = std::process::Command::new("mkfifo")
            .arg(&fifo)
            .status()
            .unwrap();
        assert!(made.success());
        let writer = {
            let fifo = fifo.clone();
            std::thread::spawn(move || std::fs::write(&fifo, b"the bytes").unwrap())
        };
        assert_eq!(read_bounded(&fifo, 100).unwrap(), b"the bytes");
        writer.join().unwrap();
        // No writer now: a second open would wait for ever; the kept bytes come back.
        assert_eq!(read_bounded(&fifo, 100).unwrap(), b"the bytes");
        assert!(read_bounded(&fifo, 4).is_err());
        // A regular file is read again.
        let f = dir.path().join("f");
        std::fs::write(&f, b"one").unwrap();
        assert_eq!(read_bounded(&f, 10).unwrap(), b"one");
        std::fs::write(&f, b"two").unwrap();
        assert_eq!(read_bounded(&f, 10).unwrap(), b"two");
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
