//! The digitizer's inbox (file I/O shell): one directory per measurement
//! set, complete once its `ready` file exists (the digitizer creates it
//! last). Which set a request takes is [`super::rules::pick_set`]'s.
//!
//! A set is read whole into memory when taken, so what is calibrated and
//! recorded is exactly what was read, whatever the digitizer does to the
//! directory afterwards. Hostile sets are bounded: at most
//! [`MAX_FILES`] regular files of at most [`MAX_FILE_BYTES`] each;
//! sub-directories, links and other entries are refused by name.

use super::rules::Candidate;
use sha2::{Digest as _, Sha256};
use std::path::{Path, PathBuf};

/// The marker a set gets in its own directory when a service takes it or
/// passes it over: a service with a fresh state directory, or a second one,
/// never takes a consumed set again (the journal alone lives in one state
/// directory; the inbox is shared).
pub const CONSUMED: &str = ".toolcal-consumed";

/// Mark a set as consumed (taken or passed over) in the inbox itself.
///
/// # Errors
/// The marker cannot be written (a read-only inbox): the journal still
/// knows the set, and the caller says so.
pub fn mark_consumed(inbox: &Path, name: &str, note: &str) -> Result<(), InboxError> {
    check_name("set", name).map_err(|m| err(inbox, m))?;
    let path = inbox.join(name).join(CONSUMED);
    std::fs::write(&path, format!("{note}\n")).map_err(|e| err(&path, e))
}

/// Claim a set for this service: create its [`CONSUMED`] marker only if no
/// service has (`O_CREAT | O_EXCL`). `Ok(false)`: another took it first.
///
/// # Errors
/// The marker cannot be created (a read-only inbox).
pub fn claim(inbox: &Path, name: &str, note: &str) -> Result<bool, InboxError> {
    use std::io::Write as _;
    check_name("set", name).map_err(|m| err(inbox, m))?;
    let path = inbox.join(name).join(CONSUMED);
    match std::fs::OpenOptions::new().write(true).create_new(true).open(&path) {
        Ok(mut f) => f.write_all(format!("{note}\n").as_bytes()).map(|()| true).map_err(|e| err(&path, e)),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
        Err(e) => Err(err(&path, e)),
    }
}

/// Most files in one set.
pub const MAX_FILES: usize = 64;
/// Largest file of a set, bytes.
pub const MAX_FILE_BYTES: u64 = 64 << 20;

/// A set could not be listed, read or written.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("{path}: {message}")]
pub struct InboxError {
    /// The file or directory.
    pub path: String,
    /// What is wrong.
    pub message: String,
}

fn err(path: &Path, message: impl std::fmt::Display) -> InboxError {
    InboxError { path: path.display().to_string(), message: message.to_string() }
}

fn ms_of(t: std::time::SystemTime) -> i64 {
    t.duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0)
}

/// Now, ms since the Unix epoch.
#[must_use]
pub fn now_ms() -> i64 {
    ms_of(std::time::SystemTime::now())
}

/// The set's files (not the `ready` marker), sorted by name, read whole.
///
/// # Errors
/// Too many or too large files, an entry that is not a regular file, a
/// file that cannot be read.
pub fn read_set(dir: &Path, ready_file: &str) -> Result<Vec<(String, Vec<u8>)>, InboxError> {
    let mut files = Vec::new();
    let entries = std::fs::read_dir(dir).map_err(|e| err(dir, e))?;
    for entry in entries {
        let entry = entry.map_err(|e| err(dir, e))?;
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if name == ready_file || name.starts_with('.') {
            continue;
        }
        let meta = std::fs::symlink_metadata(&path).map_err(|e| err(&path, e))?;
        if !meta.file_type().is_file() {
            return Err(err(&path, "not a regular file (a set holds only files)"));
        }
        if meta.len() > MAX_FILE_BYTES {
            return Err(err(
                &path,
                format!("{} bytes; a set's file is at most {MAX_FILE_BYTES}", meta.len()),
            ));
        }
        if files.len() == MAX_FILES {
            return Err(err(dir, format!("more than {MAX_FILES} files")));
        }
        files.push((name, std::fs::read(&path).map_err(|e| err(&path, e))?));
    }
    files.sort();
    Ok(files)
}

/// SHA-256 over the files' names, lengths and bytes, hex.
#[must_use]
pub fn digest(files: &[(String, Vec<u8>)]) -> String {
    let mut h = Sha256::new();
    for (name, bytes) in files {
        h.update((name.len() as u64).to_le_bytes());
        h.update(name.as_bytes());
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(bytes);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// A complete set the scan found: its candidate (ready time, digest) and
/// its files as they were read for the digest — the bytes a session then
/// calibrates, so the digest journaled is the digest of what was used.
#[derive(Debug)]
pub struct Found {
    /// Name, ready time, digest (empty when the set cannot be read).
    pub candidate: Candidate,
    /// The files, or why the set cannot be read (it is refused, and said,
    /// rather than ignored).
    pub files: Result<Vec<(String, Vec<u8>)>, InboxError>,
}

/// The complete sets of the inbox not in `known` (names already taken or
/// passed over), read whole.
///
/// # Errors
/// The inbox itself cannot be listed.
pub fn scan(inbox: &Path, ready_file: &str, known: &[(String, String)]) -> Result<Vec<Found>, InboxError> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(inbox).map_err(|e| err(inbox, e))? {
        let Ok(entry) = entry else { continue };
        let name = entry.file_name().to_string_lossy().into_owned();
        if name.starts_with('.') || known.iter().any(|(n, _)| *n == name) {
            continue;
        }
        let dir = entry.path();
        if !dir.is_dir() || dir.join(CONSUMED).exists() {
            continue;
        }
        let Ok(ready) = std::fs::metadata(dir.join(ready_file)) else {
            continue; // incomplete: the digitizer is still writing it
        };
        let ready_ms = ready.modified().map(ms_of).unwrap_or(0);
        let files = read_set(&dir, ready_file);
        let digest = files.as_ref().map(|f| digest(f)).unwrap_or_default();
        out.push(Found { candidate: Candidate { name, ready_ms, digest }, files });
    }
    Ok(out)
}

/// Check an uploaded set's name and file names (no paths, no hidden files).
///
/// # Errors
/// A name that is empty, hidden, too long, or holds a path separator.
pub fn check_name(what: &str, name: &str) -> Result<(), String> {
    if name.is_empty()
        || name.len() > 128
        || name.starts_with('.')
        || name.contains(['/', '\\', '\0'])
        || name.chars().any(char::is_control)
    {
        return Err(format!(
            "{what} {name:?}: a plain name of 1 to 128 characters, not hidden, without / or \\"
        ));
    }
    Ok(())
}

/// Put an uploaded set into the inbox as a digitizer would: files in a
/// hidden temporary directory, renamed into place, `ready` last.
///
/// # Errors
/// A name is refused, the set exists already, or the inbox cannot be written.
pub fn write_set(
    inbox: &Path,
    name: &str,
    files: &[(String, Vec<u8>)],
    ready_file: &str,
) -> Result<PathBuf, InboxError> {
    check_name("set", name).map_err(|m| err(inbox, m))?;
    if files.is_empty() || files.len() > MAX_FILES {
        return Err(err(inbox, format!("a set holds 1 to {MAX_FILES} files, not {}", files.len())));
    }
    for (f, b) in files {
        check_name("file", f).map_err(|m| err(inbox, m))?;
        if f == ready_file {
            return Err(err(inbox, format!("file {f:?} is the ready marker; the service writes it")));
        }
        if b.len() as u64 > MAX_FILE_BYTES {
            return Err(err(inbox, format!("file {f:?} is {} bytes; at most {MAX_FILE_BYTES}", b.len())));
        }
    }
    let dest = inbox.join(name);
    if dest.exists() {
        return Err(err(&dest, "a set of this name exists already"));
    }
    let tmp = inbox.join(format!(".upload-{name}-{}", now_ms()));
    std::fs::create_dir_all(&tmp).map_err(|e| err(&tmp, e))?;
    let result = (|| {
        for (f, b) in files {
            std::fs::write(tmp.join(f), b).map_err(|e| err(&tmp.join(f), e))?;
        }
        std::fs::rename(&tmp, &dest).map_err(|e| err(&dest, e))?;
        std::fs::write(dest.join(ready_file), b"").map_err(|e| err(&dest.join(ready_file), e))
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result.map(|()| dest)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inbox(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("toolcal-inbox-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn only_ready_sets_are_candidates_and_known_ones_are_skipped() {
        let d = inbox("scan");
        let files = vec![("a.csv".to_string(), b"1,2,3\n".to_vec())];
        write_set(&d, "s1", &files, "ready").unwrap();
        std::fs::create_dir_all(d.join("s2")).unwrap(); // no ready yet
        std::fs::write(d.join("s2/a.csv"), b"x").unwrap();
        let c = scan(&d, "ready", &[]).unwrap();
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].candidate.name, "s1");
        assert_eq!(c[0].candidate.digest, digest(&files));
        assert_eq!(c[0].files.as_ref().unwrap(), &files);
        let c = scan(&d, "ready", &[("s1".into(), c[0].candidate.digest.clone())]).unwrap();
        assert!(c.is_empty());
        // The same files under another name have the same digest.
        write_set(&d, "s1-copy", &files, "ready").unwrap();
        let c = scan(&d, "ready", &[]).unwrap();
        assert_eq!(c[0].candidate.digest, c[1].candidate.digest);
    }

    #[test]
    fn hostile_sets_are_refused_by_name() {
        let d = inbox("hostile");
        for (name, file) in [("../up", "a"), (".hidden", "a"), ("ok", "../a"), ("ok2", "ready"), ("", "a")] {
            let e = write_set(&d, name, &[(file.into(), b"x".to_vec())], "ready").unwrap_err();
            assert!(!e.message.is_empty());
        }
        assert!(write_set(&d, "empty", &[], "ready").is_err());
        std::fs::create_dir_all(d.join("nested/sub")).unwrap();
        std::fs::write(d.join("nested/ready"), b"").unwrap();
        let c = scan(&d, "ready", &[]).unwrap();
        assert_eq!(c.len(), 1);
        let e = c[0].files.as_ref().unwrap_err();
        assert!(e.to_string().contains("not a regular file"), "{e}");
        assert!(c[0].candidate.digest.is_empty());
    }
}
