//! Plane fits: orthogonal total least squares (default) and the thesis'
//! vertical-distance form of Appendix A (for comparison only).
//!
//! Pure: no I/O.

use super::{validate_points, FitError, FitWarning, NoiseModel, Residuals};
use crate::math::{centroid, scatter, sorted_symmetric_eigen, Dir3, Matrix3, Point3, Real, Vector3};
use serde::Serialize;

/// A fitted plane `{p : n·(p − point) = 0}`.
#[derive(Debug, Clone, Serialize)]
pub struct PlaneFit {
    /// The centroid of the points (a point on the plane), mm.
    pub point: Point3,
    /// Unit normal. Sign: toward the sensor origin, `n·(0 − point) ≥ 0`, so
    /// a digitized face's normal points at the digitizer.
    pub normal: Dir3,
    /// First in-plane principal direction (largest spread).
    pub u: Vector3,
    /// Second in-plane principal direction; `(u, v, normal)` is right-handed.
    pub v: Vector3,
    /// In-plane second moments along `u` and `v`, mm² (`λ₁ ≥ λ₂`).
    pub in_plane_moments: [Real; 2],
    /// Residuals (signed distances along `normal`).
    pub residuals: Residuals,
    /// Noise variance used for the covariance, mm².
    pub sigma2: Real,
    /// Covariance of the normal vector (3×3, world frame, rad²), first order:
    /// `σ²/N · (u uᵀ/λ₁ + v vᵀ/λ₂)` (fitting.md §1.4, plane CRLB).
    pub normal_covariance: Matrix3,
    /// Variance of the offset along the normal at the centroid, mm².
    pub offset_variance: Real,
    /// Number of points.
    pub n_points: usize,
    /// Warnings.
    pub warnings: Vec<FitWarning>,
}

impl PlaneFit {
    /// Signed distance of `p` from the plane, positive on the normal's side.
    #[must_use]
    pub fn signed_distance(&self, p: &Point3) -> Real {
        self.normal.dot(&(p - self.point))
    }

    /// Orthogonal projection of `p` onto the plane.
    #[must_use]
    pub fn project(&self, p: &Point3) -> Point3 {
        p - self.normal.into_inner() * self.signed_distance(p)
    }
}

/// The frame of an orthogonal plane fit, without its residuals and
/// covariance (what the circle needs of it).
pub(crate) struct PlaneFrame {
    /// The centroid, mm.
    pub(crate) point: Point3,
    /// Unit normal, toward the sensor origin (as [`PlaneFit::normal`]).
    pub(crate) normal: Dir3,
    /// First in-plane principal direction.
    pub(crate) u: Vector3,
    /// `normal × u`.
    pub(crate) v: Vector3,
    /// The scatter's eigenvalues, largest first (`λ₁ ≥ λ₂ ≥ λ₃ ≥ 0`), mm².
    pub(crate) moments: [Real; 3],
    /// The exact repeats among the points, if any.
    pub(crate) duplicates: Option<FitWarning>,
}

/// [`fit_plane`]'s frame: the checks, the centroid and the scatter's
/// eigenvectors.
///
/// # Errors
/// As [`fit_plane`].
pub(crate) fn plane_frame(points: &[Point3]) -> Result<PlaneFrame, FitError> {
    let duplicates = validate_points(points, "plane", 3)?;
    let c = centroid(points);
    let s = scatter(points, &c);
    let (vals, vecs) = sorted_symmetric_eigen(&s);
    let (l3, l2, l1) = (vals[0].max(0.0), vals[1].max(0.0), vals[2].max(0.0));
    if l2 <= 1e-12 * l1 || l1 == 0.0 {
        return Err(FitError::Degenerate {
            model: "plane",
            reason: format!(
                "points are collinear (spread {:.3e} mm across the line vs {:.3e} mm along it)",
                l2.sqrt(),
                l1.sqrt()
            ),
        });
    }
    let mut n = vecs[0];
    if n.dot(&(-c.coords)) < 0.0 {
        n = -n;
    }
    let u = vecs[2];
    let v = n.cross(&u);
    Ok(PlaneFrame { point: c, normal: Dir3::new_unchecked(n), u, v, moments: [l1, l2, l3], duplicates })
}

/// Orthogonal (total) least-squares plane: centroid and the eigenvector of
/// the smallest eigenvalue of the centred scatter matrix — the same as the
/// smallest right singular vector of the centred N×3 data (fitting.md §1.5).
///
/// # Errors
/// Fewer than 3 distinct points, non-finite input, or collinear points
/// (the second in-plane moment is below `(1e-6)²` of the first).
pub fn fit_plane(points: &[Point3], noise: NoiseModel) -> Result<PlaneFit, FitError> {
    let PlaneFrame { point: c, normal: n, u, v, moments: [l1, l2, l3], duplicates: dup } =
        plane_frame(points)?;
    let per_point: Vec<Real> = points.iter().map(|p| n.dot(&(p - c))).collect();
    let count = points.len();
    let residuals = Residuals::new(per_point, &vec![true; count]);
    let sum_sq = l3 * count as Real;
    let sigma2 = noise.variance(sum_sq, count.saturating_sub(3));
    let nn = count as Real;
    let normal_covariance = (u * u.transpose() / l1 + v * v.transpose() / l2) * (sigma2 / nn);
    Ok(PlaneFit {
        point: c,
        normal: n,
        u,
        v,
        in_plane_moments: [l1, l2],
        residuals,
        sigma2,
        normal_covariance,
        offset_variance: sigma2 / nn,
        n_points: count,
        warnings: dup.into_iter().collect(),
    })
}

/// The thesis' Appendix A plane `z = E·x + F·y + G`, fitted by minimising
/// vertical distances (Eq. A.A.3-A.A.4). Kept to reproduce and compare; it
/// is biased for tilted planes and undefined for vertical ones, which is why
/// [`fit_plane`] is the default.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct VerticalPlaneFit {
    /// Coefficients `[E, F, G]`.
    pub coefficients: [Real; 3],
    /// The same plane as a unit normal (`(−E, −F, 1)` normalised).
    pub normal: Dir3,
    /// RMS of the vertical residuals `z_i − (E x_i + F y_i + G)`, mm.
    pub rms_vertical: Real,
}

/// Fit Appendix A's vertical-distance plane.
///
/// # Errors
/// Fewer than 3 points, non-finite input, or a plane containing the z
/// direction (the normal equations are singular).
pub fn fit_plane_vertical(points: &[Point3]) -> Result<VerticalPlaneFit, FitError> {
    validate_points(points, "plane", 3)?;
    // Centre for conditioning; G is recovered afterwards.
    let c = centroid(points);
    let mut a = nalgebra::Matrix2::<Real>::zeros();
    let mut b = nalgebra::Vector2::<Real>::zeros();
    for p in points {
        let d = p - c;
        a += nalgebra::Vector2::new(d.x, d.y) * nalgebra::RowVector2::new(d.x, d.y);
        b += nalgebra::Vector2::new(d.x, d.y) * d.z;
    }
    let scale = a.trace().max(Real::MIN_POSITIVE);
    if a.determinant().abs() <= 1e-12 * scale * scale {
        return Err(FitError::Degenerate {
            model: "plane (z = Ex + Fy + G)",
            reason: "the plane contains the z direction; vertical distances are undefined".into(),
        });
    }
    let ef = a.lu().solve(&b).ok_or_else(|| FitError::Degenerate {
        model: "plane (z = Ex + Fy + G)",
        reason: "singular normal equations".into(),
    })?;
    let (e, f) = (ef.x, ef.y);
    let g = c.z - e * c.x - f * c.y;
    let rms = (points.iter().map(|p| (p.z - (e * p.x + f * p.y + g)).powi(2)).sum::<Real>()
        / points.len() as Real)
        .sqrt();
    Ok(VerticalPlaneFit {
        coefficients: [e, f, g],
        normal: Dir3::new_normalize(Vector3::new(-e, -f, 1.0)),
        rms_vertical: rms,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(n: &Vector3, off: &Point3) -> Vec<Point3> {
        let nd = Dir3::new_normalize(*n);
        let (u, v) = crate::math::perpendicular_basis(&nd);
        let mut pts = Vec::new();
        for i in 0..5 {
            for j in 0..4 {
                pts.push(off + u * (i as Real * 10.0) + v * (j as Real * 7.0));
            }
        }
        pts
    }

    #[test]
    fn exact_plane_far_from_origin() {
        let n = Vector3::new(0.3, -0.2, 0.9).normalize();
        let pts = grid(&n, &Point3::new(400.0, -300.0, 1900.0));
        let f = fit_plane(&pts, NoiseModel::FromResiduals).unwrap();
        assert!(f.residuals.max_abs < 1e-9);
        assert!(crate::math::line_angle(&f.normal, &n) < 1e-12);
        // Normal faces the origin.
        assert!(f.normal.dot(&(-f.point.coords)) > 0.0);
        let vf = fit_plane_vertical(&pts).unwrap();
        assert!(crate::math::line_angle(&vf.normal, &n) < 1e-10);
    }

    #[test]
    fn collinear_is_refused() {
        let pts: Vec<Point3> = (0..10).map(|i| Point3::new(i as Real, 2.0 * i as Real, 3.0)).collect();
        assert!(matches!(fit_plane(&pts, NoiseModel::FromResiduals), Err(FitError::Degenerate { .. })));
    }

    #[test]
    fn vertical_plane_refused_by_appendix_a_form() {
        let pts = grid(&Vector3::new(1.0, 0.0, 0.0), &Point3::new(5.0, 0.0, 0.0));
        assert!(fit_plane_vertical(&pts).is_err());
        assert!(fit_plane(&pts, NoiseModel::FromResiduals).is_ok());
    }

    #[test]
    fn too_few_and_nan() {
        let pts = [Point3::new(0.0, 0.0, 0.0), Point3::new(1.0, 0.0, 0.0)];
        assert!(matches!(
            fit_plane(&pts, NoiseModel::FromResiduals),
            Err(FitError::NotEnoughPoints { got: 2, need: 3, .. })
        ));
        let pts = [Point3::new(0.0, 0.0, 0.0), Point3::new(1.0, f64::NAN, 0.0), Point3::new(0.0, 1.0, 0.0)];
        assert!(matches!(
            fit_plane(&pts, NoiseModel::FromResiduals),
            Err(FitError::NonFinite { index: 1, .. })
        ));
    }
}
