//! RWS 2.0 (OmniCore, RobotWare 7/8) requests mapped onto the RWS 1.0
//! ones the state machine serves (rws.md §15, "Moved resources and
//! actions"). Pure.
//!
//! Written from the reference table, not from the client's
//! `rws::wire::Dialect`, so a wrong path on one side is caught by the
//! other. RWS 2.0 takes actions as path segments: a `?action=` query, and
//! the RWS 1.0 spellings of moved resources, are refused as a RobotWare 7
//! controller refuses them.

use super::controller::{code, Method};

/// The RWS 1.0 form of an RWS 2.0 request, or why there is none
/// (HTTP status, controller code, message).
pub type Mapped = Result<(String, Vec<(String, String)>), (u16, i64, String)>;

/// Map `method path?query` (path percent-decoded) from RWS 2.0 to 1.0.
pub fn to_rws1(method: Method, path: &str, query: &[(String, String)]) -> Mapped {
    let not_found = || Err((404, code::FAIL, format!("no resource {path} in RWS 2.0")));
    if query.iter().any(|(k, _)| k == "action") {
        return Err((400, code::INVALIDARG, "RWS 2.0 takes actions as path segments, not ?action=".into()));
    }
    let mut q: Vec<(String, String)> = query.to_vec();
    let with = |q: &mut Vec<(String, String)>, k: &str, v: &str| q.push((k.into(), v.into()));
    let segs: Vec<&str> = path.split('/').filter(|s| !s.is_empty()).collect();
    let joined = |parts: &[&str]| format!("/{}", parts.join("/"));
    let mapped = match (method, segs.as_slice()) {
        // RWS 1.0 spellings that moved are gone.
        (_, ["rw", "panel", "ctrlstate", ..])
        | (_, ["rw", "rapid", "symbol", "data", ..])
        | (_, ["rw", "rapid", "symbol", "properties", ..])
        | (_, ["rw", "rapid", "modules", ..])
        | (_, ["rw", "mastership", "rapid" | "cfg", ..])
        | (_, ["users", "rmmp", ..])
        | (_, ["rw", "rapid", "tasks", _, "motion", "calib"]) => return not_found(),
        (Method::Post, ["rw", "panel", "ctrl-state"]) => {
            with(&mut q, "action", "setctrlstate");
            "/rw/panel/ctrlstate".to_string()
        }
        (_, ["rw", "panel", "ctrl-state"]) => "/rw/panel/ctrlstate".to_string(),
        (Method::Get | Method::Post, ["rw", "rapid", "symbol", "RAPID", rest @ .., "data"])
            if !rest.is_empty() =>
        {
            if method == Method::Post {
                with(&mut q, "action", "set");
            }
            format!("/rw/rapid/symbol/data/RAPID/{}", rest.join("/"))
        }
        (Method::Get, ["rw", "rapid", "symbol", "RAPID", rest @ .., "properties"]) if !rest.is_empty() => {
            format!("/rw/rapid/symbol/properties/RAPID/{}", rest.join("/"))
        }
        (Method::Get, ["rw", "mastership", domain]) => format!("/rw/mastership/{}", rws1_domain(domain)),
        (Method::Post, ["rw", "mastership", domain, action @ ("request" | "release")]) => {
            with(&mut q, "action", action);
            format!("/rw/mastership/{}", rws1_domain(domain))
        }
        (Method::Post, ["rw", "rapid", "tasks", task, action @ ("loadmod" | "unloadmod")]) => {
            with(&mut q, "action", action);
            format!("/rw/rapid/tasks/{task}")
        }
        (Method::Get, ["rw", "rapid", "tasks", task, "modules"]) => {
            with(&mut q, "task", task);
            "/rw/rapid/modules".to_string()
        }
        (Method::Post, ["rw", "rapid", "tasks", task, "modules", module, "save"]) => {
            with(&mut q, "task", task);
            with(&mut q, "action", "save");
            format!("/rw/rapid/modules/{module}")
        }
        (Method::Get, ["rw", "rapid", "tasks", task, "modules", module, "text"]) => {
            with(&mut q, "task", task);
            with(&mut q, "resource", "module-text");
            format!("/rw/rapid/modules/{module}")
        }
        // The file service spells the home root `HOME` (rws.md §18).
        (_, ["fileservice", "HOME", rest @ ..]) => format!("/fileservice/$HOME/{}", rest.join("/")),
        // Signals: full paths only, set by a `set-value` segment.
        (_, ["rw", "iosystem", "signals", _]) => return not_found(),
        (Method::Post, ["rw", "iosystem", "signals", n, d, sig, "set-value"]) => {
            with(&mut q, "action", "set");
            format!("/rw/iosystem/signals/{n}/{d}/{sig}")
        }
        (Method::Post, ["rw", "panel", "speedratio"]) => {
            with(&mut q, "action", "setspeedratio");
            "/rw/panel/speedratio".to_string()
        }
        (Method::Post, ["rw", "rapid", "execution", action @ ("start" | "stop" | "resetpp")]) => {
            with(&mut q, "action", action);
            "/rw/rapid/execution".to_string()
        }
        _ => joined(&segs),
    };
    Ok((mapped, q))
}

/// RWS 2.0's `edit` domain is RWS 1.0's `rapid` (and `cfg`).
fn rws1_domain(domain: &str) -> &str {
    match domain {
        "edit" => "rapid",
        other => other,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(method: Method, path: &str) -> Mapped {
        to_rws1(method, path, &[])
    }

    #[test]
    fn moved_resources_map_back() {
        let ok = |m, p: &str, want: &str, q: &[(&str, &str)]| {
            let (path, query) = map(m, p).unwrap();
            assert_eq!(path, want, "{p}");
            let q: Vec<(String, String)> = q.iter().map(|(a, b)| ((*a).into(), (*b).into())).collect();
            assert_eq!(query, q, "{p}");
        };
        ok(Method::Get, "/rw/panel/ctrl-state", "/rw/panel/ctrlstate", &[]);
        ok(
            Method::Get,
            "/rw/rapid/symbol/RAPID/T_ROB1/M/t/data",
            "/rw/rapid/symbol/data/RAPID/T_ROB1/M/t",
            &[],
        );
        ok(
            Method::Post,
            "/rw/rapid/symbol/RAPID/T_ROB1/t/data",
            "/rw/rapid/symbol/data/RAPID/T_ROB1/t",
            &[("action", "set")],
        );
        ok(
            Method::Get,
            "/rw/rapid/symbol/RAPID/T/M/t/properties",
            "/rw/rapid/symbol/properties/RAPID/T/M/t",
            &[],
        );
        ok(Method::Post, "/rw/mastership/edit/request", "/rw/mastership/rapid", &[("action", "request")]);
        ok(Method::Get, "/rw/mastership/edit", "/rw/mastership/rapid", &[]);
        ok(
            Method::Post,
            "/rw/rapid/tasks/T_ROB1/unloadmod",
            "/rw/rapid/tasks/T_ROB1",
            &[("action", "unloadmod")],
        );
        ok(Method::Get, "/rw/rapid/tasks/T_ROB1/modules", "/rw/rapid/modules", &[("task", "T_ROB1")]);
        ok(
            Method::Get,
            "/rw/rapid/tasks/T_ROB1/modules/M/text",
            "/rw/rapid/modules/M",
            &[("task", "T_ROB1"), ("resource", "module-text")],
        );
        ok(
            Method::Get,
            "/rw/motionsystem/mechunits/ROB_1/jointtarget",
            "/rw/motionsystem/mechunits/ROB_1/jointtarget",
            &[],
        );
    }

    #[test]
    fn rws1_spellings_are_refused() {
        for p in [
            "/rw/panel/ctrlstate",
            "/rw/rapid/symbol/data/RAPID/T_ROB1/t",
            "/rw/mastership/rapid",
            "/rw/rapid/modules",
            "/users/rmmp",
        ] {
            assert_eq!(map(Method::Get, p).unwrap_err().0, 404, "{p}");
        }
        let q = vec![("action".to_string(), "set".to_string())];
        assert_eq!(to_rws1(Method::Post, "/rw/rapid/symbol/RAPID/T/t/data", &q).unwrap_err().0, 400);
        // A data path with nothing before `data` is not a symbol.
        assert_eq!(map(Method::Get, "/rw/rapid/symbol/RAPID/data").unwrap().0, "/rw/rapid/symbol/RAPID/data");
    }
}
