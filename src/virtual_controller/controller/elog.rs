//! The event log (rws.md §8): messages with their arguments, and the texts
//! when the client asks with `?lang=`.

use super::*;

impl Controller {
    /// Log an event; `args` fill `arg1..argN` and the `{n}` of the texts.
    pub(super) fn log_event(&mut self, req: &Request, msgtype: u8, code: i64, title: &str, desc: &str) {
        let (conseqs, causes, actions) = match code {
            10011 => ("The robot can be moved.", "", ""),
            10052 => ("The program runs from the program pointer.", "", ""),
            10053 => (
                "The program stops; the robot stands still.",
                "A stop request or the end of the program.",
                "Start the program again when ready.",
            ),
            _ => (
                "The new value is used from the next instruction that reads it.",
                "A remote client (RWS) wrote the value.",
                "Check the value if the write was not expected.",
            ),
        };
        let seq = self.elog.last().map(|e| e.seq + 1).unwrap_or(1);
        self.elog.push(ElogEntry {
            seq,
            msgtype,
            code,
            tstamp: req.now.clone(),
            title: title.into(),
            desc: desc.into(),
            conseqs: conseqs.into(),
            causes: causes.into(),
            actions: actions.into(),
            args: vec![desc.to_string()],
        });
        if self.elog.len() > 1000 {
            self.elog.remove(0);
        }
    }

    pub(super) fn elog_fields(e: &ElogEntry, lang: bool) -> Vec<(&'static str, String)> {
        const ARGS: [&str; 9] = ["arg1", "arg2", "arg3", "arg4", "arg5", "arg6", "arg7", "arg8", "arg9"];
        let mut f = vec![
            ("msgtype", e.msgtype.to_string()),
            ("code", e.code.to_string()),
            ("src-name", "RAPID".to_string()),
            ("tstamp", e.tstamp.clone()),
            ("argc", e.args.len().min(ARGS.len()).to_string()),
        ];
        for (k, a) in e.args.iter().take(ARGS.len()).enumerate() {
            f.push((ARGS[k], a.clone()));
        }
        if lang {
            f.extend([
                ("title", e.title.clone()),
                ("desc", e.desc.clone()),
                ("conseqs", e.conseqs.clone()),
                ("causes", e.causes.clone()),
                ("actions", e.actions.clone()),
            ]);
        }
        f
    }

    pub(super) fn elog_list(&self, req: &Request) -> Response {
        let limit = req.query("limit").and_then(|l| l.parse::<usize>().ok()).unwrap_or(50);
        let fifo = req.query("order") == Some("fifo");
        let lang = req.query("lang").is_some();
        let mut entries: Vec<&ElogEntry> = self.elog.iter().collect();
        if !fifo {
            entries.reverse();
        }
        let rows: Vec<(String, Vec<(&str, String)>)> = entries
            .iter()
            .take(limit)
            .map(|e| (format!("/rw/elog/0/{}", e.seq), Self::elog_fields(e, lang)))
            .collect();
        let li: Vec<LiItem<'_>> =
            rows.iter().map(|(t, f)| ("elog-message-li", t.as_str(), f.clone())).collect();
        self.state(req, "elog", &li)
    }

    /// `GET /rw/elog/0/{seq}`: one message (`elog-message`).
    pub(super) fn elog_message(&self, req: &Request, seq: &str) -> Response {
        match seq.parse::<u32>().ok().and_then(|n| self.elog.iter().find(|e| e.seq == n)) {
            Some(e) => {
                let title = format!("/rw/elog/0/{}", e.seq);
                self.state(
                    req,
                    "elog",
                    &[("elog-message", &title, Self::elog_fields(e, req.query("lang").is_some()))],
                )
            }
            None => self.error(req, 404, code::FAIL, &format!("rws_elog.cpp[88] no message {seq}")),
        }
    }
}
