//! The operator's page and the TCP history, server-rendered (pure: rows
//! in, HTML and SVG out; plots with `plotters`). No front-end build chain:
//! one HTML page with forms for approve and reject, reloading itself every
//! few seconds.

use super::rules::{jumps, Step};
use super::state::{SessionRow, SessionState};
use super::status::{Link, Status};
use crate::rapid::{Record as _, ToolData};
use plotters::prelude::*;
use serde::Serialize;

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

/// One applied change of a tool, for its history.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct HistoryPoint {
    /// The session.
    pub id: i64,
    /// The request it answered.
    pub request: i64,
    /// When it ended.
    pub time: String,
    /// The TCP (`tframe.trans`) after the session, mm.
    pub tcp_mm: [f64; 3],
    /// The change from the previous session's result.
    pub step: Option<Step>,
    /// Above the jump threshold.
    pub jump: bool,
}

/// The history of applied changes (verified sessions), oldest first.
#[must_use]
pub fn history(rows_newest_first: &[SessionRow], jump_mm: f64, jump_deg: f64) -> Vec<HistoryPoint> {
    let mut previous: Option<ToolData> = None;
    let mut pts: Vec<HistoryPoint> = rows_newest_first
        .iter()
        .rev()
        .filter(|r| r.outcome.as_deref() == Some(super::rules::Outcome::Verified.as_str()))
        .filter_map(|r| {
            let t = ToolData::parse(r.result.as_deref()?).ok()?;
            // The step is from the previous session's result, not from the
            // value the controller held before this one: a hand edit in
            // between is not the tool moving. The first applied change
            // corrects the nominal the tool started from: no step.
            let step = previous.as_ref().map(|p| {
                let (position_mm, angle_deg) = crate::service::result::change_between(p, &t);
                Step { position_mm, angle_deg }
            });
            previous = Some(t);
            Some(HistoryPoint {
                id: r.id,
                request: r.request,
                time: r.updated.clone(),
                tcp_mm: t.tframe.trans.0,
                step,
                jump: false,
            })
        })
        .collect();
    let steps: Vec<Option<Step>> = pts.iter().map(|p| p.step).collect();
    for (p, j) in pts.iter_mut().zip(jumps(&steps, jump_mm, jump_deg)) {
        p.jump = j;
    }
    pts
}

/// The history as a chart: the TCP's x, y, z at every exchange, relative
/// to the first, with jumps marked — a bent or worn tool shows as a trend,
/// a crash as a jump.
#[must_use]
pub fn history_svg(tool: &str, pts: &[HistoryPoint]) -> String {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (720, 300)).into_drawing_area();
        let _ = root.fill(&WHITE);
        let first = pts.first().map_or([0.0; 3], |p| p.tcp_mm);
        let rel: Vec<[f64; 3]> = pts.iter().map(|p| [0, 1, 2].map(|k| p.tcp_mm[k] - first[k])).collect();
        let lim = rel.iter().flatten().fold(0.5f64, |m, v| m.max(v.abs())) * 1.15;
        let n = pts.len().max(2) as f64;
        let Ok(mut chart) = ChartBuilder::on(&root)
            .caption(format!("{tool}: TCP at each exchange, relative to the first (mm)"), ("sans-serif", 15))
            .margin(10)
            .x_label_area_size(36)
            .y_label_area_size(52)
            .build_cartesian_2d(0.5..(n + 0.5), -lim..lim)
        else {
            return format!("<p>(the history of {} could not be drawn)</p>", esc(tool));
        };
        let whole = |x: &f64| if x.fract() == 0.0 { format!("{x:.0}") } else { String::new() };
        let _ = chart
            .configure_mesh()
            .x_desc("exchange")
            .y_desc("Δ (mm)")
            .x_label_formatter(&whole)
            .light_line_style(WHITE)
            .draw();
        for (k, (name, color)) in [("x", RED), ("y", GREEN), ("z", BLUE)].into_iter().enumerate() {
            let series = rel.iter().enumerate().map(|(i, r)| ((i + 1) as f64, r[k]));
            let _ = chart.draw_series(LineSeries::new(series.clone(), color.stroke_width(2))).map(|s| {
                s.label(name).legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], color))
            });
            let _ = chart.draw_series(series.map(|p| Circle::new(p, 3, color.filled())));
        }
        let _ = chart
            .draw_series(pts.iter().enumerate().filter(|(_, p)| p.jump).map(|(i, _)| {
                Rectangle::new(
                    [((i + 1) as f64 - 0.3, -lim), ((i + 1) as f64 + 0.3, lim)],
                    RGBColor(255, 140, 0).mix(0.25).filled(),
                )
            }))
            .map(|s| {
                s.label("jump").legend(|(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 12, y + 5)], RGBColor(255, 140, 0).mix(0.4).filled())
                })
            });
        let _ = chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw();
        let _ = root.present();
    }
    svg
}

/// What the page shows.
#[derive(Debug)]
pub struct PageView<'a> {
    /// The live status.
    pub status: &'a Status,
    /// Recent sessions, newest first.
    pub sessions: &'a [SessionRow],
    /// Each served tool's history.
    pub histories: &'a [(String, Vec<HistoryPoint>)],
    /// The CSRF token the page's forms carry.
    pub csrf: &'a str,
}

fn link_text(s: &Status) -> String {
    match &s.link {
        Link::Connecting => "connecting".into(),
        Link::Subscription => "connected (subscription)".into(),
        Link::Polling { because } => format!("connected (polling: {because})"),
        Link::Down { error } => format!("DOWN: {error}"),
    }
}

/// The sign-in page of a service with a token: the token is typed once and
/// kept as an `HttpOnly`, `SameSite=Strict` cookie, never in a URL.
#[must_use]
pub fn login(csrf: &str, problem: Option<&str>) -> String {
    format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>toolcal · sign in</title></head>\
         <body style=\"font-family:sans-serif;margin:2em\"><h1>toolcal</h1>{}<form method=\"post\" action=\"/login\">\
         <input type=\"hidden\" name=\"csrf\" value=\"{}\"><label>API token \
         <input type=\"password\" name=\"token\" autocomplete=\"current-password\"></label> \
         <button type=\"submit\">Sign in</button></form></body></html>",
        problem.map(|p| format!("<p style=\"color:#b00\">{}</p>", esc(p))).unwrap_or_default(),
        esc(csrf)
    )
}

/// A page that says one thing and leads back to the operator's page: the
/// answer to a form that could not be acted on (an approval that came after
/// the session ended, a stale form).
#[must_use]
pub fn notice(title: &str, message: &str) -> String {
    format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>toolcal · {t}</title></head>\
         <body style=\"font-family:sans-serif;margin:2em\"><h1>toolcal · {t}</h1>\
         <p id=\"notice\">{m}</p><p>Nothing was done. <a href=\"/\">Back to the cell</a></p></body></html>",
        t = esc(title),
        m = esc(message)
    )
}

/// The operator's page.
#[must_use]
pub fn render(v: &PageView<'_>) -> String {
    let s = v.status;
    let csrf = esc(v.csrf);
    let mut h = String::new();
    h.push_str(&format!(
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>toolcal · {}</title>\
         <style>body{{font-family:sans-serif;margin:1.5em;max-width:1100px}}table{{border-collapse:collapse}}\
         td,th{{border:1px solid #ccc;padding:3px 8px;text-align:left;font-size:90%}}\
         .held{{background:#fff4d6;border:2px solid #e0a000;padding:1em;margin:1em 0}}\
         .jump{{color:#c05000;font-weight:bold}}button{{font-size:110%;padding:.4em 1.2em;margin-right:1em}}\
         code{{font-size:85%}}</style></head><body>",
        esc(&s.tools.join(", "))
    ));
    h.push_str(&format!("<h1>toolcal · {}</h1>", esc(&s.tools.join(", "))));
    h.push_str("<table id=\"cell\">");
    let row = |k: &str, v: String| format!("<tr><th>{k}</th><td>{v}</td></tr>");
    h.push_str(&row("controller", format!("<code>{}</code> — {}", esc(&s.controller), esc(&link_text(s)))));
    h.push_str(&row(
        "handshake",
        format!(
            "tcRequest {} · last answered {}{}",
            s.tc_request,
            s.last_answered,
            if s.tc_request > s.last_answered { " · <b>the robot is waiting</b>" } else { "" }
        ),
    ));
    if let Some(l) = &s.tool_locked {
        h.push_str(&row("tool changer", format!("tool locked: {}", esc(l))));
    }
    h.push_str(&row(
        "session",
        match (s.current, &s.stage) {
            (Some(id), Some(st)) => match &s.tool {
                Some(t) => format!("#{id} ({}): {}", esc(t), esc(st)),
                None => format!("#{id}: {}", esc(st)),
            },
            _ => "idle".into(),
        },
    ));
    h.push_str("</table>");

    for r in v.sessions.iter().filter(|r| r.state == SessionState::Held) {
        h.push_str(&format!(
            "<div class=\"held\" id=\"held-{}\"><h2>Held for an operator: session #{} (request {}, tool {})</h2>",
            r.id,
            r.id,
            r.request,
            esc(&r.tool)
        ));
        h.push_str(&format!("<p>{}</p>", esc(r.message.as_deref().unwrap_or(""))));
        if let (Some(p), Some(a)) = (r.change_mm, r.change_deg) {
            h.push_str(&format!(
                "<p>Change from the controller's current value: <b>{p:.3} mm, {a:.3}°</b></p>"
            ));
        }
        // What the approval is of: the value the controller held when the
        // change was measured, the proposal, and the change between them
        // (an approval is void if the controller's value changes since).
        if let Some(c) = &r.before {
            h.push_str(&format!(
                "<p>Current value (read from the controller): <code class=\"current\">{}</code></p>",
                esc(c)
            ));
        }
        if let Some(p) = &r.result {
            h.push_str(&format!("<p>Proposed value: <code class=\"proposed\">{}</code></p>", esc(p)));
        }
        if let Some(until) = r.held_until_ms {
            h.push_str(&format!(
                "<p>Refused automatically at <span class=\"until\">{}</span> if nobody answers.</p>",
                until_text(until)
            ));
        }
        h.push_str(&format!(
            "<form method=\"post\" action=\"/api/sessions/{id}/approve\" id=\"decide-{id}\"><input type=\"hidden\" name=\"csrf\" value=\"{csrf}\">\
             <label>Operator <input name=\"operator\" id=\"operator-{id}\" required maxlength=\"64\"></label> \
             <label>Reason <input name=\"reason\" id=\"reason-{id}\" maxlength=\"200\" size=\"40\"></label><br>\
             <button id=\"approve-{id}\" type=\"submit\">Approve and write</button>\
             <button id=\"reject-{id}\" type=\"submit\" formaction=\"/api/sessions/{id}/reject\">Reject</button></form>",
            id = r.id
        ));
        h.push_str(&format!(
            "<p><a href=\"/sessions/{}/report\">the session report (plots, fits, the six errors)</a></p>\
             <iframe title=\"report\" src=\"/sessions/{}/report\" style=\"width:100%;height:520px;border:1px solid #ccc\"></iframe></div>",
            r.id, r.id
        ));
    }

    for (i, (tool, history)) in v.histories.iter().enumerate() {
        h.push_str(&format!("<h2>TCP history · {}</h2>", esc(tool)));
        if history.is_empty() {
            h.push_str("<p>No verified change yet.</p>");
            continue;
        }
        // The first chart keeps the id it always had.
        let id = if i == 0 { "history-chart".to_string() } else { format!("history-chart-{i}") };
        h.push_str(&format!("<div id=\"{id}\">{}</div>", history_svg(tool, history)));
        let jumps: Vec<&HistoryPoint> = history.iter().filter(|p| p.jump).collect();
        if !jumps.is_empty() {
            h.push_str("<p class=\"jump\">Jumps (a change from the previous exchange above the threshold: check the tool for a crash or a bad seat): ");
            h.push_str(&jumps.iter().map(|p| format!("#{}", p.id)).collect::<Vec<_>>().join(", "));
            h.push_str("</p>");
        }
    }

    h.push_str("<h2>Sessions</h2><table id=\"sessions\"><tr><th>#</th><th>tool</th><th>request</th><th>time</th><th>state</th><th>outcome</th><th>tcStatus</th><th>change</th><th>message</th><th>report</th></tr>");
    for r in v.sessions {
        let change = match (r.change_mm, r.change_deg) {
            (Some(p), Some(a)) => format!("{p:.3} mm, {a:.3}°"),
            _ => String::new(),
        };
        let report = if r.report_file.is_some() {
            format!("<a href=\"/sessions/{}/report\">report</a>", r.id)
        } else {
            String::new()
        };
        h.push_str(&format!(
            "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            r.id,
            esc(&r.tool),
            r.request,
            esc(&r.updated),
            match r.state {
                SessionState::Running => "running",
                SessionState::Held => "held",
                SessionState::Done => "done",
            },
            esc(r.outcome.as_deref().unwrap_or(&r.stage)),
            r.status.map(|s| s.to_string()).unwrap_or_default(),
            change,
            esc(r.message.as_deref().unwrap_or("")),
            report
        ));
    }
    h.push_str("</table><p><small>toolcal ");
    h.push_str(env!("CARGO_PKG_VERSION"));
    h.push_str(" · <a href=\"/api/status\">/api/status</a> · <a href=\"/api/sessions\">/api/sessions</a></small></p>");
    // The page follows the cell without reloading itself on a timer (which
    // reloaded the embedded report and wiped an operator's half-typed
    // name): it asks /api/status every 5 s and reloads only when the
    // handshake or the session changed and nobody is typing in the form.
    h.push_str(
        "<script>(function(){let last=null;function key(s){return JSON.stringify([s.handshake,s.current,s.held,s.controller&&s.controller.link&&s.controller.link.mode]);}\
         async function poll(){try{const r=await fetch('/api/status',{cache:'no-store'});if(r.ok){const k=key(await r.json());\
         const typing=[...document.querySelectorAll('input[name=operator],input[name=reason]')].some(i=>i.value!=='');\
         if(last!==null&&k!==last&&!typing){location.reload();return;}last=k;}}catch(e){}setTimeout(poll,5000);}poll();})();</script>",
    );
    h.push_str("</body></html>");
    h
}

fn until_text(ms: i64) -> String {
    crate::rapid::export::utc_from_unix(ms.div_euclid(1000))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn verified(id: i64, x: f64, step: (f64, f64)) -> SessionRow {
        SessionRow {
            id,
            tool: "tRivetGun".into(),
            request: id,
            started: "t".into(),
            updated: "t".into(),
            state: SessionState::Done,
            stage: "answered".into(),
            set_name: None,
            before: None,
            new: None,
            result: Some(format!("[TRUE,[[{x},0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]")),
            change_mm: Some(step.0),
            change_deg: Some(step.1),
            outcome: Some("verified".into()),
            status: Some(1),
            message: None,
            audit_file: None,
            report_file: None,
            held_until_ms: None,
        }
    }

    #[test]
    fn history_is_oldest_first_with_jumps() {
        let mut rows =
            vec![verified(1, 0.1, (0.3, 0.1)), verified(2, 0.2, (0.1, 0.0)), verified(3, 2.5, (2.3, 0.1))];
        let mut refused = verified(4, 9.0, (9.0, 0.0));
        refused.outcome = Some("refused".into());
        rows.push(refused);
        rows.reverse(); // newest first, as the index gives them
        let h = history(&rows, 1.0, 0.5);
        assert_eq!(h.iter().map(|p| p.id).collect::<Vec<_>>(), [1, 2, 3]);
        assert_eq!(h.iter().map(|p| p.jump).collect::<Vec<_>>(), [false, false, true]);
        assert_eq!(h[0].step, None, "the first corrects the nominal: no step");
        assert!(
            (h[2].step.unwrap().position_mm - 2.3).abs() < 1e-9,
            "from the previous result: {:?}",
            h[2].step
        );
        // Someone set the tool by hand before session 2: its change from the
        // controller's value is 5 mm, but from session 1's result 0.1 mm.
        rows.iter_mut().find(|r| r.id == 2).unwrap().change_mm = Some(5.0);
        let h = history(&rows, 1.0, 0.5);
        assert_eq!(h.iter().map(|p| p.jump).collect::<Vec<_>>(), [false, false, true]);
        assert!((h[1].step.unwrap().position_mm - 0.1).abs() < 1e-9);
        let svg = history_svg("tRivetGun", &h);
        assert!(
            svg.starts_with("<svg") && svg.contains("exchange") && svg.contains("jump"),
            "{}",
            &svg[..200]
        );
    }

    #[test]
    fn the_page_escapes_what_it_shows() {
        let st = Status {
            controller: "http://x".into(),
            link: Link::Subscription,
            tools: vec!["t<script>".into()],
            tool: None,
            tc_request: 3,
            last_answered: 2,
            current: None,
            stage: None,
            tool_locked: None,
        };
        let mut held = verified(9, 0.0, (7.0, 0.1));
        held.state = SessionState::Held;
        held.message = Some("<b>out</b>".into());
        held.before = Some("[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]".into());
        let p = render(&PageView { status: &st, sessions: &[held], histories: &[], csrf: "t0k" });
        assert!(!p.contains("<b>out</b>"), "the message is escaped");
        assert_eq!(p.matches("<script>").count(), 1, "only the page's own status poll");
        assert!(!p.contains("http-equiv=\"refresh\""), "no timed reload");
        assert!(p.contains("id=\"approve-9\"") && p.contains("the robot is waiting"));
        // The held panel shows what is approved: the current value, the
        // proposal, the change; each form carries the CSRF token.
        assert!(
            p.contains("class=\"current\">[TRUE,[[0,0,370.5]") && p.contains("class=\"proposed\">[TRUE"),
            "{p}"
        );
        assert!(p.contains("7.000 mm"));
        assert_eq!(p.matches("name=\"csrf\" value=\"t0k\"").count(), 1, "one form, two buttons");
        assert!(p.contains("name=\"operator\"") && p.contains("required"));
    }
}
