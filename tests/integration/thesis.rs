//! Reproductions of the thesis' fitting results and of its documented
//! failure (§5.3, §6.2).

use crate::util::rng;
use toolcal::cell::{self, Arc, Noise};
use toolcal::geometry::cylinder::{
    fit_cylinder, fit_cylinder_thesis_ga, intermediate_frame, CylinderOptions, ThesisCylinderParams,
    ThesisGaOptions,
};
use toolcal::math::{line_angle, rotation_from_axes, Dir3, Point3, Vector3};
use toolcal::optimize::ga::GaSettings;

/// Table 5-2's simulated cylinder.
fn table_5_2() -> ThesisCylinderParams {
    ThesisCylinderParams {
        x_mm: 2.60802492,
        y_mm: 6.12454604,
        radius_mm: 5.0,
        theta_deg: 30.0,
        phi_deg: 20.0,
    }
}

fn table_5_2_points() -> Vec<Point3> {
    let p = table_5_2();
    let w = Dir3::new_normalize(p.axis_direction());
    // Fig. 5-13: points along 0..5 units of the axis; we take 0..20 mm, 300 points.
    let mid = Point3::new(p.x_mm, p.y_mm, 0.0) + w.into_inner() * 10.0;
    cell::cylinder_points(&mut rng(52), mid, w, p.radius_mm, 20.0, 300, Arc::full(), Noise::None)
}

/// Table 5-2 → 5-3: the GA reproduction (population 500, 500 generations as
/// in Fig. 5-10) recovers the noise-free cylinder to 1e-6.
#[test]
fn table_5_3_ga_recovers_table_5_2() {
    let truth = table_5_2();
    let opts = ThesisGaOptions {
        ga: GaSettings { generations: 500, ..GaSettings::default() },
        ..Default::default()
    };
    let fit = fit_cylinder_thesis_ga(&table_5_2_points(), &opts, |_| {}).unwrap();
    let p = fit.params;
    eprintln!("GA Table 5-3 reproduction: {p:?}, fitness {:.3e}", fit.fitness);
    for (got, want, what) in [
        (p.x_mm, truth.x_mm, "x"),
        (p.y_mm, truth.y_mm, "y"),
        (p.radius_mm, truth.radius_mm, "r"),
        (p.theta_deg, truth.theta_deg, "θ"),
        (p.phi_deg, truth.phi_deg, "φ"),
    ] {
        assert!((got - want).abs() < 1e-6, "{what}: {got} vs {want}");
    }
}

/// The default LM fit recovers Table 5-2 to 1e-6 as well (far better, in
/// fact), read back in the thesis' parameters.
#[test]
fn table_5_2_lm() {
    let truth = table_5_2();
    let f = fit_cylinder(&table_5_2_points(), &CylinderOptions::default()).unwrap();
    let p = ThesisCylinderParams::from_cylinder(&f.cylinder()).unwrap();
    for (got, want) in [
        (p.x_mm, truth.x_mm),
        (p.y_mm, truth.y_mm),
        (p.radius_mm, truth.radius_mm),
        (p.theta_deg, truth.theta_deg),
        (p.phi_deg, truth.phi_deg),
    ] {
        assert!((got - want).abs() < 1e-9, "{got} vs {want}");
    }
}

/// §6.2: the real barrel was ~2 m from the camera with its axis nearly
/// parallel to the XY plane; the thesis' GA "did not succeed". Our
/// reproduction fails the same way, succeeds in the intermediate frame
/// (Eq. 5.7) with the azimuth θ ill-determined near φ = 0 (Table 6-2's
/// fluctuating θ), and the default LM needs no workaround.
#[test]
fn section_6_2_far_parallel_failure_and_intermediate_frame() {
    let (r, l, n) = (17.44, 150.0, 549);
    let mid = Point3::new(420.0, -310.0, 1930.0);
    let axis = toolcal::cell::direction(0.5, 1f64.to_radians());
    let pts = cell::cylinder_points(&mut rng(62), mid, axis, r, l, n, Arc::full(), Noise::Isotropic(0.1));
    let ga = GaSettings { generations: 300, ..GaSettings::default() };

    let plain = fit_cylinder_thesis_ga(&pts, &ThesisGaOptions { ga, ..Default::default() }, |_| {});
    let failed = match &plain {
        Err(_) => true,
        Ok(f) => line_angle(&f.fit.axis_direction, &axis).to_degrees() > 1.0 || f.fit.residuals.rms > 1.0,
    };
    assert!(failed, "the thesis GA was expected to fail in the data frame: {:?}", plain.map(|f| f.params));
    // Even with a ±3000 mm box the intercept (~95 m away at 1° elevation) is out of reach.
    let wide = ThesisGaOptions {
        ga,
        bounds: [(-3000.0, 3000.0), (-3000.0, 3000.0), (0.1, 100.0), (-180.0, 180.0), (-90.0, 90.0)],
        ..Default::default()
    };
    let wide = fit_cylinder_thesis_ga(&pts, &wide, |_| {});
    assert!(wide
        .map(|f| line_angle(&f.fit.axis_direction, &axis).to_degrees() > 1.0 || f.fit.residuals.rms > 1.0)
        .unwrap_or(true));

    // Intermediate frame: origin at the centroid, z along a nominal axis 1° off.
    let nominal = toolcal::cell::direction(0.5 + 0.01, 0.0);
    let z = nominal.into_inner();
    let x = z.cross(&Vector3::z()).normalize();
    let frame = intermediate_frame(&pts, &rotation_from_axes(&x, &z.cross(&x), &z));
    let inter = fit_cylinder_thesis_ga(
        &pts,
        &ThesisGaOptions { ga, intermediate: Some(frame), ..Default::default() },
        |_| {},
    )
    .unwrap();
    let angle = line_angle(&inter.fit.axis_direction, &axis).to_degrees();
    let lm = fit_cylinder(&pts, &CylinderOptions::default()).unwrap();
    let lm_angle = line_angle(&lm.axis_direction, &axis).to_degrees();
    eprintln!(
        "intermediate-frame GA: {:?}; axis error {angle:.4}°, rms {:.4}; LM axis error {lm_angle:.4}°",
        inter.params, inter.fit.residuals.rms
    );
    assert!(angle < 0.1, "{angle}");
    assert!(inter.fit.residuals.rms < 0.15);
    assert!(lm_angle < 0.05);
    assert!(lm.residuals.rms <= inter.fit.residuals.rms + 1e-12, "LM is the geometric optimum");
}
