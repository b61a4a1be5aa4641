//! The tool's six geometric errors and how they act on the nominal tool
//! frame (thesis Eq. 3.16-3.19, 4.4-4.8).
//!
//! Pure. Convention (the one that reproduces the thesis' Table 6-4 →
//! Tables 6-16/6-17, see `docs/CALIBRATION.md`):
//!
//! ```text
//! Δg = [Δx Δy Δz δx δy δz]                               (Eq. 4.4)
//! R  = R_nom · Rz(δz) · Ry(δy) · Rx(δx)                    (orientation errors in R_T^E, Eq. 4.8)
//! P  = P_nom + R_nom · Δp                                  (position errors along the nominal tool axes)
//! ```
//!
//! `R_nom` may be a measured, not exactly orthonormal matrix (the thesis'
//! Table 6-4); [`Frame`] keeps it as given so that the reproduction can use
//! the thesis' own numbers, and [`Frame::projected`] gives the nearest
//! rigid transform for everything else.

use crate::math::{
    euler_zyx_from_rotation, orthonormalize, rot_x, rot_y, rot_z, FrameError, Iso3, Matrix3, Orthonormalized,
    Rot3, Vector3,
};
use serde::Serialize;

/// A tool frame in the flange frame as a (possibly non-orthonormal)
/// rotation matrix and a position, mm — the thesis' Table 6-4 rows.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Frame {
    /// Rotation matrix (rows as printed).
    pub rotation: Matrix3,
    /// Position, mm.
    pub position: Vector3,
}

impl Frame {
    /// From a rigid transform.
    #[must_use]
    pub fn from_iso(iso: &Iso3) -> Self {
        Self { rotation: *iso.rotation.to_rotation_matrix().matrix(), position: iso.translation.vector }
    }

    /// The nearest rigid transform (polar projection of the rotation), with
    /// the report of how far the matrix was from orthonormal.
    ///
    /// # Errors
    /// A reflection, a non-finite matrix, or one further than `tolerance`
    /// from orthonormal.
    pub fn projected(&self, tolerance: f64) -> Result<(Iso3, Orthonormalized), FrameError> {
        let o = orthonormalize(&self.rotation, tolerance)?;
        Ok((crate::math::iso_from_parts(&o.rotation, &self.position), o))
    }
}

/// Order and names of the six degrees of freedom.
pub const DOF_NAMES: [&str; 6] = ["dx", "dy", "dz", "rx", "ry", "rz"];

/// The six geometric errors `Δg` (Eq. 4.4): position in mm along the
/// nominal tool axes, angles in radians of `Rz(δz)·Ry(δy)·Rx(δx)`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct ToolError {
    /// `[Δx, Δy, Δz]`, mm.
    pub position_mm: [f64; 3],
    /// `[δx, δy, δz]`, radians.
    pub angles_rad: [f64; 3],
}

impl ToolError {
    /// As a 6-vector `[Δx Δy Δz δx δy δz]`.
    #[must_use]
    pub fn to_array(&self) -> [f64; 6] {
        let [a, b, c] = self.position_mm;
        let [d, e, f] = self.angles_rad;
        [a, b, c, d, e, f]
    }

    /// From a 6-vector `[Δx Δy Δz δx δy δz]`.
    #[must_use]
    pub fn from_array(g: [f64; 6]) -> Self {
        Self { position_mm: [g[0], g[1], g[2]], angles_rad: [g[3], g[4], g[5]] }
    }

    /// `Rz(δz)·Ry(δy)·Rx(δx)`.
    #[must_use]
    pub fn rotation(&self) -> Matrix3 {
        let [x, y, z] = self.angles_rad;
        rot_z(z) * rot_y(y) * rot_x(x)
    }

    /// The calibrated frame: `R = R_nom·R(δ)`, `P = P_nom + R_nom·Δp`.
    #[must_use]
    pub fn apply(&self, nominal: &Frame) -> Frame {
        Frame {
            rotation: nominal.rotation * self.rotation(),
            position: nominal.position + nominal.rotation * Vector3::from(self.position_mm),
        }
    }

    /// The calibrated rigid transform of a rigid nominal.
    #[must_use]
    pub fn apply_iso(&self, nominal: &Iso3) -> Iso3 {
        let f = self.apply(&Frame::from_iso(nominal));
        crate::math::iso_from_parts(&Rot3::from_matrix_unchecked(f.rotation), &f.position)
    }

    /// The exact error between two rigid frames: `R(δ) = R_nomᵀ R_m`,
    /// `Δp = R_nomᵀ (P_m − P_nom)` (the closed-form least-squares solution
    /// for one measured frame).
    #[must_use]
    pub fn between(nominal: &Iso3, measured: &Iso3) -> Self {
        let r_nom = nominal.rotation.to_rotation_matrix();
        let dr = r_nom.inverse() * measured.rotation.to_rotation_matrix();
        let (z, y, x) = euler_zyx_from_rotation(&dr);
        let dp = r_nom.inverse() * (measured.translation.vector - nominal.translation.vector);
        Self { position_mm: [dp.x, dp.y, dp.z], angles_rad: [x, y, z] }
    }

    /// Position change magnitude, mm, and rotation angle, radians.
    #[must_use]
    pub fn magnitudes(&self) -> (f64, f64) {
        let p = Vector3::from(self.position_mm).norm();
        let r = Rot3::from_matrix_unchecked(self.rotation()).angle();
        (p, r)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::PoseXyzEulerDeg;
    use proptest::prelude::*;

    proptest! {
        /// `between` inverts `apply` for rigid frames.
        #[test]
        fn between_inverts_apply(
            x in -5.0f64..5.0, y in -5.0f64..5.0, z in -5.0f64..5.0,
            a in -0.1f64..0.1, b in -0.1f64..0.1, c in -0.1f64..0.1,
            ez in -180.0f64..180.0, ey in -80.0f64..80.0,
        ) {
            let nominal = PoseXyzEulerDeg { xyz_mm: [10.0, -20.0, 370.5], ezyx_deg: [ez, ey, 30.0] }.to_iso();
            let e = ToolError { position_mm: [x, y, z], angles_rad: [a, b, c] };
            let measured = e.apply_iso(&nominal);
            let back = ToolError::between(&nominal, &measured);
            for (p, q) in back.to_array().iter().zip(e.to_array()) {
                prop_assert!((p - q).abs() < 1e-9);
            }
        }
    }
}
