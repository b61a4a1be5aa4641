//! File I/O of the session layer (a shell): measurement directories in,
//! modules and reports out, every write atomic.

use std::io::Write as _;
use std::path::Path;

/// Why a file could not be written.
#[derive(Debug, thiserror::Error)]
pub enum FileError {
    /// The target exists and overwriting was not asked for.
    #[error("{0} exists; pass --force to overwrite it")]
    Exists(String),
    /// An I/O error, naming the path.
    #[error("{what} {path}: {source}")]
    Io {
        /// What was being done.
        what: &'static str,
        /// The path.
        path: String,
        /// Why.
        source: std::io::Error,
    },
}

/// Write `content` to `path` atomically: a temporary file in the same
/// directory, flushed to disk, then renamed over the target — a reader
/// never sees half a module, and a crash leaves the old file.
///
/// # Errors
/// The file exists (without `force`), or any I/O step fails.
pub fn write_atomic(path: &Path, content: &[u8], force: bool) -> Result<(), FileError> {
    if path.exists() && !force {
        return Err(FileError::Exists(path.display().to_string()));
    }
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "out".into());
    let tmp = dir.join(format!(".{name}.toolcal-{}.tmp", std::process::id()));
    let io = |what: &'static str, p: &Path| {
        let path = p.display().to_string();
        move |source| FileError::Io { what, path, source }
    };
    let result = (|| {
        let mut f = std::fs::File::create(&tmp).map_err(io("creating", &tmp))?;
        f.write_all(content).map_err(io("writing", &tmp))?;
        f.sync_all().map_err(io("flushing", &tmp))?;
        std::fs::rename(&tmp, path).map_err(io("renaming into", path))
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// A set's file is a regular file of the directory itself (a link, a FIFO
/// or a device is refused: a FIFO would hang the read, `/dev/zero` never
/// end it, a link read what is outside the set) and at most this size.
pub const MAX_SET_FILE_BYTES: u64 = 2 << 30;

/// Why a measurement set's file was not read (the caller names the file).
#[derive(Debug, thiserror::Error)]
pub enum SetFileError {
    /// The read failed.
    #[error("{0}")]
    Io(std::io::Error),
    /// A symbolic link.
    #[error("a link; a set's files are read only as regular files of the set")]
    Link,
    /// A FIFO, a device, a directory.
    #[error("not a regular file")]
    NotRegular,
    /// Larger than [`MAX_SET_FILE_BYTES`].
    #[error("{bytes} bytes; a point file is at most {MAX_SET_FILE_BYTES}")]
    TooLarge {
        /// Its size.
        bytes: u64,
    },
}

/// A lookup for [`super::measurement::MeasurementSet::from_files`] over a
/// directory: `None` for a file that does not exist.
pub fn dir_lookup(dir: &Path) -> impl FnMut(&str) -> Option<Result<Vec<u8>, SetFileError>> + '_ {
    move |name| {
        let p = dir.join(name);
        let meta = match std::fs::symlink_metadata(&p) {
            Ok(m) => m,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return None,
            Err(e) => return Some(Err(SetFileError::Io(e))),
        };
        if meta.file_type().is_symlink() {
            return Some(Err(SetFileError::Link));
        }
        if !meta.is_file() {
            return Some(Err(SetFileError::NotRegular));
        }
        if meta.len() > MAX_SET_FILE_BYTES {
            return Some(Err(SetFileError::TooLarge { bytes: meta.len() }));
        }
        Some(std::fs::read(&p).map_err(SetFileError::Io))
    }
}
