//! The service's durable state: an embedded SQLite database under the
//! state directory (rusqlite, SQLite compiled in). It holds the last
//! answered request, the session in progress and its stage, held sessions,
//! the sets taken or passed over, and an index of every session. The MCAP
//! logs stay the audit record; this is the index and the crash journal
//! (`toolcal history --rebuild` rebuilds the index from the logs).
//!
//! Every change is one transaction with `synchronous = FULL` in WAL mode:
//! what a call returned `Ok` for survives a `kill -9` or a power cut.
//! One service per state directory: `serve.lock` is held with an
//! exclusive OS lock for the process's life.

use rusqlite::{params, Connection, OptionalExtension as _};
use serde::Serialize;
use std::path::{Path, PathBuf};

/// The state could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum StateError {
    /// Another `toolcal serve` holds the state directory.
    #[error("{path}: another toolcal serve holds this state directory (one service per cell)")]
    Locked {
        /// The lock file.
        path: String,
    },
    /// The directory or database cannot be used.
    #[error("{path}: {message}")]
    Io {
        /// The file.
        path: String,
        /// What failed.
        message: String,
    },
}

/// Where a session is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum SessionState {
    /// Being worked on.
    Running,
    /// Waiting for an operator.
    Held,
    /// Ended (answered, superseded, or recovered).
    Done,
}

impl SessionState {
    fn parse(s: &str) -> Self {
        match s {
            "running" => SessionState::Running,
            "held" => SessionState::Held,
            _ => SessionState::Done,
        }
    }
}

/// One session of the index.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SessionRow {
    /// Its number.
    pub id: i64,
    /// The tool.
    pub tool: String,
    /// The request it serves (`tcRequest`), 0 for none.
    pub request: i64,
    /// Started, ISO 8601 UTC.
    pub started: String,
    /// Last change, ISO 8601 UTC.
    pub updated: String,
    /// `running`, `held`, `done`.
    pub state: SessionState,
    /// The stage reached: `waiting_for_set`, `calibrating`, `writing`,
    /// `written`, `held`, `answering`, `answered`, …
    pub stage: String,
    /// The measurement set.
    pub set_name: Option<String>,
    /// The backup: the controller's value before the write.
    pub before: Option<String>,
    /// The value about to be sent (recorded before it is).
    pub new: Option<String>,
    /// The value the controller holds after the session (verified), or the
    /// proposal of a held one.
    pub result: Option<String>,
    /// Change from the value before, mm.
    pub change_mm: Option<f64>,
    /// Change from the value before, degrees.
    pub change_deg: Option<f64>,
    /// How it ended: `verified`, `refused`, `out_of_bounds`, `rejected`,
    /// `expired`, `superseded`, `rolled_back`, `unknown`, `interrupted`.
    pub outcome: Option<String>,
    /// `tcStatus` sent (none when no answer was owed).
    pub status: Option<u8>,
    /// Why, in words.
    pub message: Option<String>,
    /// The session's MCAP log.
    pub audit_file: Option<String>,
    /// The HTML report.
    pub report_file: Option<String>,
    /// A held session is refused after this, ms since the epoch.
    pub held_until_ms: Option<i64>,
}

/// The database.
#[derive(Debug)]
pub struct Store {
    conn: Connection,
    path: PathBuf,
    _lock: std::fs::File,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS sessions (
  id INTEGER PRIMARY KEY AUTOINCREMENT,
  tool TEXT NOT NULL, request INTEGER NOT NULL,
  started TEXT NOT NULL, updated TEXT NOT NULL,
  state TEXT NOT NULL, stage TEXT NOT NULL,
  set_name TEXT, before TEXT, new TEXT, result TEXT,
  change_mm REAL, change_deg REAL,
  outcome TEXT, status INTEGER, message TEXT,
  audit_file TEXT, report_file TEXT, held_until_ms INTEGER, report_json TEXT, answer_json TEXT
);
CREATE INDEX IF NOT EXISTS sessions_tool ON sessions (tool, id);
CREATE TABLE IF NOT EXISTS sets (
  name TEXT PRIMARY KEY, digest TEXT NOT NULL, session INTEGER, note TEXT NOT NULL, at TEXT NOT NULL
);
";

/// `last_answered` := max(itself, ?1): it only grows (a reset is
/// [`Store::restart_numbering`]'s).
const RAISE_LAST_ANSWERED: &str = "INSERT INTO meta (key, value) VALUES ('last_answered', ?1) \
     ON CONFLICT(key) DO UPDATE SET value = CAST(MAX(CAST(value AS INTEGER), ?1) AS TEXT)";

const COLUMNS: &str = "id, tool, request, started, updated, state, stage, set_name, before, new, result, \
                       change_mm, change_deg, outcome, status, message, audit_file, report_file, held_until_ms";

fn row(r: &rusqlite::Row<'_>) -> rusqlite::Result<SessionRow> {
    Ok(SessionRow {
        id: r.get(0)?,
        tool: r.get(1)?,
        request: r.get(2)?,
        started: r.get(3)?,
        updated: r.get(4)?,
        state: SessionState::parse(&r.get::<_, String>(5)?),
        stage: r.get(6)?,
        set_name: r.get(7)?,
        before: r.get(8)?,
        new: r.get(9)?,
        result: r.get(10)?,
        change_mm: r.get(11)?,
        change_deg: r.get(12)?,
        outcome: r.get(13)?,
        status: r.get::<_, Option<i64>>(14)?.map(|s| s as u8),
        message: r.get(15)?,
        audit_file: r.get(16)?,
        report_file: r.get(17)?,
        held_until_ms: r.get(18)?,
    })
}

/// How a session ends, for [`Store::finish`].
#[derive(Debug, Clone)]
pub struct Ending {
    /// How it ended.
    pub outcome: super::rules::Outcome,
    /// `tcStatus` sent, if an answer was written.
    pub status: Option<u8>,
    /// Why.
    pub message: String,
    /// The value the controller holds (verified).
    pub result: Option<String>,
}

impl Store {
    /// Open (or create) the database under `dir`, taking the directory's lock.
    ///
    /// # Errors
    /// [`StateError::Locked`] while another service runs on `dir`;
    /// [`StateError::Io`] when the directory or database cannot be used.
    pub fn open(dir: &Path) -> Result<Self, StateError> {
        let io = |path: &Path, e: &dyn std::fmt::Display| StateError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        };
        std::fs::create_dir_all(dir).map_err(|e| io(dir, &e))?;
        let lock_path = dir.join("serve.lock");
        let lock = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(|e| io(&lock_path, &e))?;
        match lock.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                return Err(StateError::Locked { path: lock_path.display().to_string() })
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(&lock_path, &e)),
        }
        let path = dir.join("toolcal.sqlite");
        let conn = Connection::open(&path).map_err(|e| io(&path, &e))?;
        conn.execute_batch("PRAGMA journal_mode = WAL; PRAGMA synchronous = FULL; PRAGMA foreign_keys = ON;")
            .and_then(|()| conn.execute_batch(SCHEMA))
            .map_err(|e| io(&path, &e))?;
        Ok(Self { conn, path, _lock: lock })
    }

    /// Open a state directory for reading while no service holds it
    /// (`toolcal history`); a running service's database is read the same
    /// way, as SQLite allows readers beside a writer.
    ///
    /// # Errors
    /// No database there, or it cannot be read.
    pub fn open_read_only(dir: &Path) -> Result<Connection, StateError> {
        let path = dir.join("toolcal.sqlite");
        if !path.is_file() {
            return Err(StateError::Io {
                path: path.display().to_string(),
                message: "no state database".into(),
            });
        }
        Connection::open_with_flags(&path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)
            .map_err(|e| StateError::Io { path: path.display().to_string(), message: e.to_string() })
    }

    fn err(&self, e: rusqlite::Error) -> StateError {
        StateError::Io { path: self.path.display().to_string(), message: e.to_string() }
    }

    /// The last request answered (0 before any).
    ///
    /// # Errors
    /// The database cannot be read.
    pub fn last_answered(&self) -> Result<i64, StateError> {
        let v: Option<String> = self
            .conn
            .query_row("SELECT value FROM meta WHERE key = 'last_answered'", [], |r| r.get(0))
            .optional()
            .map_err(|e| self.err(e))?;
        Ok(v.and_then(|s| s.parse().ok()).unwrap_or(0))
    }

    /// Start a session for `request`.
    ///
    /// # Errors
    /// The database cannot be written.
    pub fn begin(&mut self, tool: &str, request: i64, now: &str) -> Result<i64, StateError> {
        self.conn
            .execute(
                "INSERT INTO sessions (tool, request, started, updated, state, stage) VALUES (?1, ?2, ?3, ?3, 'running', 'waiting_for_set')",
                params![tool, request, now],
            )
            .map_err(|e| self.err(e))?;
        Ok(self.conn.last_insert_rowid())
    }

    /// Move a session to `stage`.
    ///
    /// # Errors
    /// The database cannot be written.
    pub fn stage(&mut self, id: i64, stage: &str, now: &str) -> Result<(), StateError> {
        self.conn
            .execute("UPDATE sessions SET stage = ?2, updated = ?3 WHERE id = ?1", params![id, stage, now])
            .map(|_| ())
            .map_err(|e| self.err(e))
    }

    /// Record the backup (`before`) or the value about to be sent (`new`).
    ///
    /// # Errors
    /// The database cannot be written.
    pub fn values(
        &mut self,
        id: i64,
        before: Option<&str>,
        new: Option<&str>,
        stage: &str,
        now: &str,
    ) -> Result<(), StateError> {
        self.conn
            .execute(
                "UPDATE sessions SET before = COALESCE(?2, before), new = COALESCE(?3, new), stage = ?4, updated = ?5 WHERE id = ?1",
                params![id, before, new, stage, now],
            )
            .map(|_| ())
            .map_err(|e| self.err(e))
    }

    /// Take `set` for session `id` (or pass it over with `note`), so that no
    /// other session takes it — recorded before the set is read.
    ///
    /// # Errors
    /// The database cannot be written.
    pub fn mark_set(
        &mut self,
        name: &str,
        digest: &str,
        session: Option<i64>,
        note: &str,
        now: &str,
    ) -> Result<(), StateError> {
        let sql = sql_error(&self.path);
        let tx = self.conn.transaction().map_err(&sql)?;
        tx.execute(
            "INSERT OR REPLACE INTO sets (name, digest, session, note, at) VALUES (?1, ?2, ?3, ?4, ?5)",
            params![name, digest, session, note, now],
        )
        .map_err(&sql)?;
        if let Some(id) = session {
            tx.execute(
                "UPDATE sessions SET set_name = ?2, updated = ?3 WHERE id = ?1",
                params![id, name, now],
            )
            .map_err(&sql)?;
        }
        tx.commit().map_err(&sql)
    }

    /// Every set taken or passed over: `(name, digest)`.
    ///
    /// # Errors
    /// The database cannot be read.
    pub fn used_sets(&self) -> Result<Vec<(String, String)>, StateError> {
        let mut st = self.conn.prepare("SELECT name, digest FROM sets").map_err(|e| self.err(e))?;
        let rows = st.query_map([], |r| Ok((r.get(0)?, r.get(1)?))).map_err(|e| self.err(e))?;
        rows.collect::<Result<_, _>>().map_err(|e| self.err(e))
    }

    /// Hold session `id` for an operator until `until_ms`, with its proposal.
    ///
    /// # Errors
    /// The database cannot be written.
    #[allow(clippy::too_many_arguments)]
    pub fn hold(
        &mut self,
        id: i64,
        proposal: &str,
        change: Option<(f64, f64)>,
        message: &str,
        until_ms: i64,
        report: &crate::service::Report,
        now: &str,
    ) -> Result<(), StateError> {
        let json = serde_json::to_string(report).unwrap_or_default();
        self.conn
            .execute(
                "UPDATE sessions SET state = 'held', stage = 'held', result = ?2, change_mm = ?3, change_deg = ?4, message = ?5, \
                 held_until_ms = ?6, report_json = ?7, audit_file = ?8, report_file = ?9, updated = ?10 WHERE id = ?1",
                params![
                    id,
                    proposal,
                    change.map(|c| c.0),
                    change.map(|c| c.1),
                    message,
                    until_ms,
                    json,
                    report.audit_file,
                    report.report_file,
                    now
                ],
            )
            .map(|_| ())
            .map_err(|e| self.err(e))
    }

    /// Keep a session's report (the latest; an approval's push replaces it).
    ///
    /// # Errors
    /// The database cannot be written.
    pub fn report(&mut self, id: i64, report: &crate::service::Report, now: &str) -> Result<(), StateError> {
        let json = serde_json::to_string(report).unwrap_or_default();
        let change = report.write_back.as_ref().and_then(|w| w.change_from_current.as_ref());
        self.conn
            .execute(
                "UPDATE sessions SET report_json = ?2, audit_file = ?3, report_file = COALESCE(?4, report_file), \
                 change_mm = COALESCE(?5, change_mm), change_deg = COALESCE(?6, change_deg), updated = ?7 WHERE id = ?1",
                params![
                    id,
                    json,
                    report.audit_file,
                    report.report_file,
                    change.map(|c| c.position_mm),
                    change.map(|c| c.angle_deg),
                    now
                ],
            )
            .map(|_| ())
            .map_err(|e| self.err(e))
    }

    /// End session `id`. When `answered` is given, it becomes the last
    /// answered request in the same transaction, so the two never disagree.
    ///
    /// # Errors
    /// The database cannot be written.
    pub fn finish(
        &mut self,
        id: i64,
        end: &Ending,
        answered: Option<i64>,
        now: &str,
    ) -> Result<(), StateError> {
        let sql = sql_error(&self.path);
        let tx = self.conn.transaction().map_err(&sql)?;
        tx.execute(
            "UPDATE sessions SET state = 'done', stage = ?2, outcome = ?3, status = ?4, message = ?5, \
             result = COALESCE(?6, result), held_until_ms = NULL, updated = ?7 WHERE id = ?1",
            params![
                id,
                if answered.is_some() { "answered" } else { "ended" },
                end.outcome.as_str(),
                end.status.map(i64::from),
                end.message,
                end.result,
                now
            ],
        )
        .map_err(&sql)?;
        if let Some(n) = answered {
            tx.execute(RAISE_LAST_ANSWERED, params![n]).map_err(&sql)?;
        }
        tx.commit().map_err(&sql)
    }

    /// Record that `request` has been answered (recovery of an answer
    /// written but not journaled).
    ///
    /// # Errors
    /// The database cannot be written.
    pub fn set_answered(&mut self, request: i64) -> Result<(), StateError> {
        self.conn.execute(RAISE_LAST_ANSWERED, params![request]).map(|_| ()).map_err(|e| self.err(e))
    }

    /// Keep the answer about to be written (a restart re-sends exactly it).
    ///
    /// # Errors
    /// The database cannot be written.
    pub fn pending_answer(&mut self, id: i64, a: &super::rules::Answer, now: &str) -> Result<(), StateError> {
        self.conn
            .execute(
                "UPDATE sessions SET answer_json = ?2, updated = ?3 WHERE id = ?1",
                params![id, serde_json::to_string(a).unwrap_or_default(), now],
            )
            .map(|_| ())
            .map_err(|e| self.err(e))
    }

    /// The answer kept by [`Store::pending_answer`].
    ///
    /// # Errors
    /// The database cannot be read.
    pub fn pending_answer_of(&self, id: i64) -> Result<Option<super::rules::Answer>, StateError> {
        let j: Option<String> = self
            .conn
            .query_row("SELECT answer_json FROM sessions WHERE id = ?1", params![id], |r| r.get(0))
            .optional()
            .map(Option::flatten)
            .map_err(|e| self.err(e))?;
        Ok(j.and_then(|j| serde_json::from_str(&j).ok()))
    }

    /// Where a session's log is (a refused session has a log but no report).
    ///
    /// # Errors
    /// The database cannot be written.
    pub fn report_paths(&mut self, id: i64, audit_file: &Path, now: &str) -> Result<(), StateError> {
        let html = audit_file.with_extension("html");
        self.conn
            .execute(
                "UPDATE sessions SET audit_file = COALESCE(audit_file, ?2), report_file = COALESCE(report_file, ?3), updated = ?4 WHERE id = ?1",
                params![id, audit_file.display().to_string(), html.is_file().then(|| html.display().to_string()), now],
            )
            .map(|_| ())
            .map_err(|e| self.err(e))
    }

    /// The robot's numbering restarted ([`super::rules::renumbered`]): the
    /// last answered request becomes `n`.
    ///
    /// # Errors
    /// The database cannot be written.
    pub fn restart_numbering(&mut self, n: i64) -> Result<(), StateError> {
        self.conn
            .execute(
                "INSERT INTO meta (key, value) VALUES ('last_answered', ?1) ON CONFLICT(key) DO UPDATE SET value = ?1",
                params![n.to_string()],
            )
            .map(|_| ())
            .map_err(|e| self.err(e))
    }

    /// One session.
    ///
    /// # Errors
    /// The database cannot be read.
    pub fn session(&self, id: i64) -> Result<Option<SessionRow>, StateError> {
        self.conn
            .query_row(&format!("SELECT {COLUMNS} FROM sessions WHERE id = ?1"), params![id], row)
            .optional()
            .map_err(|e| self.err(e))
    }

    /// A session's report, as JSON text.
    ///
    /// # Errors
    /// The database cannot be read.
    pub fn report_json(&self, id: i64) -> Result<Option<String>, StateError> {
        self.conn
            .query_row("SELECT report_json FROM sessions WHERE id = ?1", params![id], |r| r.get(0))
            .optional()
            .map(Option::flatten)
            .map_err(|e| self.err(e))
    }

    /// Sessions not done (running or held), oldest first.
    ///
    /// # Errors
    /// The database cannot be read.
    pub fn open_sessions(&self) -> Result<Vec<SessionRow>, StateError> {
        sessions_where(&self.conn, "state != 'done'", &[]).map_err(|e| self.err(e))
    }

    /// The index, newest first, optionally of one tool.
    ///
    /// # Errors
    /// The database cannot be read.
    pub fn sessions(&self, tool: Option<&str>, limit: usize) -> Result<Vec<SessionRow>, StateError> {
        list(&self.conn, tool, limit).map_err(|e| self.err(e))
    }

    /// Replace the index with `rows` (a rebuild from the MCAP logs), each
    /// under its own session id (the sets journal and the logs name it); a
    /// session still open in the journal keeps its row. The journal's
    /// `last_answered` is kept.
    ///
    /// # Errors
    /// The database cannot be written.
    pub fn rebuild(&mut self, rows: &[SessionRow]) -> Result<(), StateError> {
        let sql = sql_error(&self.path);
        let tx = self.conn.transaction().map_err(&sql)?;
        tx.execute("DELETE FROM sessions WHERE state = 'done'", []).map_err(&sql)?;
        for r in rows {
            tx.execute(
                "INSERT OR IGNORE INTO sessions (id, tool, request, started, updated, state, stage, set_name, before, new, result, \
                 change_mm, change_deg, outcome, status, message, audit_file, report_file) VALUES (?17, ?1, ?2, ?3, ?4, 'done', ?5, \
                 ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16)",
                params![
                    r.tool,
                    r.request,
                    r.started,
                    r.updated,
                    r.stage,
                    r.set_name,
                    r.before,
                    r.new,
                    r.result,
                    r.change_mm,
                    r.change_deg,
                    r.outcome,
                    r.status.map(i64::from),
                    r.message,
                    r.audit_file,
                    r.report_file,
                    r.id
                ],
            )
            .map_err(&sql)?;
        }
        tx.commit().map_err(&sql)
    }
}

/// A database error, naming the file.
fn sql_error(path: &Path) -> impl Fn(rusqlite::Error) -> StateError + '_ {
    move |e| StateError::Io { path: path.display().to_string(), message: e.to_string() }
}

fn sessions_where(
    conn: &Connection,
    cond: &str,
    p: &[&dyn rusqlite::ToSql],
) -> rusqlite::Result<Vec<SessionRow>> {
    let mut st = conn.prepare(&format!("SELECT {COLUMNS} FROM sessions WHERE {cond} ORDER BY id"))?;
    let rows = st.query_map(p, row)?;
    rows.collect()
}

/// The index, newest first (`limit` rows at most), from any connection.
///
/// # Errors
/// The database cannot be read.
pub fn list(conn: &Connection, tool: Option<&str>, limit: usize) -> rusqlite::Result<Vec<SessionRow>> {
    let limit = i64::try_from(limit).unwrap_or(i64::MAX);
    let mut st = conn.prepare(&format!(
        "SELECT {COLUMNS} FROM sessions WHERE (?1 IS NULL OR tool = ?1 COLLATE NOCASE) ORDER BY id DESC LIMIT ?2"
    ))?;
    let rows = st.query_map(params![tool, limit], row)?;
    rows.collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("toolcal-state-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn one_service_per_state_directory() {
        let d = dir("lock");
        let s = Store::open(&d).unwrap();
        match Store::open(&d) {
            Err(StateError::Locked { path }) => assert!(path.ends_with("serve.lock")),
            other => panic!("{other:?}"),
        }
        drop(s);
        Store::open(&d).unwrap();
    }

    #[test]
    fn the_journal_survives_a_reopen() {
        let d = dir("journal");
        let id;
        {
            let mut s = Store::open(&d).unwrap();
            assert_eq!(s.last_answered().unwrap(), 0);
            id = s.begin("tRivetGun", 7, "t0").unwrap();
            s.mark_set("set-1", "abc", Some(id), "taken", "t1").unwrap();
            s.values(id, Some("[TRUE,...old]"), None, "writing", "t2").unwrap();
            s.values(id, None, Some("[TRUE,...new]"), "writing", "t3").unwrap();
        }
        let mut s = Store::open(&d).unwrap();
        let open = s.open_sessions().unwrap();
        assert_eq!(open.len(), 1);
        let r = &open[0];
        assert_eq!((r.id, r.request, r.stage.as_str()), (id, 7, "writing"));
        assert_eq!(r.before.as_deref(), Some("[TRUE,...old]"));
        assert_eq!(r.new.as_deref(), Some("[TRUE,...new]"));
        assert_eq!(r.set_name.as_deref(), Some("set-1"));
        assert_eq!(s.used_sets().unwrap(), vec![("set-1".to_string(), "abc".to_string())]);
        let end = Ending {
            outcome: crate::serve::rules::Outcome::Verified,
            status: Some(1),
            message: String::new(),
            result: Some("v".into()),
        };
        s.finish(id, &end, Some(7), "t4").unwrap();
        // last_answered only grows.
        s.set_answered(3).unwrap();
        assert_eq!(s.last_answered().unwrap(), 7);
        assert!(s.open_sessions().unwrap().is_empty());
        let all = s.sessions(Some("tRivetGun"), 10).unwrap();
        assert_eq!(all[0].outcome.as_deref(), Some("verified"));
        assert_eq!(all[0].state, SessionState::Done);
        assert!(s.sessions(Some("other"), 10).unwrap().is_empty());
    }

    #[test]
    fn an_unwritable_directory_is_a_clear_error() {
        let d = dir("ro");
        std::fs::create_dir_all(&d).unwrap();
        let file = d.join("not-a-dir");
        std::fs::write(&file, b"x").unwrap();
        let e = Store::open(&file.join("state")).unwrap_err();
        assert!(e.to_string().contains("not-a-dir"), "{e}");
    }
}
