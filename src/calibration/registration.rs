//! Vision-to-base registration from flange poses (thesis Eq. 3.13-3.15).
//!
//! Pure. Each robot pose gives `base_from_vision = base_from_flange ·
//! (vision_from_flange)⁻¹`. With several poses the estimates should agree if
//! the robot itself is calibrated (the thesis' assumption, §3.3); their
//! spread is the consistency report, and their least-squares mean
//! (translation mean, chordal rotation mean by SVD) the estimate.

use crate::math::{iso_from_parts, Iso3, Matrix3, Rot3, Vector3};
use serde::Serialize;

/// One robot pose with the flange as the controller and the digitizer saw it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PosePair {
    /// From the controller (tool0 in base).
    pub base_from_flange: Iso3,
    /// From the flange circle fit.
    pub vision_from_flange: Iso3,
}

/// Registration result.
#[derive(Debug, Clone, Serialize)]
pub struct Registration {
    /// The estimate.
    pub base_from_vision: Iso3,
    /// Per pose: distance of its estimate's origin from the mean, mm.
    pub translation_deviation_mm: Vec<f64>,
    /// Per pose: rotation angle between its estimate and the mean, degrees.
    pub rotation_deviation_deg: Vec<f64>,
}

/// Least-squares registration.
///
/// # Panics
/// On an empty slice (callers check).
#[must_use]
pub fn register(pairs: &[PosePair]) -> Registration {
    assert!(!pairs.is_empty(), "registration needs at least one pose");
    let each: Vec<Iso3> = pairs.iter().map(|p| p.base_from_flange * p.vision_from_flange.inverse()).collect();
    let t = each.iter().fold(Vector3::zeros(), |s, e| s + e.translation.vector) / each.len() as f64;
    let sum = each.iter().fold(Matrix3::zeros(), |s, e| s + e.rotation.to_rotation_matrix().matrix());
    let svd = sum.svd(true, true);
    let (u, vt) = (svd.u.expect("u"), svd.v_t.expect("v_t"));
    let mut d = Matrix3::identity();
    d[(2, 2)] = (u * vt).determinant().signum();
    let r = Rot3::from_matrix_unchecked(u * d * vt);
    let mean = iso_from_parts(&r, &t);
    Registration {
        base_from_vision: mean,
        translation_deviation_mm: each.iter().map(|e| (e.translation.vector - t).norm()).collect(),
        rotation_deviation_deg: each
            .iter()
            .map(|e| e.rotation.angle_to(&mean.rotation).to_degrees())
            .collect(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::PoseXyzEulerDeg;

    #[test]
    fn consistent_poses_agree() {
        let base_from_vision =
            PoseXyzEulerDeg { xyz_mm: [2500.0, -300.0, 900.0], ezyx_deg: [170.0, 5.0, -90.0] }.to_iso();
        let pairs: Vec<PosePair> = [[0.0, 90.0, 0.0], [20.0, 80.0, 5.0], [-10.0, 85.0, -20.0]]
            .iter()
            .map(|e| {
                let bf = PoseXyzEulerDeg { xyz_mm: [1150.8, 28.7, 1324.9], ezyx_deg: *e }.to_iso();
                PosePair { base_from_flange: bf, vision_from_flange: base_from_vision.inverse() * bf }
            })
            .collect();
        let r = register(&pairs);
        assert!((r.base_from_vision.translation.vector - base_from_vision.translation.vector).norm() < 1e-9);
        assert!(r.rotation_deviation_deg.iter().all(|d| *d < 1e-9));
    }
}
