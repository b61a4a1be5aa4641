//! Behaviour of the fits beyond accuracy: robustness to stray points, rigid
//! motion invariance, warnings for suspicious input.

use crate::util::{rms, rng};
use proptest::prelude::*;
use toolcal::cell::{self, Arc, Noise};
use toolcal::geometry::circle::{fit_circle_3d, CircleMethod, CircleOptions, SensorNoise};
use toolcal::geometry::cylinder::{fit_cylinder, CylinderOptions};
use toolcal::geometry::{FitOptions, FitWarning, RobustLossOption};
use toolcal::math::{line_angle, Dir3, Iso3, Point3, PoseXyzEulerDeg, Vector3};
use toolcal::optimize::lm::RobustLoss;

fn tukey() -> FitOptions {
    FitOptions { robust: RobustLossOption(RobustLoss::Tukey { c: 4.685 }), ..Default::default() }
}

/// Stray digitized points (the probe slipped off the barrel) are rejected by
/// the Tukey loss, reported by index with their residual, and the fit
/// matches the clean one.
#[test]
fn tukey_rejects_stray_points_on_a_cylinder() {
    let axis = cell::direction(0.3, 0.2);
    let mid = Point3::new(100.0, 200.0, 1900.0);
    let mut pts =
        cell::cylinder_points(&mut rng(5), mid, axis, 17.44, 150.0, 549, Arc::full(), Noise::Isotropic(0.1));
    let clean = fit_cylinder(&pts, &CylinderOptions::default()).unwrap();
    let strays = [10usize, 200, 333, 480];
    for (k, &i) in strays.iter().enumerate() {
        pts[i] += Vector3::new(3.0 + k as f64, -2.0, 4.0);
    }
    let plain = fit_cylinder(&pts, &CylinderOptions::default()).unwrap();
    let robust = fit_cylinder(&pts, &CylinderOptions { fit: tukey(), ..Default::default() }).unwrap();
    let rejected: Vec<usize> = robust.rejected.iter().map(|r| r.index).collect();
    assert_eq!(rejected, strays);
    assert!(robust.rejected.iter().all(|r| r.residual_mm.abs() > r.threshold_mm));
    assert!(robust.warnings.contains(&FitWarning::RejectedPoints { count: 4 }));
    assert!((robust.radius - clean.radius).abs() < 0.002, "{} vs {}", robust.radius, clean.radius);
    let turned = line_angle(&robust.axis_direction, &clean.axis_direction).to_degrees();
    assert!(turned < 0.005, "{turned}° (the axis 1σ is 0.011°)");
    assert!(plain.residuals.rms > robust.residuals.rms, "stray points inflate the plain fit");
    assert_eq!(robust.method, "lm(tukey)");
}

#[test]
fn tukey_rejects_stray_points_on_a_circle() {
    let n = Dir3::new_normalize(Vector3::new(0.1, 0.2, -1.0));
    let c = Point3::new(50.0, 6.0, -1800.0);
    let mut pts = cell::circle_points(&mut rng(6), c, n, 63.0, 58, Arc::full(), Noise::Isotropic(0.1));
    pts[3] += Vector3::new(2.0, 2.0, 0.0);
    pts[40] += n.into_inner() * 3.0;
    for method in [CircleMethod::Hyper, CircleMethod::Lm, CircleMethod::Lm3d] {
        let f = fit_circle_3d(&pts, &CircleOptions { method, fit: tukey(), ..Default::default() }).unwrap();
        let idx: Vec<usize> = f.rejected.iter().map(|r| r.index).collect();
        assert_eq!(idx, vec![3, 40], "{method:?}: {:?}", f.rejected);
        assert!((f.center - c).norm() < 0.1, "{method:?}");
    }
}

/// The joint 3-D LM with the line-of-sight noise model reaches the
/// Cramér-Rao bound of the anisotropic model (computed numerically below:
/// per point the whitened Jacobian with the foot-point angle profiled out),
/// where the isotropic pipeline does not — the reason the option exists.
#[test]
fn line_of_sight_weights_reach_the_anisotropic_bound() {
    use nalgebra::{SMatrix, SVector};
    let n = Dir3::new_normalize(Vector3::new(0.6, 0.0, -0.8));
    let c = Point3::new(0.0, 0.0, -1800.0);
    let (r, npts, lateral, depth) = (63.0, 58usize, 0.05, 0.5);
    // Expected Fisher information over a uniform angle (fine grid).
    let (u, v) = toolcal::math::perpendicular_basis(&n);
    let mut fisher = SMatrix::<f64, 6, 6>::zeros();
    let grid = 3600;
    for k in 0..grid {
        let t = std::f64::consts::TAU * k as f64 / grid as f64;
        let radial = u * t.cos() + v * t.sin();
        let p = c + radial * r;
        let los = (p - Point3::origin()).normalize();
        let l = los * los.transpose();
        let w = (nalgebra::Matrix3::identity() - l) / lateral + l / depth;
        let nn = n.into_inner();
        let cols = [u, v, nn, -nn * (r * t.cos()), -nn * (r * t.sin()), radial];
        let a = nalgebra::Matrix3x6::from_columns(&cols.map(|d| w * d));
        let b: SVector<f64, 3> = w * ((v * t.cos() - u * t.sin()) * r);
        let proj = nalgebra::Matrix3::identity() - b * b.transpose() / b.norm_squared();
        fisher += a.transpose() * proj * a;
    }
    let cov = (fisher * (npts as f64 / grid as f64)).try_inverse().unwrap();
    let bound = (cov[(0, 0)] + cov[(1, 1)] + cov[(2, 2)]).sqrt();
    let noise = Noise::LineOfSight { sensor: Point3::origin(), lateral, depth };
    let sensor = SensorNoise::LineOfSight { sensor_origin: [0.0; 3], lateral_mm: lateral, depth_mm: depth };
    let mut g = rng(8);
    let (mut iso, mut los) = (vec![], vec![]);
    for _ in 0..1000 {
        let pts = cell::circle_points(&mut g, c, n, r, npts, Arc::full(), noise);
        iso.push((fit_circle_3d(&pts, &CircleOptions::default()).unwrap().center - c).norm());
        let o = CircleOptions { method: CircleMethod::Lm3d, sensor: sensor.clone(), ..Default::default() };
        los.push((fit_circle_3d(&pts, &o).unwrap().center - c).norm());
    }
    eprintln!(
        "centre RMS with depth noise: isotropic {:.4} mm, line-of-sight weighted {:.4} mm, CRLB {bound:.4} mm",
        rms(&iso),
        rms(&los)
    );
    assert!(rms(&los) / bound <= 1.10, "weighted fit {:.4} vs bound {bound:.4}", rms(&los));
    assert!(rms(&iso) / bound > 1.10, "the isotropic pipeline is not efficient here");
}

#[test]
fn suspicious_units_and_duplicates_are_warned() {
    // A flange digitized in metres: radius 0.063.
    let n = Dir3::new_normalize(Vector3::z());
    let mut pts = cell::circle_points(
        &mut rng(9),
        Point3::new(0.05, 0.0, 1.8),
        n,
        0.063,
        58,
        Arc::full(),
        Noise::Isotropic(1e-5),
    );
    pts.push(pts[0]);
    let f = fit_circle_3d(&pts, &CircleOptions::default()).unwrap();
    assert!(f.warnings.iter().any(|w| matches!(w, FitWarning::SuspiciousUnits { .. })), "{:?}", f.warnings);
    assert!(f.warnings.contains(&FitWarning::DuplicatePoints { indices: vec![58] }));
}

#[test]
fn short_cylinder_arc_warns_with_the_uncertainty() {
    let axis = cell::direction(0.3, 0.2);
    let pts = cell::cylinder_points(
        &mut rng(10),
        Point3::new(0.0, 0.0, 1900.0),
        axis,
        17.44,
        150.0,
        549,
        Arc::facing_origin(60.0),
        Noise::Isotropic(0.1),
    );
    let f = fit_cylinder(&pts, &CylinderOptions::default()).unwrap();
    let w = f.warnings.iter().find_map(|w| match w {
        FitWarning::ShortArc { arc_deg, radius_sd_mm } => Some((*arc_deg, *radius_sd_mm)),
        _ => None,
    });
    let (arc, sd) = w.expect("short arc warning");
    assert!(arc < 61.0 && sd > 0.05, "{arc} {sd}");
}

fn motion(x: f64, y: f64, z: f64, ez: f64, ey: f64, ex: f64) -> Iso3 {
    PoseXyzEulerDeg { xyz_mm: [x, y, z], ezyx_deg: [ez, ey, ex] }.to_iso()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    /// Moving the data rigidly moves the fitted circle and cylinder the
    /// same way (no hidden dependence on the coordinate frame).
    #[test]
    fn fits_are_invariant_under_rigid_motion(
        x in -3000.0f64..3000.0, y in -3000.0f64..3000.0, z in -3000.0f64..3000.0,
        ez in -180.0f64..180.0, ey in -90.0f64..90.0, ex in -180.0f64..180.0, seed in 0u64..1000,
    ) {
        let m = motion(x, y, z, ez, ey, ex);
        let axis = cell::direction(0.4, 0.3);
        let pts = cell::cylinder_points(&mut rng(seed), Point3::new(10.0, 20.0, 1500.0), axis, 17.44, 150.0, 200, Arc::facing_origin(180.0), Noise::Isotropic(0.1));
        let moved: Vec<Point3> = pts.iter().map(|p| m * p).collect();
        let a = fit_cylinder(&pts, &CylinderOptions::default()).unwrap();
        let b = fit_cylinder(&moved, &CylinderOptions::default()).unwrap();
        prop_assert!((b.radius - a.radius).abs() < 1e-7);
        prop_assert!(line_angle(&b.axis_direction, &(m.rotation * a.axis_direction.into_inner())) < 1e-9);
        prop_assert!((b.axis_point - m * a.axis_point).norm() < 1e-6);

        let n = Dir3::new_normalize(Vector3::new(0.2, -0.3, 0.9));
        let cp = cell::circle_points(&mut rng(seed + 1), Point3::new(0.0, 0.0, 1800.0), n, 63.0, 58, Arc::facing_origin(120.0), Noise::Isotropic(0.1));
        let cm: Vec<Point3> = cp.iter().map(|p| m * p).collect();
        for method in [CircleMethod::Kasa, CircleMethod::Hyper, CircleMethod::Lm] {
            let o = CircleOptions { method, ..Default::default() };
            let (ca, cb) = (fit_circle_3d(&cp, &o).unwrap(), fit_circle_3d(&cm, &o).unwrap());
            prop_assert!((cb.center - m * ca.center).norm() < 1e-6);
            // Kåsa and Hyper are closed forms: equal to rounding. LM stops
            // where the cost no longer falls by more than its own rounding,
            // which for points ~5 m from the origin (coordinates rounded at
            // ~1e-12 mm, the cost at ~1e-11 of itself) leaves ~1e-7 mm of the
            // radius undetermined (proptest found 1.1e-7): 1e-6 mm is 1e-5 σ.
            let tol = if method == CircleMethod::Lm { 1e-6 } else { 1e-7 };
            prop_assert!((cb.radius - ca.radius).abs() < tol, "{method:?} {} {}", ca.radius, cb.radius);
            prop_assert!(line_angle(&cb.normal, &(m.rotation * ca.normal.into_inner())) < 1e-9);
        }
    }
}

/// The circle-bias claim (docs/FITTING.md: Hyper has zero essential bias)
/// tested where the bias is visible: R = 1, σ = 0.05, N = 1000 on a full
/// circle (fitting.md §1, after Al-Sharadqah & Chernov 2009). In units of
/// σ²/R the second-order radius bias is Kåsa +1, Pratt +2, Taubin +1,
/// Hyper 0; 3000 trials measure it to about ±0.012. Each method is checked
/// from both sides, so a Hyper that picked up Taubin's or Pratt's bias — or
/// a test too weak to see any bias — fails.
#[test]
fn hyper_has_no_essential_bias_where_the_others_do() {
    use rand::Rng as _;
    use rand_distr::{Distribution, StandardNormal};
    use toolcal::geometry::circle::fit_circle_2d;
    use toolcal::math::Point2;
    let (r, sigma, n, trials) = (1.0, 0.05, 1000, 3000);
    let unit = sigma * sigma / r;
    let methods = [
        (CircleMethod::Kasa, 1.0),
        (CircleMethod::Pratt, 2.0),
        (CircleMethod::Taubin, 1.0),
        (CircleMethod::Hyper, 0.0),
    ];
    let mut g = rng(4242);
    let mut sums = [0.0; 4];
    for _ in 0..trials {
        let pts: Vec<Point2> = (0..n)
            .map(|_| {
                let t: f64 = g.gen_range(0.0..std::f64::consts::TAU);
                let (ex, ey): (f64, f64) = (StandardNormal.sample(&mut g), StandardNormal.sample(&mut g));
                Point2::new(3.0 + r * t.cos() + sigma * ex, -2.0 + r * t.sin() + sigma * ey)
            })
            .collect();
        for (k, (m, _)) in methods.iter().enumerate() {
            sums[k] += fit_circle_2d(&pts, *m).unwrap().radius - r;
        }
    }
    for (k, (m, theory)) in methods.iter().enumerate() {
        let bias = sums[k] / trials as f64 / unit;
        eprintln!("{m:?}: radius bias {bias:+.3} σ²/R (theory {theory:+})");
        assert!((bias - theory).abs() < 0.1, "{m:?}: bias {bias:+.3} σ²/R, theory {theory:+}");
    }
}
