//! No silent wrong answer: the default calibration rejects
//! stray points and says which, refuses data its residuals contradict, and
//! never reports an uncertainty smaller than the data allow. Seeded
//! Monte-Carlo against the virtual cell's truth.

use crate::util::rng;
use toolcal::calibration::pipeline::CalibrationError;
use toolcal::calibration::{calibrate, CalibrationSettings, MeasurementSet};
use toolcal::cell::{Measurements, Scene};
use toolcal::math::{Point3, Vector3};
use toolcal::rapid::{Record as _, ToolData};

const NOMINAL: &str = "[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]";

fn nominal() -> ToolData {
    ToolData::parse(NOMINAL).unwrap()
}

fn set(m: &Measurements) -> MeasurementSet<'_> {
    MeasurementSet {
        flange_circle: &m.flange_circle,
        flange_x_points: &m.flange_x_points,
        barrel_cylinder: &m.barrel_cylinder,
        tool_tip: Some(&m.tool_tip),
        tool_roll: None,
        sigma: Default::default(),
    }
}

/// The true Δg of the scene's tool against the nominal (mm, rad).
fn truth(scene: &Scene) -> [f64; 6] {
    let nom = nominal().tframe.to_iso().unwrap();
    let mut g = toolcal::calibration::ToolError::between(&nom, &scene.flange_from_tool).to_array();
    g[5] = 0.0; // δz is not observable without a roll feature (kept nominal)
    g
}

/// Push `k` random barrel points 25 mm radially off the barrel (a stray
/// reflection, a probe that touched the mount).
fn add_strays(scene: &Scene, m: &mut Measurements, k: usize, g: &mut impl rand::Rng) -> Vec<usize> {
    let vt = scene.vision_from_flange * scene.flange_from_tool;
    let w = vt.rotation * Vector3::z();
    let a = vt * Point3::origin();
    let mut picked = Vec::new();
    while picked.len() < k {
        let i = g.gen_range(0..m.barrel_cylinder.len());
        if picked.contains(&i) {
            continue;
        }
        let p = m.barrel_cylinder[i];
        let d = p - a;
        let radial = (d - w * w.dot(&d)).normalize();
        m.barrel_cylinder[i] = p + radial * 25.0;
        picked.push(i);
    }
    picked.sort_unstable();
    picked
}

#[test]
fn stray_points_are_rejected_and_the_error_stays_within_its_sigma() {
    let scene = Scene::thesis_like();
    let want = truth(&scene);
    let settings = CalibrationSettings::default();
    for (strays, seed) in [(0usize, 120u64), (5, 121), (15, 122)] {
        let mut g = rng(seed);
        let trials = 200;
        let (mut within, mut total, mut exact_rejections, mut calibrated) = (0usize, 0usize, 0usize, 0usize);
        let mut trials_all_within = 0usize;
        for _ in 0..trials {
            let mut m = scene.measure(&mut g);
            let bad = add_strays(&scene, &mut m, strays, &mut g);
            let Ok(c) = calibrate(&set(&m), &nominal(), &settings) else { continue };
            calibrated += 1;
            if c.barrel_fit.rejected == bad && c.flange_fit.rejected.is_empty() {
                exact_rejections += 1;
            }
            let got = c.tool_error.to_array();
            let mut all = true;
            for k in 0..6 {
                if let Some(s) = c.stddev[k] {
                    total += 1;
                    if (got[k] - want[k]).abs() <= 3.0 * s {
                        within += 1;
                    } else {
                        all = false;
                    }
                }
            }
            trials_all_within += usize::from(all);
        }
        eprintln!(
            "{strays} strays: {calibrated}/{trials} calibrated, exact rejections {exact_rejections}, errors within 3σ \
             {within}/{total}, trials with every DOF within 3σ {trials_all_within}"
        );
        let frac = within as f64 / total as f64;
        assert!(
            calibrated as f64 >= 0.99 * trials as f64,
            "{strays} strays: {calibrated}/{trials} calibrated"
        );
        assert!(frac >= 0.99, "{strays} strays: {:.2}% of the errors within 3σ", frac * 100.0);
        // The stricter reading too: every DOF of the trial within 3σ.
        assert!(
            trials_all_within as f64 >= 0.99 * calibrated as f64,
            "{strays} strays: {trials_all_within} trials"
        );
        // Exactly the stray points are rejected (and on clean data, none).
        assert!(
            exact_rejections as f64 >= 0.99 * calibrated as f64,
            "{strays} strays: the rejections were exact in {exact_rejections}/{calibrated}"
        );
    }
}

#[test]
fn a_plain_fit_would_have_been_silently_wrong() {
    // The case: 15 strays of 25 mm among 549 barrel points. Without
    // the robust stage the χ² gate refuses; with it (the default) the points
    // are named and the result is right.
    let scene = Scene::thesis_like();
    let mut g = rng(7);
    let mut m = scene.measure(&mut g);
    let bad = add_strays(&scene, &mut m, 15, &mut g);
    let plain = CalibrationSettings { robust: toolcal::optimize::lm::RobustLoss::None, ..Default::default() };
    match calibrate(&set(&m), &nominal(), &plain) {
        Err(CalibrationError::Quality { set, reason }) => {
            assert_eq!(set, "barrel_cylinder");
            assert!(reason.contains("× the declared σ") && reason.contains("stray points"), "{reason}");
        }
        other => panic!("expected a refusal, got {other:?}"),
    }
    let c = calibrate(&set(&m), &nominal(), &CalibrationSettings::default()).unwrap();
    assert_eq!(c.barrel_fit.rejected, bad);
    assert!(c.warnings.iter().any(|w| w.contains("15 stray point(s) rejected")), "{:?}", c.warnings);
    let want = truth(&scene);
    for k in [0, 1, 3, 4] {
        let e = (c.tool_error.to_array()[k] - want[k]).abs();
        assert!(e <= 3.0 * c.stddev[k].unwrap(), "dof {k}: error {e}");
    }
}

#[test]
fn too_few_points_wrong_sigma_and_metres_are_refused_by_cause() {
    let scene = Scene::thesis_like();
    let m = scene.measure(&mut rng(8));
    let settings = CalibrationSettings::default();
    // A flange digitized with 3 points.
    let three = Measurements { flange_circle: m.flange_circle[..3].to_vec(), ..m.clone() };
    match calibrate(&set(&three), &nominal(), &settings) {
        Err(CalibrationError::Quality { set, reason }) => {
            assert_eq!(set, "flange_circle");
            assert!(reason.contains("3 point(s)") && reason.contains("at least 10"), "{reason}");
        }
        other => panic!("{other:?}"),
    }
    // σ declared at half the digitizer's.
    let half = CalibrationSettings { sigma_mm: 0.05, ..Default::default() };
    match calibrate(&set(&m), &nominal(), &half) {
        Err(CalibrationError::Quality { reason, .. }) => {
            assert!(reason.contains("declared σ 0.05"), "{reason}")
        }
        other => panic!("{other:?}"),
    }
    // The same set in metres: named as units, not as geometry.
    let s = |v: &[Point3]| v.iter().map(|p| Point3::from(p.coords * 1e-3)).collect::<Vec<_>>();
    let metres = Measurements {
        flange_circle: s(&m.flange_circle),
        flange_x_points: s(&m.flange_x_points),
        barrel_cylinder: s(&m.barrel_cylinder),
        tool_tip: s(&m.tool_tip),
        tool_roll: vec![],
    };
    match calibrate(&set(&metres), &nominal(), &settings) {
        Err(CalibrationError::Quality { reason, .. }) => {
            assert!(reason.starts_with("units") && reason.contains("metres"), "{reason}")
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn the_reported_uncertainty_is_never_below_what_the_data_allow() {
    // Data noisier than declared (σ 0.11 against 0.1, within the gate): the
    // covariance uses the a-posteriori σ̂, so the reported 1σ grows with it.
    let mut scene = Scene::thesis_like();
    let m = scene.measure(&mut rng(9));
    let c = calibrate(&set(&m), &nominal(), &CalibrationSettings::default()).unwrap();
    scene.noise = toolcal::cell::Noise::Isotropic(0.11);
    let noisy = scene.measure(&mut rng(9));
    let n = calibrate(&set(&noisy), &nominal(), &CalibrationSettings::default()).unwrap();
    let t = n.barrel_fit.residual_test.unwrap();
    assert!(t.passed && t.covariance_scale > 1.0, "{t:?}");
    let (sd, sdn) = (c.stddev[0].unwrap(), n.stddev[0].unwrap());
    assert!(sdn > sd * 1.04, "σ grows with the data's noise: {sd} → {sdn}");
    // A declared σ is a floor: residuals below it do not shrink the report.
    let t = c.barrel_fit.residual_test.unwrap();
    assert!(t.covariance_scale >= 1.0);
}

#[test]
fn a_point_a_metre_off_is_rejected_not_a_reason_to_fail() {
    // A typo in one coordinate (−1910 → −2910): before the guard the robust
    // fit started from an axis dragged by it and did not converge.
    let scene = Scene::thesis_like();
    let mut m = scene.measure(&mut rng(10));
    m.barrel_cylinder[100].z -= 1000.0;
    m.flange_circle[7].y += 1000.0;
    let c = calibrate(&set(&m), &nominal(), &CalibrationSettings::default()).unwrap();
    assert_eq!(c.barrel_fit.rejected, vec![100]);
    assert_eq!(c.flange_fit.rejected, vec![7]);
    assert!(c.barrel_fit.rejected_residuals_mm[0] > 900.0);
}

#[test]
fn more_than_ten_percent_stray_points_refuse_the_set() {
    let scene = Scene::thesis_like();
    let mut g = rng(11);
    let mut m = scene.measure(&mut g);
    add_strays(&scene, &mut m, 70, &mut g); // 12.8% of 549
    match calibrate(&set(&m), &nominal(), &CalibrationSettings::default()) {
        Err(CalibrationError::Quality { set, reason }) => {
            assert_eq!(set, "barrel_cylinder");
            assert!(
                reason.contains("70 of 549 points are stray") && reason.contains("more than 10%"),
                "{reason}"
            );
        }
        other => panic!("{other:?}"),
    }
}
