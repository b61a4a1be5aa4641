//! Cramér-Rao (KCR) lower bounds of the fits (pure): the closed forms of
//! `fitting.md` §1.4 (circle) and §2.7 (cylinder), and a numeric bound from
//! the expected Fisher information for any residual model (the thesis'
//! five-parameter cylinder of §5.3, whose bound has no simple closed form).
//!
//! Used by `toolcal study` to draw the bound beside the estimators. The
//! accuracy tests (`tests/integration/crlb.rs`) keep their own copy of the
//! closed forms on purpose: a wrong bound here cannot pass its own test.
//!
//! All bounds are for isotropic Gaussian noise σ per coordinate, points
//! uniform in angle over a symmetric arc (and in height over the barrel's
//! length), at the truth; they are asymptotic (large N), so below about ten
//! points the estimators' RMS is not expected to follow them.

use crate::math::{Point3, Real};
use nalgebra::{DMatrix, DVector};

/// `(C1, C2, S2, D)` of a symmetric arc of total `span` (radians),
/// `fitting.md` §1.4: `C1 = sin α/α`, `C2 = ½ + sin 2α/(4α)`,
/// `S2 = ½ − sin 2α/(4α)`, `D = C2 − C1²`, α = span/2.
#[must_use]
pub fn arc_moments(span: Real) -> (Real, Real, Real, Real) {
    let a = span / 2.0;
    let c1 = a.sin() / a;
    let c2 = 0.5 + (2.0 * a).sin() / (4.0 * a);
    let s2 = 0.5 - (2.0 * a).sin() / (4.0 * a);
    (c1, c2, s2, c2 - c1 * c1)
}

/// The bound of a 3-D circle fit (RMS values, mm and radians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CircleBound {
    /// sd of the radius.
    pub radius: Real,
    /// RMS of the centre in the circle's plane.
    pub centre_in_plane: Real,
    /// RMS of the centre in 3-D.
    pub centre_3d: Real,
    /// RMS angle of the normal, radians.
    pub normal: Real,
}

/// `fitting.md` §1.4: `n` points over `span` radians of a circle of
/// `radius`, noise σ.
#[must_use]
pub fn circle(n: usize, sigma: Real, radius: Real, span: Real) -> CircleBound {
    let (_, c2, s2, d) = arc_moments(span);
    let v = sigma * sigma / n as Real;
    let in_plane = v / d + v / s2;
    let along_normal = v * c2 / d;
    let tilt = v / (radius * radius) * (1.0 / d + 1.0 / s2);
    CircleBound {
        radius: (v * c2 / d).sqrt(),
        centre_in_plane: in_plane.sqrt(),
        centre_3d: (in_plane + along_normal).sqrt(),
        normal: tilt.sqrt(),
    }
}

/// The bound of a cylinder fit (RMS values, mm and radians).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CylinderBound {
    /// sd of the radius.
    pub radius: Real,
    /// RMS of the axis position at mid-length, perpendicular to the axis.
    pub position_mid: Real,
    /// RMS angle of the axis, radians.
    pub angle: Real,
}

/// `fitting.md` §2.7: `n` points on `length` of a barrel over `span`
/// radians of its circumference, noise σ. The radius does not enter.
#[must_use]
pub fn cylinder(n: usize, sigma: Real, length: Real, span: Real) -> CylinderBound {
    let (_, c2, s2, d) = arc_moments(span);
    let v = sigma * sigma / n as Real;
    CylinderBound {
        radius: (v * c2 / d).sqrt(),
        position_mid: (v / d + v / s2).sqrt(),
        angle: (12.0 * v / (length * length) * (1.0 / c2 + 1.0 / s2)).sqrt(),
    }
}

/// The effective σ of points with their own σᵢ, for the closed forms:
/// weighted least squares has Fisher information `Σ gᵢgᵢᵀ/σᵢ²`, so where
/// the σᵢ do not depend on where the points lie, `σ²/n` of the closed
/// forms becomes `1/Σ(1/σᵢ²)`: `σ_eff = (mean of 1/σᵢ²)^(-1/2)` at the same
/// `n`. `None` for an empty slice or a σ that is not positive.
#[must_use]
pub fn effective_sigma(sigmas: &[Real]) -> Option<Real> {
    if sigmas.is_empty() || sigmas.iter().any(|s| !(s.is_finite() && *s > 0.0)) {
        return None;
    }
    let info = sigmas.iter().map(|s| 1.0 / (s * s)).sum::<Real>() / sigmas.len() as Real;
    Some(info.sqrt().recip())
}

/// [`circle`] for points with their own σᵢ ([`effective_sigma`]).
#[must_use]
pub fn circle_weighted(sigmas: &[Real], radius: Real, span: Real) -> Option<CircleBound> {
    effective_sigma(sigmas).map(|s| circle(sigmas.len(), s, radius, span))
}

/// [`cylinder`] for points with their own σᵢ ([`effective_sigma`]).
#[must_use]
pub fn cylinder_weighted(sigmas: &[Real], length: Real, span: Real) -> Option<CylinderBound> {
    effective_sigma(sigmas).map(|s| cylinder(sigmas.len(), s, length, span))
}

/// The bound on `params` of any model whose per-point residual (signed
/// geometric distance) is `residual(params, p)`: `σ² (Σ g gᵀ)⁻¹` with
/// `g = ∂residual/∂params` by central differences at the truth, the sum
/// over `sample` (noise-free points drawn as the data would be) scaled to
/// `n` points — the expected Fisher information. `None` when it is singular
/// (the model cannot be identified from such points).
#[must_use]
pub fn numeric(
    residual: impl Fn(&[Real], &Point3) -> Real,
    params: &[Real],
    sample: &[Point3],
    n: usize,
    sigma: Real,
) -> Option<DMatrix<Real>> {
    let k = params.len();
    let mut fisher = DMatrix::<Real>::zeros(k, k);
    let mut p = params.to_vec();
    for q in sample {
        let mut g = DVector::<Real>::zeros(k);
        for j in 0..k {
            let h = 1e-6 * params[j].abs().max(1.0);
            p[j] = params[j] + h;
            let up = residual(&p, q);
            p[j] = params[j] - h;
            let down = residual(&p, q);
            p[j] = params[j];
            g[j] = (up - down) / (2.0 * h);
        }
        fisher += &g * g.transpose();
    }
    fisher *= n as Real / sample.len() as Real / (sigma * sigma);
    fisher.try_inverse()
}

#[cfg(test)]
mod tests {
    use super::*;

    // The tables of fitting.md §1.4 (flange: N 58, σ 0.1, R 63) and §2.7
    // (barrel: N 549, σ 0.1, L 150).
    #[test]
    fn the_closed_forms_give_the_reference_tables() {
        for (deg, sd_r, in_plane, c3, normal_deg) in [
            (360.0, 0.0131, 0.0263, 0.0294, 0.0239),
            (180.0, 0.0302, 0.0465, 0.0555, 0.0423),
            (90.0, 0.1350, 0.1524, 0.2036, 0.1386),
        ] {
            let b = circle(58, 0.1, 63.0, f64::to_radians(deg));
            let close = |a: f64, b: f64| (a - b).abs() < 0.0006 + 0.003 * b;
            assert!(close(b.radius, sd_r), "{deg}: {b:?}");
            assert!(close(b.centre_in_plane, in_plane), "{deg}: {b:?}");
            assert!(close(b.centre_3d, c3), "{deg}: {b:?}");
            assert!(close(b.normal.to_degrees(), normal_deg), "{deg}: {b:?}");
        }
        for (deg, sd_r, pos, angle_deg) in
            [(360.0, 0.0043, 0.0085, 0.0113), (180.0, 0.0098, 0.0151, 0.0113), (90.0, 0.0439, 0.0495, 0.0146)]
        {
            let b = cylinder(549, 0.1, 150.0, f64::to_radians(deg));
            let close = |a: f64, b: f64| (a - b).abs() < 0.0002 + 0.01 * b;
            assert!(close(b.radius, sd_r) && close(b.position_mid, pos), "{deg}: {b:?}");
            assert!(close(b.angle.to_degrees(), angle_deg), "{deg}: {b:?}");
        }
    }

    #[test]
    fn the_weighted_bound_is_the_closed_form_at_the_effective_sigma() {
        // Equal σ: the unweighted bound.
        let same = cylinder_weighted(&[0.1; 549], 150.0, 1.0).unwrap();
        assert!((same.radius - cylinder(549, 0.1, 150.0, 1.0).radius).abs() < 1e-15);
        // Half at 0.05, half at 0.2: 1/σ² averages (400 + 25)/2 = 212.5.
        let s = effective_sigma(&[0.05, 0.2]).unwrap();
        assert!((s - 212.5f64.sqrt().recip()).abs() < 1e-12);
        // The numeric bound with per-point σ agrees.
        let sample: Vec<Point3> = (0..3600)
            .map(|i| {
                let t = f64::from(i) * std::f64::consts::TAU / 3600.0;
                Point3::new(5.0 * t.cos(), 5.0 * t.sin(), 0.0)
            })
            .collect();
        let r = |g: &[f64], p: &Point3| ((p.x - g[0]).powi(2) + (p.y - g[1]).powi(2)).sqrt() - g[2];
        let num = numeric(r, &[0.0, 0.0, 5.0], &sample, 16, s).unwrap();
        let closed = circle_weighted(&[0.05, 0.2].repeat(8), 5.0, std::f64::consts::TAU).unwrap();
        assert!((num[(2, 2)].sqrt() - closed.radius).abs() < 1e-9);
        assert!(effective_sigma(&[0.1, 0.0]).is_none() && effective_sigma(&[]).is_none());
    }

    #[test]
    fn the_numeric_bound_agrees_with_the_closed_form() {
        // A full circle in z = 0 as (a, b, R): residual = |p − c| − R.
        let sample: Vec<Point3> = (0..3600)
            .map(|i| {
                let t = f64::from(i) * std::f64::consts::TAU / 3600.0;
                Point3::new(5.0 * t.cos(), 5.0 * t.sin(), 0.0)
            })
            .collect();
        let r = |g: &[f64], p: &Point3| ((p.x - g[0]).powi(2) + (p.y - g[1]).powi(2)).sqrt() - g[2];
        let cov = numeric(r, &[0.0, 0.0, 5.0], &sample, 15, 0.1).unwrap();
        let b = circle(15, 0.1, 5.0, std::f64::consts::TAU);
        assert!(((cov[(0, 0)] + cov[(1, 1)]).sqrt() - b.centre_in_plane).abs() < 1e-6);
        assert!((cov[(2, 2)].sqrt() - b.radius).abs() < 1e-6);
        // Points on a line identify no circle.
        let line: Vec<Point3> = (0..10).map(|i| Point3::new(f64::from(i), 0.0, 0.0)).collect();
        let flat = |g: &[f64], p: &Point3| p.y - g[0] - g[1] * 0.0;
        assert!(numeric(flat, &[0.0, 1.0], &line, 10, 0.1).is_none());
    }
}
