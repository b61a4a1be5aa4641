//! The committed virtual-cell fixtures are reproducible: they are exactly
//! what `cell::Scene::thesis_like()` digitizes with seed 2015. Run with
//! `TOOLCAL_BLESS=1` to rewrite them after a deliberate change.

use crate::util::rng;
use toolcal::cell::Scene;
use toolcal::pointset::to_csv;

fn check(dir: &str, name: &str, content: &str) {
    let path = format!("{}/fixtures/{dir}/{name}", env!("CARGO_MANIFEST_DIR"));
    if std::env::var_os("TOOLCAL_BLESS").is_some() {
        std::fs::create_dir_all(format!("{}/fixtures/{dir}", env!("CARGO_MANIFEST_DIR"))).unwrap();
        std::fs::write(&path, content).unwrap();
        return;
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    assert!(
        committed == content,
        "{path} differs from what the virtual cell produces; rerun with TOOLCAL_BLESS=1 if intended"
    );
}

#[test]
fn virtual_cell_fixture_is_reproducible() {
    let m = Scene::thesis_like().measure(&mut rng(2015));
    let header = "# toolcal virtual cell: Scene::thesis_like(), seed 2015, sigma 0.1 mm, vision frame, mm\n";
    check("virtual-cell", "flange_circle.csv", &format!("{header}{}", to_csv(&m.flange_circle)));
    check("virtual-cell", "flange_x_point.csv", &format!("{header}{}", to_csv(&m.flange_x_points)));
    check("virtual-cell", "barrel_cylinder.csv", &format!("{header}{}", to_csv(&m.barrel_cylinder)));
    check("virtual-cell", "tool_tip.csv", &format!("{header}{}", to_csv(&m.tool_tip)));
}

/// A second measurement of the same cell with the robot moved: the digitizer
/// stays where it was, so `base_from_vision` is the same for both sets
/// (`toolcal register` checks exactly that).
#[test]
fn virtual_cell_second_pose_fixture_is_reproducible() {
    use toolcal::math::PoseXyzEulerDeg;
    let first = Scene::thesis_like();
    let base_from_flange_1 =
        PoseXyzEulerDeg { xyz_mm: [1150.8, 28.7, 1324.9], ezyx_deg: [0.0, 90.0, 0.0] }.to_iso();
    let base_from_vision = base_from_flange_1 * first.vision_from_flange.inverse();
    let base_from_flange_2 =
        PoseXyzEulerDeg { xyz_mm: [1100.0, 128.7, 1224.9], ezyx_deg: [10.0, 80.0, 5.0] }.to_iso();
    let scene = Scene { vision_from_flange: base_from_vision.inverse() * base_from_flange_2, ..first };
    let m = scene.measure(&mut rng(2016));
    let header = "# toolcal virtual cell, second robot pose: Scene::thesis_like() moved to X,Y,Z,EZ,EY,EX = 1100,128.7,1224.9,10,80,5, seed 2016, sigma 0.1 mm\n";
    check("virtual-cell-pose2", "flange_circle.csv", &format!("{header}{}", to_csv(&m.flange_circle)));
    check("virtual-cell-pose2", "flange_x_point.csv", &format!("{header}{}", to_csv(&m.flange_x_points)));
    check("virtual-cell-pose2", "barrel_cylinder.csv", &format!("{header}{}", to_csv(&m.barrel_cylinder)));
    check("virtual-cell-pose2", "tool_tip.csv", &format!("{header}{}", to_csv(&m.tool_tip)));
}
