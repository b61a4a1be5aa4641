//! The self-calibration analysis of thesis §4.4.1-4.4.2 (after Gong et al.
//! 2000): why a tool + camera link extension cannot be identified from
//! hole-distance measurements.
//!
//! Pure. For target pairs `(i, j)` measured from robot orientations
//! `R_Ei`, `R_Ej`, Eq. 4.44 gives one row
//! `G_ij = 2 (X_ci − X_cj)ᵀ (R_Ei − R_Ej) J_E` with `J_E` the 3×12 position
//! Jacobian of the two extension links (six errors each, Fig. 4-6). Stacked
//! (Eq. 4.45) `G = M · 2J_E` with `M` n×3, hence `GᵀG = 4 J_Eᵀ D J_E`
//! (Eq. 4.49) and `rank(GᵀG) ≤ 3` (Eq. 4.50) for any number of
//! measurements: nine of the twelve parameters are never identifiable.

use crate::math::{Rot3, Vector3};
use nalgebra::{DMatrix, SMatrix};
use serde::Serialize;

/// One distance measurement between two targets.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetPair {
    /// Measured position of target i (base frame), mm.
    pub x_i: Vector3,
    /// Measured position of target j, mm.
    pub x_j: Vector3,
    /// Flange orientation when measuring i.
    pub r_i: Rot3,
    /// Flange orientation when measuring j.
    pub r_j: Rot3,
}

/// The 3×12 position Jacobian of a two-link extension (Eq. 4.11, position
/// rows, per link): link 1 from the flange to the second link's origin
/// (`link1_mm`), link 2 from there to the camera point (`link2_mm`), both
/// aligned with the flange frame (Fig. 4-5/4-6).
#[must_use]
pub fn extension_jacobian(link1_mm: &Vector3, link2_mm: &Vector3) -> SMatrix<f64, 3, 12> {
    let mut j = SMatrix::<f64, 3, 12>::zeros();
    let levers = [link1_mm + link2_mm, *link2_mm];
    for (k, lever) in levers.iter().enumerate() {
        for (i, e) in [Vector3::x(), Vector3::y(), Vector3::z()].iter().enumerate() {
            j.fixed_view_mut::<3, 1>(0, 6 * k + i).copy_from(e);
            j.fixed_view_mut::<3, 1>(0, 6 * k + 3 + i).copy_from(&e.cross(lever));
        }
    }
    j
}

/// `G` of Eq. 4.45 (n×12).
#[must_use]
pub fn g_matrix(pairs: &[TargetPair], j_e: &SMatrix<f64, 3, 12>) -> DMatrix<f64> {
    let mut g = DMatrix::zeros(pairs.len(), 12);
    for (row, p) in pairs.iter().enumerate() {
        let d = p.x_i - p.x_j;
        let dr = p.r_i.matrix() - p.r_j.matrix();
        let r = (d.transpose() * dr * j_e) * 2.0;
        for c in 0..12 {
            g[(row, c)] = r[(0, c)];
        }
    }
    g
}

/// The rank analysis.
#[derive(Debug, Clone, Serialize)]
pub struct SelfCalReport {
    /// Number of measurement rows.
    pub rows: usize,
    /// Number of unknowns (12).
    pub unknowns: usize,
    /// Numerical rank of `GᵀG` (singular values above `1e-9 ×` the largest).
    pub rank: usize,
    /// Singular values of `GᵀG`, descending.
    pub singular_values: Vec<f64>,
    /// The bound of Eq. 4.50.
    pub rank_bound: usize,
}

/// Analyse a set of measurements.
#[must_use]
pub fn analyze(pairs: &[TargetPair], j_e: &SMatrix<f64, 3, 12>) -> SelfCalReport {
    let g = g_matrix(pairs, j_e);
    let gtg = g.transpose() * &g;
    let mut s: Vec<f64> = gtg.singular_values().iter().copied().collect();
    s.sort_by(|a, b| b.total_cmp(a));
    let tol = 1e-9 * s.first().copied().unwrap_or(0.0);
    let rank = s.iter().filter(|v| **v > tol).count();
    SelfCalReport { rows: pairs.len(), unknowns: 12, rank, singular_values: s, rank_bound: 3 }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::rotation_from_euler_zyx_deg;

    /// Eq. 4.50: however many and however varied the measurements, the
    /// rank never exceeds 3 of 12.
    #[test]
    fn rank_never_exceeds_three() {
        let j = extension_jacobian(&Vector3::new(0.0, 0.0, 370.5), &Vector3::new(80.0, 0.0, -150.0));
        let pairs: Vec<TargetPair> = (0..200)
            .map(|k| {
                let f = k as f64;
                TargetPair {
                    x_i: Vector3::new(
                        1000.0 + 7.0 * f,
                        (f * 1.3).sin() * 300.0,
                        500.0 + (f * 0.7).cos() * 200.0,
                    ),
                    x_j: Vector3::new(900.0 - 3.0 * f, (f * 0.9).cos() * 250.0, 450.0),
                    r_i: rotation_from_euler_zyx_deg(f * 13.0, 80.0 - f % 40.0, f * 7.0),
                    r_j: rotation_from_euler_zyx_deg(-f * 11.0, 60.0 + f % 30.0, f * 3.0),
                }
            })
            .collect();
        let r = analyze(&pairs, &j);
        assert_eq!(r.rank, 3, "{:?}", r.singular_values);
        assert!(r.singular_values[3] < 1e-9 * r.singular_values[0]);
    }
}
