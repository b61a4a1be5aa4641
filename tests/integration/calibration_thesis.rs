//! Reproduction of the thesis' calibration tables from its Table 6-4 frames
//! (`fixtures/thesis/table_6_4.json`). What each number
//! means and why some differ: `docs/THESIS.md`.

use nalgebra::Matrix3;
use toolcal::calibration::identify::{self, ga_fitness, GaIdentifySettings, IdentifyProblem, LinearSettings};
use toolcal::calibration::ToolError;
use toolcal::optimize::ga::GaSettings;

pub(crate) fn table_6_4() -> IdentifyProblem {
    let text =
        std::fs::read_to_string(format!("{}/fixtures/thesis/table_6_4.json", env!("CARGO_MANIFEST_DIR")))
            .unwrap();
    IdentifyProblem::from_frames_json(&text).unwrap()
}

fn deg(e: &ToolError) -> [f64; 3] {
    e.angles_rad.map(f64::to_degrees)
}

/// §4.1 and Fig. 6-8: cond(J_E) ~1e5 → ~2.6 after Eq. 4.24; RMSE falls to
/// the floor in a few iterations; the converged solution is the LM's.
#[test]
fn linear_formulation_table_6_5_and_fig_6_8() {
    let p = table_6_4();
    let lin = identify::solve_linear(&p, &LinearSettings::default()).unwrap();
    eprintln!(
        "linear: {:?} deg {:?}, rmse {:?}, cond {:.4e} → {:.4}",
        lin.error.position_mm,
        deg(&lin.error),
        lin.rmse_trace,
        lin.condition_raw,
        lin.condition_normalized
    );
    assert!((lin.condition_raw - 137_272.25).abs() < 1.0, "order 1e5: {}", lin.condition_raw);
    assert!((lin.condition_normalized - 2.618034).abs() < 1e-5);
    assert_eq!(lin.jacobian[0][4], 1.0, "normalised lever arm (Eq. 4.24)");
    assert!(lin.rmse_trace.len() <= 7 && *lin.rmse_trace.last().unwrap() < 1e-12, "{:?}", lin.rmse_trace);
    let lm = identify::solve_lm(&p).unwrap();
    for (a, b) in lin.error.to_array().iter().zip(lm.error.to_array()) {
        assert!((a - b).abs() < 1e-10);
    }
    // Table 6-5 where the method determines it: Δx, Δy to 5 µm, δz to 1e-4°;
    // δx within 5e-4°. δy and Δz: see docs/THESIS.md.
    let t65 = [-0.705815564, -0.510370452];
    assert!((lin.error.position_mm[0] - t65[0]).abs() < 5e-6);
    assert!((lin.error.position_mm[1] - t65[1]).abs() < 5e-5);
    let d = deg(&lin.error);
    assert!((d[2] - 0.223368453).abs() < 1e-4, "{d:?}");
    assert!((d[0] - -1.144895889).abs() < 5e-4, "{d:?}");
    // Unnormalised, the same fixed point is reached (the Jacobian only shapes the path).
    let raw = identify::solve_linear(&p, &LinearSettings { normalize: false, ..Default::default() }).unwrap();
    assert!((raw.error.position_mm[0] - lin.error.position_mm[0]).abs() < 1e-9);
}

/// The default exact solver: δy equals the GA's −0.02609° (Tables 6-9,
/// 6-14, 6-16), and Δz ≈ 0: the TCP was placed on the measured axis at the
/// nominal length.
#[test]
fn lm_solution_and_orthonormality_report() {
    let p = table_6_4();
    let lm = identify::solve_lm(&p).unwrap();
    let d = deg(&lm.error);
    eprintln!("lm: {:?} deg {d:?}, orthonormality {:?}", lm.error.position_mm, lm.orthonormality);
    assert!((d[1] - -0.02609231).abs() < 1e-6);
    assert!((d[0] - -1.14521274).abs() < 1e-6 && (d[2] - 0.22336831).abs() < 1e-6);
    assert!(lm.error.position_mm[2].abs() < 1e-4);
    assert!((lm.orthonormality.measured[0] - 5.674e-3).abs() < 1e-5);
    assert!((lm.orthonormality.nominal - 2.838e-3).abs() < 1e-5);
}

/// §6.4, Tables 6-7/6-8: position only (w = 1, 0), 500 generations,
/// population 100. The GA reaches the exact `R_nom⁻¹(P_m − P_nom)` of the
/// printed (non-orthonormal) nominal, as the thesis did, to its run-to-run
/// precision (~1e-6 mm).
#[test]
fn ga_position_only_table_6_7() {
    let p = table_6_4();
    let s = GaIdentifySettings {
        ga: GaSettings { population: 100, generations: 500, stall_generations: 500, ..GaSettings::default() },
        weights: (1.0, 0.0),
        ..Default::default()
    };
    let r = identify::solve_ga(&p, &s, |_, _| {}).unwrap();
    eprintln!("GA position only: {:?}, fitness {:?}", r.error.position_mm, r.fitness);
    let t67 = [-0.705815507, -0.51034175499, 0.00097941593];
    for k in 0..3 {
        assert!((r.error.position_mm[k] - t67[k]).abs() < 2e-6, "{k}: {:?}", r.error.position_mm);
    }
    assert!(r.fitness[0] < 1e-5);
    assert_eq!(r.searched, [true, true, true, false, false, false]);
    // Table 6-8: the calibrated position is the measured one.
    let cal = identify::calibrated_frame(&p, &r.error);
    assert!((cal.position - p.measured[0].position).norm() < 1e-5);
}

/// §6.5, Table 6-9/6-10 and §6.6, Tables 6-12..6-17: the thesis' fitness
/// values come from the spectral matrix norm; the floor 0.00141989 is the
/// measured matrix's distance from any rotation reachable from the
/// nominal, and δx, δz lie in a flat valley of that norm, so the GA scatters
/// them by ~1e-3° while δy is fixed at −0.02609°.
#[test]
fn ga_orientation_and_full_pose_tables_6_9_to_6_17() {
    let p = table_6_4();
    let orient = GaIdentifySettings {
        ga: GaSettings { population: 300, generations: 500, stall_generations: 500, ..GaSettings::default() },
        weights: (0.0, 1.0),
        ..Default::default()
    };
    let r = identify::solve_ga(&p, &orient, |_, _| {}).unwrap();
    let d = deg(&r.error);
    eprintln!("GA orientation only: {d:?}, fitness {:.8}", r.fitness[0]);
    assert!((r.fitness[0] - 0.00141989).abs() < 5e-9, "Table 6-10 best fitness: {}", r.fitness[0]);
    assert!((d[1] - -0.02609).abs() < 2e-4, "{d:?}");
    assert!((d[0] - -1.1463).abs() < 2e-3 && (d[2] - 0.2218).abs() < 3e-3, "{d:?}");
    // The thesis' own Table 6-9 solution has the same fitness in this norm.
    let t69 = ToolError::from_array([
        0.0,
        0.0,
        0.0,
        (-1.14584428f64).to_radians(),
        (-0.02608992f64).to_radians(),
        0.22273761f64.to_radians(),
    ]);
    assert!((ga_fitness(&p, &t69, (0.0, 1.0)) - 0.00141989).abs() < 1e-8);

    let full = GaIdentifySettings {
        ga: GaSettings { population: 500, generations: 500, stall_generations: 500, ..GaSettings::default() },
        weights: (1.0, 1.0),
        ..Default::default()
    };
    let r = identify::solve_ga(&p, &full, |_, _| {}).unwrap();
    eprintln!("GA full pose: {:?} {:?}, fitness {:.8}", r.error.position_mm, deg(&r.error), r.fitness[0]);
    // Table 6-16 reports 0.00141994 for population 500; our GA reaches the
    // floor itself (the thesis' run left ~5e-8 in the position part).
    assert!(r.fitness[0] <= 0.00141994 && r.fitness[0] >= 0.0014198914 - 1e-10, "{}", r.fitness[0]);
    let t616 = [-0.70581560, -0.51034164, 0.00097941];
    for k in 0..3 {
        assert!((r.error.position_mm[k] - t616[k]).abs() < 2e-6, "{:?}", r.error.position_mm);
    }
    // Table 6-17's calibrated rotation, to the GA's valley scatter.
    let cal = identify::calibrated_frame(&p, &r.error);
    let t617 = Matrix3::new(
        0.99973601,
        0.02294865,
        0.00172159,
        0.01246900,
        -0.49989707,
        0.86603040,
        0.01936553,
        -0.86577634,
        -0.49998537,
    );
    assert!((cal.rotation - t617).abs().max() < 5e-5, "{}", cal.rotation);
}

/// Eq. 5.8: Monte-Carlo averaging of repeated GA runs.
#[test]
fn ga_monte_carlo_mean() {
    let p = table_6_4();
    let s = GaIdentifySettings {
        ga: GaSettings { population: 100, generations: 200, stall_generations: 200, ..GaSettings::default() },
        weights: (0.0, 1.0),
        runs: 4,
        ..Default::default()
    };
    let r = identify::solve_ga(&p, &s, |_, _| {}).unwrap();
    assert_eq!(r.runs.len(), 4);
    let seeds: Vec<u64> = r.runs.iter().map(|x| x.settings.seed).collect();
    assert_eq!(seeds, vec![0, 1, 2, 3]);
    let mean_dy = r.runs.iter().map(|x| x.best[1]).sum::<f64>() / 4.0;
    assert!((r.error.angles_rad[1] - mean_dy).abs() < 1e-15);
}
