//! The file service (rws.md §6.1): upload, download, directories, rename,
//! copy and delete under `$HOME`, `$TEMP` and `$RAMDISK`.

use super::*;

impl Controller {
    pub(super) fn file_key(parts: &[&str]) -> Option<String> {
        if parts.is_empty() || parts.iter().any(|p| *p == ".." || *p == ".") {
            return None;
        }
        let first = parts[0].to_ascii_uppercase();
        if !matches!(first.as_str(), "$HOME" | "$TEMP" | "$RAMDISK") {
            return None;
        }
        Some(
            std::iter::once(first)
                .chain(parts[1..].iter().map(|p| p.to_ascii_uppercase()))
                .collect::<Vec<_>>()
                .join("/"),
        )
    }

    pub(super) fn upload(&mut self, req: &Request, parts: &[&str]) -> Response {
        let Some(key) = Self::file_key(parts) else {
            return self.error(
                req,
                400,
                -1073438716,
                &format!("rws_fileservice.cpp[60] invalid path {}", parts.join("/")),
            );
        };
        if !self.dir_exists(key.rsplit_once('/').map_or("", |(d, _)| d)) || self.dir_exists(&key) {
            return self.error(
                req,
                404,
                -1073438713,
                &format!("rws_fileservice.cpp[64] no directory for {}", parts.join("/")),
            );
        }
        let existed = self.files.insert(key, (parts.join("/"), req.body.clone())).is_some();
        Response {
            status: if existed { 200 } else { 201 },
            content_type: self.ctype(req),
            body: String::new(),
        }
    }

    /// A root or a created directory.
    pub(super) fn dir_exists(&self, key: &str) -> bool {
        matches!(key, "$HOME" | "$TEMP" | "$RAMDISK") || self.dirs.contains_key(key)
    }

    /// `GET /fileservice/{dir}`: `fs-dir` and `fs-file` items (rws.md §7).
    pub(super) fn list_dir(&self, req: &Request, key: &str) -> Response {
        let prefix = format!("{key}/");
        let child = |k: &str| k.strip_prefix(&prefix).is_some_and(|rest| !rest.contains('/'));
        let name = |shown: &str| shown.rsplit('/').next().unwrap_or(shown).to_string();
        let date = "2026-01-01 T 00:00:00".to_string();
        let mut items: Vec<LiItem<'_>> = Vec::new();
        let dir_names: Vec<String> =
            self.dirs.iter().filter(|(k, _)| child(k)).map(|(_, v)| name(v)).collect();
        let file_names: Vec<(String, usize)> =
            self.files.iter().filter(|(k, _)| child(k)).map(|(_, (v, b))| (name(v), b.len())).collect();
        for d in &dir_names {
            items.push((
                "fs-dir",
                d.as_str(),
                vec![("fs-cdate", date.clone()), ("fs-mdate", date.clone()), ("fs-readonly", "false".into())],
            ));
        }
        for (f, size) in &file_names {
            items.push((
                "fs-file",
                f.as_str(),
                vec![
                    ("fs-cdate", date.clone()),
                    ("fs-mdate", date.clone()),
                    ("fs-size", size.to_string()),
                    ("fs-readonly", "false".into()),
                ],
            ));
        }
        self.state(req, "fileservice", &items)
    }

    /// `POST /fileservice/{path}` with `fs-action` = `create`, `rename` or
    /// `copy` and `fs-newname` (rws.md §6.1).
    pub(super) fn file_action(&mut self, req: &Request, parts: &[&str]) -> Response {
        match req.form("fs-action") {
            Some("create") => self.create_dir(req, parts),
            Some("rename") => self.move_or_copy(req, parts, false),
            Some("copy") => self.move_or_copy(req, parts, true),
            other => self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_fileservice.cpp[121] fs-action {other:?} is not create, rename or copy"),
            ),
        }
    }

    /// A file or directory name a controller accepts.
    pub(super) fn valid_name(n: &str) -> bool {
        !n.is_empty()
            && n != "."
            && n != ".."
            && !n.starts_with('$')
            && !n.contains(['\\', ':', '*', '?', '"', '<', '>', '|'])
    }

    /// `fs-action=create&fs-newname=a/b`: creates the directory and any
    /// missing parents (201).
    pub(super) fn create_dir(&mut self, req: &Request, parts: &[&str]) -> Response {
        let Some(parent) = Self::file_key(parts).filter(|k| self.dir_exists(k)) else {
            return self.error(
                req,
                404,
                -1073438713,
                &format!("rws_fileservice.cpp[120] no directory {}", parts.join("/")),
            );
        };
        let newname = req.form("fs-newname").unwrap_or("");
        let names: Vec<&str> = newname.split('/').collect();
        if newname.starts_with('/') || !names.iter().all(|n| Self::valid_name(n)) {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_fileservice.cpp[122] invalid directory name {newname:?}"),
            );
        }
        let mut key = parent;
        let mut shown = parts.join("/");
        for n in names {
            key = format!("{key}/{}", n.to_ascii_uppercase());
            shown = format!("{shown}/{n}");
            if self.files.contains_key(&key) {
                return self.error(
                    req,
                    409,
                    code::INVALIDARG,
                    &format!("rws_fileservice.cpp[123] {shown} is a file"),
                );
            }
            self.dirs.entry(key.clone()).or_insert_with(|| shown.clone());
        }
        Response { status: 201, content_type: self.ctype(req), body: String::new() }
    }

    /// `fs-action=rename|copy&fs-newname=N[&fs-overwrite=true]` on a file or
    /// a directory. `N` is a name in the same directory, or an absolute
    /// `/fileservice/...` path (a move). Rename answers 204 for a file and
    /// 200 for a directory, copy 204; an existing target is 409 unless a
    /// copy says `fs-overwrite=true` (file onto file only).
    pub(super) fn move_or_copy(&mut self, req: &Request, parts: &[&str], copy: bool) -> Response {
        let what = if copy { "copy" } else { "rename" };
        let src = Self::file_key(parts);
        let is_dir = src.as_ref().is_some_and(|k| self.dirs.contains_key(k));
        let Some(src) = src.filter(|k| is_dir || self.files.contains_key(k)) else {
            let root = Self::file_key(parts).is_some_and(|k| self.dir_exists(&k));
            return if root {
                self.error(
                    req,
                    400,
                    code::INVALIDARG,
                    &format!("rws_fileservice.cpp[130] cannot {what} {}", parts.join("/")),
                )
            } else {
                self.error(
                    req,
                    404,
                    -1073438708,
                    &format!("rws_fileservice.cpp[131] no file {}", parts.join("/")),
                )
            };
        };
        let newname = req.form("fs-newname").unwrap_or("");
        let target_parts: Vec<String> = match newname.strip_prefix("/fileservice/") {
            Some(abs) => abs.split('/').map(str::to_string).collect(),
            None if Self::valid_name(newname) && !newname.contains('/') => {
                parts[..parts.len() - 1].iter().map(|p| p.to_string()).chain([newname.to_string()]).collect()
            }
            None => Vec::new(),
        };
        let target_refs: Vec<&str> = target_parts.iter().map(String::as_str).collect();
        let dst = Self::file_key(&target_refs)
            .filter(|_| target_refs.len() > 1 && Self::valid_name(target_refs[target_refs.len() - 1]));
        let Some(dst) = dst else {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_fileservice.cpp[132] invalid fs-newname {newname:?}"),
            );
        };
        if !self.dir_exists(dst.rsplit_once('/').map_or("", |(d, _)| d)) {
            return self.error(
                req,
                404,
                -1073438713,
                &format!("rws_fileservice.cpp[133] no directory for {newname}"),
            );
        }
        if dst == src || dst.starts_with(&format!("{src}/")) {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_fileservice.cpp[134] cannot {what} {} into itself", parts.join("/")),
            );
        }
        let overwrite = copy && !is_dir && req.form("fs-overwrite") == Some("true");
        let taken = self.dirs.contains_key(&dst) || (self.files.contains_key(&dst) && !overwrite);
        if taken {
            return self.error(
                req,
                409,
                code::INVALIDARG,
                &format!("rws_fileservice.cpp[135] {newname} exists"),
            );
        }
        let shown = target_parts.join("/");
        // Everything at or below `src`, re-keyed under `dst`.
        let below = format!("{src}/");
        let rekey = |k: &str| format!("{dst}{}", &k[src.len()..]);
        let reshow = |v: &str, old_len: usize| format!("{shown}{}", v.get(old_len..).unwrap_or(""));
        let old_shown_len = parts.join("/").len();
        let files: Vec<(String, (String, Vec<u8>))> = self
            .files
            .iter()
            .filter(|(k, _)| **k == src || k.starts_with(&below))
            .map(|(k, (v, b))| (rekey(k), (reshow(v, old_shown_len), b.clone())))
            .collect();
        let dirs: Vec<(String, String)> = self
            .dirs
            .iter()
            .filter(|(k, _)| **k == src || k.starts_with(&below))
            .map(|(k, v)| (rekey(k), reshow(v, old_shown_len)))
            .collect();
        if !copy {
            self.files.retain(|k, _| *k != src && !k.starts_with(&below));
            self.dirs.retain(|k, _| *k != src && !k.starts_with(&below));
        }
        self.files.extend(files);
        self.dirs.extend(dirs);
        let status = if is_dir && !copy { 200 } else { 204 };
        Response { status, content_type: self.ctype(req), body: String::new() }
    }

    /// The exact bytes of the file at a decoded `/fileservice/…` path
    /// (the response body is text; the HTTP shell serves these instead, so a
    /// binary file comes back unchanged).
    #[must_use]
    pub fn file_content(&self, path: &str) -> Option<&[u8]> {
        let parts: Vec<&str> = path.split('/').filter(|p| !p.is_empty()).collect();
        let rest = parts.strip_prefix(&["fileservice"])?;
        Self::file_key(rest).and_then(|k| self.files.get(&k)).map(|(_, b)| b.as_slice())
    }

    pub(super) fn download(&self, req: &Request, parts: &[&str]) -> Response {
        if let Some(k) = Self::file_key(parts).filter(|k| self.dir_exists(k)) {
            return self.list_dir(req, &k);
        }
        match Self::file_key(parts).and_then(|k| self.files.get(&k)) {
            Some((_, bytes)) => Response {
                status: 200,
                content_type: "application/octet-stream",
                body: String::from_utf8_lossy(bytes).into_owned(),
            },
            None => self.error(
                req,
                404,
                -1073438708,
                &format!("rws_fileservice.cpp[80] no file {}", parts.join("/")),
            ),
        }
    }

    pub(super) fn delete_file(&mut self, req: &Request, parts: &[&str]) -> Response {
        if let Some(k) = Self::file_key(parts).filter(|k| self.dirs.contains_key(k)) {
            // A directory goes with everything below it (rws.md §7).
            let below = format!("{k}/");
            self.dirs.retain(|d, _| *d != k && !d.starts_with(&below));
            self.files.retain(|f, _| !f.starts_with(&below));
            return self.no_content(req);
        }
        match Self::file_key(parts).and_then(|k| self.files.remove(&k)) {
            Some(_) => self.no_content(req),
            None => self.error(
                req,
                404,
                -1073438708,
                &format!("rws_fileservice.cpp[90] no file {}", parts.join("/")),
            ),
        }
    }
}
