//! Criterion benchmarks of the geometric core (issue #2): 3-D circle fit of
//! 58 points, cylinder LM fit of 549 points, and the thesis' GA cylinder
//! reproduction at its own settings (population 500, 1000 generations,
//! stall limit 1000). Results and machine: `docs/BENCHMARKS.md`.

#![allow(missing_docs)] // criterion_group! generates an undocumented fn

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use std::time::Duration;
use toolcal::cell::{self, Arc, Noise};
use toolcal::geometry::circle::{fit_circle_3d, CircleMethod, CircleOptions};
use toolcal::geometry::cylinder::{
    fit_cylinder, fit_cylinder_thesis_ga, intermediate_frame, CylinderOptions, ThesisGaOptions,
};
use toolcal::math::{rotation_from_axes, Dir3, Point3, Vector3};

fn flange() -> Vec<Point3> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
    let n = Dir3::new_normalize(Vector3::new(0.25, -0.24, -0.94));
    cell::circle_points(
        &mut rng,
        Point3::new(250.0, -150.0, 1776.0),
        n,
        63.0,
        58,
        Arc::full(),
        Noise::Isotropic(0.1),
    )
}

fn barrel() -> (Vec<Point3>, Dir3) {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(2);
    let axis = cell::direction(0.5, 40f64.to_radians());
    let pts = cell::cylinder_points(
        &mut rng,
        Point3::new(420.0, -310.0, 1930.0),
        axis,
        17.44,
        150.0,
        549,
        Arc::full(),
        Noise::Isotropic(0.1),
    );
    (pts, axis)
}

fn circles(c: &mut Criterion) {
    let pts = flange();
    let mut g = c.benchmark_group("circle3d_58");
    for m in [CircleMethod::Kasa, CircleMethod::Hyper, CircleMethod::Lm, CircleMethod::Lm3d] {
        let opts = CircleOptions { method: m, ..Default::default() };
        g.bench_function(m.name(), |b| b.iter(|| fit_circle_3d(black_box(&pts), &opts).unwrap()));
    }
    g.finish();
}

fn cylinders(c: &mut Criterion) {
    let (pts, _) = barrel();
    let opts = CylinderOptions::default();
    c.bench_function("cylinder_lm_549", |b| b.iter(|| fit_cylinder(black_box(&pts), &opts).unwrap()));
}

fn thesis_ga(c: &mut Criterion) {
    let (pts, axis) = barrel();
    // The thesis' experimental configuration: intermediate frame (§6.2).
    let z = axis.into_inner();
    let x = z.cross(&Vector3::z()).normalize();
    let frame = intermediate_frame(&pts, &rotation_from_axes(&x, &z.cross(&x), &z));
    let opts = ThesisGaOptions { intermediate: Some(frame), ..Default::default() };
    let mut g = c.benchmark_group("cylinder_ga_thesis");
    g.sample_size(10).measurement_time(Duration::from_secs(20));
    g.bench_function("pop500_gen1000_549pts", |b| {
        b.iter(|| fit_cylinder_thesis_ga(black_box(&pts), &opts, |_| {}).unwrap())
    });
    g.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default();
    targets = circles, cylinders, thesis_ga
}
criterion_main!(benches);
