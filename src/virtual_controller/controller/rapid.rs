//! RAPID symbols and modules (rws.md §4, §6): read, write with its
//! preconditions, properties, module text, set-syncpers, module save,
//! loadmod and unloadmod.

use super::*;

impl Controller {
    /// Parse and load a module (replacing one of the same name).
    ///
    /// # Errors
    /// RAPID syntax errors, with line and column.
    pub fn load_module(&mut self, text: &str) -> Result<String, VcError> {
        let m = parse_module(text)?;
        let name = m.name.clone();
        self.symbols.retain(|s| !s.module.eq_ignore_ascii_case(&name));
        for d in &m.declarations {
            let value = d.value_span.map(|(s, e)| text[s..e].to_string()).unwrap_or_default();
            self.symbols.push(Symbol {
                module: name.clone(),
                name: d.name.clone(),
                type_name: d.type_name.to_ascii_lowercase(),
                kind: d.kind,
                value,
            });
        }
        let count = self.modules.get(&name.to_ascii_uppercase()).map(|m| m.2 + 1).unwrap_or(0);
        self.modules.insert(name.to_ascii_uppercase(), (m, text.to_string(), count));
        Ok(name)
    }

    /// The current value of a symbol (for tests and the cell service).
    #[must_use]
    pub fn symbol(&self, name: &str) -> Option<&str> {
        self.symbols.iter().find(|s| s.name.eq_ignore_ascii_case(name)).map(|s| s.value.as_str())
    }

    /// The tooldata it holds: `(module, name, declaration keywords, value)`,
    /// for `virtual-controller --list-tools`.
    #[must_use]
    pub fn tools(&self) -> Vec<(String, String, &'static str, String)> {
        self.symbols
            .iter()
            .filter(|s| s.type_name == "tooldata")
            .map(|s| (s.module.clone(), s.name.clone(), s.kind.keywords(), s.value.clone()))
            .collect()
    }

    /// How many writes to the data symbol `name` were applied (any case).
    #[must_use]
    pub fn writes_of(&self, name: &str) -> u32 {
        self.writes.get(&name.to_ascii_uppercase()).copied().unwrap_or(0)
    }

    /// Set a data symbol's value as a technician at the FlexPendant would
    /// (Program Data › Edit): the value changes, the write is counted and
    /// subscribers are told, but no RWS client was involved.
    ///
    /// # Errors
    /// No such symbol, or the value is not a RAPID literal.
    pub fn edit_at_pendant(&mut self, name: &str, value: &str) -> Result<(), VcError> {
        crate::rapid::parse_value(value)
            .map_err(|source| VcError::Literal { value: value.to_string(), source })?;
        let i = self
            .symbols
            .iter()
            .position(|s| s.name.eq_ignore_ascii_case(name))
            .ok_or_else(|| VcError::NoSymbol(name.to_string()))?;
        *self.writes.entry(self.symbols[i].name.to_ascii_uppercase()).or_insert(0) += 1;
        self.symbols[i].value = value.to_string();
        self.events.push(Change::Data {
            task: "T_ROB1".into(),
            symbol: self.symbols[i].name.clone(),
            value: value.to_string(),
        });
        Ok(())
    }

    /// Arm [`Fault::StoreAltered`]: the next data write stores an altered value.
    pub fn alter_next_write(&mut self) {
        self.alter_next_write = true;
    }

    /// A module's text as loaded or last synced (`set-syncpers`): the
    /// persisted copy, which may hold older PERS values than the task.
    #[must_use]
    pub fn persisted_module_text(&self, name: &str) -> Option<&str> {
        self.modules.get(&name.to_ascii_uppercase()).map(|m| m.1.as_str())
    }

    /// The saved text of a module as a save or `set-syncpers` would write it
    /// now: the module's source with every PERS value replaced by its current
    /// value.
    #[must_use]
    pub fn synced_module_text(&self, name: &str) -> Option<String> {
        let (m, text, _) = self.modules.get(&name.to_ascii_uppercase())?;
        let mut edits: Vec<(usize, usize, String)> = m
            .declarations
            .iter()
            .filter(|d| d.kind.usable_as_motion_tool() && !d.array)
            .filter_map(|d| {
                let (s, e) = d.value_span?;
                let v = self.symbols.iter().find(|x| {
                    x.module.eq_ignore_ascii_case(&m.name) && x.name.eq_ignore_ascii_case(&d.name)
                })?;
                Some((s, e, v.value.clone()))
            })
            .collect();
        edits.sort_by_key(|e| std::cmp::Reverse(e.0));
        let mut new = text.clone();
        for (s, e, v) in edits {
            new.replace_range(s..e, &v);
        }
        Some(new)
    }

    pub(super) fn find_symbol(&self, path: &[&str]) -> Option<usize> {
        // [task, symbol] or [task, module, symbol]; an optional ";value" suffix.
        let strip = |s: &str| s.split(';').next().unwrap_or("").to_string();
        let (task, module, name) = match path {
            [t, s] => (strip(t), None, strip(s)),
            [t, m, s] => (strip(t), Some(strip(m)), strip(s)),
            _ => return None,
        };
        if !task.eq_ignore_ascii_case("T_ROB1") {
            return None;
        }
        self.symbols.iter().position(|s| {
            s.name.eq_ignore_ascii_case(&name)
                && module.as_deref().is_none_or(|m| s.module.eq_ignore_ascii_case(m))
        })
    }

    pub(super) fn symbol_data(
        &mut self,
        req: &Request,
        method: Method,
        path: &[&str],
        action: Option<&str>,
    ) -> Response {
        let Some(i) = self.find_symbol(path) else {
            return self.error(
                req,
                404,
                code::NO_SUCH_SYMBOL,
                &format!("rws_resource_rapid_symbol_data.cpp[210] no symbol {}", path.join("/")),
            );
        };
        match (method, action) {
            (Method::Get, None) => {
                let s = &self.symbols[i];
                let title = format!("RAPID/T_ROB1/{}/{}", s.module, s.name);
                self.state(req, "rapid", &[("rap-data", &title, vec![("value", s.value.clone())])])
            }
            (Method::Post, Some("set")) => self.set_symbol(req, i),
            _ => self.error(
                req,
                400,
                code::INVALIDARG,
                "rws_resource_rapid_symbol_data.cpp[300] unsupported action",
            ),
        }
    }

    /// Writes need RAPID mastership (implicit in AUTO when free) and, in
    /// manual mode, RMMP (rws.md §4.5).
    pub(super) fn write_allowed(&self, req: &Request) -> Option<Response> {
        if let Some(h) = self.mastership.get("rapid") {
            if *h != Holder::Session(req.session) {
                return Some(self.error(
                    req,
                    403,
                    code::RESOURCE_HELD,
                    "rws_component_rapid.cpp[426] mastership held by another client",
                ));
            }
        }
        if self.opmode == OpMode::Manr && !self.rmmp.contains(&req.session) {
            return Some(self.error(
                req,
                403,
                code::REJECT,
                "rws_component_rapid.cpp[430] manual mode without RMMP",
            ));
        }
        None
    }

    pub(super) fn properties(&self, req: &Request, path: &[&str]) -> Response {
        let Some(i) = self.find_symbol(path) else {
            return self.error(
                req,
                404,
                code::NO_SUCH_SYMBOL,
                &format!("rws_symbol_properties.cpp[77] no symbol {}", path.join("/")),
            );
        };
        let s = &self.symbols[i];
        let symtyp = match s.kind {
            DeclKind::Const => "con",
            DeclKind::Var => "var",
            _ => "per",
        };
        let ro = s.kind == DeclKind::Const || s.module.eq_ignore_ascii_case("BASE");
        let title = format!("RAPID/T_ROB1/{}/{}", s.module, s.name);
        self.state(
            req,
            "rapid",
            &[(
                "rap-sympropvar",
                &title,
                vec![
                    ("symburl", title.clone()),
                    ("symtyp", symtyp.into()),
                    ("named", "TRUE".into()),
                    ("dattyp", s.type_name.clone()),
                    ("ndim", "0".into()),
                    ("local", if s.kind == DeclKind::LocalPers { "TRUE" } else { "FALSE" }.into()),
                    ("ro", if ro { "TRUE" } else { "FALSE" }.into()),
                    ("taskvar", if s.kind == DeclKind::TaskPers { "TRUE" } else { "FALSE" }.into()),
                ],
            )],
        )
    }

    pub(super) fn module_list(&self, req: &Request) -> Response {
        let items: Vec<(String, Vec<(&str, String)>)> = self
            .modules
            .values()
            .map(|(m, _, _)| {
                let kind = if m.attributes.iter().any(|a| a == "SYSMODULE") { "SysMod" } else { "ProgMod" };
                (format!("T_ROB1/{}", m.name), vec![("name", m.name.clone()), ("type", kind.to_string())])
            })
            .collect();
        let li: Vec<LiItem<'_>> =
            items.iter().map(|(t, f)| ("rap-module-info-li", t.as_str(), f.clone())).collect();
        self.state(req, "rapid", &li)
    }

    pub(super) fn module_text(&self, req: &Request, name: &str) -> Response {
        match self.modules.get(&name.to_ascii_uppercase()) {
            Some((m, text, count)) => {
                let title = format!("T_ROB1/{}", m.name);
                self.state(
                    req,
                    "rapid",
                    &[(
                        "rap-module-text",
                        &title,
                        vec![("module-text", text.clone()), ("change-count", count.to_string())],
                    )],
                )
            }
            None => self.error(
                req,
                404,
                code::FAIL,
                &format!("rws_resource_rapid_module.cpp[120] no module {name}"),
            ),
        }
    }

    /// Copy the current PERS values into the module's text (rws.md §4.6).
    pub(super) fn set_syncpers(&mut self, req: &Request, name: &str) -> Response {
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        let key = name.to_ascii_uppercase();
        let (Some(count), Some(new)) = (self.modules.get(&key).map(|m| m.2), self.synced_module_text(name))
        else {
            return self.error(
                req,
                400,
                code::NO_SUCH_SYMBOL,
                &format!("rws_resource_rapid_module.cpp[130] no module {name}"),
            );
        };
        match parse_module(&new) {
            Ok(parsed) => {
                self.modules.insert(key, (parsed, new, count + 1));
                self.no_content(req)
            }
            Err(e) => {
                self.error(req, 500, code::FAIL, &format!("set-syncpers produced an unreadable module: {e}"))
            }
        }
    }

    /// Save a module to the file service with its current PERS values
    /// (`?action=save`, fields `name` and `path`, rws.md §18; RWS 2.0's
    /// `…/modules/{m}/save` maps here). The loaded module is unchanged.
    pub(super) fn save_module(&mut self, req: &Request, name: &str) -> Response {
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        let Some(text) = self.synced_module_text(name) else {
            return self.error(
                req,
                400,
                code::NO_SUCH_SYMBOL,
                &format!("rws_resource_rapid_module.cpp[140] no module {name}"),
            );
        };
        let file = req.form("name").map_or_else(|| format!("{name}.mod"), str::to_string);
        // RWS 2.0 spells the root `HOME`, RWS 1.0 `$HOME` (rws.md §18).
        let dir = req.form("path").unwrap_or("$HOME").trim_end_matches('/');
        let dir = match dir.strip_prefix("HOME") {
            Some(rest) if !dir.starts_with('$') => format!("$HOME{rest}"),
            _ => dir.to_string(),
        };
        let parts: Vec<String> =
            format!("{dir}/{file}").split('/').filter(|p| !p.is_empty()).map(String::from).collect();
        let refs: Vec<&str> = parts.iter().map(String::as_str).collect();
        let Some(key) = Self::file_key(&refs).filter(|_| Self::valid_name(&file)) else {
            return self.error(
                req,
                400,
                -1073438716,
                &format!("rws_fileservice.cpp[60] invalid path {dir}/{file}"),
            );
        };
        if !self.dir_exists(key.rsplit_once('/').map_or("", |(d, _)| d)) {
            return self.error(req, 404, -1073438713, &format!("rws_fileservice.cpp[64] no directory {dir}"));
        }
        self.files.insert(key, (refs.join("/"), text.into_bytes()));
        self.no_content(req)
    }

    pub(super) fn loadmod(&mut self, req: &Request) -> Response {
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        if self.running {
            return self.error(req, 400, -1073442809, "rws_task.cpp[200] RAPID is running");
        }
        let path = req.form("modulepath").unwrap_or("");
        let parts: Vec<&str> = path.split('/').filter(|p| !p.is_empty()).collect();
        let Some((_, bytes)) = Self::file_key(&parts).and_then(|k| self.files.get(&k)).cloned() else {
            return self.error(req, 400, -1073438708, &format!("rws_task.cpp[210] no file {path}"));
        };
        // Controller files are Latin-1.
        let text: String = match String::from_utf8(bytes) {
            Ok(t) => t,
            Err(e) => e.into_bytes().iter().map(|b| *b as char).collect(),
        };
        let replace = req.form("replace").is_some_and(|r| r.eq_ignore_ascii_case("true"));
        match parse_module(&text) {
            Ok(m) if self.modules.contains_key(&m.name.to_ascii_uppercase()) && !replace => self.error(
                req,
                400,
                -1073442813,
                &format!("rws_task.cpp[220] module {} already loaded", m.name),
            ),
            Ok(_) => match self.load_module(&text) {
                Ok(_) => self.no_content(req),
                Err(e) => self.error(req, 400, code::FAIL, &e.to_string()),
            },
            Err(e) => {
                self.error(req, 400, code::FAIL, &format!("rws_task.cpp[230] RAPID error in {path}: {e}"))
            }
        }
    }

    pub(super) fn unloadmod(&mut self, req: &Request) -> Response {
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        let name = req.form("module").unwrap_or("");
        if name.eq_ignore_ascii_case("BASE") || self.modules.remove(&name.to_ascii_uppercase()).is_none() {
            return self.error(
                req,
                400,
                code::NO_SUCH_SYMBOL,
                &format!("rws_task.cpp[240] no module {name}"),
            );
        }
        self.symbols.retain(|s| !s.module.eq_ignore_ascii_case(name));
        self.no_content(req)
    }

    pub(super) fn set_symbol(&mut self, req: &Request, i: usize) -> Response {
        let Some(value) = req.form("value") else {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                "rws_resource_rapid_symbol_data.cpp[534] no value",
            );
        };
        let s = &self.symbols[i];
        if s.kind == DeclKind::Const || s.module.eq_ignore_ascii_case("BASE") {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_resource_rapid_symbol_data.cpp[540] {} is read-only", s.name),
            );
        }
        if let Some(r) = self.write_allowed(req) {
            return r;
        }
        let ok = match s.type_name.as_str() {
            "tooldata" => ToolData::parse(value).is_ok(),
            "num" | "dnum" => crate::rapid::parse_value(value)
                .is_ok_and(|v| matches!(v.kind, crate::rapid::ValueKind::Num(_))),
            "bool" => crate::rapid::parse_value(value)
                .is_ok_and(|v| matches!(v.kind, crate::rapid::ValueKind::Bool(_))),
            "string" => crate::rapid::parse_value(value)
                .is_ok_and(|v| matches!(v.kind, crate::rapid::ValueKind::Str(_))),
            _ => crate::rapid::parse_value(value).is_ok(),
        };
        if !ok {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_resource_rapid_symbol_data.cpp[560] {value:?} is not a valid {}", s.type_name),
            );
        }
        let mut value = value.to_string();
        if std::mem::take(&mut self.alter_next_write) {
            if let Ok(mut t) = ToolData::parse(&value) {
                t.tframe.trans.0[0] += 0.5;
                value = t.to_string();
            }
        }
        *self.writes.entry(self.symbols[i].name.to_ascii_uppercase()).or_insert(0) += 1;
        self.symbols[i].value = value.clone();
        self.events.push(Change::Data { task: "T_ROB1".into(), symbol: self.symbols[i].name.clone(), value });
        let what = format!("{}/{} set by a remote client", self.symbols[i].module, self.symbols[i].name);
        self.log_event(req, 1, 10052, "Data changed", &what);
        self.no_content(req)
    }
}
