//! The calibration pipeline on the virtual cell:
//! Appendix D's flange pose, the nominal tool of Appendix E (370.5 mm),
//! σ = 0.1 mm, 58 flange and 549 barrel points, ≥ 200 seeded trials.

use crate::util::rng;
use toolcal::calibration::identify::{GaIdentifySettings, LinearSettings};
use toolcal::calibration::{
    calibrate, CalibrationError, CalibrationSettings, MeasurementSet, Method, ToolError,
};
use toolcal::cell::{Measurements, Scene};
use toolcal::math::{Iso3, Point3, Vector3};
use toolcal::optimize::ga::GaSettings;
use toolcal::rapid::{Record, ToolData};

pub(crate) fn nominal() -> ToolData {
    ToolData::parse("[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]").unwrap()
}

fn set(m: &Measurements, tip: bool, roll: bool) -> MeasurementSet<'_> {
    MeasurementSet {
        flange_circle: &m.flange_circle,
        flange_x_points: &m.flange_x_points,
        barrel_cylinder: &m.barrel_cylinder,
        tool_tip: tip.then_some(&m.tool_tip[..]),
        tool_roll: roll.then_some(&m.tool_roll[..]),
        sigma: Default::default(),
    }
}

/// The truth in the error model, with unobservable components pinned the
/// way the pipeline pins them: without a tip, the TCP is where the true axis
/// crosses the plane through the nominal TCP perpendicular to the nominal axis.
fn truth(scene: &Scene, tip: bool, roll: bool) -> [f64; 6] {
    let nominal = nominal().tframe.to_iso().unwrap();
    let t = scene.flange_from_tool;
    let w = t.rotation * Vector3::z();
    let mut measured: Iso3 = t;
    if !tip {
        let p_nom = nominal.translation.vector;
        let a_nom = nominal.rotation * Vector3::z();
        let c = t.translation.vector;
        let s = a_nom.dot(&(p_nom - c)) / a_nom.dot(&w);
        measured.translation.vector = c + w * s;
    }
    let mut g = ToolError::between(&nominal, &measured).to_array();
    if !roll {
        // Without roll the rotation is R_nom·Ry·Rx fitted to the true axis.
        let a = nominal.rotation.inverse() * w;
        g[3] = (-a.y).asin();
        g[4] = a.x.atan2(a.z);
        g[5] = 0.0;
    }
    if !tip {
        g[2] = 0.0;
    }
    g
}

fn monte_carlo(tip: bool, roll: bool, trials: usize, seed: u64) {
    let mut scene = Scene::thesis_like();
    scene.n_roll = if roll { 5 } else { 0 };
    let want = truth(&scene, tip, roll);
    let settings = CalibrationSettings::default();
    let mut errs: Vec<[f64; 6]> = Vec::new();
    let mut sds: Vec<[f64; 6]> = Vec::new();
    let mut within = [0usize; 6];
    let mut g = rng(seed);
    for _ in 0..trials {
        let m = scene.measure(&mut g);
        let c = calibrate(&set(&m, tip, roll), &nominal(), &settings).unwrap();
        assert_eq!(c.observable, [true, true, tip, true, true, roll]);
        let got = c.tool_error.to_array();
        let mut e = [0.0; 6];
        let mut s = [0.0; 6];
        for k in 0..6 {
            e[k] = got[k] - want[k];
            match c.stddev[k] {
                Some(sd) => {
                    s[k] = sd;
                    if e[k].abs() <= 3.0 * sd {
                        within[k] += 1;
                    }
                }
                None => {
                    assert_eq!(got[k], 0.0, "unobservable DOF {k} keeps its nominal value");
                    within[k] += 1;
                }
            }
        }
        errs.push(e);
        sds.push(s);
    }
    for k in 0..6 {
        if !(tip || k != 2) || !(roll || k != 5) {
            continue;
        }
        let n = trials as f64;
        let mean = errs.iter().map(|e| e[k]).sum::<f64>() / n;
        let spread = (errs.iter().map(|e| (e[k] - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
        let reported = sds.iter().map(|s| s[k]).sum::<f64>() / n;
        let unit = if k < 3 { 1.0 } else { 1f64.to_degrees() };
        eprintln!(
            "tip={tip} roll={roll} {}: bias {:+.5}, MC spread {:.5}, reported σ {:.5} (ratio {:.3}), within 3σ {}/{trials}",
            toolcal::calibration::DOF_NAMES[k],
            mean * unit,
            spread * unit,
            reported * unit,
            reported / spread,
            within[k]
        );
        assert!(within[k] as f64 >= 0.99 * n, "DOF {k}: only {} of {trials} within 3σ", within[k]);
        assert!((reported / spread - 1.0).abs() <= 0.2, "DOF {k}: reported σ {reported} vs spread {spread}");
        assert!(
            mean.abs() < 3.0 * spread / n.sqrt() + 0.2 * spread,
            "DOF {k}: bias {mean} vs spread {spread}"
        );
    }
}

#[test]
fn virtual_cell_axis_only() {
    monte_carlo(false, false, 250, 31);
}

#[test]
fn virtual_cell_with_tip() {
    monte_carlo(true, false, 250, 32);
}

#[test]
fn virtual_cell_all_six_dof() {
    monte_carlo(true, true, 250, 33);
}

/// GA, linear and LM agree where the problem is well posed.
#[test]
fn methods_agree_on_the_virtual_cell() {
    let mut scene = Scene::thesis_like();
    scene.n_roll = 5;
    let m = scene.measure(&mut rng(40));
    let s = set(&m, true, true);
    let lm = calibrate(&s, &nominal(), &CalibrationSettings::default()).unwrap();
    let lin = calibrate(
        &s,
        &nominal(),
        &CalibrationSettings { method: Method::Linear(LinearSettings::default()), ..Default::default() },
    )
    .unwrap();
    let ga = GaIdentifySettings {
        ga: GaSettings { population: 200, generations: 400, stall_generations: 400, ..GaSettings::default() },
        ..Default::default()
    };
    let ga = calibrate(&s, &nominal(), &CalibrationSettings { method: Method::Ga(ga), ..Default::default() })
        .unwrap();
    for k in 0..6 {
        let (a, b, c) =
            (lm.tool_error.to_array()[k], lin.tool_error.to_array()[k], ga.tool_error.to_array()[k]);
        let sd = lm.stddev[k].unwrap();
        assert!((a - b).abs() < 1e-9, "linear vs lm, DOF {k}");
        assert!((a - c).abs() < 0.1 * sd, "ga vs lm, DOF {k}: {c} vs {a} (σ {sd})");
    }
    assert_eq!(ga.method, "ga");
    assert!(lm.within_bounds);
    // The calibrated tooldata keeps the nominal load and is a valid literal.
    assert_eq!(lm.tooldata.tload, nominal().tload);
    assert!(ToolData::parse(&lm.tooldata.to_string()).is_ok());
}

#[test]
fn bad_inputs_are_refused_with_reasons() {
    let scene = Scene::thesis_like();
    let m = scene.measure(&mut rng(41));
    let settings = CalibrationSettings::default();
    // An alignment point on the flange centre.
    let center = scene.vision_from_flange * Point3::origin();
    let bad_align = vec![center; 3];
    let s = MeasurementSet { flange_x_points: &bad_align, ..set(&m, false, false) };
    let e = calibrate(&s, &nominal(), &settings).unwrap_err();
    assert!(matches!(&e, CalibrationError::Geometry(msg) if msg.contains("alignment point")), "{e}");
    // Repeated digitizations that disagree.
    let mut spread = m.flange_x_points.clone();
    spread[0].x += 3.0;
    let s = MeasurementSet { flange_x_points: &spread, ..set(&m, false, false) };
    let e = calibrate(&s, &nominal(), &settings).unwrap_err();
    assert!(matches!(&e, CalibrationError::PointSet { set, .. } if set == "flange_x_point"), "{e}");
    // A tip far off the axis.
    let off: Vec<Point3> = m.tool_tip.iter().map(|p| p + Vector3::new(4.0, 0.0, 0.0)).collect();
    let s = MeasurementSet { tool_tip: Some(&off), ..set(&m, true, false) };
    let e = calibrate(&s, &nominal(), &settings).unwrap_err();
    assert!(e.to_string().contains("off the barrel axis"), "{e}");
    // A nominal 30° away from the barrel.
    let wrong =
        ToolData::parse("[TRUE,[[0,0,370.5],[0.9659258,0.258819,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]")
            .unwrap();
    let e = calibrate(&set(&m, false, false), &wrong, &settings).unwrap_err();
    assert!(e.to_string().contains("from the nominal tool axis"), "{e}");
    // Barrel and flange swapped.
    let s = MeasurementSet {
        flange_circle: &m.barrel_cylinder,
        barrel_cylinder: &m.flange_circle,
        ..set(&m, false, false)
    };
    let e = calibrate(&s, &nominal(), &settings).unwrap_err();
    assert!(e.to_string().contains("flange_circle"), "the swapped set is named: {e}");
    // Out of bounds: a nominal 8 mm off.
    let off_nominal =
        ToolData::parse("[TRUE,[[8,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]").unwrap();
    let c = calibrate(&set(&m, false, false), &off_nominal, &settings).unwrap();
    assert!(!c.within_bounds && c.warnings.iter().any(|w| w.contains("exceeds the bounds")));
}
