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
