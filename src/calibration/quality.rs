//! Quality gates of a calibration: no silent wrong answer. Pure.
//!
//! A result that may go into a robot unattended must be right within its
//! stated σ or refused with its cause named. Three checks, all against the
//! *declared* digitizer σ (the FP7000's 0.1 mm, thesis §5.1):
//!
//! * **Residual χ² test.** For a fit with isotropic Gaussian noise σ per
//!   coordinate, `T = Σ r²/σ²` is χ²-distributed on the fit's degrees of
//!   freedom: the 3-D circle's residual is the distance from the circle, two
//!   normal components per point, so `ν = 2N − 6`; the cylinder's is the
//!   distance from the surface, one component, `ν = N − 5`. `T` above the
//!   `1 − 10⁻⁶` quantile refuses the fit (stray points the robust stage did
//!   not catch, a wrong σ, the wrong feature digitized): one false refusal
//!   in a million fits of clean data, and still a refusal for σ̂/σ ≥ 1.15
//!   on 549 barrel points or ≥ 1.33 on 58 flange points. (At 10⁻³ a cell
//!   would refuse clean data about once in 500 sessions — a Monte-Carlo run
//!   of the test suite found one.) `T` below the `10⁻³` quantile is only a
//!   warning (a σ declared too large makes the reported uncertainty
//!   conservative, not wrong).
//! * **Honest covariance.** The fits' covariance is `σ²(JᵀJ)⁻¹` with σ the
//!   declared value; it is scaled by `max(1, σ̂²/σ²)` with `σ̂² = Σr²/ν`,
//!   so the reported uncertainty is never smaller than the data allow and
//!   never zero because a fit has no redundancy.
//! * **Minimum point counts** (`docs/CALIBRATION.md`): below them the χ²
//!   test has too few degrees of freedom to see a problem and the normal's
//!   tilt — which moves the whole tool frame — is poorly determined.
//!
//! The χ² quantile is Wilson–Hilferty's cube-root normal approximation. At
//! the 1 − 10⁻⁶ tail it is 1.6% high at ν = 14, 0.9% at 25, 0.2% at ≥ 100
//! (against the incomplete gamma function): a slightly higher threshold,
//! so an error on the side of not refusing clean data.

/// Upper tail probability at which the χ² gate refuses.
pub const CHI2_ALPHA: f64 = 1e-6;
/// Lower tail probability below which residuals draw a warning.
pub const CHI2_WARN_ALPHA: f64 = 1e-3;

/// The smallest flange-circle count: at 10 points σ = 0.1 mm on a 63 mm
/// rim gives a normal tilt of about σ/(R·√(N/2)) = 0.041° (fitting.md §1),
/// 0.26 mm at a 370 mm TCP, and the χ² test 14 degrees of freedom.
pub const MIN_CIRCLE_POINTS: usize = 10;
/// The smallest barrel count: 30 points give the cylinder's χ² 25 degrees
/// of freedom; the axis direction σ at 150 mm of barrel is then about
/// 0.1·√(12/30)/150 rad = 0.024° (fitting.md §2).
pub const MIN_CYLINDER_POINTS: usize = 30;
/// The smallest count of repeated digitizations of one point (flange x
/// mark, tip, roll feature): three give a spread to check against σ.
pub const MIN_REPEATS: usize = 3;
/// Above this fraction of points rejected as stray, the rest is not trusted.
pub const MAX_REJECTED_FRACTION: f64 = 0.10;

/// `Φ⁻¹(p)` by Acklam's rational approximation (relative error < 1.2e-9).
#[must_use]
pub fn normal_quantile(p: f64) -> f64 {
    const A: [f64; 6] = [
        -3.969683028665376e1,
        2.209460984245205e2,
        -2.759285104469687e2,
        1.38357751867269e2,
        -3.066479806614716e1,
        2.506628277459239,
    ];
    const B: [f64; 5] = [
        -5.447609879822406e1,
        1.615858368580409e2,
        -1.556989798598866e2,
        6.680131188771972e1,
        -1.328068155288572e1,
    ];
    const C: [f64; 6] = [
        -7.784894002430293e-3,
        -3.223964580411365e-1,
        -2.400758277161838,
        -2.549732539343734,
        4.374664141464968,
        2.938163982698783,
    ];
    const D: [f64; 4] = [7.784695709041462e-3, 3.224671290700398e-1, 2.445134137142996, 3.754408661907416];
    let p = p.clamp(1e-300, 1.0 - 1e-16);
    let tail = |q: f64| {
        (((((C[0] * q + C[1]) * q + C[2]) * q + C[3]) * q + C[4]) * q + C[5])
            / ((((D[0] * q + D[1]) * q + D[2]) * q + D[3]) * q + 1.0)
    };
    if p < 0.02425 {
        tail((-2.0 * p.ln()).sqrt())
    } else if p > 1.0 - 0.02425 {
        -tail((-2.0 * (1.0 - p).ln()).sqrt())
    } else {
        let q = p - 0.5;
        let r = q * q;
        (((((A[0] * r + A[1]) * r + A[2]) * r + A[3]) * r + A[4]) * r + A[5]) * q
            / (((((B[0] * r + B[1]) * r + B[2]) * r + B[3]) * r + B[4]) * r + 1.0)
    }
}

/// The `p` quantile of χ² on `nu` degrees of freedom (Wilson–Hilferty).
#[must_use]
pub fn chi2_quantile(p: f64, nu: f64) -> f64 {
    let z = normal_quantile(p);
    let a = 2.0 / (9.0 * nu);
    (nu * (1.0 - a + z * a.sqrt()).powi(3)).max(0.0)
}

/// The χ² check of one fit.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ResidualTest {
    /// `Σ r²/σ²` over the kept points.
    pub chi2: f64,
    /// Degrees of freedom.
    pub dof: usize,
    /// `σ̂/σ`: the a-posteriori σ over the declared one.
    pub ratio: f64,
    /// The refusal threshold on `chi2` (upper [`CHI2_ALPHA`] quantile).
    pub upper: f64,
    /// The warning threshold on `chi2` (lower [`CHI2_WARN_ALPHA`] quantile).
    pub lower: f64,
    /// Whether the fit passes.
    pub passed: bool,
    /// The factor the covariance was scaled by, `max(1, σ̂²/σ²)`.
    pub covariance_scale: f64,
}

/// Test residuals of RMS `rms_mm` over `kept` points, `rows` normal
/// components per point and `params` fitted parameters, against `sigma_mm`.
#[must_use]
pub fn residual_test(rms_mm: f64, kept: usize, rows: usize, params: usize, sigma_mm: f64) -> ResidualTest {
    let dof = (rows * kept).saturating_sub(params);
    // Σr² over the components: the residual norm already sums them per point.
    let chi2 = kept as f64 * rms_mm * rms_mm / (sigma_mm * sigma_mm);
    let nu = dof.max(1) as f64;
    let (upper, lower) = (chi2_quantile(1.0 - CHI2_ALPHA, nu), chi2_quantile(CHI2_WARN_ALPHA, nu));
    let ratio = if dof > 0 { (chi2 / nu).sqrt() } else { 0.0 };
    ResidualTest {
        chi2,
        dof,
        ratio,
        upper,
        lower,
        passed: dof == 0 || chi2 <= upper,
        covariance_scale: (ratio * ratio).max(1.0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_match_tables() {
        // Φ⁻¹ and χ² quantiles from standard tables.
        assert!((normal_quantile(0.975) - 1.959964).abs() < 1e-5);
        assert!((normal_quantile(1e-3) + 3.090232).abs() < 1e-5);
        assert!((chi2_quantile(0.999, 10.0) - 29.588).abs() / 29.588 < 0.01);
        assert!((chi2_quantile(0.999, 100.0) - 149.449).abs() / 149.449 < 0.003);
        assert!((chi2_quantile(0.001, 100.0) - 61.918).abs() / 61.918 < 0.005);
        // 1 − 10⁻⁶ on 100 dof: 182.13 (the incomplete gamma function, bisected); Wilson–Hilferty within 1%.
        assert!((chi2_quantile(1.0 - 1e-6, 100.0) - 182.13).abs() / 182.13 < 0.01);
    }

    #[test]
    fn the_gate_passes_the_declared_sigma_and_refuses_more() {
        // 549 barrel points at the declared σ pass; at 1.2 σ they do not.
        assert!(residual_test(0.1, 549, 1, 5, 0.1).passed);
        assert!(!residual_test(0.12, 549, 1, 5, 0.1).passed);
        assert!(residual_test(0.12 * 2f64.sqrt(), 58, 2, 6, 0.1).passed, "the flange's limit is 1.33");
        assert!(!residual_test(0.14 * 2f64.sqrt(), 58, 2, 6, 0.1).passed);
        let t = residual_test(0.15, 549, 1, 5, 0.1);
        assert!(!t.passed && (t.ratio - 1.5 * (549.0f64 / 544.0).sqrt()).abs() < 1e-9);
        // The circle's distance has two components: rms √2·σ is nominal.
        assert!(residual_test(0.1 * 2f64.sqrt(), 58, 2, 6, 0.1).passed);
        // No redundancy: nothing to test, and the declared σ is used.
        let t = residual_test(0.0, 3, 2, 6, 0.1);
        assert!(t.passed && t.covariance_scale == 1.0);
    }
}
