//! `toolcal study`: the thesis' chapter 5 simulations, rerun (pure: CPU
//! only, seeded, parallel with rayon; the CLI writes the files).
//!
//! | study | thesis | question |
//! |---|---|---|
//! | `circle_points` | §5.4, Fig. 5-12 | circle centre accuracy vs number of points (thesis: 15 suffice) |
//! | `cylinder_points` | §5.5, Figs. 5-15..5-17 | cylinder RMSPE, RMSOE, radius error vs points (thesis: 300 needed) |
//! | `partial_arcs` | §5.2 remark on Kasa, §6.1 | the same on the arcs a digitizer operator reaches |
//! | `real_geometry` | §6.2 | the barrel about 2 m from the camera, axis nearly ∥ XY |
//! | `planning` | ch. 6 | the tool-frame error (TCP mm, axis °) vs flange and barrel counts |
//!
//! Every estimator is run on the very same point sets; each trial's
//! generator is seeded from `(seed, study, n, trial)`, so a run is
//! reproducible whatever the thread count. Beside each estimator the
//! Cramér-Rao bound ([`crate::geometry::bounds`]) is drawn: an RMS on it is
//! as good as any unbiased estimator can do.

pub mod plot;

use crate::calibration::{calibrate, CalibrationSettings, MeasurementSet};
use crate::cell::{self, Arc, Noise, Scene};
use crate::geometry::bounds;
use crate::geometry::circle::{fit_circle_3d, CircleMethod, CircleOptions};
use crate::geometry::cylinder::{
    fit_cylinder, fit_cylinder_thesis_ga, intermediate_frame, CylinderOptions, ThesisCylinderParams,
    ThesisGaOptions,
};
use crate::math::{angle_between, line_angle, Dir3, Point3, Real, Vector3};
use crate::rapid::{Record as _, ToolData};
use rand::SeedableRng as _;
use rayon::prelude::*;
use std::fmt::Write as _;

/// The studies, in the order `toolcal study` runs them.
pub const STUDIES: [&str; 5] =
    ["circle_points", "cylinder_points", "partial_arcs", "real_geometry", "planning"];

/// The thesis' digitizer noise (§5.4, §5.5: "normally distributed noise
/// with a variance of 0.1"; its figures match σ = 0.1, which is used).
pub const SIGMA: Real = 0.1;

/// How much work.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StudyOptions {
    /// Seed of every trial's generator.
    pub seed: u64,
    /// Trials as a fraction of the full run (1.0 full; 0.1 quick).
    pub scale: Real,
}

/// One line of a figure.
#[derive(Debug, Clone, PartialEq)]
pub struct Line {
    /// Legend.
    pub name: String,
    /// `(x, y)`.
    pub points: Vec<(Real, Real)>,
    /// Drawn dashed (a bound).
    pub dashed: bool,
}

/// One figure.
#[derive(Debug, Clone, PartialEq)]
pub struct Figure {
    /// File stem.
    pub id: String,
    /// Title.
    pub title: String,
    /// x axis.
    pub x_label: String,
    /// y axis.
    pub y_label: String,
    /// Lines.
    pub lines: Vec<Line>,
}

/// A study's result.
#[derive(Debug, Clone, PartialEq)]
pub struct Study {
    /// Its id (one of [`STUDIES`]).
    pub id: &'static str,
    /// Figures.
    pub figures: Vec<Figure>,
    /// `estimator,n,arc_deg,metric,value,crlb,trials,failed` rows, with the header.
    pub csv: String,
    /// What the data say, each with the thesis' claim where there is one.
    pub findings: Vec<String>,
    /// Markdown table(s) for the document.
    pub tables: String,
    /// Trials run.
    pub trials: u64,
}

fn trials(full: usize, scale: Real) -> usize {
    ((full as Real * scale).round() as usize).max(3)
}

/// A trial's generator: the same numbers whatever thread draws them.
fn rng(seed: u64, study: u64, n: usize, trial: usize) -> rand_xoshiro::Xoshiro256PlusPlus {
    let mut h = seed ^ 0x9E37_79B9_7F4A_7C15;
    for v in [study, n as u64, trial as u64] {
        h = (h ^ v).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h ^= h >> 31;
    }
    rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(h)
}

fn rms(v: &[Real]) -> Real {
    if v.is_empty() {
        return Real::NAN;
    }
    (v.iter().map(|x| x * x).sum::<Real>() / v.len() as Real).sqrt()
}

fn median(v: &[Real]) -> Real {
    if v.is_empty() {
        return Real::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(Real::total_cmp);
    s[s.len() / 2]
}

/// `a − b` in degrees, wrapped into (−180°, 180°].
fn wrap_deg(d: Real) -> Real {
    let w = d.rem_euclid(360.0);
    if w > 180.0 {
        w - 360.0
    } else {
        w
    }
}

fn random_normal(rng: &mut impl rand::Rng) -> Dir3 {
    loop {
        let v = Vector3::new(rng.gen::<Real>() - 0.5, rng.gen::<Real>() - 0.5, rng.gen::<Real>() - 0.5);
        if v.norm() > 0.05 && v.norm() <= 0.5 {
            return Dir3::new_normalize(v);
        }
    }
}

/// Accumulates the CSV and the lines.
struct Sink {
    csv: String,
    trials: u64,
}

impl Sink {
    fn new() -> Self {
        Self { csv: "estimator,n,arc_deg,metric,value,crlb,trials,failed\n".into(), trials: 0 }
    }
    #[allow(clippy::too_many_arguments)]
    fn row(
        &mut self,
        est: &str,
        n: usize,
        arc: Real,
        metric: &str,
        v: Real,
        crlb: Real,
        t: usize,
        failed: usize,
    ) {
        // RFC 4180: a name with a comma or a quote is quoted.
        let est =
            if est.contains([',', '"']) { format!("\"{}\"", est.replace('"', "\"\"")) } else { est.into() };
        let _ = writeln!(self.csv, "{est},{n},{arc},{metric},{v:.6},{crlb:.6},{t},{failed}");
    }
}

/// The value of a line at `x = n` (NaN when the line has no such point).
fn at(l: &[(Real, Real)], n: Real) -> Real {
    l.iter().find(|p| p.0 == n).map_or(Real::NAN, |p| p.1)
}

/// The first `n` of `ns` whose value is below `limit` and stays below for
/// every larger `n`.
fn first_below(points: &[(Real, Real)], limit: Real) -> Option<Real> {
    (0..points.len()).find(|&i| points[i..].iter().all(|(_, y)| *y < limit)).map(|i| points[i].0)
}

fn line(name: &str, points: Vec<(Real, Real)>, dashed: bool) -> Line {
    Line { name: name.into(), points, dashed }
}

/// Trials of one `n`, in parallel; `f` returns `None` for a refused fit.
fn run_trials<T: Send>(
    count: usize,
    tick: &(dyn Fn(u64) + Sync),
    f: impl Fn(usize) -> Option<T> + Sync,
) -> (Vec<T>, usize) {
    let out: Vec<Option<T>> = (0..count)
        .into_par_iter()
        .map(|t| {
            let r = f(t);
            tick(1);
            r
        })
        .collect();
    let failed = out.iter().filter(|o| o.is_none()).count();
    (out.into_iter().flatten().collect(), failed)
}

/// The work units of a study (trials), for a progress bar.
#[must_use]
pub fn work(id: &str, opts: &StudyOptions) -> u64 {
    let s = opts.scale;
    let n = match id {
        "circle_points" => CIRCLE_NS.len() * trials(2000, s),
        "cylinder_points" => CYL_NS.len() * (trials(500, s) + trials(30, s)),
        "partial_arcs" => ARCS.len() * (FLANGE_NS.len() * trials(1000, s) + BARREL_NS.len() * trials(400, s)),
        "real_geometry" => REAL_NS.len() * (trials(400, s) + 2 * trials(20, s)),
        "planning" => PLAN_TIPS.len() * PLAN_FLANGE.len() * PLAN_BARREL.len() * trials(400, s),
        _ => 0,
    };
    n as u64
}

/// Run study `id` (one of [`STUDIES`]); `tick` is told of every trial done.
/// `None` for an unknown id.
#[must_use]
pub fn run(id: &str, opts: &StudyOptions, tick: &(dyn Fn(u64) + Sync)) -> Option<Study> {
    Some(match id {
        "circle_points" => circle_points(opts, tick),
        "cylinder_points" => cylinder_points(opts, tick),
        "partial_arcs" => partial_arcs(opts, tick),
        "real_geometry" => real_geometry(opts, tick),
        "planning" => planning(opts, tick),
        _ => return None,
    })
}

const CIRCLE_NS: [usize; 16] = [3, 4, 5, 6, 8, 10, 12, 15, 20, 25, 30, 40, 50, 60, 80, 100];

/// §5.4, Fig. 5-12: a circle of radius 5 (the circle of Table 5-1) in a
/// random orientation, points uniform over the whole circumference.
fn circle_points(opts: &StudyOptions, tick: &(dyn Fn(u64) + Sync)) -> Study {
    let t = trials(2000, opts.scale);
    let radius = 5.0;
    let mut sink = Sink::new();
    let methods = [("Kasa (thesis)", CircleMethod::Kasa), ("Hyper (toolcal default)", CircleMethod::Hyper)];
    let mut rms_lines: Vec<Vec<(Real, Real)>> = vec![Vec::new(); 2];
    let mut mean_lines: Vec<Vec<(Real, Real)>> = vec![Vec::new(); 2];
    let mut median_lines: Vec<Vec<(Real, Real)>> = vec![Vec::new(); 2];
    let mut crlb = Vec::new();
    for &n in &CIRCLE_NS {
        let (errs, failed) = run_trials(t, tick, |k| {
            let mut g = rng(opts.seed, 1, n, k);
            let normal = random_normal(&mut g);
            let centre = Point3::new(3.0, 4.0, 0.0);
            let pts =
                cell::circle_points(&mut g, centre, normal, radius, n, Arc::full(), Noise::Isotropic(SIGMA));
            let e: Option<Vec<Real>> = methods
                .iter()
                .map(|(_, m)| {
                    let o = CircleOptions { method: *m, ..CircleOptions::default() };
                    fit_circle_3d(&pts, &o).ok().map(|f| (f.center - centre).norm())
                })
                .collect();
            e
        });
        let b = bounds::circle(n, SIGMA, radius, std::f64::consts::TAU).centre_3d;
        crlb.push((n as Real, b));
        for (j, (name, _)) in methods.iter().enumerate() {
            let v: Vec<Real> = errs.iter().map(|e| e[j]).collect();
            let (r, m, md) = (rms(&v), v.iter().sum::<Real>() / v.len().max(1) as Real, median(&v));
            rms_lines[j].push((n as Real, r));
            mean_lines[j].push((n as Real, m));
            median_lines[j].push((n as Real, md));
            sink.row(name, n, 360.0, "centre_rms_mm", r, b, t, failed);
            sink.row(name, n, 360.0, "centre_mean_mm", m, b, t, failed);
            sink.row(name, n, 360.0, "centre_median_mm", md, b, t, failed);
        }
        sink.trials += t as u64;
    }
    let mut lines = Vec::new();
    for (j, (name, _)) in methods.iter().enumerate() {
        lines.push(line(&format!("{name}: RMS"), rms_lines[j].clone(), false));
        lines.push(line(&format!("{name}: mean |e|"), mean_lines[j].clone(), false));
        if j == 0 {
            lines.push(line(&format!("{name}: median |e|"), median_lines[j].clone(), false));
        }
    }
    lines.push(line("Cramér-Rao bound (RMS)", crlb.clone(), true));
    let kasa_rms = first_below(&rms_lines[0], 0.05);
    let kasa_mean = first_below(&mean_lines[0], 0.05);
    let kasa_median = first_below(&median_lines[0], 0.05);
    let findings = vec![
        format!(
            "Kasa's 3-D centre error at 3 points: RMS {:.3} mm, mean {:.3}, median {:.3} (thesis: about 0.24); at 15 points: RMS {:.3}, mean {:.3}, median {:.3} (thesis: below 0.05). Three random points often bunch on one side of the circle, so the RMS at 3 is dominated by a few near-degenerate triples.",
            at(&rms_lines[0], 3.0), at(&mean_lines[0], 3.0), at(&median_lines[0], 3.0),
            at(&rms_lines[0], 15.0), at(&mean_lines[0], 15.0), at(&median_lines[0], 15.0)
        ),
        format!(
            "The error stays below 0.05 mm from {} points by the median, {} by the mean and {} by the RMS (thesis: 15 points suffice; it does not say which statistic it plotted).",
            kasa_median.map_or("no tested".into(), |n| format!("{n:.0}")),
            kasa_mean.map_or("no tested".into(), |n| format!("{n:.0}")),
            kasa_rms.map_or("no tested".into(), |n| format!("{n:.0}"))
        ),
        format!(
            "On a full circle Kasa and Hyper are the same to within {:.1}% from 10 points on, and both follow the Cramér-Rao bound (RMS/bound {:.2} and {:.2} at 15 points, {:.2} and {:.2} at 100): the number of points, not the method, sets the accuracy — the error falls as 1/√N, with no knee at 15.",
            rms_lines[0].iter().zip(&rms_lines[1]).filter(|(a, _)| a.0 >= 10.0).map(|(a, b)| ((a.1 - b.1) / b.1).abs() * 100.0).fold(0.0, Real::max),
            at(&rms_lines[0], 15.0) / at(&crlb, 15.0),
            at(&rms_lines[1], 15.0) / at(&crlb, 15.0),
            at(&rms_lines[0], 100.0) / at(&crlb, 100.0),
            at(&rms_lines[1], 100.0) / at(&crlb, 100.0)
        ),
    ];
    let mut tables =
        String::from("| N | Kasa RMS mm | Kasa mean mm | Hyper RMS mm | CRLB mm |\n|---|---|---|---|---|\n");
    for (i, &n) in CIRCLE_NS.iter().enumerate() {
        let _ = writeln!(
            tables,
            "| {n} | {:.4} | {:.4} | {:.4} | {:.4} |",
            rms_lines[0][i].1, mean_lines[0][i].1, rms_lines[1][i].1, crlb[i].1
        );
    }
    Study {
        id: "circle_points",
        figures: vec![Figure {
            id: "circle_points".into(),
            title: format!("Circle centre error vs points (R 5, σ {SIGMA}, full circle, {t} trials each)"),
            x_label: "points on the circle".into(),
            y_label: "3-D centre error (mm)".into(),
            lines,
        }],
        csv: sink.csv,
        findings,
        tables,
        trials: sink.trials,
    }
}

const CYL_NS: [usize; 15] = [5, 10, 20, 30, 50, 75, 100, 150, 200, 250, 300, 400, 500, 700, 1000];

/// Table 5-2's cylinder: axis through (2.608, 6.1245, 0), θ 30°, φ 20°,
/// radius 5, points over the axis range 0..5 and the whole circumference.
fn thesis_cylinder() -> ThesisCylinderParams {
    ThesisCylinderParams {
        x_mm: 2.608_024_92,
        y_mm: 6.124_546_04,
        radius_mm: 5.0,
        theta_deg: 30.0,
        phi_deg: 20.0,
    }
}

/// The signed distance residual of the thesis' parametrisation
/// `[x0, y0, r, θ, φ]` (mm, mm, mm, rad, rad).
fn thesis_residual(g: &[Real], p: &Point3) -> Real {
    let (t, f) = (g[3], g[4]);
    let w = Vector3::new(t.cos() * f.sin(), t.sin() * f.sin(), f.cos());
    let d = p.coords - Vector3::new(g[0], g[1], 0.0);
    (d - w * d.dot(&w)).norm() - g[2]
}

fn cylinder_points(opts: &StudyOptions, tick: &(dyn Fn(u64) + Sync)) -> Study {
    let (t_ls, t_ga) = (trials(500, opts.scale), trials(30, opts.scale));
    let truth = thesis_cylinder();
    let w = truth.axis_direction();
    let base = Point3::new(truth.x_mm, truth.y_mm, 0.0);
    let mid = base + w * 2.5;
    let axis = Dir3::new_normalize(w);
    let draw = |g: &mut rand_xoshiro::Xoshiro256PlusPlus, n: usize, noise: Noise| {
        cell::cylinder_points(g, mid, axis, truth.radius_mm, 5.0, n, Arc::full(), noise)
    };
    let sample = draw(&mut rng(opts.seed, 99, 0, 0), 20_000, Noise::None);
    let params =
        [truth.x_mm, truth.y_mm, truth.radius_mm, truth.theta_deg.to_radians(), truth.phi_deg.to_radians()];
    let mut sink = Sink::new();
    // Each estimator twice: every fit, and only the fits the χ² test of the
    // residuals against σ accepts (calibration::quality, what `calibrate`
    // and `fit --sigma` apply) — a wrong minimum must not pass silently.
    let names = [
        "GA (thesis: pop 500, 1000 gen, stall 1000)",
        "GA, fits passing the χ² gate",
        "LM (toolcal default)",
        "LM, fits passing the χ² gate",
    ];
    let metrics = ["RMSPE mm", "RMSOE deg", "radius RMS mm"];
    let mut lines: Vec<Vec<Vec<(Real, Real)>>> = vec![vec![Vec::new(); 3]; 4];
    let mut refused: Vec<[usize; 2]> = Vec::new();
    let mut crlb: Vec<Vec<(Real, Real)>> = vec![Vec::new(); 3];
    let gate = |rms_mm: Real, kept: usize| {
        crate::calibration::quality::residual_test(rms_mm, kept, 1, 5, SIGMA).passed
    };
    for &n in &CYL_NS {
        let errors = |p: &ThesisCylinderParams| -> [Real; 3] {
            let dp = ((p.x_mm - truth.x_mm).powi(2) + (p.y_mm - truth.y_mm).powi(2)).sqrt();
            let dt = wrap_deg(p.theta_deg - truth.theta_deg);
            let df = p.phi_deg - truth.phi_deg;
            [dp, ((dt * dt + df * df) / 2.0).sqrt(), p.radius_mm - truth.radius_mm]
        };
        let (ls, ls_failed) = run_trials(t_ls, tick, |k| {
            let pts = draw(&mut rng(opts.seed, 2, n, k), n, Noise::Isotropic(SIGMA));
            let f = fit_cylinder(&pts, &CylinderOptions::default()).ok()?;
            let ok = gate(f.residuals.rms, f.n_points - f.rejected.len());
            ThesisCylinderParams::from_cylinder(&f.cylinder()).map(|p| (errors(&p), ok))
        });
        let (ga, ga_failed) = run_trials(t_ga, tick, |k| {
            let pts = draw(&mut rng(opts.seed, 2, n, k), n, Noise::Isotropic(SIGMA));
            let mut o = ThesisGaOptions::default();
            o.ga.seed = opts.seed ^ (k as u64) << 20 ^ n as u64;
            let f = fit_cylinder_thesis_ga(&pts, &o, |_| {}).ok()?;
            let ok = gate(f.fit.residuals.rms, f.fit.n_points - f.fit.rejected.len());
            ThesisCylinderParams::from_cylinder(&f.fit.cylinder()).map(|p| (errors(&p), ok))
        });
        let cov = bounds::numeric(thesis_residual, &params, &sample, n, SIGMA);
        let b = cov.map_or([Real::NAN; 3], |c| {
            [
                (c[(0, 0)] + c[(1, 1)]).sqrt(),
                ((c[(3, 3)] + c[(4, 4)]) / 2.0).sqrt().to_degrees(),
                c[(2, 2)].sqrt(),
            ]
        });
        for m in 0..3 {
            crlb[m].push((n as Real, b[m]));
        }
        refused.push([ga.iter().filter(|e| !e.1).count(), ls.iter().filter(|e| !e.1).count()]);
        let series = [
            (&ga, ga_failed, t_ga, false),
            (&ga, ga_failed, t_ga, true),
            (&ls, ls_failed, t_ls, false),
            (&ls, ls_failed, t_ls, true),
        ];
        for (j, (res, failed, t, gated)) in series.into_iter().enumerate() {
            for m in 0..3 {
                let v: Vec<Real> = res.iter().filter(|e| !gated || e.1).map(|e| e.0[m]).collect();
                let r = rms(&v);
                lines[j][m].push((n as Real, r));
                let refused_here = if gated { res.iter().filter(|e| !e.1).count() } else { 0 };
                sink.row(names[j], n, 360.0, metrics[m], r, b[m], t, failed + refused_here);
            }
        }
        sink.trials += (t_ls + t_ga) as u64;
    }
    let mut figures = Vec::new();
    for (m, (fig, thesis)) in
        [("cylinder_rmspe", "Fig. 5-15"), ("cylinder_rmsoe", "Fig. 5-16"), ("cylinder_radius", "Fig. 5-17")]
            .iter()
            .enumerate()
    {
        let mut l: Vec<Line> = (0..4).map(|j| line(names[j], lines[j][m].clone(), false)).collect();
        l.push(line("Cramér-Rao bound", crlb[m].clone(), true));
        figures.push(Figure {
            id: (*fig).into(),
            title: format!("{} vs points ({thesis}; Table 5-2 cylinder, σ {SIGMA})", metrics[m]),
            x_label: "points on the cylinder".into(),
            y_label: metrics[m].into(),
            lines: l,
        });
    }
    let ratio = |j: usize, m: usize, n: Real| at(&lines[j][m], n) / at(&crlb[m], n);
    let below = |j: usize, m: usize, limit: Real| {
        first_below(&lines[j][m], limit).map_or("no tested count".into(), |n| format!("{n:.0} points"))
    };
    let idx = |n: usize| CYL_NS.iter().position(|&x| x == n).unwrap_or(0);
    let worst_ga = CYL_NS
        .iter()
        .enumerate()
        .filter(|(_, &n)| n >= 200)
        .map(|(i, &n)| (n, lines[0][0][i].1 / crlb[0][i].1))
        .fold((0, 0.0), |a, b| if b.1 > a.1 { b } else { a });
    let lm_refused_small: usize =
        CYL_NS.iter().zip(&refused).filter(|(&n, _)| n <= 75).map(|(_, r)| r[1]).sum();
    let lm_small = CYL_NS.iter().filter(|&&n| n <= 75).count() * t_ls;
    let lm_small_worst = CYL_NS
        .iter()
        .enumerate()
        .filter(|(_, &n)| (10..=75).contains(&n))
        .map(|(i, _)| lines[2][0][i].1 / crlb[0][i].1)
        .fold(0.0, Real::max);
    let findings = vec![
        format!(
            "RMSPE at 5 points: GA {:.3} mm (thesis 0.07); at 300: GA {:.4}, LM {:.4}, bound {:.4} mm. The thesis' 0.01 mm at 250–300 points is below the bound at 300 ({:.4} mm): no unbiased estimator reaches it at σ {SIGMA}; the bound itself falls below 0.01 mm only past the 1000 points tested ({:.4} mm at 1000).",
            at(&lines[0][0], 5.0), at(&lines[0][0], 300.0), at(&lines[2][0], 300.0), at(&crlb[0], 300.0),
            at(&crlb[0], 300.0), at(&crlb[0], 1000.0)
        ),
        format!(
            "RMSOE of the GA at 5 points {:.1}° (thesis above 30°), at 20 {:.1}° (thesis below 5°), at 200 {:.2}° (thesis below 1°); it stays below 1° from {} on, LM from {}, the bound from {}.",
            at(&lines[0][1], 5.0), at(&lines[0][1], 20.0), at(&lines[0][1], 200.0),
            below(0, 1, 1.0), below(2, 1, 1.0),
            first_below(&crlb[1], 1.0).map_or("no tested count".into(), |n| format!("{n:.0} points"))
        ),
        format!(
            "Radius RMS of the GA at 5 points {:.3} mm (thesis 0.2); below 0.02 mm from {} (thesis 250–300), LM from {}.",
            at(&lines[0][2], 5.0), below(0, 2, 0.02), below(2, 2, 0.02)
        ),
        format!(
            "At 300 points the GA is at {:.2}/{:.2}/{:.2} × the bound (position/orientation/radius) and LM at {:.2}/{:.2}/{:.2}. From 200 points up the GA's RMSPE is at most {:.1} × the bound (at {} points){}; {} of its fits there fail the χ² gate.",
            ratio(0, 0, 300.0), ratio(0, 1, 300.0), ratio(0, 2, 300.0),
            ratio(2, 0, 300.0), ratio(2, 1, 300.0), ratio(2, 2, 300.0),
            worst_ga.1, worst_ga.0,
            if worst_ga.1 > 2.0 {
                format!(": the GA at the thesis' settings is not reliable — some of its {t_ga} runs per count end in a wrong minimum")
            } else {
                String::new()
            },
            CYL_NS.iter().zip(&refused).filter(|(&n, _)| n >= 200).map(|(_, r)| r[0]).sum::<usize>()
        ),
        format!(
            "LM on this short cylinder (length = radius) below 100 points: RMSPE up to {:.1} × the bound ({:.2} mm at 30 points against {:.3}){}; the χ² gate refuses {lm_refused_small} of its {lm_small} fits at 5–75 points, and the fits it passes have RMSPE {:.3} mm at 30 and {:.4} at 100 (bound {:.4}).",
            lm_small_worst,
            lines[2][0][idx(30)].1, crlb[0][idx(30)].1,
            if lm_small_worst > 3.0 { ": some trials end in a wrong minimum" } else { "" },
            lines[3][0][idx(30)].1, lines[3][0][idx(100)].1, crlb[0][idx(100)].1
        ),
        format!(
            "Past 300 points the errors keep falling as 1/√N (bound {:.4} mm at 300, {:.4} at 1000): no point count drives them to zero; the count follows from the accuracy wanted.",
            at(&crlb[0], 300.0), at(&crlb[0], 1000.0)
        ),
    ];
    let mut tables = String::from(
        "| N | GA RMSPE mm | LM RMSPE mm | LM gated | bound | GA RMSOE ° | LM RMSOE ° | bound | GA radius mm | LM radius mm | bound | refused by the χ² gate GA / LM |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for (i, &n) in CYL_NS.iter().enumerate() {
        let _ = writeln!(
            tables,
            "| {n} | {:.4} | {:.4} | {:.4} | {:.4} | {:.3} | {:.3} | {:.3} | {:.4} | {:.4} | {:.4} | {}/{t_ga} · {}/{t_ls} |",
            lines[0][0][i].1,
            lines[2][0][i].1,
            lines[3][0][i].1,
            crlb[0][i].1,
            lines[0][1][i].1,
            lines[2][1][i].1,
            crlb[1][i].1,
            lines[0][2][i].1,
            lines[2][2][i].1,
            crlb[2][i].1,
            refused[i][0],
            refused[i][1]
        );
    }
    Study { id: "cylinder_points", figures, csv: sink.csv, findings, tables, trials: sink.trials }
}

const ARCS: [Real; 5] = [360.0, 180.0, 120.0, 90.0, 45.0];
const FLANGE_NS: [usize; 8] = [8, 15, 30, 58, 100, 200, 400, 800];
const BARREL_NS: [usize; 7] = [50, 100, 200, 300, 549, 1000, 2000];

/// The flange (R 63) and the barrel (r 17.44, L 150) of the real tool on
/// the arcs a digitizer reaches from one side, about 2 m from the camera.
fn partial_arcs(opts: &StudyOptions, tick: &(dyn Fn(u64) + Sync)) -> Study {
    let (tf, tb) = (trials(1000, opts.scale), trials(400, opts.scale));
    let mut sink = Sink::new();
    let mut flange_lines = Vec::new();
    let mut barrel_lines = Vec::new();
    let mut findings = Vec::new();
    let mut tables = String::from(
        "Flange centre (3-D) RMS / CRLB:\n\n| arc | N | Kasa | Hyper | CRLB mm |\n|---|---|---|---|---|\n",
    );
    let mut btable = String::from("\nBarrel (LM, toolcal default) RMS / CRLB:\n\n| arc | N | axis position | axis angle | radius | CRLB position mm |\n|---|---|---|---|---|---|\n");
    for &arc in &ARCS {
        let span = arc.to_radians();
        let centre = Point3::new(50.0, 6.0, -1800.0);
        let mut kasa = Vec::new();
        let mut hyper = Vec::new();
        for &n in &FLANGE_NS {
            let (errs, failed) = run_trials(tf, tick, |k| {
                let mut g = rng(opts.seed, 3, n * 1000 + arc as usize, k);
                let normal = Dir3::new_normalize(Vector3::new(0.02, -0.48, 0.87));
                let pts = cell::circle_points(
                    &mut g,
                    centre,
                    normal,
                    63.0,
                    n,
                    Arc::facing_origin(arc),
                    Noise::Isotropic(SIGMA),
                );
                let e: Option<Vec<Real>> = [CircleMethod::Kasa, CircleMethod::Hyper]
                    .iter()
                    .map(|m| {
                        let o = CircleOptions { method: *m, ..CircleOptions::default() };
                        fit_circle_3d(&pts, &o).ok().map(|f| (f.center - centre).norm())
                    })
                    .collect();
                e
            });
            let b = bounds::circle(n, SIGMA, 63.0, span).centre_3d;
            let rk = rms(&errs.iter().map(|e| e[0]).collect::<Vec<_>>());
            let rh = rms(&errs.iter().map(|e| e[1]).collect::<Vec<_>>());
            sink.row("Kasa", n, arc, "flange_centre_rms_mm", rk, b, tf, failed);
            sink.row("Hyper", n, arc, "flange_centre_rms_mm", rh, b, tf, failed);
            kasa.push((n as Real, rk / b));
            hyper.push((n as Real, rh / b));
            let _ = writeln!(tables, "| {arc:.0}° | {n} | {:.2} | {:.2} | {b:.4} |", rk / b, rh / b);
            sink.trials += tf as u64;
        }
        findings.push(format!(
            "Flange on a {arc:.0}° arc, centre RMS / bound: at 15 points Kasa {:.2}, Hyper {:.2}; at 58 (the thesis' count) Kasa {:.2}, Hyper {:.2}; at 800 Kasa {:.2}, Hyper {:.2}.",
            at(&kasa, 15.0), at(&hyper, 15.0), at(&kasa, 58.0), at(&hyper, 58.0), at(&kasa, 800.0), at(&hyper, 800.0)
        ));
        flange_lines.push(line(&format!("Kasa {arc:.0}°"), kasa, false));
        flange_lines.push(line(&format!("Hyper {arc:.0}°"), hyper, true));
        let mut pos = Vec::new();
        let mut ang = Vec::new();
        let axis = cell::direction(0.3, 0.7);
        let mid = Point3::new(40.0, -20.0, -1900.0);
        for &n in &BARREL_NS {
            let (errs, failed) = run_trials(tb, tick, |k| {
                let mut g = rng(opts.seed, 4, n * 1000 + arc as usize, k);
                let pts = cell::cylinder_points(
                    &mut g,
                    mid,
                    axis,
                    17.44,
                    150.0,
                    n,
                    Arc::facing_origin(arc),
                    Noise::Isotropic(SIGMA),
                );
                let f = fit_cylinder(&pts, &CylinderOptions::default()).ok()?.cylinder();
                let w = f.axis_direction.into_inner();
                let d = mid - f.axis_point;
                let off = (d - w * d.dot(&w)).norm();
                Some([off, line_angle(&w, &axis), f.radius - 17.44])
            });
            let b = bounds::cylinder(n, SIGMA, 150.0, span);
            let r = [0, 1, 2].map(|m| rms(&errs.iter().map(|e| e[m]).collect::<Vec<_>>()));
            sink.row("LM", n, arc, "barrel_position_rms_mm", r[0], b.position_mid, tb, failed);
            sink.row(
                "LM",
                n,
                arc,
                "barrel_angle_rms_deg",
                r[1].to_degrees(),
                b.angle.to_degrees(),
                tb,
                failed,
            );
            sink.row("LM", n, arc, "barrel_radius_rms_mm", r[2], b.radius, tb, failed);
            pos.push((n as Real, r[0] / b.position_mid));
            ang.push((n as Real, r[1] / b.angle));
            let _ = writeln!(
                btable,
                "| {arc:.0}° | {n} | {:.2} | {:.2} | {:.2} | {:.4} |",
                r[0] / b.position_mid,
                r[1] / b.angle,
                r[2] / b.radius,
                b.position_mid
            );
            sink.trials += tb as u64;
        }
        findings.push(format!(
            "Barrel on a {arc:.0}° arc, LM RMS / bound: axis position {:.2} at 50 points, {:.2} at 549, {:.2} at 2000; axis angle {:.2} at 549.",
            at(&pos, 50.0), at(&pos, 549.0), at(&pos, 2000.0), at(&ang, 549.0)
        ));
        barrel_lines.push(line(&format!("position {arc:.0}°"), pos, false));
        barrel_lines.push(line(&format!("angle {arc:.0}°"), ang, true));
    }
    tables.push_str(&btable);
    Study {
        id: "partial_arcs",
        figures: vec![
            Figure {
                id: "partial_arcs_flange".into(),
                title: format!(
                    "Flange centre RMS / Cramér-Rao bound on partial arcs (R 63, σ {SIGMA}, {tf} trials)"
                ),
                x_label: "points on the flange".into(),
                y_label: "centre RMS / bound".into(),
                lines: flange_lines,
            },
            Figure {
                id: "partial_arcs_barrel".into(),
                title: format!(
                    "Barrel axis RMS / Cramér-Rao bound on partial arcs (r 17.44, L 150, {tb} trials)"
                ),
                x_label: "points on the barrel".into(),
                y_label: "axis RMS / bound".into(),
                lines: barrel_lines,
            },
        ],
        csv: sink.csv,
        findings,
        tables,
        trials: sink.trials,
    }
}

const REAL_NS: [usize; 6] = [50, 100, 200, 300, 549, 1000];

/// §6.2: the barrel about 2 m from the camera with its axis 1° from the
/// camera's XY plane; the thesis GA in the data frame (§5.3) and in its
/// intermediate frame (§6.2), and the default LM.
fn real_geometry(opts: &StudyOptions, tick: &(dyn Fn(u64) + Sync)) -> Study {
    let (t_ls, t_ga) = (trials(400, opts.scale), trials(20, opts.scale));
    let axis = cell::direction(0.4, 1f64.to_radians());
    let mid = Point3::new(50.0, 6.0, -1950.0);
    let mut sink = Sink::new();
    let names = ["GA, data frame (§5.3)", "GA, intermediate frame (§6.2)", "LM (toolcal default)"];
    let mut ang: Vec<Vec<(Real, Real)>> = vec![Vec::new(); 3];
    let mut pos: Vec<Vec<(Real, Real)>> = vec![Vec::new(); 3];
    let mut crlb_a = Vec::new();
    let mut fails = [0usize; 3];
    let mut tables = String::from(
        "| N | estimator | axis angle RMS ° | axis position RMS mm | failed |\n|---|---|---|---|---|\n",
    );
    for &n in &REAL_NS {
        let b = bounds::cylinder(n, SIGMA, 150.0, std::f64::consts::TAU);
        crlb_a.push((n as Real, b.angle.to_degrees()));
        let err = |c: &crate::geometry::cylinder::Cylinder| {
            let w = c.axis_direction.into_inner();
            let d = mid - c.axis_point;
            [line_angle(&w, &axis).to_degrees(), (d - w * d.dot(&w)).norm()]
        };
        let points = |k: usize| {
            let mut g = rng(opts.seed, 5, n, k);
            cell::cylinder_points(&mut g, mid, axis, 17.44, 150.0, n, Arc::full(), Noise::Isotropic(SIGMA))
        };
        for j in 0..3 {
            let t = if j == 2 { t_ls } else { t_ga };
            let (res, failed) = run_trials(t, tick, |k| {
                let pts = points(k);
                let c = match j {
                    2 => fit_cylinder(&pts, &CylinderOptions::default()).ok()?.cylinder(),
                    _ => {
                        let mut o = ThesisGaOptions::default();
                        o.ga.seed = opts.seed ^ ((k as u64) << 20) ^ n as u64;
                        if j == 1 {
                            // The thesis used the flange frame's orientation (§6.2): its z
                            // is the tool axis to within the mounting error (about 1.2°).
                            let tilted =
                                crate::math::Rot3::from_axis_angle(&Vector3::x_axis(), 1.2f64.to_radians())
                                    * Vector3::z();
                            let r = crate::math::Rot3::rotation_between(&tilted, &axis.into_inner())
                                .unwrap_or_else(crate::math::Rot3::identity);
                            o.intermediate = Some(intermediate_frame(&pts, &r));
                        }
                        let f = fit_cylinder_thesis_ga(&pts, &o, |_| {}).ok()?;
                        if f.at_search_limit(&o).is_some() {
                            return None;
                        }
                        f.fit.cylinder()
                    }
                };
                Some(err(&c))
            });
            fails[j] += failed;
            let ra = rms(&res.iter().map(|e| e[0]).collect::<Vec<_>>());
            let rp = rms(&res.iter().map(|e| e[1]).collect::<Vec<_>>());
            ang[j].push((n as Real, ra));
            pos[j].push((n as Real, rp));
            sink.row(names[j], n, 360.0, "axis_angle_rms_deg", ra, b.angle.to_degrees(), t, failed);
            sink.row(names[j], n, 360.0, "axis_position_rms_mm", rp, b.position_mid, t, failed);
            let _ = writeln!(tables, "| {n} | {} | {ra:.4} | {rp:.4} | {failed}/{t} |", names[j]);
            sink.trials += t as u64;
        }
    }
    let findings = vec![
        format!(
            "At 549 points the axis angle RMS is {:.3}° for the GA in the data frame ({} of {} fits ended on the search box or were refused), {:.4}° in the intermediate frame and {:.4}° for LM, against a bound of {:.4}°.",
            at(&ang[0], 549.0), fails[0], REAL_NS.len() * t_ga, at(&ang[1], 549.0), at(&ang[2], 549.0), at(&crlb_a, 549.0)
        ),
        "The thesis' five-parameter model (axis through its z = 0 intercept) is ill-conditioned when the axis is nearly parallel to the camera's XY plane 2 m away (fitting.md §2.5): the intercept is metres away; the thesis moved the fit into an intermediate frame (§6.2), which is what makes the GA usable at all in the real cell.".into(),
    ];
    let mut lines = Vec::new();
    for j in 0..3 {
        lines.push(line(names[j], ang[j].clone(), false));
    }
    lines.push(line("Cramér-Rao bound", crlb_a, true));
    Study {
        id: "real_geometry",
        figures: vec![Figure {
            id: "real_geometry".into(),
            title: format!("Barrel axis angle at 2 m, axis 1° from XY (r 17.44, L 150, σ {SIGMA})"),
            x_label: "points on the barrel".into(),
            y_label: "axis angle RMS (deg)".into(),
            lines,
        }],
        csv: sink.csv,
        findings,
        tables,
        trials: sink.trials,
    }
}

const PLAN_FLANGE: [usize; 7] = [8, 15, 30, 58, 120, 250, 500];
const PLAN_BARREL: [usize; 6] = [50, 150, 300, 549, 1000, 2000];
const PLAN_TIPS: [usize; 2] = [5, 20];
/// The CAD nominal of the thesis' rivet gun (rapid/TcToolData.mod).
const NOMINAL: &str = "[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";

/// The whole calibration (the default LM identification) of the
/// thesis-like cell against its truth, for a grid of flange and barrel
/// point counts (5 tip digitizations, as §6.1).
fn planning(opts: &StudyOptions, tick: &(dyn Fn(u64) + Sync)) -> Study {
    let t = trials(400, opts.scale);
    let nominal = ToolData::parse(NOMINAL).expect("the nominal literal parses");
    let mut sink = Sink::new();
    let mut tcp_lines = Vec::new();
    let mut tables = String::new();
    let mut grid = Vec::new();
    let refusal = std::sync::Mutex::new(None::<String>);
    for &nt in &PLAN_TIPS {
        let _ = write!(
            tables,
            "\n{nt} tip digitizations — TCP error RMS mm (axis error RMS °) [reported 1σ TCP mm, mean]:\n\n| flange \\ barrel |"
        );
        for nb in PLAN_BARREL {
            let _ = write!(tables, " {nb} |");
        }
        tables.push_str("\n|---|");
        tables.push_str(&"---|".repeat(PLAN_BARREL.len()));
        tables.push('\n');
        for &nf in &PLAN_FLANGE {
            let _ = write!(tables, "| {nf} |");
            let mut l = Vec::new();
            for &nb in &PLAN_BARREL {
                let (res, failed) = run_trials(t, tick, |k| {
                    let mut scene = Scene::thesis_like();
                    scene.n_flange = nf;
                    scene.n_barrel = nb;
                    scene.n_tip = nt;
                    let mut g = rng(opts.seed, 6, (nt * 1000 + nf) * 10_000 + nb, k);
                    let m = scene.measure(&mut g);
                    let set = MeasurementSet {
                        flange_circle: &m.flange_circle,
                        flange_x_points: &m.flange_x_points,
                        barrel_cylinder: &m.barrel_cylinder,
                        tool_tip: Some(&m.tool_tip),
                        tool_roll: None,
                        sigma: Default::default(),
                    };
                    let c = match calibrate(&set, &nominal, &CalibrationSettings::default()) {
                        Ok(c) => c,
                        Err(e) => {
                            let mut r = refusal.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                            r.get_or_insert_with(|| format!("{nf} flange points: {e}"));
                            return None;
                        }
                    };
                    let truth = scene.flange_from_tool;
                    let tcp = (c.flange_from_tool.translation.vector - truth.translation.vector).norm();
                    let z = |i: &crate::math::Iso3| i.rotation * Vector3::z();
                    let axis = angle_between(&z(&c.flange_from_tool), &z(&truth)).to_degrees();
                    let sd = c.stddev[..3].iter().flatten().map(|s| s * s).sum::<Real>().sqrt();
                    Some([tcp, axis, sd])
                });
                let key = (nt * 1000 + nf) * 10_000 + nb;
                sink.trials += t as u64;
                if res.is_empty() {
                    sink.row("LM calibration", key, 360.0, "tcp_rms_mm", Real::NAN, Real::NAN, t, failed);
                    tables.push_str(" refused |");
                    continue;
                }
                let r = [0, 1].map(|m| rms(&res.iter().map(|e| e[m]).collect::<Vec<_>>()));
                let reported = res.iter().map(|e| e[2]).sum::<Real>() / res.len() as Real;
                sink.row("LM calibration", key, 360.0, "tcp_rms_mm", r[0], reported, t, failed);
                sink.row("LM calibration", key, 360.0, "axis_rms_deg", r[1], Real::NAN, t, failed);
                let _ = write!(tables, " {:.3} ({:.3}°) [{reported:.3}] |", r[0], r[1]);
                l.push((nb as Real, r[0]));
                grid.push((nt, nf, nb, r[0], r[1], reported, failed));
            }
            tables.push('\n');
            if !l.is_empty() {
                tcp_lines.push(line(&format!("{nf} flange, {nt} tip"), l, nt != PLAN_TIPS[0]));
            }
        }
    }
    let cheapest = |limit: Real, tips: usize| {
        grid.iter().filter(|g| g.0 == tips && g.3 <= limit && g.6 == 0).min_by_key(|g| g.1 + g.2).map_or_else(
            || format!("no tested combination reaches {limit} mm"),
            |g| format!("{} flange and {} barrel points ({:.3} mm, axis {:.3}°)", g.1, g.2, g.3, g.4),
        )
    };
    let honest =
        grid.iter().map(|g| g.3 / g.5).fold((Real::MAX, 0.0), |(a, b), r| (a.min(r), Real::max(b, r)));
    let under: Vec<String> =
        grid.iter().filter(|g| g.3 / g.5 > 1.2).map(|g| format!("{}/{}/{}", g.1, g.2, g.0)).collect();
    let cell = |nt: usize, nf: usize, nb: usize| {
        grid.iter().find(|g| (g.0, g.1, g.2) == (nt, nf, nb)).map_or(Real::NAN, |g| g.3)
    };
    let (t0, t1) = (PLAN_TIPS[0], PLAN_TIPS[1]);
    let mut findings = vec![];
    for &nt in &PLAN_TIPS {
        findings.push(format!(
            "With {nt} tip digitizations: for 0.1 mm RMS at the TCP the fewest points tested are {}; for 0.2 mm, {}.",
            cheapest(0.1, nt),
            cheapest(0.2, nt)
        ));
    }
    findings.push(format!(
        "The flange count sets the TCP error (its normal tilts the {:.0} mm lever to the TCP): with {t0} tips, at 549 barrel points, {:.3} mm at 15 flange points, {:.3} at 58, {:.3} at 250, {:.3} at 500; the barrel count hardly changes it ({:.3}–{:.3} mm at 58 flange points over 50–2000 barrel points) but sets the axis error. At 500 flange points {t1} tips instead of {t0} take the TCP from {:.3} to {:.3} mm.",
        Scene::thesis_like().flange_from_tool.translation.vector.norm(),
        cell(t0, 15, 549), cell(t0, 58, 549), cell(t0, 250, 549), cell(t0, 500, 549),
        PLAN_BARREL.iter().map(|&b| cell(t0, 58, b)).fold(Real::MAX, Real::min),
        PLAN_BARREL.iter().map(|&b| cell(t0, 58, b)).fold(0.0, Real::max),
        cell(t0, 500, 549), cell(t1, 500, 549)
    ));
    findings.push(format!(
        "Observed TCP RMS / reported 1σ (the root-sum-square of the three TCP sds, averaged over trials) ranges {:.2}–{:.2} across the grid (1.0 = the reported σ is right; above 1 it would be too small){}.",
        honest.0,
        honest.1,
        if under.is_empty() {
            String::new()
        } else {
            format!("; above 1.2 at flange/barrel/tips {}", under.join(", "))
        }
    ));
    if let Some(r) = refusal.into_inner().unwrap_or_else(std::sync::PoisonError::into_inner) {
        findings.push(format!("Refused by the calibration (the whole row): {r}."));
    }
    Study {
        id: "planning",
        figures: vec![Figure {
            id: "planning".into(),
            title: format!(
                "Tool TCP error vs barrel points (thesis cell, σ {SIGMA}, {t} trials; dashed: {t1} tips)"
            ),
            x_label: "points on the barrel".into(),
            y_label: "TCP RMS error (mm)".into(),
            lines: tcp_lines,
        }],
        csv: sink.csv,
        findings,
        tables,
        trials: sink.trials,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Three 10-point trials of the study's short cylinder (Table 5-2:
    /// length = radius = 5 mm) whose screened start ended in a wrong
    /// minimum 64–78° off the axis, refused by the χ² gate: the full
    /// multi-start finds the minimum the gate passes, near the true axis.
    #[test]
    fn the_short_cylinders_wrong_minima_of_the_study_are_found_right() {
        let truth = thesis_cylinder();
        let axis = Dir3::new_normalize(truth.axis_direction());
        let mid = Point3::new(truth.x_mm, truth.y_mm, 0.0) + truth.axis_direction() * 2.5;
        for k in [275, 403, 483] {
            let mut g = rng(2015, 2, 10, k);
            let pts =
                cell::cylinder_points(&mut g, mid, axis, 5.0, 5.0, 10, Arc::full(), Noise::Isotropic(SIGMA));
            let f = fit_cylinder(&pts, &CylinderOptions::default()).unwrap();
            let t = crate::calibration::quality::residual_test(f.residuals.rms, 10, 1, 5, SIGMA);
            assert!(t.passed, "trial {k}: rms {} refused", f.residuals.rms);
            let off = line_angle(&f.axis_direction, &axis).to_degrees();
            assert!(off < 20.0, "trial {k}: axis {off:.1}° off");
        }
    }

    #[test]
    fn a_quick_circle_study_is_reproducible_and_near_the_bound() {
        let o = StudyOptions { seed: 3, scale: 0.05 };
        let a = run("circle_points", &o, &|_| {}).unwrap();
        let b = run("circle_points", &o, &|_| {}).unwrap();
        assert_eq!(a.csv, b.csv, "seeded: the same numbers on every run");
        // 100 trials at 100 points: the RMS is known to about ±7%.
        let hyper = &a.figures[0].lines[3].points;
        let crlb = &a.figures[0].lines[5].points;
        let (h, c) = (hyper.last().unwrap().1, crlb.last().unwrap().1);
        assert!((0.8..1.25).contains(&(h / c)), "Hyper at 100 points: {h} vs bound {c}");
        assert!(svg_has_lines(&plot::svg(&a.figures[0])));
        assert!(run("nope", &o, &|_| {}).is_none());
    }

    fn svg_has_lines(s: &str) -> bool {
        s.starts_with("<svg") && s.matches("<polyline").count() >= 5
    }
}
