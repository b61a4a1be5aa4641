//! Criterion benchmarks of the calibration engine (issue #3): a full
//! offline calibration of one measurement set (parse, fits, frames, LM,
//! covariance), the thesis' GA full-pose identification (population 500 ×
//! 500 generations) and its linear formulation (4 iterations). Results and
//! machine: `docs/BENCHMARKS.md`.
#![allow(missing_docs)] // criterion_group! generates an undocumented fn

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use std::time::Duration;
use toolcal::calibration::identify::{self, GaIdentifySettings, IdentifyProblem, LinearSettings};
use toolcal::calibration::{calibrate, CalibrationSettings, MeasurementSet};
use toolcal::optimize::ga::GaSettings;
use toolcal::pointset::parse_points;
use toolcal::rapid::{Record, ToolData};

fn read(name: &str) -> String {
    std::fs::read_to_string(format!("{}/fixtures/virtual-cell/{name}", env!("CARGO_MANIFEST_DIR"))).unwrap()
}

fn table_6_4() -> IdentifyProblem {
    let text =
        std::fs::read_to_string(format!("{}/fixtures/thesis/table_6_4.json", env!("CARGO_MANIFEST_DIR")))
            .unwrap();
    IdentifyProblem::from_frames_json(&text).unwrap()
}

fn offline(c: &mut Criterion) {
    let texts = [
        read("flange_circle.csv"),
        read("flange_x_point.csv"),
        read("barrel_cylinder.csv"),
        read("tool_tip.csv"),
    ];
    let nominal = ToolData::parse("[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]").unwrap();
    let settings = CalibrationSettings::default();
    c.bench_function("calibrate_offline_full", |b| {
        b.iter(|| {
            let sets: Vec<_> = texts.iter().map(|t| parse_points(black_box(t)).unwrap().points).collect();
            let m = MeasurementSet {
                flange_circle: &sets[0],
                flange_x_points: &sets[1],
                barrel_cylinder: &sets[2],
                tool_tip: Some(&sets[3]),
                tool_roll: None,
                sigma: Default::default(),
            };
            calibrate(&m, &nominal, &settings).unwrap()
        })
    });
}

fn solvers(c: &mut Criterion) {
    let p = table_6_4();
    let lin = LinearSettings { max_iterations: 4, tolerance: 0.0, ..Default::default() };
    c.bench_function("identify_linear_4_iterations", |b| {
        b.iter(|| identify::solve_linear(black_box(&p), &lin).unwrap())
    });
    c.bench_function("identify_lm", |b| b.iter(|| identify::solve_lm(black_box(&p)).unwrap()));
    let ga = GaIdentifySettings {
        ga: GaSettings { population: 500, generations: 500, stall_generations: 500, ..GaSettings::default() },
        ..Default::default()
    };
    let mut g = c.benchmark_group("identify_ga");
    g.sample_size(10).measurement_time(Duration::from_secs(10));
    g.bench_function("full_pose_pop500_gen500", |b| {
        b.iter(|| identify::solve_ga(black_box(&p), &ga, |_, _| {}).unwrap())
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default();
    targets = offline, solvers, audit_overhead, kinematics
}
criterion_main!(benches);

/// What a calibration session records (the CLI's `session` module writes
/// the same channels): measured as the cost of the recorder alone.
fn audit_overhead(c: &mut Criterion) {
    use toolcal::audit::{schema, Recorder};
    let dir = std::env::temp_dir().join(format!("toolcal-bench-audit-{}", std::process::id()));
    let texts = [
        read("flange_circle.csv"),
        read("flange_x_point.csv"),
        read("barrel_cylinder.csv"),
        read("tool_tip.csv"),
    ];
    let sets: Vec<_> = texts.iter().map(|t| parse_points(t).unwrap().points).collect();
    let nominal = ToolData::parse("[TRUE,[[0,0,370.5],[1,0,0,0]],[5,[0,0,120],[1,0,0,0],0,0,0]]").unwrap();
    let m = MeasurementSet {
        flange_circle: &sets[0],
        flange_x_points: &sets[1],
        barrel_cylinder: &sets[2],
        tool_tip: Some(&sets[3]),
        tool_roll: None,
        sigma: Default::default(),
    };
    let cal = calibrate(&m, &nominal, &CalibrationSettings::default()).unwrap();
    let result = serde_json::to_value(&cal).unwrap();
    let mut bytes = 0u64;
    for durability in [toolcal::audit::Durability::Process, toolcal::audit::Durability::Disk] {
        c.bench_function(&format!("audit_session_recording_{durability:?}"), |b| {
            b.iter(|| {
                let mut r = Recorder::create(&dir, "bench", durability).unwrap();
                r.step("session_started", "").unwrap();
                for (i, t) in texts.iter().enumerate() {
                    r.attach(&format!("f{i}.csv"), "text/csv", t.as_bytes()).unwrap();
                }
                for (i, s) in sets.iter().enumerate() {
                    let topic: &'static str = ["/vision/a", "/vision/b", "/vision/c", "/vision/d"][i];
                    r.publish(schema::point_cloud_channel(topic), &schema::point_cloud(0, "vision", s))
                        .unwrap();
                }
                r.step("inputs_recorded", "").unwrap();
                r.publish(schema::fit_channel("/fit/x"), &result["flange_fit"]).unwrap();
                r.publish(schema::fit_channel("/fit/y"), &result["barrel_fit"]).unwrap();
                r.step("fits_done", "").unwrap();
                r.publish(
                    schema::TF,
                    &schema::frame_transforms(0, &[("vision", "flange", cal.vision_from_flange)]),
                )
                .unwrap();
                r.publish(schema::RESULT, &result).unwrap();
                r.step("calibrated", "").unwrap();
                let p = r.finish().unwrap();
                bytes = std::fs::metadata(&p).unwrap().len();
                std::fs::remove_file(p).unwrap();
            })
        });
    }
    eprintln!("audit session file: {bytes} bytes");
    std::fs::remove_dir_all(&dir).ok();
}

/// The virtual controller's arm: forward kinematics per robtarget answer,
/// the inverse per configured or commanded flange pose.
fn kinematics(c: &mut Criterion) {
    use toolcal::kinematics::Arm;
    let arm = Arm::irb4400_60();
    let q0 = [20f64, 10.0, 15.0, 30.0, 40.0, -50.0].map(f64::to_radians);
    let pose = arm.base_from_flange(&q0);
    let mut g = c.benchmark_group("kinematics_irb4400");
    g.bench_function("forward", |b| b.iter(|| arm.base_from_flange(black_box(&q0))));
    g.bench_function("inverse_all_branches", |b| b.iter(|| arm.solutions(black_box(&pose), &q0).unwrap()));
    g.finish();
}
