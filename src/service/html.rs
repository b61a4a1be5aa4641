//! The session report as one self-contained HTML page: SVG plots made with
//! `plotters` (measured points and the fitted circle and cylinder in two
//! projections, residual histograms against the declared σ, the six errors
//! with 1σ bars), the tooldata before and after with the diff, the
//! controller and the write-back stages. Pure: report and points in, text
//! out.

use super::measurement::MeasurementSet;
use super::report::Report;
use super::writeback::WriteBackReport;
use crate::calibration::pipeline::FitSummary;
use crate::math::{perpendicular_basis, Dir3, Point3, Vector3};
use plotters::prelude::*;

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;")
}

const W: u32 = 420;
const H: u32 = 320;

fn range(v: impl Iterator<Item = f64> + Clone, pad: f64) -> std::ops::Range<f64> {
    let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)));
    if !lo.is_finite() || !hi.is_finite() {
        return -1.0..1.0;
    }
    let span = (hi - lo).max(1e-6);
    (lo - pad * span)..(hi + pad * span)
}

/// A scatter of `pts` with `curves` overlaid (equal axes when `equal`).
fn scatter(
    title: &str,
    xl: &str,
    yl: &str,
    pts: &[(f64, f64)],
    curves: &[Vec<(f64, f64)>],
    equal: bool,
) -> String {
    let mut svg = String::new();
    {
        // Equal axes need a square plot area: a square canvas with equal
        // label margins on both axes.
        let size = if equal { (H + 16, H + 16) } else { (W, H) };
        let root = SVGBackend::with_string(&mut svg, size).into_drawing_area();
        let _ = root.fill(&WHITE);
        let all = pts.iter().copied().chain(curves.iter().flatten().copied());
        let (mut xr, mut yr) = (range(all.clone().map(|p| p.0), 0.08), range(all.map(|p| p.1), 0.08));
        if equal {
            let half = ((xr.end - xr.start).max(yr.end - yr.start)) / 2.0;
            let (cx, cy) = ((xr.start + xr.end) / 2.0, (yr.start + yr.end) / 2.0);
            xr = (cx - half)..(cx + half);
            yr = (cy - half)..(cy + half);
        }
        let Ok(mut chart) = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 15))
            .margin(8)
            .x_label_area_size(40)
            .y_label_area_size(if equal { 40 } else { 48 })
            .build_cartesian_2d(xr, yr)
        else {
            return svg_fallback(title);
        };
        let _ = chart.configure_mesh().x_desc(xl).y_desc(yl).light_line_style(WHITE).draw();
        let _ = chart.draw_series(pts.iter().map(|p| Circle::new(*p, 2, BLUE.mix(0.6).filled())));
        for c in curves {
            let _ = chart.draw_series(LineSeries::new(c.iter().copied(), RED.stroke_width(2)));
        }
        let _ = root.present();
    }
    svg
}

fn svg_fallback(title: &str) -> String {
    format!("<p>({} could not be drawn)</p>", esc(title))
}

/// A histogram of residuals with the normal density of σ scaled to it.
fn histogram(title: &str, residuals: &[f64], sigma: f64) -> String {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (W, H)).into_drawing_area();
        let _ = root.fill(&WHITE);
        let lim = residuals.iter().fold(4.0 * sigma, |m, r| m.max(r.abs())) * 1.05;
        let bins = 31usize;
        let w = 2.0 * lim / bins as f64;
        let mut counts = vec![0usize; bins];
        for r in residuals {
            let k = (((r + lim) / w) as usize).min(bins - 1);
            counts[k] += 1;
        }
        let n = residuals.len().max(1) as f64;
        let pdf = |x: f64| {
            n * w * (-(x * x) / (2.0 * sigma * sigma)).exp() / (sigma * (2.0 * std::f64::consts::PI).sqrt())
        };
        let ymax = counts.iter().copied().max().unwrap_or(1) as f64;
        let ymax = ymax.max(pdf(0.0)) * 1.1;
        let Ok(mut chart) = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 15))
            .margin(8)
            .x_label_area_size(32)
            .y_label_area_size(40)
            .build_cartesian_2d(-lim..lim, 0.0..ymax)
        else {
            return svg_fallback(title);
        };
        let _ =
            chart.configure_mesh().x_desc("residual (mm)").y_desc("points").light_line_style(WHITE).draw();
        let _ = chart.draw_series(counts.iter().enumerate().map(|(k, c)| {
            let x0 = -lim + k as f64 * w;
            Rectangle::new([(x0, 0.0), (x0 + w, *c as f64)], BLUE.mix(0.45).filled())
        }));
        let _ = chart
            .draw_series(LineSeries::new(
                (0..=200).map(|i| -lim + 2.0 * lim * i as f64 / 200.0).map(|x| (x, pdf(x))),
                RED.stroke_width(2),
            ))
            .map(|s| {
                s.label(format!("declared σ = {sigma} mm"))
                    .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], RED))
            });
        let _ = chart.configure_series_labels().background_style(WHITE.mix(0.8)).border_style(BLACK).draw();
        let _ = root.present();
    }
    svg
}

/// The six errors with 1σ bars; unobservable ones drawn grey at 0.
fn errors_plot(r: &Report) -> String {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (2 * W, H)).into_drawing_area();
        let _ = root.fill(&WHITE);
        let (left, right) = root.split_horizontally(W);
        let v = r.tool_error.to_array();
        let sd = r.stddev.to_array();
        let obs = r.observable.to_array();
        for (area, ks, unit, title) in [
            (&left, 0..3, "mm", "position errors Δx Δy Δz (1σ bars)"),
            (&right, 3..6, "deg", "orientation errors δx δy δz (1σ bars)"),
        ] {
            let lim = ks.clone().map(|k| v[k].abs() + 3.0 * sd[k].unwrap_or(0.0)).fold(1e-3, f64::max) * 1.2;
            let Ok(mut chart) = ChartBuilder::on(area)
                .caption(title, ("sans-serif", 15))
                .margin(8)
                .x_label_area_size(32)
                .y_label_area_size(52)
                .build_cartesian_2d(-0.5..2.5, -lim..lim)
            else {
                continue;
            };
            let names = ["Δx", "Δy", "Δz", "δx", "δy", "δz"];
            let base = ks.start;
            let _ = chart
                .configure_mesh()
                .x_labels(3)
                .x_label_formatter(&|x: &f64| {
                    names.get(base + x.round().max(0.0) as usize).map_or(String::new(), |s| (*s).to_string())
                })
                .y_desc(unit)
                .light_line_style(WHITE)
                .draw();
            for k in ks {
                let x = (k - base) as f64;
                match (obs[k], sd[k]) {
                    (true, Some(s)) => {
                        let _ = chart.draw_series(std::iter::once(ErrorBar::new_vertical(
                            x,
                            v[k] - s,
                            v[k],
                            v[k] + s,
                            BLUE.filled(),
                            10,
                        )));
                    }
                    _ => {
                        let _ = chart.draw_series(std::iter::once(Cross::new(
                            (x, 0.0),
                            6,
                            BLACK.mix(0.4).stroke_width(2),
                        )));
                    }
                }
            }
            let _ = chart.draw_series(LineSeries::new([(-0.5, 0.0), (2.5, 0.0)], BLACK.mix(0.3)));
        }
        let _ = root.present();
    }
    svg
}

fn v3(a: [f64; 3]) -> Vector3 {
    Vector3::new(a[0], a[1], a[2])
}

/// A circle of radius `r` about the origin, as a closed polyline.
fn circle_curve(r: f64) -> Vec<(f64, f64)> {
    (0..=180).map(|i| std::f64::consts::TAU * i as f64 / 180.0).map(|t| (r * t.cos(), r * t.sin())).collect()
}

/// Most points a scatter draws: an SVG circle is ~90 bytes, so a 2-million
/// point scan drawn whole made a 374 MB page no browser renders. Above this
/// the scatters show every k-th point and say so; the histograms bin them
/// all.
pub(crate) const MAX_PLOTTED: usize = 3000;

/// Every `k`-th point, `k` the smallest stride that keeps at most
/// [`MAX_PLOTTED`] (deterministic: the same page for the same points).
fn decimate<T: Copy>(v: &[T]) -> (Vec<T>, usize) {
    let k = v.len().div_ceil(MAX_PLOTTED).max(1);
    (v.iter().step_by(k).copied().collect(), k)
}

/// The note under decimated plots.
fn decimation_note(set: &str, n: usize, k: usize) -> String {
    if k == 1 {
        return String::new();
    }
    format!(
        "<p class=\"note\">The {set} plots show every {k}th point ({} of {n}); the fit and the histogram use all of \
         them.</p>",
        n.div_ceil(k)
    )
}

/// Flange: points in the circle's plane and edge-on; residuals in the plane.
fn flange_plots(f: &FitSummary, pts: &[Point3], sigma: f64) -> String {
    let c = Point3::from(v3(f.point));
    let n = Dir3::new_normalize(v3(f.direction));
    let (u, v) = perpendicular_basis(&n);
    let uv: Vec<(f64, f64)> = pts.iter().map(|p| ((p - c).dot(&u), (p - c).dot(&v))).collect();
    let un: Vec<(f64, f64)> = pts.iter().map(|p| ((p - c).dot(&u), (p - c).dot(&n))).collect();
    let circle = circle_curve(f.radius_mm);
    let edge = vec![(-f.radius_mm, 0.0), (f.radius_mm, 0.0)];
    let res: Vec<f64> = uv.iter().map(|(a, b)| (a * a + b * b).sqrt() - f.radius_mm).collect();
    let ((uv_shown, k), (un_shown, _)) = (decimate(&uv), decimate(&un));
    format!(
        "{}{}{}{}",
        scatter("flange rim in its plane (u, v)", "u (mm)", "v (mm)", &uv_shown, &[circle], true),
        scatter("flange rim edge-on (u, normal)", "u (mm)", "normal (mm)", &un_shown, &[edge], false),
        histogram("flange: radial residuals", &res, sigma),
        decimation_note("flange", pts.len(), k)
    )
}

/// Barrel: cross-section along the axis and a side view; radial residuals.
fn barrel_plots(f: &FitSummary, pts: &[Point3], sigma: f64) -> String {
    let c = Point3::from(v3(f.point));
    let a = Dir3::new_normalize(v3(f.direction));
    let (u, v) = perpendicular_basis(&a);
    let cross: Vec<(f64, f64)> = pts.iter().map(|p| ((p - c).dot(&u), (p - c).dot(&v))).collect();
    let side: Vec<(f64, f64)> = pts.iter().map(|p| ((p - c).dot(&a), (p - c).dot(&u))).collect();
    let circle = circle_curve(f.radius_mm);
    let [t0, t1] = f.axial_extent;
    let lines =
        vec![vec![(t0, f.radius_mm), (t1, f.radius_mm)], vec![(t0, -f.radius_mm), (t1, -f.radius_mm)]];
    let res: Vec<f64> = cross.iter().map(|(x, y)| (x * x + y * y).sqrt() - f.radius_mm).collect();
    let ((cross_shown, k), (side_shown, _)) = (decimate(&cross), decimate(&side));
    format!(
        "{}{}{}{}",
        scatter("barrel cross-section (along the axis)", "u (mm)", "v (mm)", &cross_shown, &[circle], true),
        scatter("barrel side view (axis, u)", "along the axis (mm)", "u (mm)", &side_shown, &lines, false),
        histogram("barrel: radial residuals", &res, sigma),
        decimation_note("barrel", pts.len(), k)
    )
}

fn row(cells: &[String]) -> String {
    format!("<tr>{}</tr>", cells.iter().map(|c| format!("<td>{c}</td>")).collect::<String>())
}

fn page_head(tool: &str) -> String {
    format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>toolcal session: {t}</title>\
         <style>body{{font-family:sans-serif;margin:1.5em;max-width:1000px}}table{{border-collapse:collapse;margin:.5em 0}}\
         td,th{{border:1px solid #ccc;padding:3px 8px;text-align:left;font-size:.92em}}code{{font-size:.9em}}\
         .ok{{color:#060}}.bad{{color:#a00;font-weight:bold}}.plots svg{{display:inline-block;margin:4px}}</style></head><body>\n",
        t = esc(tool)
    )
}

fn write_back_summary(wb: &WriteBackReport) -> String {
    let class = if wb.verified || matches!(wb.outcome, super::writeback::WriteBackOutcome::DryRun) {
        "ok"
    } else {
        "bad"
    };
    format!("<p class=\"{class}\" id=\"write-back\">write-back: {}</p>\n", esc(&wb.summary()))
}

fn write_back_tables(wb: &WriteBackReport) -> String {
    let mut h = String::new();
    h.push_str("<h3>Diff</h3>\n<table><tr><th>field</th><th>before</th><th>after</th></tr>\n");
    for d in &wb.diff {
        h.push_str(&row(&[
            esc(&d.field),
            format!("<code>{}</code>", esc(&d.before)),
            format!("<code>{}</code>", esc(&d.after)),
        ]));
    }
    h.push_str("</table>\n<h3>Write-back stages</h3>\n<table><tr><th>stage</th><th>ok</th><th>at (ms)</th><th>detail</th></tr>\n");
    for s in &wb.stages {
        h.push_str(&row(&[
            esc(s.stage.as_str()),
            if s.ok { "yes".into() } else { "<b>no</b>".into() },
            format!("{:.1}", s.at_ms),
            esc(&s.detail),
        ]));
    }
    h.push_str("</table>\n");
    if let Some(f) = &wb.backup_file {
        h.push_str(&format!("<p>backup module: <code>{}</code></p>\n", esc(f)));
    }
    h
}

/// The tooldata rows of a write-back: the value before and the value written.
fn write_back_rows(wb: &WriteBackReport) -> String {
    let mut h = String::new();
    if let Some(b) = &wb.before {
        h.push_str(&row(&["on the controller before".into(), format!("<code>{}</code>", esc(b))]));
    }
    if let Some(n) = &wb.new {
        h.push_str(&row(&["written".into(), format!("<code>{}</code>", esc(n))]));
    }
    h
}

fn warnings_section(warnings: &[String]) -> String {
    if warnings.is_empty() {
        return String::new();
    }
    let items: String = warnings.iter().map(|w| format!("<li>{}</li>", esc(w))).collect();
    format!("<h2>Warnings</h2>\n<ul>{items}</ul>\n")
}

/// Where the tool is: the flange pose the robot reported while the set was
/// measured (Appendix D's X,Y,Z,EZ,EY,EX) and the calibrated TCP in the
/// robot's base frame (Eq. 3.15 composed with the tool frame).
fn robot_section(r: &Report) -> String {
    let mut h = String::from("<h2>Robot</h2>\n<table>\n");
    match &r.flange_pose {
        Some(p) => h.push_str(&row(&[
            "flange pose (tool0 in base)".into(),
            format!(
                "X {:.3} Y {:.3} Z {:.3} mm · EZ {:.4} EY {:.4} EX {:.4}°",
                p.xyz_mm[0], p.xyz_mm[1], p.xyz_mm[2], p.ezyx_deg[0], p.ezyx_deg[1], p.ezyx_deg[2]
            ),
        ])),
        None => h.push_str(&row(&[
            "flange pose".into(),
            "not given (no controller, no [robot] flange_pose)".into(),
        ])),
    }
    match r.tcp_in_base {
        Some(t) => h.push_str(&row(&[
            "TCP in base (calibrated)".into(),
            format!("X {:.3} Y {:.3} Z {:.3} mm", t[0], t[1], t[2]),
        ])),
        None => h.push_str(&row(&["TCP in base".into(), "unknown without the flange pose".into()])),
    }
    h.push_str(&row(&[
        "TCP in the flange (tframe)".into(),
        format!("{:.3} {:.3} {:.3} mm", r.tframe.trans[0], r.tframe.trans[1], r.tframe.trans[2]),
    ]));
    h.push_str("</table>\n");
    h
}

fn controller_section(c: &super::report::ControllerReport) -> String {
    let mut h = String::new();
    h.push_str(&format!(
        "<h2>Controller</h2>\n<p><code>{}</code>, RWS {}</p>\n<table>",
        esc(&c.url),
        esc(&c.rws)
    ));
    for (k, v) in &c.identity {
        h.push_str(&row(&[esc(k), esc(v)]));
    }
    h.push_str("</table>\n<p>read: ");
    h.push_str(&esc(&c.read.join("; ")));
    h.push_str("</p>\n");
    h
}

/// The page of a push's result, either kind.
#[must_use]
pub fn render_result(r: &super::ToolResult) -> String {
    match r {
        super::ToolResult::Calibration(r) => render(r, None),
        super::ToolResult::Pivot(p) => render_pivot(p),
    }
}

/// The page of a pivot TCP and its push.
#[must_use]
pub fn render_pivot(p: &super::result::PivotReport) -> String {
    let tool = p.tool_name.as_deref().unwrap_or("tool");
    let mut h = page_head(tool);
    h.push_str(&format!("<h1>toolcal pivot TCP: {}</h1>\n", esc(tool)));
    h.push_str(&format!(
        "<p>toolcal {} · pivot from {} poses · <code>{}</code> (<code>{}</code>)</p>\n",
        esc(&p.toolcal_version),
        p.errors_mm.len(),
        esc(&p.file),
        esc(&p.poses_digest)
    ));
    if let Some(wb) = &p.write_back {
        h.push_str(&write_back_summary(wb));
    }
    h.push_str(
        "<h2>TCP in the flange frame</h2>\n<table><tr><th></th><th>value (mm)</th><th>1σ (mm)</th></tr>\n",
    );
    for (k, axis) in ["x", "y", "z"].iter().enumerate() {
        h.push_str(&row(&[
            (*axis).to_string(),
            format!("{:.4}", p.tcp_in_flange[k]),
            format!("{:.4}", p.tcp_stddev_mm[k]),
        ]));
    }
    h.push_str(&format!(
        "</table>\n<p>tip error max {:.4} mm, min {:.4} mm, mean {:.4} mm; orientation spread {:.1}°; orientation {}</p>\n",
        p.max_error_mm,
        p.min_error_mm,
        p.mean_error_mm,
        p.orientation_spread_deg,
        match p.tool_rotation {
            Some(q) => format!("taught <code>[{:.6},{:.6},{:.6},{:.6}]</code>", q[0], q[1], q[2], q[3]),
            None => "not taught: the target keeps its own".into(),
        }
    ));
    if let Some(wb) = &p.write_back {
        h.push_str("<h2>Tooldata</h2>\n<table>\n");
        h.push_str(&write_back_rows(wb));
        h.push_str("</table>\n");
        h.push_str(&write_back_tables(wb));
    }
    if let Some(c) = &p.controller {
        h.push_str(&controller_section(c));
    }
    h.push_str(&warnings_section(&p.warnings));
    if let Some(a) = &p.audit_file {
        h.push_str(&format!("<p>session log: <code>{}</code></p>\n", esc(a)));
    }
    h.push_str("</body></html>\n");
    h
}

/// The page. `set` gives the points for the plots (without it the page has
/// the numbers and the error plot only).
#[must_use]
pub fn render(r: &Report, set: Option<&MeasurementSet>) -> String {
    let sigma = set.and_then(|s| s.config.sigma_mm).unwrap_or(0.1);
    let tool = r.tool_name.as_deref().unwrap_or("tool");
    let mut h = String::new();
    h.push_str(&page_head(tool));
    h.push_str(&format!("<h1>toolcal session: {}</h1>\n", esc(tool)));
    h.push_str(&format!(
        "<p>{} · operator {} · toolcal {} · method <b>{}</b> · measurement <code>{}</code> (<code>{}</code>)</p>\n",
        esc(r.created_utc.as_deref().unwrap_or("date not recorded")),
        esc(r.operator.as_deref().unwrap_or("not recorded")),
        esc(&r.toolcal_version),
        esc(&r.method),
        esc(&r.measurement_dir),
        esc(&r.measurement_digest)
    ));
    if let Some(a) = &r.approval {
        h.push_str(&format!(
            "<p class=\"approval\">held for an operator (outside the unattended bounds) and <b>approved by {}</b> at \
             {} (toolcal serve, session {}){}</p>\n",
            esc(&a.operator),
            esc(&a.approved_utc),
            a.session,
            a.reason.as_deref().map_or(String::new(), |why| format!(": “{}”", esc(why)))
        ));
    }
    if let Some(c) = &r.controller {
        let id = |k: &str| c.identity.get(k).map_or("?", String::as_str);
        // A push carries the identity read when the result was calibrated
        // at the same address (ToolResult::set_push), and says so.
        let (mode, when) = match c.identity.get("read_at").map(String::as_str) {
            Some("calibration") => {
                ("mode not read by the push".to_string(), " (identity read when it calibrated)")
            }
            _ => (id("opmode").to_string(), ""),
        };
        h.push_str(&format!(
            "<p>controller <b>{}</b> (RobotWare {}, system id <code>{}</code>){} at <code>{}</code>, {}</p>\n",
            esc(id("name")),
            esc(id("rwversion")),
            esc(id("sysid")),
            when,
            esc(&c.url),
            esc(&mode)
        ));
    }
    if let Some(wb) = &r.write_back {
        h.push_str(&write_back_summary(wb));
    }
    let bounds = format!("{} mm, {}°", r.bounds.position_mm, r.bounds.angle_deg);
    h.push_str(&format!(
        "<p>change from nominal: {:.4} mm, {:.4}° — <span class=\"{}\">{}</span> (bounds {})</p>\n",
        r.change.position_mm,
        r.change.angle_deg,
        if r.within_bounds { "ok" } else { "bad" },
        if r.within_bounds { "within bounds" } else { "OUTSIDE BOUNDS" },
        esc(&bounds)
    ));
    h.push_str("<h2>Tool error Δg (nominal tool frame, Eq. 4.4)</h2>\n<table><tr><th>DOF</th><th>value</th><th>1σ</th></tr>\n");
    let names = ["Δx (mm)", "Δy (mm)", "Δz (mm)", "δx (deg)", "δy (deg)", "δz (deg)"];
    let (v, sd, obs) = (r.tool_error.to_array(), r.stddev.to_array(), r.observable.to_array());
    for k in 0..6 {
        let s = match (obs[k], sd[k]) {
            (true, Some(s)) => format!("{s:.4}"),
            _ => "not observable: nominal kept".into(),
        };
        h.push_str(&row(&[names[k].into(), format!("{:+.4}", v[k]), s]));
    }
    h.push_str("</table>\n<div class=\"plots\">");
    h.push_str(&errors_plot(r));
    h.push_str("</div>\n<h2>Fits</h2>\n<table><tr><th>set</th><th>points</th><th>radius (mm)</th><th>rms (mm)</th><th>max residual (mm)</th><th>rejected</th><th>σ</th></tr>\n");
    for (name, f) in [("flange circle", &r.fits.flange_circle), ("barrel cylinder", &r.fits.barrel_cylinder)]
    {
        h.push_str(&row(&[
            name.into(),
            f.n_points.to_string(),
            format!("{:.3} ± {:.3}", f.radius_mm, f.radius_sd_mm),
            format!("{:.4}", f.rms_mm),
            format!("{:.4}", f.max_residual_mm),
            f.rejected.len().to_string(),
            sigma_cell(f.point_sigma_mm),
        ]));
    }
    h.push_str("</table>\n");
    if let Some(s) = set {
        h.push_str("<div class=\"plots\">");
        h.push_str(&flange_plots(&r.fits.flange_circle, &s.flange_circle, sigma));
        h.push_str(&barrel_plots(&r.fits.barrel_cylinder, &s.barrel, sigma));
        h.push_str("</div>\n");
    }
    h.push_str("<h2>Tooldata</h2>\n<table>\n");
    h.push_str(&row(&["nominal".into(), format!("<code>{}</code>", esc(&r.nominal_tooldata))]));
    h.push_str(&row(&["calibrated".into(), format!("<code>{}</code>", esc(&r.tooldata))]));
    if let Some(wb) = &r.write_back {
        h.push_str(&write_back_rows(wb));
    }
    h.push_str("</table>\n");
    if let Some(wb) = &r.write_back {
        h.push_str(&write_back_tables(wb));
    }
    h.push_str(&robot_section(r));
    if let Some(c) = &r.controller {
        h.push_str(&controller_section(c));
    }
    // The timings stay in the JSON report (`timings_ms`): a developer's
    // numbers, not the operator's.
    h.push_str(&warnings_section(&r.warnings));
    if let Some(a) = &r.audit_file {
        h.push_str(&format!("<p>session log: <code>{}</code> (open it in Foxglove; <code>toolcal audit report</code> rebuilds this page)</p>\n", esc(a)));
    }
    h.push_str("</body></html>\n");
    h
}

/// The page of a session a gate refused (`calibrate` exit 8, a set `serve`
/// refused): the reason first, then each set's points and residuals
/// against a plain fit with no gate — stray points, a wrong unit or a
/// swapped file show in the plots — so the operator can see why.
/// `when` is the session's UTC time.
#[must_use]
pub fn render_refused(tool: &str, when: &str, reason: &str, set: &MeasurementSet) -> String {
    use crate::geometry::{circle, cylinder};
    let sigma = set.config.sigma_mm.unwrap_or(0.1);
    let mut h = page_head(tool);
    h.push_str(&format!("<h1>toolcal session refused: {}</h1>\n", esc(tool)));
    h.push_str(&format!(
        "<p>{} · toolcal {} · measurement <code>{}</code> (<code>{}</code>)</p>\n",
        esc(when),
        env!("CARGO_PKG_VERSION"),
        esc(&set.source),
        esc(&set.digest)
    ));
    h.push_str(&format!(
        "<p class=\"bad\">Refused: {}</p>\n<p>Nothing was written. The plots below fit each set plainly, with no \
         quality gate and no stray-point rejection: they show the data as measured, not a result.</p>\n",
        esc(reason)
    ));
    h.push_str("<div class=\"plots\">");
    match circle::fit_circle_3d(&set.flange_circle, &circle::CircleOptions::default()) {
        Ok(f) => h.push_str(&flange_plots(&FitSummary::circle(&f), &set.flange_circle, sigma)),
        Err(e) => h.push_str(&format!("<p>flange circle: no plain fit either ({})</p>", esc(&e.to_string()))),
    }
    match cylinder::fit_cylinder(&set.barrel, &cylinder::CylinderOptions::default()) {
        Ok(f) => h.push_str(&barrel_plots(&FitSummary::cylinder(&f), &set.barrel, sigma)),
        Err(e) => {
            h.push_str(&format!("<p>barrel cylinder: no plain fit either ({})</p>", esc(&e.to_string())))
        }
    }
    h.push_str("</div>\n");
    h.push_str(&warnings_section(&set.warnings));
    h.push_str("</body></html>\n");
    h
}

/// How the fit weighed its points: each by its own σ, or one σ for all.
pub(crate) fn sigma_cell(point_sigma_mm: Option<[f64; 2]>) -> String {
    match point_sigma_mm {
        Some([lo, hi]) => format!("the points' own, {lo}–{hi} mm (each residual weighed by 1/σᵢ)"),
        None => "one for every point (sigma_mm)".into(),
    }
}
