//! Monte-Carlo accuracy of the circle and cylinder fits against the
//! closed-form Cramér-Rao (KCR) bounds of `fitting.md` §1.4 and §2.7.
//!
//! With σ = 0.1 mm, 58 flange points (R = 63 mm) on full,
//! 180° and 90° arcs, and 549 barrel points (r = 17.44 mm, L = 150 mm) on full,
//! 180°, 120° and 90° arcs, in a general direction, nearly parallel to the XY
//! plane (1°) and exactly parallel, about 2 m from the origin: RMS/CRLB ≤ 1.10
//! for every estimated quantity, and |mean radius bias| < 0.3 × sd(R) bound.
//!
//! The closed-form bound is the inverse of the *expected* Fisher information;
//! for random point positions it is slightly below the true bound (Jensen),
//! so the test is, if anything, strict.

use crate::util::{arc_moments, mean, rms, rng};
use toolcal::cell::{self, Arc, Noise};
use toolcal::geometry::circle::{fit_circle_3d, CircleMethod, CircleOptions};
use toolcal::geometry::cylinder::{fit_cylinder, CylinderOptions};
use toolcal::math::{line_angle, Dir3, Point3, Vector3};

const SIGMA: f64 = 0.1;

struct Check {
    name: String,
    ratios: Vec<(&'static str, f64, f64)>,
    bias: f64,
    radius_bound: f64,
}

impl Check {
    fn assert(&self) {
        let mut line = format!("{:<44}", self.name);
        for (q, rms, bound) in &self.ratios {
            line.push_str(&format!(" {q} {rms:.4}/{bound:.4}={:.3}", rms / bound));
        }
        line.push_str(&format!(" bias/sd={:+.3}", self.bias / self.radius_bound));
        eprintln!("{line}");
        for (q, rms, bound) in &self.ratios {
            assert!(rms / bound <= 1.10, "{}: {q} RMS {rms:.5} exceeds 1.10 × CRLB {bound:.5}", self.name);
            // From below too: an (almost) unbiased estimator cannot beat the
            // bound, so an RMS well under it means the bound is wrong. With
            // ≥ 1000 trials the RMS is known to ±2.2%, so 0.9 is ~5σ away.
            assert!(
                rms / bound >= 0.90,
                "{}: {q} RMS {rms:.5} is below 0.90 × CRLB {bound:.5}: is the bound right?",
                self.name
            );
        }
        assert!(
            self.bias.abs() < 0.3 * self.radius_bound,
            "{}: radius bias {:.5} ≥ 0.3 × {:.5}",
            self.name,
            self.bias,
            self.radius_bound
        );
    }
}

fn circle_case(arc_deg: f64, method: CircleMethod, trials: usize, seed: u64) -> Check {
    let (n, r) = (58usize, 63.0);
    let (_, c2, s2, d) = arc_moments(arc_deg.to_radians());
    let nn = n as f64;
    let s2v = SIGMA * SIGMA;
    let sd_r = (s2v * c2 / (nn * d)).sqrt();
    let centre_in_plane = (s2v / (nn * d) + s2v / (nn * s2)).sqrt();
    let centre_3d = (centre_in_plane.powi(2) + s2v * c2 / (nn * d)).sqrt();
    let normal = (s2v / (nn * r * r * d) + s2v / (nn * r * r * s2)).sqrt();
    let center = Point3::new(250.0, -150.0, 1776.0);
    // Tilted about 20° from the camera axis (fitting.md §3.2).
    let nrm = Dir3::new_normalize(Vector3::new(0.25, -0.24, -0.94));
    let mut g = rng(seed);
    let (mut e_c, mut e_ci, mut e_n, mut e_r) = (vec![], vec![], vec![], vec![]);
    let opts = CircleOptions { method, ..Default::default() };
    for _ in 0..trials {
        let pts = cell::circle_points(
            &mut g,
            center,
            nrm,
            r,
            n,
            Arc::facing_origin(arc_deg),
            Noise::Isotropic(SIGMA),
        );
        let f = fit_circle_3d(&pts, &opts).expect("fit");
        let dc = f.center - center;
        e_c.push(dc.norm());
        e_ci.push((dc - nrm.into_inner() * nrm.dot(&dc)).norm());
        e_n.push(line_angle(&f.normal, &nrm));
        e_r.push(f.radius - r);
    }
    Check {
        name: format!("circle {arc_deg:>3}° {}", method.name()),
        ratios: vec![
            ("centre3d", rms(&e_c), centre_3d),
            ("centre∥", rms(&e_ci), centre_in_plane),
            ("normal°", rms(&e_n).to_degrees(), normal.to_degrees()),
            ("radius", rms(&e_r), sd_r),
        ],
        bias: mean(&e_r),
        radius_bound: sd_r,
    }
}

/// Every arc the issue names, with the default (Hyper) and the LM fits.
#[test]
fn circle_fits_reach_the_crlb() {
    let mut seed = 100;
    for arc in [360.0, 180.0, 90.0] {
        for method in [CircleMethod::Hyper, CircleMethod::Lm, CircleMethod::Lm3d] {
            seed += 1;
            circle_case(arc, method, 2000, seed).assert();
        }
    }
}

fn cylinder_case(arc_deg: f64, elevation_deg: f64, trials: usize, seed: u64) -> Check {
    let (n, r, l) = (549usize, 17.44, 150.0);
    let (_, c2, s2, d) = arc_moments(arc_deg.to_radians());
    let nn = n as f64;
    let s2v = SIGMA * SIGMA;
    let sd_r = (s2v * c2 / (nn * d)).sqrt();
    let position = (s2v / (nn * d) + s2v / (nn * s2)).sqrt();
    let angle = (12.0 * s2v / (nn * l * l) * (1.0 / c2 + 1.0 / s2)).sqrt();
    let mid = Point3::new(420.0, -310.0, 1930.0);
    let axis = cell::direction(30f64.to_radians(), elevation_deg.to_radians());
    let mut g = rng(seed);
    let (mut e_a, mut e_p, mut e_r) = (vec![], vec![], vec![]);
    for _ in 0..trials {
        let pts = cell::cylinder_points(
            &mut g,
            mid,
            axis,
            r,
            l,
            n,
            Arc::facing_origin(arc_deg),
            Noise::Isotropic(SIGMA),
        );
        let f = fit_cylinder(&pts, &CylinderOptions::default()).expect("fit");
        e_a.push(line_angle(&f.axis_direction, &axis));
        e_p.push((mid - f.cylinder().closest_axis_point(&mid)).norm());
        e_r.push(f.radius - r);
    }
    Check {
        name: format!("cylinder {arc_deg:>3}° elevation {elevation_deg:>2}°"),
        ratios: vec![
            ("angle°", rms(&e_a).to_degrees(), angle.to_degrees()),
            ("position", rms(&e_p), position),
            ("radius", rms(&e_r), sd_r),
        ],
        bias: mean(&e_r),
        radius_bound: sd_r,
    }
}

#[test]
fn cylinder_fits_reach_the_crlb_general_axis() {
    for (k, arc) in [360.0, 180.0, 120.0, 90.0].into_iter().enumerate() {
        cylinder_case(arc, 40.0, 1000, 200 + k as u64).assert();
    }
}

/// The geometry that broke the thesis' GA (§6.2): axis nearly or exactly
/// parallel to the XY plane, 2 m from the origin.
#[test]
fn cylinder_fits_reach_the_crlb_parallel_to_xy() {
    for (k, arc) in [360.0, 180.0, 120.0, 90.0].into_iter().enumerate() {
        cylinder_case(arc, 1.0, 1000, 300 + k as u64).assert();
        cylinder_case(arc, 0.0, 1000, 400 + k as u64).assert();
    }
}

/// The reported covariance is the same first-order covariance, so its
/// square root must match the Monte-Carlo spread (within 10%).
#[test]
fn reported_cylinder_sigma_matches_the_spread() {
    let (n, r, l) = (549usize, 17.44, 150.0);
    let mid = Point3::new(420.0, -310.0, 1930.0);
    let axis = cell::direction(0.5, 0.7);
    let mut g = rng(7);
    let (mut errs, mut sds) = (vec![], vec![]);
    for _ in 0..500 {
        let pts = cell::cylinder_points(
            &mut g,
            mid,
            axis,
            r,
            l,
            n,
            Arc::facing_origin(120.0),
            Noise::Isotropic(SIGMA),
        );
        let f = fit_cylinder(&pts, &CylinderOptions::default()).unwrap();
        errs.push(f.radius - r);
        sds.push(f.radius_sd());
    }
    let ratio = rms(&errs) / mean(&sds);
    eprintln!("cylinder 120°: radius RMS / mean reported sd = {ratio:.3}");
    assert!((ratio - 1.0).abs() < 0.1, "{ratio}");
}

/// Points with their own σ. Half the points (chosen at random,
/// independent of where they lie) have σ = 0.05 mm, the rest 0.2 mm. The
/// weighted bound is the closed form with `σ²/n` replaced by
/// `1/Σ(1/σᵢ²)` (the Fisher information of weighted least squares is
/// `Σ gᵢgᵢᵀ/σᵢ²`, and with σᵢ independent of position its expectation is
/// the unweighted one's times the mean of `1/σᵢ²`). The weighted fits must
/// reach it from both sides; the unweighted fit of the same points must not
/// (the weighting is what reaches it).
fn mixed_sigma(g: &mut impl rand::Rng, pts: &mut [Point3]) -> Vec<f64> {
    use rand_distr::{Distribution, Normal};
    pts.iter_mut()
        .map(|p| {
            let s = if g.gen_bool(0.5) { 0.05 } else { 0.2 };
            let nd = Normal::new(0.0, s).unwrap();
            *p += Vector3::new(nd.sample(g), nd.sample(g), nd.sample(g));
            s
        })
        .collect()
}

#[test]
fn weighted_fits_reach_the_weighted_crlb() {
    use toolcal::geometry::circle::fit_circle_3d_weighted;
    use toolcal::geometry::cylinder::fit_cylinder_weighted;
    let info = |s: &[f64]| s.iter().map(|x| 1.0 / (x * x)).sum::<f64>();
    // Cylinder: 549 points, 120° of a 150 mm barrel.
    let (n, r, l, arc) = (549usize, 17.44, 150.0, 120.0f64);
    let (_, c2, s2, d) = arc_moments(arc.to_radians());
    let mid = Point3::new(420.0, -310.0, 1930.0);
    let axis = cell::direction(30f64.to_radians(), 40f64.to_radians());
    let mut g = rng(2020);
    let (mut w_a, mut w_r, mut u_a, mut u_r, mut v_sum) = (vec![], vec![], vec![], vec![], 0.0);
    let trials = 1000;
    for _ in 0..trials {
        let mut pts = cell::cylinder_points(&mut g, mid, axis, r, l, n, Arc::facing_origin(arc), Noise::None);
        let s = mixed_sigma(&mut g, &mut pts);
        v_sum += 1.0 / info(&s);
        let f = fit_cylinder_weighted(&pts, Some(&s), &CylinderOptions::default()).expect("weighted fit");
        w_a.push(line_angle(&f.axis_direction, &axis));
        w_r.push(f.radius - r);
        let u = fit_cylinder(&pts, &CylinderOptions::default()).expect("fit");
        u_a.push(line_angle(&u.axis_direction, &axis));
        u_r.push(u.radius - r);
    }
    let v = v_sum / trials as f64;
    let sd_r = (v * c2 / d).sqrt();
    let angle = (12.0 * v / (l * l) * (1.0 / c2 + 1.0 / s2)).sqrt();
    Check {
        name: "cylinder 120° mixed σ, weighted".into(),
        ratios: vec![("angle°", rms(&w_a).to_degrees(), angle.to_degrees()), ("radius", rms(&w_r), sd_r)],
        bias: mean(&w_r),
        radius_bound: sd_r,
    }
    .assert();
    let (ua, ur) = (rms(&u_a) / angle, rms(&u_r) / sd_r);
    eprintln!("cylinder 120° mixed σ, unweighted: angle {ua:.3}, radius {ur:.3} × the weighted bound");
    assert!(ua > 1.5 && ur > 1.5, "the unweighted fit should not reach the weighted bound: {ua}, {ur}");

    // Circle: 58 points on the whole flange rim (R = 63 mm).
    let (n, r) = (58usize, 63.0);
    let (_, c2, _, d) = arc_moments(std::f64::consts::TAU);
    let center = Point3::new(250.0, -150.0, 1776.0);
    let nrm = Dir3::new_normalize(Vector3::new(0.25, -0.24, -0.94));
    let (mut e_r, mut e_n, mut v_sum) = (vec![], vec![], 0.0);
    for _ in 0..2000 {
        let mut pts = cell::circle_points(&mut g, center, nrm, r, n, Arc::full(), Noise::None);
        let s = mixed_sigma(&mut g, &mut pts);
        v_sum += 1.0 / info(&s);
        let f = fit_circle_3d_weighted(&pts, Some(&s), &CircleOptions::default()).expect("weighted fit");
        e_r.push(f.radius - r);
        e_n.push(line_angle(&f.normal, &nrm));
    }
    let v = v_sum / 2000.0;
    let sd_r = (v * c2 / d).sqrt();
    // Full circle: s2 = d = ½, so the tilt bound is √(4v)/R.
    let normal = (4.0 * v / (r * r)).sqrt();
    Check {
        name: "circle 360° mixed σ, weighted".into(),
        ratios: vec![("normal°", rms(&e_n).to_degrees(), normal.to_degrees()), ("radius", rms(&e_r), sd_r)],
        bias: mean(&e_r),
        radius_bound: sd_r,
    }
    .assert();
}
