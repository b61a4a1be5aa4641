//! Numeric types, frame conventions and the ABB orientation boundary.
//!
//! Pure: no I/O. Everything in the crate works in **millimetres** and
//! **radians**; degrees appear only where a value crosses the ABB boundary
//! (`OrientZYX`, RAPID text, RWS), and such functions say so in their name.
//!
//! Transforms are named `a_from_b`: `a_from_b * p_in_b = p_in_a`, so chains
//! read right to left (`vision_from_tool = vision_from_flange * flange_from_tool`).
//!
//! # ABB conventions
//! * Quaternion `[q1, q2, q3, q4] = [w, x, y, z]`, canonical sign `q1 >= 0`
//!   ([`AbbQuaternion`]).
//! * `OrientZYX(EZ, EY, EX)` is `R = Rz(EZ)·Ry(EY)·Rx(EX)` — thesis Eq. 3.5-3.9,
//!   the same sequence ABB uses ([`rotation_from_euler_zyx`]).
//!
//! The thesis' Table A-2 prints the flange rotation for `EZ,EY,EX = 0,90,0` as
//! `[[0,1,0],[0,0,1],[-1,0,0]]`, which has determinant −1 (a reflection). The
//! correct matrix is `Ry(90°) = [[0,0,1],[0,1,0],[-1,0,0]]`; see
//! `docs/THESIS.md` and the test `table_a2_is_not_a_rotation`.

use nalgebra as na;
use serde::Serialize;

/// The scalar type of every computation.
pub type Real = f64;
/// A point in 3-D, mm.
pub type Point3 = na::Point3<Real>;
/// A point in 2-D, mm.
pub type Point2 = na::Point2<Real>;
/// A free vector in 3-D.
pub type Vector3 = na::Vector3<Real>;
/// A free vector in 2-D.
pub type Vector2 = na::Vector2<Real>;
/// A 3×3 matrix.
pub type Matrix3 = na::Matrix3<Real>;
/// A unit vector in 3-D (directions, normals, axes).
pub type Dir3 = na::Unit<Vector3>;
/// A rotation in 3-D.
pub type Rot3 = na::Rotation3<Real>;
/// A unit quaternion (nalgebra order: `w` is the scalar part).
pub type UnitQuat = na::UnitQuaternion<Real>;
/// A rigid transform (rotation + translation, mm).
pub type Iso3 = na::Isometry3<Real>;

/// Degrees to radians.
#[must_use]
pub fn deg(x_deg: Real) -> Real {
    x_deg.to_radians()
}

/// Rotation about a coordinate axis, thesis Eq. 3.5 (Z), 3.6 (Y), 3.7 (X).
#[must_use]
pub fn rot_x(angle: Real) -> Matrix3 {
    let (s, c) = angle.sin_cos();
    Matrix3::new(1.0, 0.0, 0.0, 0.0, c, -s, 0.0, s, c)
}

/// See [`rot_x`].
#[must_use]
pub fn rot_y(angle: Real) -> Matrix3 {
    let (s, c) = angle.sin_cos();
    Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c)
}

/// See [`rot_x`].
#[must_use]
pub fn rot_z(angle: Real) -> Matrix3 {
    let (s, c) = angle.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// `R = Rz(ez)·Ry(ey)·Rx(ex)` (thesis Eq. 3.8/3.9; ABB `OrientZYX`), radians.
#[must_use]
pub fn rotation_from_euler_zyx(ez: Real, ey: Real, ex: Real) -> Rot3 {
    Rot3::from_matrix_unchecked(rot_z(ez) * rot_y(ey) * rot_x(ex))
}

/// Euler ZYX angles `(ez, ey, ex)` in radians such that
/// `R = Rz(ez)·Ry(ey)·Rx(ex)`, with `ey ∈ [−π/2, π/2]`.
///
/// At the gimbal lock (`|ey| = π/2`, e.g. the thesis' flange pose
/// `0, 90, 0` of Appendix D) only `ez ∓ ex` is determined; this function then
/// returns `ex = 0` and puts the whole rotation about the vertical into `ez`,
/// so that the round trip through [`rotation_from_euler_zyx`] is exact.
#[must_use]
pub fn euler_zyx_from_rotation(r: &Rot3) -> (Real, Real, Real) {
    let m = r.matrix();
    // From Eq. 3.9: r31 = −sin(ey), r32 = cos(ey) sin(ex), r33 = cos(ey) cos(ex),
    // r21 = cos(ey) sin(ez), r11 = cos(ey) cos(ez).
    let sy = (-m[(2, 0)]).clamp(-1.0, 1.0);
    let cy = (m[(0, 0)].hypot(m[(1, 0)])).max(m[(2, 1)].hypot(m[(2, 2)]));
    if cy > 1e-9 {
        let ey = sy.atan2(cy);
        let ez = m[(1, 0)].atan2(m[(0, 0)]);
        let ex = m[(2, 1)].atan2(m[(2, 2)]);
        (ez, ey, ex)
    } else if sy > 0.0 {
        // ey = +90°: R = [[0, sin(ex−ez), cos(ex−ez)], [0, cos(ex−ez), −sin(ex−ez)], [−1, 0, 0]]
        // with ex = 0: r12 = −sin(ez), r22 = cos(ez).
        let ez = (-m[(0, 1)]).atan2(m[(1, 1)]);
        (ez, std::f64::consts::FRAC_PI_2, 0.0)
    } else {
        // ey = −90°: with ex = 0, r12 = −sin(ez), r22 = cos(ez) as well.
        let ez = (-m[(0, 1)]).atan2(m[(1, 1)]);
        (ez, -std::f64::consts::FRAC_PI_2, 0.0)
    }
}

/// Euler ZYX in **degrees** `(EZ, EY, EX)`, as the FlexPendant and
/// `EulerZYX()` show them.
#[must_use]
pub fn euler_zyx_deg_from_rotation(r: &Rot3) -> [Real; 3] {
    let (z, y, x) = euler_zyx_from_rotation(r);
    [z.to_degrees(), y.to_degrees(), x.to_degrees()]
}

/// `OrientZYX(EZ, EY, EX)` with angles in **degrees** (the ABB boundary).
#[must_use]
pub fn rotation_from_euler_zyx_deg(ez_deg: Real, ey_deg: Real, ex_deg: Real) -> Rot3 {
    rotation_from_euler_zyx(deg(ez_deg), deg(ey_deg), deg(ex_deg))
}

/// A flange or robtarget pose as the controller shows it:
/// `X, Y, Z` in mm and `EZ, EY, EX` in degrees (Appendix D, Table A-1).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct PoseXyzEulerDeg {
    /// Position, mm.
    pub xyz_mm: [Real; 3],
    /// Euler ZYX angles `[EZ, EY, EX]`, degrees.
    pub ezyx_deg: [Real; 3],
}

impl PoseXyzEulerDeg {
    /// The rigid transform this pose describes.
    #[must_use]
    pub fn to_iso(&self) -> Iso3 {
        let r = rotation_from_euler_zyx_deg(self.ezyx_deg[0], self.ezyx_deg[1], self.ezyx_deg[2]);
        Iso3::from_parts(
            na::Translation3::new(self.xyz_mm[0], self.xyz_mm[1], self.xyz_mm[2]),
            UnitQuat::from_rotation_matrix(&r),
        )
    }

    /// The pose of a rigid transform.
    #[must_use]
    pub fn from_iso(iso: &Iso3) -> Self {
        let t = iso.translation.vector;
        Self {
            xyz_mm: [t.x, t.y, t.z],
            ezyx_deg: euler_zyx_deg_from_rotation(&iso.rotation.to_rotation_matrix()),
        }
    }
}

/// A quaternion in ABB order `[q1, q2, q3, q4] = [w, x, y, z]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct AbbQuaternion(pub [Real; 4]);

impl AbbQuaternion {
    /// The canonical ABB quaternion of a rotation: unit norm, `q1 >= 0`.
    ///
    /// At `q1 = 0` (a 180° rotation) the sign is fixed by making the first
    /// non-zero of `q2, q3, q4` positive, so the result is unique.
    #[must_use]
    pub fn from_unit_quat(q: &UnitQuat) -> Self {
        let mut v = [q.w, q.i, q.j, q.k];
        let first = v.iter().copied().find(|c| c.abs() > 1e-15).unwrap_or(1.0);
        if v[0] < 0.0 || (v[0].abs() <= 1e-15 && first < 0.0) {
            v.iter_mut().for_each(|c| *c = -*c);
        }
        Self(v)
    }

    /// Euclidean norm `‖q‖`.
    #[must_use]
    pub fn norm(&self) -> Real {
        self.0.iter().map(|c| c * c).sum::<Real>().sqrt()
    }

    /// The rotation, after normalising. `None` if the norm is not finite or
    /// is zero.
    #[must_use]
    pub fn to_unit_quat(&self) -> Option<UnitQuat> {
        let n = self.norm();
        if !n.is_finite() || n < 1e-12 {
            return None;
        }
        let [w, x, y, z] = self.0;
        Some(UnitQuat::from_quaternion(na::Quaternion::new(w, x, y, z)))
    }
}

/// Result of projecting a measured, not quite orthonormal matrix onto SO(3).
#[derive(Debug, Clone, Serialize)]
pub struct Orthonormalized {
    /// The nearest rotation in the Frobenius norm (polar decomposition).
    pub rotation: Rot3,
    /// `max |(MᵀM − I)_ij|` of the input: how far it was from orthonormal.
    pub orthonormality_error: Real,
    /// `‖M − R‖_F`: how much the projection changed the matrix.
    pub frobenius_change: Real,
    /// Determinant of the input.
    pub determinant: Real,
}

/// Errors of the frame helpers.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FrameError {
    /// The matrix is a reflection or singular, not a rotation.
    #[error("matrix is not a rotation: determinant {determinant:.6} (a rotation has +1)")]
    NotARotation {
        /// Determinant of the offending matrix.
        determinant: Real,
    },
    /// The matrix holds NaN or infinity.
    #[error("matrix has a non-finite entry")]
    NonFinite,
    /// Orthonormality error above the caller's tolerance.
    #[error("matrix is {error:.3e} from orthonormal, above the tolerance {tolerance:.3e}")]
    NotOrthonormal {
        /// `max |(MᵀM − I)_ij|`.
        error: Real,
        /// The tolerance given.
        tolerance: Real,
    },
}

/// `max |(MᵀM − I)_ij|`.
#[must_use]
pub fn orthonormality_error(m: &Matrix3) -> Real {
    (m.transpose() * m - Matrix3::identity()).abs().max()
}

/// Project a measured "rotation" matrix onto the nearest rotation and report
/// how far off it was. Never silent: the caller gets the error numbers and
/// decides; matrices further than `tolerance` from orthonormal are refused,
/// as are reflections (the thesis' Table A-2).
///
/// The thesis' Table 6-4 matrices are off by up to 6e-3, so callers handling
/// those use a tolerance of about 1e-2 and record the reported error.
///
/// # Errors
/// [`FrameError::NonFinite`], [`FrameError::NotARotation`] for `det <= 0`,
/// [`FrameError::NotOrthonormal`] above `tolerance`.
pub fn orthonormalize(m: &Matrix3, tolerance: Real) -> Result<Orthonormalized, FrameError> {
    if m.iter().any(|x| !x.is_finite()) {
        return Err(FrameError::NonFinite);
    }
    let determinant = m.determinant();
    if determinant <= 0.0 {
        return Err(FrameError::NotARotation { determinant });
    }
    let error = orthonormality_error(m);
    if error > tolerance {
        return Err(FrameError::NotOrthonormal { error, tolerance });
    }
    // Polar decomposition through the SVD: R = U Vᵀ, with det(R) = +1
    // guaranteed since det(M) > 0 (Higham, "Computing the polar decomposition").
    let svd = m.svd(true, true);
    let (u, v_t) = (svd.u.expect("u requested"), svd.v_t.expect("v_t requested"));
    let mut r = u * v_t;
    if r.determinant() < 0.0 {
        // Only reachable for nearly singular input; keep det = +1.
        let mut u2 = u;
        u2.column_mut(2).neg_mut();
        r = u2 * v_t;
    }
    Ok(Orthonormalized {
        rotation: Rot3::from_matrix_unchecked(r),
        orthonormality_error: error,
        frobenius_change: (m - r).norm(),
        determinant,
    })
}

/// Two unit vectors `(u, v)` such that `(u, v, n)` is a right-handed
/// orthonormal basis. Branch-light construction of Duff et al., "Building an
/// orthonormal basis, revisited" (JCGT 2017), with no singular direction.
#[must_use]
pub fn perpendicular_basis(n: &Dir3) -> (Vector3, Vector3) {
    let sign = 1.0_f64.copysign(n.z);
    let a = -1.0 / (sign + n.z);
    let b = n.x * n.y * a;
    let u = Vector3::new(1.0 + sign * n.x * n.x * a, sign * b, -sign * n.x);
    let v = Vector3::new(b, sign + n.y * n.y * a, -n.y);
    (u, v)
}

/// Angle between two directions, radians in `[0, π]` (robust near 0 and π).
#[must_use]
pub fn angle_between(a: &Vector3, b: &Vector3) -> Real {
    a.cross(b).norm().atan2(a.dot(b))
}

/// Angle between two lines (unsigned directions), radians in `[0, π/2]`.
#[must_use]
pub fn line_angle(a: &Vector3, b: &Vector3) -> Real {
    a.cross(b).norm().atan2(a.dot(b).abs())
}

/// Skew-symmetric matrix `[v]×` with `[v]× w = v × w`.
#[must_use]
pub fn skew(v: &Vector3) -> Matrix3 {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Centroid of a non-empty point set.
///
/// # Panics
/// On an empty slice (a programmer error: every fit checks its count first).
#[must_use]
pub fn centroid(points: &[Point3]) -> Point3 {
    assert!(!points.is_empty(), "centroid of no points");
    let sum = points.iter().fold(Vector3::zeros(), |acc, p| acc + p.coords);
    Point3::from(sum / points.len() as Real)
}

/// Symmetric scatter matrix `Σ (p − c)(p − c)ᵀ / N` about `c`.
#[must_use]
pub fn scatter(points: &[Point3], c: &Point3) -> Matrix3 {
    let mut m = Matrix3::zeros();
    for p in points {
        let d = p - c;
        m += d * d.transpose();
    }
    m / points.len().max(1) as Real
}

/// Eigen-decomposition of a symmetric 3×3 matrix with eigenvalues sorted
/// ascending and the matching unit eigenvectors as columns.
#[must_use]
pub fn sorted_symmetric_eigen(m: &Matrix3) -> ([Real; 3], [Vector3; 3]) {
    let eig = na::SymmetricEigen::new(*m);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let vals = idx.map(|i| eig.eigenvalues[i]);
    let vecs = idx.map(|i| eig.eigenvectors.column(i).into_owned().normalize());
    (vals, vecs)
}

/// The rotation whose columns are `x, y, z` (assumed orthonormal, right-handed).
#[must_use]
pub fn rotation_from_axes(x: &Vector3, y: &Vector3, z: &Vector3) -> Rot3 {
    Rot3::from_matrix_unchecked(Matrix3::from_columns(&[*x, *y, *z]))
}

/// Build an isometry from a rotation and a translation (mm).
#[must_use]
pub fn iso_from_parts(rotation: &Rot3, translation: &Vector3) -> Iso3 {
    Iso3::from_parts(na::Translation3::from(*translation), UnitQuat::from_rotation_matrix(rotation))
}

/// Rows of a matrix as nested arrays, for JSON output.
#[must_use]
pub fn matrix3_rows(m: &Matrix3) -> [[Real; 3]; 3] {
    [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]]
}

#[cfg(test)]
mod tests {
    use super::*;
    use approx::assert_relative_eq;
    use proptest::prelude::*;

    /// Appendix D's flange pose is at the gimbal lock; the round trip must be exact.
    #[test]
    fn appendix_d_pose_round_trip() {
        let pose = PoseXyzEulerDeg { xyz_mm: [1150.8, 28.7, 1324.9], ezyx_deg: [0.0, 90.0, 0.0] };
        let iso = pose.to_iso();
        let r = iso.rotation.to_rotation_matrix();
        let expected = Matrix3::new(0.0, 0.0, 1.0, 0.0, 1.0, 0.0, -1.0, 0.0, 0.0);
        assert_relative_eq!(*r.matrix(), expected, epsilon = 1e-12);
        let back = PoseXyzEulerDeg::from_iso(&iso);
        for k in 0..3 {
            assert_relative_eq!(back.xyz_mm[k], pose.xyz_mm[k], epsilon = 1e-9);
            assert_relative_eq!(back.ezyx_deg[k], pose.ezyx_deg[k], epsilon = 1e-9);
        }
    }

    /// Table A-2 of the thesis prints a reflection; we refuse it by name.
    #[test]
    fn table_a2_is_not_a_rotation() {
        let printed = Matrix3::new(0.0, 1.0, 0.0, 0.0, 0.0, 1.0, -1.0, 0.0, 0.0);
        assert_relative_eq!(printed.determinant(), -1.0);
        assert!(matches!(
            orthonormalize(&printed, 1e-2),
            Err(FrameError::NotARotation { determinant }) if (determinant + 1.0).abs() < 1e-12
        ));
    }

    /// Table 6-4's measured matrix is ~6e-3 from orthonormal; the projection
    /// reports it instead of hiding it.
    #[test]
    fn table_6_4_measured_is_reported_not_silently_fixed() {
        let m = Matrix3::new(
            0.99973901,
            0.02287969,
            0.00313807,
            0.01369228,
            -0.49987496,
            0.86606358,
            0.01864527,
            -0.86578654,
            -0.49992601,
        );
        let o = orthonormalize(&m, 1e-2).unwrap();
        assert!(o.orthonormality_error > 1e-3 && o.orthonormality_error < 1e-2, "{o:?}");
        assert!(orthonormality_error(o.rotation.matrix()) < 1e-12);
        assert!(matches!(orthonormalize(&m, 1e-4), Err(FrameError::NotOrthonormal { .. })));
    }

    #[test]
    fn gimbal_minus_90() {
        let r = rotation_from_euler_zyx_deg(30.0, -90.0, 0.0);
        let [z, y, x] = euler_zyx_deg_from_rotation(&r);
        assert_relative_eq!(z, 30.0, epsilon = 1e-9);
        assert_relative_eq!(y, -90.0, epsilon = 1e-9);
        assert_relative_eq!(x, 0.0, epsilon = 1e-9);
    }

    #[test]
    fn quaternion_canonical_sign() {
        let q = UnitQuat::from_quaternion(na::Quaternion::new(-0.5, 0.5, -0.5, 0.5));
        let a = AbbQuaternion::from_unit_quat(&q);
        assert!(a.0[0] > 0.0);
        assert_relative_eq!(a.0[1], -0.5);
        // 180° about −x: canonical form has q2 > 0.
        let q = UnitQuat::from_quaternion(na::Quaternion::new(0.0, -1.0, 0.0, 0.0));
        assert_eq!(AbbQuaternion::from_unit_quat(&q).0, [0.0, 1.0, 0.0, 0.0]);
        assert!(AbbQuaternion([0.0; 4]).to_unit_quat().is_none());
        assert!(AbbQuaternion([f64::NAN, 0.0, 0.0, 0.0]).to_unit_quat().is_none());
    }

    proptest! {
        /// Euler ZYX → matrix → Euler → matrix is the identity map on rotations,
        /// including near and at the gimbal lock.
        #[test]
        fn euler_matrix_round_trip(
            z in -180.0f64..180.0, y in prop_oneof![-90.0f64..90.0, Just(90.0), Just(-90.0)],
            x in -180.0f64..180.0,
        ) {
            let r = rotation_from_euler_zyx_deg(z, y, x);
            let [z2, y2, x2] = euler_zyx_deg_from_rotation(&r);
            let r2 = rotation_from_euler_zyx_deg(z2, y2, x2);
            prop_assert!((r.matrix() - r2.matrix()).abs().max() < 1e-9);
        }

        /// Matrix → ABB quaternion → matrix, with the canonical sign.
        #[test]
        fn quaternion_round_trip(z in -180.0f64..180.0, y in -90.0f64..90.0, x in -180.0f64..180.0) {
            let r = rotation_from_euler_zyx_deg(z, y, x);
            let q = AbbQuaternion::from_unit_quat(&UnitQuat::from_rotation_matrix(&r));
            prop_assert!(q.0[0] >= 0.0);
            prop_assert!((q.norm() - 1.0).abs() < 1e-12);
            let back = q.to_unit_quat().unwrap().to_rotation_matrix();
            prop_assert!((r.matrix() - back.matrix()).abs().max() < 1e-12);
        }

        #[test]
        fn basis_is_orthonormal(x in -1.0f64..1.0, y in -1.0f64..1.0, z in -1.0f64..1.0) {
            prop_assume!(Vector3::new(x, y, z).norm() > 1e-3);
            let n = Dir3::new_normalize(Vector3::new(x, y, z));
            let (u, v) = perpendicular_basis(&n);
            prop_assert!((u.norm() - 1.0).abs() < 1e-12 && (v.norm() - 1.0).abs() < 1e-12);
            prop_assert!(u.dot(&v).abs() < 1e-12 && u.dot(&n).abs() < 1e-12);
            prop_assert!((u.cross(&v) - n.into_inner()).norm() < 1e-12);
        }

        #[test]
        fn iso_inverse_is_identity(x in -2000.0f64..2000.0, z in -180.0f64..180.0, y in -90.0f64..90.0) {
            let a_from_b = PoseXyzEulerDeg { xyz_mm: [x, 0.5 * x, 100.0], ezyx_deg: [z, y, 10.0] }.to_iso();
            let id = a_from_b * a_from_b.inverse();
            prop_assert!(id.translation.vector.norm() < 1e-9);
            prop_assert!(id.rotation.angle() < 1e-12);
        }
    }
}
