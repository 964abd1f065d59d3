//! Crash-safe file replacement: every file this crate writes goes through [`atomic_write`].
//!
//! A reader (or a resumed session after a crash or power loss) sees either the old complete file
//! or the new complete file, never a half-written one: the bytes go to a temporary file in the
//! same directory (same file system, so the rename is atomic), which is flushed and fsynced, then
//! renamed over the target; finally the directory is fsynced so the rename itself is durable.

use std::ffi::OsString;
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use serde::Serialize;

use super::IoLayerError;

/// A byte sink that can also seek; what [`atomic_write`] hands to its writer closure.
///
/// Seeking is offered because some encoders (EXR offset tables, TIFF directories) patch earlier
/// bytes after writing the pixel data.
pub trait WriteSeek: Write + Seek {}

impl<T: Write + Seek + ?Sized> WriteSeek for T {}

/// Distinguishes temporary files of concurrent writers within one process.
static TEMP_COUNTER: AtomicU64 = AtomicU64::new(0);

/// Buffer size for file writes; large enough that multi-megabyte frames need few syscalls.
const WRITE_BUFFER_BYTES: usize = 1 << 20;

/// How many temporary names to try before giving up (a clash needs a stale file with our
/// pid and counter, so more than one retry means something odd is going on).
const TEMP_NAME_ATTEMPTS: u32 = 16;

/// Writes `path` atomically: `write` fills a temporary file next to it, which then replaces `path`.
///
/// The temporary file is named `.<name>.tmp-<pid>-<counter>` in the target's directory. On any
/// error (from `write` or from flushing, syncing or renaming) the temporary file is removed and
/// the previous content of `path`, if any, is untouched; the same holds if `write` panics.
/// The new file gets default permissions (those of the old file are not copied).
pub fn atomic_write<F>(path: &Path, write: F) -> Result<(), IoLayerError>
where
    F: FnOnce(&mut dyn WriteSeek) -> io::Result<()>,
{
    atomic_write_with(path, |w| {
        write(w).map_err(|source| IoLayerError::io(path, "write", source))
    })
}

/// [`atomic_write`] with a closure that reports its own [`IoLayerError`] (used by the encoders,
/// whose messages are not I/O errors).
pub(crate) fn atomic_write_with<F>(path: &Path, write: F) -> Result<(), IoLayerError>
where
    F: FnOnce(&mut dyn WriteSeek) -> Result<(), IoLayerError>,
{
    let (temp_path, file) = create_temp(path)?;
    let guard = TempGuard {
        path: Some(temp_path.clone()),
    };
    let mut writer = BufWriter::with_capacity(WRITE_BUFFER_BYTES, file);
    write(&mut writer)?;
    let file = writer
        .into_inner()
        .map_err(|e| IoLayerError::io(path, "flush", e.into_error()))?;
    file.sync_all()
        .map_err(|source| IoLayerError::io(path, "fsync", source))?;
    drop(file);
    fs::rename(&temp_path, path).map_err(|source| IoLayerError::io(path, "rename over", source))?;
    guard.disarm();
    sync_dir(path)
}

/// Writes `value` as pretty-printed JSON followed by a newline, atomically.
pub fn write_json<T: Serialize + ?Sized>(path: &Path, value: &T) -> Result<(), IoLayerError> {
    let mut bytes = serde_json::to_vec_pretty(value).map_err(|source| IoLayerError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    bytes.push(b'\n');
    atomic_write(path, |w| w.write_all(&bytes))
}

/// Writes `text` verbatim (UTF-8), atomically.
pub fn write_text(path: &Path, text: &str) -> Result<(), IoLayerError> {
    atomic_write(path, |w| w.write_all(text.as_bytes()))
}

/// Removes the temporary file when dropped, unless disarmed after a successful rename.
struct TempGuard {
    path: Option<PathBuf>,
}

impl TempGuard {
    fn disarm(mut self) {
        self.path = None;
    }
}

impl Drop for TempGuard {
    fn drop(&mut self) {
        if let Some(p) = self.path.take() {
            if let Err(e) = fs::remove_file(&p) {
                tracing::warn!(path = %p.display(), error = %e, "could not remove temporary file");
            }
        }
    }
}

fn parent_dir(path: &Path) -> &Path {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    }
}

/// Creates a fresh temporary file beside `path` (never reusing an existing one).
fn create_temp(path: &Path) -> Result<(PathBuf, File), IoLayerError> {
    let name = path
        .file_name()
        .ok_or_else(|| IoLayerError::invalid(path, "the target path has no file name"))?;
    let dir = parent_dir(path);
    let pid = std::process::id();
    let mut last_err = None;
    for _ in 0..TEMP_NAME_ATTEMPTS {
        let counter = TEMP_COUNTER.fetch_add(1, Ordering::Relaxed);
        let mut temp_name = OsString::from(".");
        temp_name.push(name);
        temp_name.push(format!(".tmp-{pid}-{counter}"));
        let temp_path = dir.join(temp_name);
        match OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(&temp_path)
        {
            Ok(f) => return Ok((temp_path, f)),
            Err(e) if e.kind() == io::ErrorKind::AlreadyExists => last_err = Some(e),
            Err(e) => return Err(IoLayerError::io(path, "create a temporary file for", e)),
        }
    }
    Err(IoLayerError::io(
        path,
        "find a free temporary name for",
        last_err.unwrap_or_else(|| io::Error::other("no attempt made")),
    ))
}

/// Makes the rename durable: on POSIX the directory entry lives in the directory's own data.
#[cfg(unix)]
fn sync_dir(path: &Path) -> Result<(), IoLayerError> {
    File::open(parent_dir(path))
        .and_then(|d| d.sync_all())
        .map_err(|source| IoLayerError::io(path, "fsync the directory of", source))
}

/// Windows cannot open a directory as a file; its rename is already journaled by NTFS.
#[cfg(not(unix))]
fn sync_dir(_path: &Path) -> Result<(), IoLayerError> {
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir_entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn writes_and_replaces_leaving_no_temp_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.txt");
        write_text(&p, "first").unwrap();
        assert_eq!(fs::read_to_string(&p).unwrap(), "first");
        write_text(&p, "second, longer").unwrap();
        assert_eq!(fs::read_to_string(&p).unwrap(), "second, longer");
        assert_eq!(dir_entries(dir.path()), vec!["a.txt".to_string()]);
    }

    #[test]
    fn failing_writer_keeps_old_file_and_removes_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("frame.bin");
        fs::write(&p, b"old content").unwrap();
        let err = atomic_write(&p, |w| {
            w.write_all(&[7u8; 10_000])?;
            Err(io::Error::other("sensor unplugged midway"))
        })
        .unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("frame.bin"), "{msg}");
        assert!(msg.contains("sensor unplugged midway"), "{msg}");
        assert_eq!(fs::read(&p).unwrap(), b"old content");
        assert_eq!(dir_entries(dir.path()), vec!["frame.bin".to_string()]);
    }

    #[test]
    fn panicking_writer_keeps_old_file_and_removes_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.json");
        fs::write(&p, b"{}").unwrap();
        let r = std::panic::catch_unwind(|| {
            let _ = atomic_write(&p, |w| {
                w.write_all(b"partial")?;
                panic!("writer bug");
            });
        });
        assert!(r.is_err());
        assert_eq!(fs::read(&p).unwrap(), b"{}");
        assert_eq!(dir_entries(dir.path()), vec!["x.json".to_string()]);
    }

    #[test]
    fn missing_directory_is_an_error_naming_the_path() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("no_such_dir").join("out.txt");
        let err = write_text(&p, "x").unwrap_err();
        assert!(err.to_string().contains("out.txt"), "{err}");
        assert!(!p.exists());
    }

    #[test]
    fn json_is_pretty_with_trailing_newline() {
        #[derive(Serialize)]
        struct S {
            exposure_us: u32,
            name: &'static str,
        }
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.json");
        write_json(
            &p,
            &S {
                exposure_us: 1500,
                name: "flat",
            },
        )
        .unwrap();
        let text = fs::read_to_string(&p).unwrap();
        assert_eq!(
            text,
            "{\n  \"exposure_us\": 1500,\n  \"name\": \"flat\"\n}\n"
        );
    }

    #[test]
    fn writer_can_seek_back_and_patch() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("patched.bin");
        atomic_write(&p, |w| {
            w.write_all(b"XXXXdata")?;
            w.seek(io::SeekFrom::Start(0))?;
            w.write_all(b"HEAD")?;
            Ok(())
        })
        .unwrap();
        assert_eq!(fs::read(&p).unwrap(), b"HEADdata");
    }

    #[test]
    fn temp_names_are_unique_and_hidden() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.png");
        let (a, fa) = create_temp(&p).unwrap();
        let (b, fb) = create_temp(&p).unwrap();
        drop((fa, fb));
        assert_ne!(a, b);
        let an = a.file_name().unwrap().to_string_lossy().into_owned();
        assert!(an.starts_with(".t.png.tmp-"), "{an}");
    }
}
