//! Shared helpers of the integration tests.

use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

/// The seeded generator every test uses (house style: injected, seeded RNG).
pub(crate) fn rng(seed: u64) -> Xoshiro256PlusPlus {
    Xoshiro256PlusPlus::seed_from_u64(seed)
}

/// Root mean square.
pub(crate) fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
}

/// Arithmetic mean.
pub(crate) fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

/// Closed-form arc moments of fitting.md §1.4 for a symmetric arc of total
/// span `span` (radians): `(C1, C2, S2, D)`.
pub(crate) fn arc_moments(span: f64) -> (f64, f64, f64, f64) {
    let a = span / 2.0;
    let c1 = a.sin() / a;
    let c2 = 0.5 + (2.0 * a).sin() / (4.0 * a);
    let s2 = 0.5 - (2.0 * a).sin() / (4.0 * a);
    (c1, c2, s2, c2 - c1 * c1)
}
