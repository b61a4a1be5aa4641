//! The digitizer's inbox (file I/O shell): one directory per measurement
//! set, complete once its `ready` file exists (the digitizer creates it
//! last). Which set a request takes is [`super::rules::pick_set`]'s.
//!
//! A scan reads listings only (names, sizes, times, `ready`); only the set
//! a request chooses is read, whole and once, so what is calibrated and
//! recorded is exactly what was read, whatever the digitizer does to the
//! directory afterwards. Hostile sets are
//! bounded by their listing, before a byte is read: at most [`MAX_FILES`]
//! regular files of at most [`MAX_FILE_BYTES`] each and [`MAX_SET_BYTES`]
//! in all; a set that is a link, sub-directories, links and other entries
//! are refused by name; uploads stop at `[inbox] max_pending_mib` pending (default [`MAX_INBOX_BYTES`]).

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
    check_name("set", name).map_err(|m| refused(inbox, m))?;
    use std::io::Write as _;
    let path = set_dir(inbox, name)?.join(CONSUMED);
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    // A marker planted as a link (or a FIFO) is not followed out of the set.
    not_following(&mut options)
        .open(&path)
        .and_then(|mut f| f.write_all(format!("{note}\n").as_bytes()))
        .map_err(|e| err(&path, e))
}

/// `options` that open the last path component only if it is no link
/// (`O_NOFOLLOW`: ELOOP otherwise) and never wait on a FIFO (`O_NONBLOCK`).
fn not_following(options: &mut std::fs::OpenOptions) -> &mut std::fs::OpenOptions {
    #[cfg(unix)]
    {
        use std::os::unix::fs::OpenOptionsExt as _;
        options.custom_flags(libc::O_NOFOLLOW | libc::O_NONBLOCK);
    }
    options
}

/// Whether a set carries the consumed marker (a link named so counts: it
/// is never followed, and the set is never taken).
fn is_consumed(dir: &Path) -> bool {
    std::fs::symlink_metadata(dir.join(CONSUMED)).is_ok()
}

/// Claim a set for this service: create its [`CONSUMED`] marker only if no
/// service has (`O_CREAT | O_EXCL`). `Ok(false)`: another took it first.
///
/// # Errors
/// The marker cannot be created (a read-only inbox).
pub fn claim(inbox: &Path, name: &str, note: &str) -> Result<bool, InboxError> {
    use std::io::Write as _;
    check_name("set", name).map_err(|m| refused(inbox, m))?;
    let path = set_dir(inbox, name)?.join(CONSUMED);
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
/// Largest set (all its files), bytes.
pub const MAX_SET_BYTES: u64 = 256 << 20;
/// Most bytes the inbox's unconsumed sets may hold before an upload is
/// refused as "insufficient storage" (507): a flood of uploads fills no disk.
pub const MAX_INBOX_BYTES: u64 = 1 << 30;

/// What went wrong with a set, for the caller that must answer for it
/// (an upload's HTTP status; a scan's refusal).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum InboxErrorKind {
    /// The set breaks a rule (a name, a link, a count, a size).
    Refused,
    /// A set of that name exists already.
    Exists,
    /// The inbox is full (its byte limit, or the disk: `ENOSPC`).
    Full,
    /// The file system failed otherwise.
    Io,
}

/// A set could not be listed, read or written.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("{path}: {message}")]
pub struct InboxError {
    /// The file or directory.
    pub path: String,
    /// What is wrong.
    pub message: String,
    /// Which kind of failure.
    pub kind: InboxErrorKind,
}

impl InboxError {
    /// The error with its path relative to `inbox` (`set12/barrel.csv: …`):
    /// what the robot's 80-character `tcMessage` can carry.
    #[must_use]
    pub fn within(&self, inbox: &Path) -> String {
        let p = Path::new(&self.path);
        match p.strip_prefix(inbox) {
            Ok(rel) if !rel.as_os_str().is_empty() => format!("{}: {}", rel.display(), self.message),
            _ => self.to_string(),
        }
    }
}

fn refused(path: &Path, message: impl std::fmt::Display) -> InboxError {
    InboxError {
        path: path.display().to_string(),
        message: message.to_string(),
        kind: InboxErrorKind::Refused,
    }
}

fn err(path: &Path, e: std::io::Error) -> InboxError {
    let kind = match e.kind() {
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded => InboxErrorKind::Full,
        // A file the service may not read is the set's problem, for good.
        std::io::ErrorKind::PermissionDenied => InboxErrorKind::Refused,
        _ => InboxErrorKind::Io,
    };
    InboxError { path: path.display().to_string(), message: e.to_string(), kind }
}

fn ms_of(t: std::time::SystemTime) -> i64 {
    t.duration_since(std::time::UNIX_EPOCH).map(|d| d.as_millis() as i64).unwrap_or(0)
}

/// Now, ms since the Unix epoch.
#[must_use]
pub fn now_ms() -> i64 {
    ms_of(std::time::SystemTime::now())
}

/// One file of a set as listed: name, path, size, modification time (ns).
type Listed = (String, PathBuf, u64, i128);

/// The set's files (not the `ready` marker, not hidden files), sorted by
/// name, from the directory's listing only: nothing is read. Every rule a
/// set must keep is checked here, so a hostile set costs a listing.
fn list_set(dir: &Path, ready_file: &str) -> Result<Vec<Listed>, InboxError> {
    let mut files = Vec::new();
    let mut total = 0u64;
    for entry in std::fs::read_dir(dir).map_err(|e| err(dir, e))? {
        let entry = entry.map_err(|e| err(dir, e))?;
        let path = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        if name == ready_file || name.starts_with('.') {
            continue;
        }
        let meta = std::fs::symlink_metadata(&path).map_err(|e| err(&path, e))?;
        if meta.file_type().is_symlink() {
            return Err(refused(&path, "a link (a set holds only regular files; links are refused)"));
        }
        if !meta.file_type().is_file() {
            return Err(refused(&path, "not a regular file (a set holds only files)"));
        }
        if meta.len() > MAX_FILE_BYTES {
            return Err(refused(
                &path,
                format!("{} bytes; a set's file is at most {MAX_FILE_BYTES}", meta.len()),
            ));
        }
        total += meta.len();
        if total > MAX_SET_BYTES {
            return Err(refused(
                dir,
                format!("more than {MAX_SET_BYTES} bytes in all; a set is at most that"),
            ));
        }
        if files.len() == MAX_FILES {
            return Err(refused(dir, format!("more than {MAX_FILES} files")));
        }
        let mtime = meta
            .modified()
            .ok()
            .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
            .map_or(0, |d| d.as_nanos() as i128);
        files.push((name, path, meta.len(), mtime));
    }
    files.sort();
    Ok(files)
}

/// A set directory itself must not be a link (it would be followed out of
/// the inbox).
fn set_dir(inbox: &Path, name: &str) -> Result<PathBuf, InboxError> {
    let dir = inbox.join(name);
    let meta = std::fs::symlink_metadata(&dir).map_err(|e| err(&dir, e))?;
    if meta.file_type().is_symlink() {
        return Err(refused(&dir, "a link (a set is a directory of the inbox itself; links are refused)"));
    }
    Ok(dir)
}

/// The set `name` of the inbox, read whole: its files sorted by name (not
/// the `ready` marker). This is what a session calibrates and records.
///
/// # Errors
/// The set breaks a rule (a link, a sub-directory, too many or too large
/// files), or a file cannot be read.
pub fn read_set(inbox: &Path, name: &str, ready_file: &str) -> Result<Vec<(String, Vec<u8>)>, InboxError> {
    let dir = set_dir(inbox, name)?;
    list_set(&dir, ready_file)?
        .into_iter()
        .map(|(n, path, len, _)| read_listed(&path, len).map(|b| (n, b)))
        .collect()
}

/// Read a file as it was listed, and only that: opened without following
/// a link (`O_NOFOLLOW`) and without blocking on a FIFO (`O_NONBLOCK`), the
/// open file must still be a regular file of the listed length, and no
/// more than that length is read. A file swapped for a link, a FIFO or a
/// bigger file between the listing and the read is refused, never read
/// without bound or waited on.
fn read_listed(path: &Path, len: u64) -> Result<Vec<u8>, InboxError> {
    use std::io::Read as _;
    let mut options = std::fs::OpenOptions::new();
    options.read(true);
    let file = not_following(&mut options).open(path).map_err(|e| {
        if e.raw_os_error() == Some(libc::ELOOP) {
            refused(path, "a link (a set holds only regular files; links are refused)")
        } else {
            err(path, e)
        }
    })?;
    let meta = file.metadata().map_err(|e| err(path, e))?;
    if !meta.file_type().is_file() {
        return Err(refused(path, "not a regular file (a set holds only files)"));
    }
    if meta.len() != len {
        return Err(refused(
            path,
            format!("changed while it was read ({len} bytes listed, {} now)", meta.len()),
        ));
    }
    let mut bytes = Vec::with_capacity(len as usize);
    file.take(len + 1).read_to_end(&mut bytes).map_err(|e| err(path, e))?;
    if bytes.len() as u64 != len {
        return Err(refused(
            path,
            format!("changed while it was read ({len} bytes listed, {} read)", bytes.len()),
        ));
    }
    Ok(bytes)
}

/// SHA-256 over the files' names, lengths and bytes, hex.
#[must_use]
pub fn digest(files: &[(String, Vec<u8>)]) -> String {
    let mut h = Sha256::new();
    for (name, bytes) in files {
        digest_one(&mut h, name, bytes);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

fn digest_one(h: &mut Sha256, name: &str, bytes: &[u8]) {
    h.update((name.len() as u64).to_le_bytes());
    h.update(name.as_bytes());
    h.update((bytes.len() as u64).to_le_bytes());
    h.update(bytes);
}

/// A complete set the scan found, from its listing: its candidate (name,
/// ready time), or why it cannot be taken. Nothing of it is read: only the
/// set a request chooses is, by [`read_set`].
#[derive(Debug)]
pub struct Found {
    /// Name and ready time.
    pub candidate: Candidate,
    /// Why the set cannot be taken (it is refused with this, and said,
    /// rather than ignored).
    pub problem: Option<InboxError>,
}

/// The complete sets of the inbox not in `known` (names already taken or
/// passed over), from listings only: names, sizes, times and `ready`. A
/// waiting request scans every 50 ms; no set's bytes are read here.
///
/// # Errors
/// The inbox itself cannot be listed.
pub fn scan(inbox: &Path, ready_file: &str, known: &[(String, String)]) -> Result<Vec<Found>, InboxError> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(inbox).map_err(|e| err(inbox, e))? {
        let Ok(entry) = entry else { continue };
        // A set's name goes into paths, the journal and tcMessage: a name
        // that is not UTF-8 is no set (it could not be opened again by name).
        let Ok(name) = entry.file_name().into_string() else { continue };
        if name.starts_with('.') || known.iter().any(|(n, _)| *n == name) {
            continue;
        }
        let dir = entry.path();
        let Ok(kind) = entry.file_type() else { continue };
        // A link to a directory (a set elsewhere) is refused by name; a link
        // to anything else is no set and is ignored, as a file would be.
        if kind.is_symlink() && std::fs::metadata(&dir).is_ok_and(|m| m.is_dir()) {
            // Never followed: refused as soon as it is seen (a link is
            // never "still being written"), and nothing is written into
            // or read through it (no marker is put where it points).
            let ready_ms = std::fs::symlink_metadata(&dir).and_then(|m| m.modified()).map(ms_of).unwrap_or(0);
            let problem = set_dir(inbox, &name).err();
            out.push(Found { candidate: Candidate { name, ready_ms }, problem });
            continue;
        }
        if !kind.is_dir() || is_consumed(&dir) {
            continue;
        }
        let Ok(ready) = std::fs::metadata(dir.join(ready_file)) else {
            continue; // incomplete: the digitizer is still writing it
        };
        let ready_ms = ready.modified().map(ms_of).unwrap_or(0);
        // Every rule a set keeps is in its listing: a hostile set is
        // refused by name here, before a byte of it is read.
        let problem = match list_set(&dir, ready_file) {
            Ok(_) => None,
            // The file system failed (EMFILE, EIO): not the set's fault;
            // left for a later scan, never refused for it.
            Err(e) if e.kind == InboxErrorKind::Io => {
                tracing::debug!(set = %name, "not scanned this time: {e}");
                continue;
            }
            Err(e) => Some(e),
        };
        out.push(Found { candidate: Candidate { name, ready_ms }, problem });
    }
    Ok(out)
}

/// The bytes the unconsumed sets of the inbox hold (listings only).
///
/// # Errors
/// The inbox cannot be listed.
pub fn pending_bytes(inbox: &Path) -> Result<u64, InboxError> {
    let mut total = 0;
    for entry in std::fs::read_dir(inbox).map_err(|e| err(inbox, e))? {
        let Ok(entry) = entry else { continue };
        let dir = entry.path();
        if !entry.file_type().is_ok_and(|k| k.is_dir()) || is_consumed(&dir) {
            continue;
        }
        let Ok(files) = std::fs::read_dir(&dir) else { continue };
        total += files
            .filter_map(Result::ok)
            .filter_map(|f| f.metadata().ok())
            .filter(std::fs::Metadata::is_file)
            .map(|m| m.len())
            .sum::<u64>();
    }
    Ok(total)
}

/// A set's or file's name that the inbox does not take ([`check_name`]).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{what} {name:?}: a plain name of 1 to 128 characters, not hidden, without / or \\")]
pub struct NameError {
    /// `set` or `file`.
    pub what: &'static str,
    /// The name as given.
    pub name: String,
}

/// Check an uploaded set's name and file names (no paths, no hidden files).
///
/// # Errors
/// A name that is empty, hidden, too long, or holds a path separator.
pub fn check_name(what: &'static str, name: &str) -> Result<(), NameError> {
    if name.is_empty()
        || name.len() > 128
        || name.starts_with('.')
        || name.contains(['/', '\\', '\0'])
        || name.chars().any(char::is_control)
    {
        return Err(NameError { what, name: name.to_string() });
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
    max_pending: u64,
) -> Result<PathBuf, InboxError> {
    check_name("set", name).map_err(|m| refused(inbox, m))?;
    if files.is_empty() || files.len() > MAX_FILES {
        return Err(refused(inbox, format!("a set holds 1 to {MAX_FILES} files, not {}", files.len())));
    }
    let mut total = 0u64;
    for (f, b) in files {
        check_name("file", f).map_err(|m| refused(inbox, m))?;
        if f == ready_file {
            return Err(refused(inbox, format!("file {f:?} is the ready marker; the service writes it")));
        }
        if b.len() as u64 > MAX_FILE_BYTES {
            return Err(refused(inbox, format!("file {f:?} is {} bytes; at most {MAX_FILE_BYTES}", b.len())));
        }
        total += b.len() as u64;
    }
    if total > MAX_SET_BYTES {
        return Err(refused(inbox, format!("{total} bytes in all; a set is at most {MAX_SET_BYTES}")));
    }
    let pending = pending_bytes(inbox)?;
    if pending + total > max_pending {
        return Err(InboxError {
            path: inbox.display().to_string(),
            message: format!(
                "the inbox holds {pending} bytes of sets not yet taken; with this set's {total} that is over its \
                 {max_pending} (inbox.max_pending_mib)"
            ),
            kind: InboxErrorKind::Full,
        });
    }
    let dest = inbox.join(name);
    if std::fs::symlink_metadata(&dest).is_ok() {
        return Err(InboxError {
            path: dest.display().to_string(),
            message: "a set of this name exists already".into(),
            kind: InboxErrorKind::Exists,
        });
    }
    // A directory of its own (created, never reused: two uploads of one
    // name at once do not mix), complete with its `ready` marker before one
    // rename puts it in place: a failure leaves nothing behind.
    let tag: u64 = rand::random();
    let tmp = inbox.join(format!(".upload-{name}-{tag:016x}"));
    std::fs::create_dir(&tmp).map_err(|e| err(&tmp, e))?;
    let result = (|| {
        for (f, b) in files {
            std::fs::write(tmp.join(f), b).map_err(|e| err(&tmp.join(f), e))?;
        }
        std::fs::write(tmp.join(ready_file), b"").map_err(|e| err(&tmp.join(ready_file), e))?;
        std::fs::rename(&tmp, &dest).map_err(|e| match e.kind() {
            std::io::ErrorKind::DirectoryNotEmpty | std::io::ErrorKind::AlreadyExists => InboxError {
                path: dest.display().to_string(),
                message: "a set of this name exists already".into(),
                kind: InboxErrorKind::Exists,
            },
            _ => err(&dest, e),
        })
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
        write_set(&d, "s1", &files, "ready", MAX_INBOX_BYTES).unwrap();
        std::fs::create_dir_all(d.join("s2")).unwrap(); // no ready yet
        std::fs::write(d.join("s2/a.csv"), b"x").unwrap();
        let c = scan(&d, "ready", &[]).unwrap();
        assert_eq!(c.len(), 1);
        assert_eq!(c[0].candidate.name, "s1");
        assert!(c[0].problem.is_none());
        assert_eq!(read_set(&d, "s1", "ready").unwrap(), files);
        let c = scan(&d, "ready", &[("s1".into(), digest(&files))]).unwrap();
        assert!(c.is_empty());
        // The same files under another name have the same digest, once read.
        write_set(&d, "s1-copy", &files, "ready", MAX_INBOX_BYTES).unwrap();
        assert_eq!(digest(&read_set(&d, "s1-copy", "ready").unwrap()), digest(&files));
        // A file changed after a scan is read as it is now.
        std::fs::write(d.join("s1/a.csv"), b"1,2,3,4\n").unwrap();
        assert_eq!(
            digest(&read_set(&d, "s1", "ready").unwrap()),
            digest(&[("a.csv".into(), b"1,2,3,4\n".to_vec())])
        );
    }

    #[test]
    fn hostile_sets_are_refused_by_name() {
        let d = inbox("hostile");
        for (name, file) in [("../up", "a"), (".hidden", "a"), ("ok", "../a"), ("ok2", "ready"), ("", "a")] {
            let e =
                write_set(&d, name, &[(file.into(), b"x".to_vec())], "ready", MAX_INBOX_BYTES).unwrap_err();
            assert!(!e.message.is_empty());
        }
        assert!(write_set(&d, "empty", &[], "ready", MAX_INBOX_BYTES).is_err());
        std::fs::create_dir_all(d.join("nested/sub")).unwrap();
        std::fs::write(d.join("nested/ready"), b"").unwrap();
        let c = scan(&d, "ready", &[]).unwrap();
        assert_eq!(c.len(), 1);
        let e = c[0].problem.as_ref().unwrap();
        assert!(e.to_string().contains("not a regular file"), "{e}");
    }

    #[cfg(unix)]
    #[test]
    fn a_linked_set_is_refused_and_nothing_is_written_through_it() {
        let d = inbox("linked");
        let outside = inbox("linked-target");
        write_set(&outside, "real", &[("a.csv".into(), b"1,2,3\n".to_vec())], "ready", MAX_INBOX_BYTES)
            .unwrap();
        std::os::unix::fs::symlink(outside.join("real"), d.join("via-link")).unwrap();
        let c = scan(&d, "ready", &[]).unwrap();
        assert_eq!(c.len(), 1);
        let e = c[0].problem.as_ref().unwrap();
        assert!(e.message.contains("a link") && e.path.ends_with("via-link"), "{e}");
        assert!(read_set(&d, "via-link", "ready").unwrap_err().message.contains("a link"));
        assert!(claim(&d, "via-link", "x").is_err());
        assert!(mark_consumed(&d, "via-link", "x").is_err());
        assert!(!outside.join("real").join(CONSUMED).exists(), "no marker written where the link points");
        // A file of a set that is a link, too.
        std::fs::create_dir_all(d.join("s")).unwrap();
        std::os::unix::fs::symlink(outside.join("real/a.csv"), d.join("s/a.csv")).unwrap();
        std::fs::write(d.join("s/ready"), b"").unwrap();
        let c = scan(&d, "ready", &[("via-link".into(), String::new())]).unwrap();
        assert!(c[0].problem.as_ref().unwrap().message.contains("a link"), "{:?}", c[0].problem);
    }

    #[cfg(unix)]
    #[test]
    fn a_file_swapped_after_the_listing_is_refused_not_followed_or_waited_on() {
        let d = inbox("swapped");
        write_set(&d, "s", &[("a.csv".into(), b"1,2,3\n".to_vec())], "ready", MAX_INBOX_BYTES).unwrap();
        let listed = list_set(&d.join("s"), "ready").unwrap();
        let (path, len) = (listed[0].1.clone(), listed[0].2);
        assert_eq!(read_listed(&path, len).unwrap(), b"1,2,3\n");
        // A bigger file in its place.
        std::fs::write(&path, b"1,2,3\n4,5,6\n").unwrap();
        assert!(read_listed(&path, len).unwrap_err().message.contains("changed while it was read"));
        // A link in its place (to a file outside the set).
        let outside = d.join("outside.csv");
        std::fs::write(&outside, b"9,9,9\n").unwrap();
        std::fs::remove_file(&path).unwrap();
        std::os::unix::fs::symlink(&outside, &path).unwrap();
        let e = read_listed(&path, len).unwrap_err();
        assert!(e.message.contains("a link") && e.kind == InboxErrorKind::Refused, "{e}");
        // A FIFO in its place: refused at once, never waited on.
        std::fs::remove_file(&path).unwrap();
        let c = std::ffi::CString::new(path.to_str().unwrap()).unwrap();
        // SAFETY: `c` is a NUL-terminated path that outlives the call.
        #[allow(unsafe_code)]
        let made = unsafe { libc::mkfifo(c.as_ptr(), 0o600) };
        assert_eq!(made, 0);
        assert!(read_listed(&path, len).unwrap_err().message.contains("not a regular file"));
    }

    #[cfg(unix)]
    #[test]
    fn a_marker_planted_as_a_link_is_not_followed() {
        let d = inbox("marker-link");
        let target = d.join("planted-target");
        write_set(&d, "s", &[("a.csv".into(), b"1,2,3\n".to_vec())], "ready", MAX_INBOX_BYTES).unwrap();
        std::os::unix::fs::symlink(&target, d.join("s").join(CONSUMED)).unwrap();
        // Counted as consumed (never taken), and no marker is written through it.
        assert!(scan(&d, "ready", &[]).unwrap().is_empty());
        assert!(mark_consumed(&d, "s", "x").is_err());
        assert!(!target.exists(), "a file created where the link points");
    }

    #[test]
    fn sizes_are_refused_from_the_listing_and_a_full_inbox_is_named() {
        let d = inbox("sizes");
        std::fs::create_dir_all(d.join("big")).unwrap();
        let f = std::fs::File::create(d.join("big/barrel.csv")).unwrap();
        f.set_len(MAX_FILE_BYTES + 1).unwrap(); // sparse: no disk used
        std::fs::write(d.join("big/ready"), b"").unwrap();
        let c = scan(&d, "ready", &[]).unwrap();
        let e = c[0].problem.as_ref().unwrap();
        assert!(
            e.message.contains("bytes; a set's file is at most") && e.path.ends_with("barrel.csv"),
            "{e}"
        );
        // Pending bytes count toward the inbox limit (sparse again).
        let f = std::fs::File::create(d.join("big/more.csv")).unwrap();
        f.set_len(MAX_INBOX_BYTES).unwrap();
        let e = write_set(&d, "next", &[("a.csv".into(), b"1,2,3\n".to_vec())], "ready", MAX_INBOX_BYTES)
            .unwrap_err();
        assert_eq!(e.kind, InboxErrorKind::Full, "{e}");
        assert!(e.message.contains("sets not yet taken"), "{e}");
        // Consumed sets do not count.
        mark_consumed(&d, "big", "passed over").unwrap();
        write_set(&d, "next", &[("a.csv".into(), b"1,2,3\n".to_vec())], "ready", MAX_INBOX_BYTES).unwrap();
        let e = write_set(&d, "next", &[("a.csv".into(), b"1,2,3\n".to_vec())], "ready", MAX_INBOX_BYTES)
            .unwrap_err();
        assert_eq!(e.kind, InboxErrorKind::Exists);
    }
}
