//! `toolcal fit plane|circle|cylinder FILE`.

use super::points::{read_point_file, PointFileArgs};
use super::{xyz, Failure, InputContext, Outcome};
use anyhow::anyhow;
use clap::{Args, ValueEnum};
use serde_json::json;
use std::io::IsTerminal as _;
use std::path::PathBuf;
use toolcal::geometry::circle::{
    fit_circle_3d_weighted, CircleFit, CircleMethod, CircleOptions, SensorNoise,
};
use toolcal::geometry::cylinder::{
    fit_cylinder_thesis_ga, fit_cylinder_weighted, intermediate_frame, CylinderFit, CylinderInit,
    CylinderOptions, ThesisGaOptions,
};
use toolcal::geometry::plane::{fit_plane, PlaneFit};
use toolcal::geometry::{FitOptions, FitWarning, NoiseModel, RobustLossOption};
use toolcal::math::{rotation_from_axes, sorted_symmetric_eigen, Point3};
use toolcal::optimize::ga::GaSettings;
use toolcal::optimize::lm::RobustLoss;

#[derive(Debug, Clone, Copy, ValueEnum)]
pub(crate) enum Shape {
    Plane,
    Circle,
    Cylinder,
}

#[derive(Debug, Args)]
pub(crate) struct FitArgs {
    /// The shape to fit.
    shape: Shape,
    /// Point file: csv, text, named, pts, ply or e57 (`toolcal points`
    /// says what it gives). Points with their own σ are weighed by 1/σ.
    file: PathBuf,
    #[command(flatten)]
    read: PointFileArgs,
    /// Circle: kasa|pratt|taubin|hyper|lm|lm3d (default hyper).
    /// Cylinder: lm|ga|ga-intermediate (default lm).
    #[arg(long)]
    method: Option<String>,
    /// Print one JSON object instead of the report.
    #[arg(long)]
    json: bool,
    /// Robust loss: tukey, huber, or tukey:C / huber:K with a threshold in
    /// robust standard deviations.
    #[arg(long)]
    robust: Option<String>,
    /// Sensor σ in mm for the covariance (default: from the residuals).
    #[arg(long)]
    sigma: Option<f64>,
    /// Circle lm3d: σ across the line of sight to the sensor at the origin, mm.
    #[arg(long, requires = "depth_sigma")]
    lateral_sigma: Option<f64>,
    /// Circle lm3d: σ along the line of sight, mm.
    #[arg(long, requires = "lateral_sigma")]
    depth_sigma: Option<f64>,
    /// Cylinder lm start: auto|pca|search.
    #[arg(long, default_value = "auto")]
    init: String,
    /// GA: seed of the random number generator.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// GA: population size (thesis: 500).
    #[arg(long, default_value_t = 500)]
    population: usize,
    /// GA: generations (thesis: 1000).
    #[arg(long, default_value_t = 1000)]
    generations: usize,
    /// Time the fit in-process: repeat it N times on the parsed points and
    /// report the median, minimum and mean time per fit (not the GA).
    #[arg(long, value_name = "N")]
    repeat: Option<usize>,
}

fn parse_robust(s: Option<&str>) -> Result<RobustLoss, Failure> {
    let Some(s) = s else {
        return Ok(RobustLoss::None);
    };
    let (name, value) = match s.split_once(':') {
        Some((n, v)) => (n, Some(v)),
        None => (s, None),
    };
    let value = value
        .map(|v| v.parse::<f64>().ok().filter(|x| x.is_finite() && *x > 0.0).ok_or(v))
        .transpose()
        .map_err(|v| Failure::Usage(anyhow!("--robust threshold {v:?} is not a positive number")))?;
    match name {
        "tukey" => Ok(RobustLoss::Tukey { c: value.unwrap_or(4.685) }),
        "huber" => Ok(RobustLoss::Huber { k: value.unwrap_or(1.345) }),
        "none" => Ok(RobustLoss::None),
        other => Err(Failure::Usage(anyhow!("unknown robust loss {other:?}; expected tukey, huber or none"))),
    }
}

pub(crate) fn run(args: &FitArgs) -> Result<Outcome, Failure> {
    let path = args.file.display().to_string();
    let set = read_point_file(&args.file, &args.read)?;
    let sig = set.sigma_mm.as_deref();
    for w in &set.warnings {
        eprintln!("warning: {path}: {w}");
    }
    let noise = match args.sigma {
        Some(s) if s.is_finite() && s > 0.0 => NoiseModel::Sensor { sigma_mm: s },
        Some(s) => return Err(Failure::Usage(anyhow!("--sigma {s} must be a positive number of mm"))),
        None => NoiseModel::FromResiduals,
    };
    let fit_options = FitOptions { robust: RobustLossOption(parse_robust(args.robust.as_deref())?), noise };
    let pts = &set.points;
    let context = || format!("fitting {path}");
    if args.repeat == Some(0) {
        return Err(Failure::Usage(anyhow!("--repeat must be at least 1")));
    }
    if args.repeat.is_some() && matches!(args.method.as_deref(), Some("ga" | "ga-intermediate")) {
        return Err(Failure::Usage(anyhow!("--repeat times the least-squares fits, not the GA")));
    }
    let mut timed: Option<Timing> = None;
    let value = match args.shape {
        Shape::Plane => {
            let f = fit_plane(pts, noise).input(context)?;
            timed = args.repeat.map(|n| {
                time_fit(n, || {
                    let _ = std::hint::black_box(fit_plane(std::hint::black_box(pts), noise));
                })
            });
            gate(args, &path, "plane", f.residuals.rms, pts.len(), 1, 3)?;
            report_plane(&f, &path, args.json)
        }
        Shape::Circle => {
            let method = CircleMethod::parse(args.method.as_deref().unwrap_or("hyper"))
                .map_err(|e| Failure::Usage(e.into()))?;
            let sensor = match (args.lateral_sigma, args.depth_sigma) {
                (Some(lateral_mm), Some(depth_mm)) if lateral_mm > 0.0 && depth_mm > 0.0 => {
                    SensorNoise::LineOfSight { sensor_origin: [0.0; 3], lateral_mm, depth_mm }
                }
                (None, None) => SensorNoise::Isotropic,
                _ => {
                    return Err(Failure::Usage(anyhow!("--lateral-sigma and --depth-sigma must be positive")))
                }
            };
            let opts = CircleOptions { method, fit: fit_options, sensor, ..Default::default() };
            let f = fit_circle_3d_weighted(pts, sig, &opts).input(context)?;
            timed = args.repeat.map(|n| {
                time_fit(n, || {
                    let _ =
                        std::hint::black_box(fit_circle_3d_weighted(std::hint::black_box(pts), sig, &opts));
                })
            });
            if matches!(opts.sensor, SensorNoise::Isotropic) {
                // The residual is the distance from the circle: two components.
                gate(args, &path, "circle", f.residuals.test_rms(), f.n_points - f.rejected.len(), 2, 6)?;
            }
            report_circle(&f, &path, args.json)
        }
        Shape::Cylinder => {
            let f = match args.method.as_deref().unwrap_or("lm") {
                "lm" => {
                    let init = match args.init.as_str() {
                        "auto" => CylinderInit::Auto,
                        "pca" => CylinderInit::Pca,
                        "search" => CylinderInit::Search,
                        other => {
                            return Err(Failure::Usage(anyhow!(
                                "unknown --init {other:?}; expected auto, pca or search"
                            )))
                        }
                    };
                    let opts = CylinderOptions { fit: fit_options, init, direction_hint: None };
                    let f = fit_cylinder_weighted(pts, sig, &opts).input(context)?;
                    timed = args.repeat.map(|n| {
                        time_fit(n, || {
                            let _ = std::hint::black_box(fit_cylinder_weighted(
                                std::hint::black_box(pts),
                                sig,
                                &opts,
                            ));
                        })
                    });
                    f
                }
                m @ ("ga" | "ga-intermediate") => {
                    let ga = GaSettings {
                        population: args.population,
                        generations: args.generations,
                        stall_generations: args.generations,
                        seed: args.seed,
                        ..GaSettings::default()
                    };
                    // Without a flange frame, the intermediate frame's z is the
                    // points' principal direction (the thesis used the flange's).
                    let intermediate = (m == "ga-intermediate").then(|| {
                        let c = toolcal::math::centroid(pts);
                        let (_, v) = sorted_symmetric_eigen(&toolcal::math::scatter(pts, &c));
                        let z = v[2];
                        let x = v[1];
                        intermediate_frame(pts, &rotation_from_axes(&x, &z.cross(&x), &z))
                    });
                    let opts = ThesisGaOptions { ga, intermediate, ..Default::default() };
                    let progress = std::io::stderr().is_terminal() && !args.json;
                    let total = args.generations;
                    let r = fit_cylinder_thesis_ga(pts, &opts, |g| {
                        if progress && (g.generation % 10 == 0 || g.generation == total) {
                            let done = g.generation * 40 / total.max(1);
                            eprint!(
                                "\rGA [{:<40}] {}/{} best {:.6e}",
                                "#".repeat(done),
                                g.generation,
                                total,
                                g.best
                            );
                        }
                    })
                    .input(context)?;
                    if progress {
                        eprintln!();
                    }
                    eprintln!(
                        "thesis parameters (GA frame): x {:.6} mm, y {:.6} mm, r {:.6} mm, θ {:.6}°, φ {:.6}°, fitness {:.6e}",
                        r.params.x_mm, r.params.y_mm, r.params.radius_mm, r.params.theta_deg, r.params.phi_deg, r.fitness
                    );
                    if let Some((name, v, lo, hi)) = r.at_search_limit(&opts) {
                        return Err(Failure::Quality(anyhow!(
                            "{path}: the GA's {name} = {v:.3} mm is at its search limit [{lo}, {hi}] mm: the search \
                             failed (rms {:.3} mm); use --method lm",
                            r.fit.residuals.rms
                        )));
                    }
                    let mut fit = r.fit;
                    // Honour --sigma: the covariance uses the larger of the
                    // declared σ² and the a-posteriori σ̂² (as every fit does).
                    if let Some(s) = args.sigma {
                        let k = (s * s).max(fit.sigma2) / fit.sigma2.max(f64::MIN_POSITIVE);
                        let c = &mut fit.covariance;
                        c.matrix = c.matrix.map(|r| r.map(|x| x * k));
                        c.axis_direction = c.axis_direction.map(|r| r.map(|x| x * k));
                        c.axis_point = c.axis_point.map(|r| r.map(|x| x * k));
                        c.radius *= k;
                        fit.sigma2 = (s * s).max(fit.sigma2);
                    }
                    fit
                }
                other => {
                    return Err(Failure::Usage(anyhow!(
                        "unknown cylinder method {other:?}; expected lm, ga or ga-intermediate"
                    )))
                }
            };
            gate(args, &path, "cylinder", f.residuals.test_rms(), f.n_points - f.rejected.len(), 1, 5)?;
            report_cylinder(&f, &path, args.json)
        }
    };
    match (value, timed) {
        (Some(mut v), t) => {
            if let Some(t) = t {
                v["timing"] = json!(t);
            }
            println!("{}", serde_json::to_string_pretty(&v).map_err(anyhow::Error::from)?);
        }
        (None, Some(t)) => println!(
            "  timing: {} fits in-process, median {:.1} µs, min {:.1} µs, mean {:.1} µs per fit",
            t.repeat, t.median_us, t.min_us, t.mean_us
        ),
        (None, None) => {}
    }
    Ok(Outcome::Success)
}

/// Time per fit of `--repeat N`, µs.
#[derive(Debug, Clone, Copy, serde::Serialize)]
struct Timing {
    repeat: usize,
    median_us: f64,
    min_us: f64,
    mean_us: f64,
}

/// Untimed fits before the timed ones: caches and branch predictors warm,
/// as a criterion warm-up does, so that a short run (200 fits of 25 µs are
/// 5 ms) times the steady state the in-process peers are timed in. (It did
/// not explain the slower first data sets of the peers runs: those stayed,
/// with the VM's phases.)
const WARM_UP: std::time::Duration = std::time::Duration::from_millis(50);

/// Run `fit` `n` times on the already-parsed points (parsing and printing
/// are not timed) and summarise the wall time of each call,
/// after [`WARM_UP`] of untimed ones (at least one).
fn time_fit(n: usize, mut fit: impl FnMut()) -> Timing {
    let start = std::time::Instant::now();
    fit();
    while start.elapsed() < WARM_UP {
        fit();
    }
    let mut t: Vec<f64> = (0..n)
        .map(|_| {
            let s = std::time::Instant::now();
            fit();
            s.elapsed().as_secs_f64() * 1e6
        })
        .collect();
    t.sort_by(f64::total_cmp);
    Timing { repeat: n, median_us: t[n / 2], min_us: t[0], mean_us: t.iter().sum::<f64>() / n as f64 }
}

/// With `--sigma`: the χ² test of the residuals against it
/// (`calibration::quality`); refused with exit 8 beyond the gate.
fn gate(
    args: &FitArgs,
    path: &str,
    shape: &str,
    rms: f64,
    kept: usize,
    rows: usize,
    params: usize,
) -> Result<(), Failure> {
    let Some(sigma) = args.sigma else { return Ok(()) };
    let t = toolcal::calibration::quality::residual_test(rms, kept, rows, params, sigma);
    if t.passed {
        return Ok(());
    }
    Err(Failure::Quality(anyhow!(
        "{path}: {shape} residual rms {rms:.4} mm is {:.2}× the declared σ {sigma} mm (χ² {:.0} on {} degrees of \
         freedom, limit {:.0}): stray points (try --robust tukey), a σ declared too small, the wrong shape, or a \
         failed fit",
        t.ratio, t.chi2, t.dof, t.upper
    )))
}

fn print_warnings(warnings: &[FitWarning]) {
    for w in warnings {
        println!("  warning: {w}");
    }
}

fn p3(p: &Point3) -> [f64; 3] {
    [p.x, p.y, p.z]
}

fn sd_diag(m: &[[f64; 3]; 3]) -> [f64; 3] {
    [m[0][0].max(0.0).sqrt(), m[1][1].max(0.0).sqrt(), m[2][2].max(0.0).sqrt()]
}

fn report_plane(f: &PlaneFit, path: &str, json: bool) -> Option<serde_json::Value> {
    if json {
        return Some(json!({
            "file": path,
            "point": p3(&f.point),
            "normal": xyz(&f.normal),
            "rms": f.residuals.rms,
            "max_residual": f.residuals.max_abs,
            "n_points": f.n_points,
            "residuals": f.residuals.per_point,
            "covariance": {
                "normal": toolcal::math::matrix3_rows(&f.normal_covariance),
                "offset": f.offset_variance,
                "sigma": f.sigma2.sqrt(),
            },
            "method": "tls",
            "warnings": f.warnings,
        }));
    }
    println!("plane fit (orthogonal least squares) of {} points from {path}", f.n_points);
    println!("  point    {:>12.4} {:>12.4} {:>12.4} mm (centroid)", f.point.x, f.point.y, f.point.z);
    println!("  normal   {:>12.8} {:>12.8} {:>12.8}", f.normal.x, f.normal.y, f.normal.z);
    println!("  rms {:.4} mm, max {:.4} mm", f.residuals.rms, f.residuals.max_abs);
    print_warnings(&f.warnings);
    None
}

fn report_circle(f: &CircleFit, path: &str, json: bool) -> Option<serde_json::Value> {
    if json {
        return Some(json!({
            "file": path,
            "center": p3(&f.center),
            "normal": xyz(&f.normal),
            "radius": f.radius,
            "radius_sd": f.radius_sd(),
            "rms": f.residuals.rms,
            "max_residual": f.residuals.max_abs,
            "n_points": f.n_points,
            "arc_deg": f.arc_deg,
            "rejected": f.rejected.iter().map(|r| r.index).collect::<Vec<_>>(),
            "rejections": f.rejected,
            "residuals": f.residuals.per_point,
            "covariance": f.covariance,
            "sigma": f.sigma2.sqrt(),
            "method": f.method,
            "warnings": f.warnings,
        }));
    }
    let sc = sd_diag(&f.covariance.center);
    println!("circle fit ({}) of {} points from {path}", f.method, f.n_points);
    println!(
        "  centre   {:>12.4} {:>12.4} {:>12.4} mm  (1σ {:.4} {:.4} {:.4})",
        f.center.x, f.center.y, f.center.z, sc[0], sc[1], sc[2]
    );
    println!("  normal   {:>12.8} {:>12.8} {:>12.8}", f.normal.x, f.normal.y, f.normal.z);
    println!("  radius   {:.4} ± {:.4} mm (1σ)", f.radius, f.radius_sd());
    println!(
        "  rms {:.4} mm, max {:.4} mm, arc {:.1}°, {} rejected",
        f.residuals.rms,
        f.residuals.max_abs,
        f.arc_deg,
        f.rejected.len()
    );
    print_warnings(&f.warnings);
    None
}

fn report_cylinder(f: &CylinderFit, path: &str, json: bool) -> Option<serde_json::Value> {
    if json {
        return Some(json!({
            "file": path,
            "axis_point": p3(&f.axis_point),
            "axis_direction": xyz(&f.axis_direction),
            "radius": f.radius,
            "radius_sd": f.radius_sd(),
            "axial_extent": f.axial_extent,
            "rms": f.residuals.rms,
            "max_residual": f.residuals.max_abs,
            "n_points": f.n_points,
            "arc_deg": f.arc_deg,
            "iterations": f.iterations,
            "rejected": f.rejected.iter().map(|r| r.index).collect::<Vec<_>>(),
            "rejections": f.rejected,
            "residuals": f.residuals.per_point,
            "covariance": f.covariance,
            "sigma": f.sigma2.sqrt(),
            "method": f.method,
            "warnings": f.warnings,
        }));
    }
    let sp = sd_diag(&f.covariance.axis_point);
    let m = &f.covariance.matrix;
    let tilt_sd = (m[0][0] + m[1][1]).max(0.0).sqrt().to_degrees();
    println!("cylinder fit ({}) of {} points from {path}", f.method, f.n_points);
    println!(
        "  axis point {:>12.4} {:>12.4} {:>12.4} mm  (1σ {:.4} {:.4} {:.4}; closest to the centroid)",
        f.axis_point.x, f.axis_point.y, f.axis_point.z, sp[0], sp[1], sp[2]
    );
    println!(
        "  direction  {:>12.8} {:>12.8} {:>12.8}  (1σ {:.4}°)",
        f.axis_direction.x, f.axis_direction.y, f.axis_direction.z, tilt_sd
    );
    println!("  radius     {:.4} ± {:.4} mm (1σ)", f.radius, f.radius_sd());
    println!("  extent     {:.2} .. {:.2} mm along the axis", f.axial_extent[0], f.axial_extent[1]);
    println!(
        "  rms {:.4} mm, max {:.4} mm, arc {:.1}°, {} rejected, {} iterations",
        f.residuals.rms,
        f.residuals.max_abs,
        f.arc_deg,
        f.rejected.len(),
        f.iterations
    );
    print_warnings(&f.warnings);
    None
}
