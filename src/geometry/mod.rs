//! Geometric estimation: planes, circles and cylinders from digitized points.
//!
//! Pure: no I/O. Every fit validates its input (count, finiteness,
//! degeneracy), returns its parameters with per-point residuals, RMS and
//! maximum residual, a covariance `σ̂²(JᵀJ)⁻¹` (σ̂ from the residuals, or the
//! sensor σ when given), the points a robust loss rejected and why, and
//! warnings for results that look precise but are not.
//!
//! Methods and their sources: `docs/FITTING.md`; accuracy is tested against
//! the closed-form Cramér-Rao bounds of `fitting.md` in `tests/integration`.

pub mod bounds;
pub mod circle;
pub mod cylinder;
pub mod plane;

use crate::math::{Point3, Real};
use crate::optimize::lm::RobustLoss;
use serde::Serialize;

/// Errors of the fits.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum FitError {
    /// Fewer (distinct) points than the model needs.
    #[error("need at least {need} distinct points for a {model} fit, got {got}")]
    NotEnoughPoints {
        /// The model.
        model: &'static str,
        /// Points given (distinct).
        got: usize,
        /// Minimum.
        need: usize,
    },
    /// A coordinate is NaN or infinite.
    #[error("point {index} has a non-finite coordinate ({x}, {y}, {z})")]
    NonFinite {
        /// Zero-based index of the point.
        index: usize,
        /// Coordinates as given.
        x: Real,
        /// See `x`.
        y: Real,
        /// See `x`.
        z: Real,
    },
    /// The points do not determine the model (collinear for a circle,
    /// coplanar for a cylinder, …).
    #[error("degenerate input for a {model} fit: {reason}")]
    Degenerate {
        /// The model.
        model: &'static str,
        /// What is degenerate, with the numbers.
        reason: String,
    },
    /// The arc is too short for the radius to mean anything.
    #[error(
        "the points cover only {arc_deg:.1}° of the {model}; the radius would be uncertain by \
         ±{radius_sd_mm:.3} mm (1σ) on r ≈ {radius_mm:.3} mm — digitize more of the circumference"
    )]
    ArcTooShort {
        /// The model.
        model: &'static str,
        /// Angular coverage of the points about the centre or axis, degrees.
        arc_deg: Real,
        /// Radius estimate, mm.
        radius_mm: Real,
        /// Expected standard deviation of the radius, mm.
        radius_sd_mm: Real,
    },
    /// The optimiser did not converge.
    #[error("{model} fit did not converge after {iterations} iterations (rms {rms:.4e} mm)")]
    NotConverged {
        /// The model.
        model: &'static str,
        /// Iterations used.
        iterations: usize,
        /// RMS residual at the last iterate.
        rms: Real,
    },
    /// A setting is out of range.
    #[error("invalid setting: {0}")]
    InvalidSetting(String),
}

/// Something about a fit a user should know although it succeeded.
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
#[non_exhaustive]
pub enum FitWarning {
    /// Points that occur more than once (same coordinates to 1e-9 mm).
    DuplicatePoints {
        /// Zero-based indices of the repeats (the later occurrences).
        indices: Vec<usize>,
    },
    /// A radius that suggests the data are not in millimetres.
    SuspiciousUnits {
        /// The fitted radius, in the data's units.
        radius: Real,
        /// What the value suggests.
        hint: String,
    },
    /// The arc is short: the radius and centre are much less certain than
    /// the residuals suggest.
    ShortArc {
        /// Angular coverage, degrees.
        arc_deg: Real,
        /// Expected 1σ of the radius, mm.
        radius_sd_mm: Real,
    },
    /// Points the robust loss rejected.
    RejectedPoints {
        /// How many.
        count: usize,
    },
    /// The fit residual is far above the stated sensor σ.
    ResidualAboveSensor {
        /// RMS residual, mm.
        rms_mm: Real,
        /// Sensor σ given, mm.
        sensor_sigma_mm: Real,
    },
}

impl std::fmt::Display for FitWarning {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            FitWarning::DuplicatePoints { indices } => {
                // A whole file duplicated lists hundreds: the first ten say
                // where to look, the count says how many (JSON has them all).
                const SHOWN: usize = 10;
                let shown: Vec<String> = indices.iter().take(SHOWN).map(ToString::to_string).collect();
                let more = indices.len().saturating_sub(SHOWN);
                write!(f, "{} duplicate point(s) at index {}", indices.len(), shown.join(", "))?;
                if more > 0 {
                    write!(f, " and {more} more")?;
                }
                Ok(())
            }
            FitWarning::SuspiciousUnits { radius, hint } => write!(f, "radius {radius:.6}: {hint}"),
            FitWarning::ShortArc { arc_deg, radius_sd_mm } => {
                write!(f, "points cover only {arc_deg:.1}°: radius uncertain by ±{radius_sd_mm:.4} mm (1σ)")
            }
            FitWarning::RejectedPoints { count } => {
                write!(f, "{count} point(s) rejected as outliers")
            }
            FitWarning::ResidualAboveSensor { rms_mm, sensor_sigma_mm } => write!(
                f,
                "rms residual {rms_mm:.4} mm is far above the sensor σ {sensor_sigma_mm:.4} mm: \
                 wrong shape, moved part or stray points?"
            ),
        }
    }
}

/// A point a robust loss rejected, with the reason in numbers.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Rejection {
    /// Zero-based index into the input.
    pub index: usize,
    /// Its residual, mm.
    pub residual_mm: Real,
    /// The threshold it exceeded, mm.
    pub threshold_mm: Real,
}

/// Residual statistics of a fit.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Residuals {
    /// Signed orthogonal distance of each point from the fitted shape, mm.
    pub per_point: Vec<Real>,
    /// RMS over the points kept (not rejected), mm.
    pub rms: Real,
    /// Largest absolute residual over the points kept, mm.
    pub max_abs: Real,
    /// With per-point σ: `√(Σ wᵢ rᵢ² / N)` over the points kept, with
    /// `wᵢ = (σ/σᵢ)²` and σ the noise model's (the RMS the residuals would
    /// have at σ); what the χ² gate tests. `None` for an unweighted fit.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weighted_rms: Option<Real>,
}

impl Residuals {
    /// Statistics over the points whose `keep` flag is set.
    #[must_use]
    pub fn new(per_point: Vec<Real>, keep: &[bool]) -> Self {
        let kept: Vec<Real> = per_point.iter().zip(keep).filter(|(_, k)| **k).map(|(r, _)| *r).collect();
        let n = kept.len().max(1) as Real;
        let rms = (kept.iter().map(|r| r * r).sum::<Real>() / n).sqrt();
        let max_abs = kept.iter().fold(0.0, |m: Real, r| m.max(r.abs()));
        Self { per_point, rms, max_abs, weighted_rms: None }
    }

    /// As [`Residuals::new`], with the weighted RMS of relative weights `w`.
    #[must_use]
    pub fn weighted(per_point: Vec<Real>, keep: &[bool], w: &[Real]) -> Self {
        let (mut sum, mut n) = (0.0, 0usize);
        for ((r, k), w) in per_point.iter().zip(keep).zip(w) {
            if *k {
                sum += w * r * r;
                n += 1;
            }
        }
        let weighted = (sum / n.max(1) as Real).sqrt();
        Self { weighted_rms: Some(weighted), ..Self::new(per_point, keep) }
    }

    /// The RMS the noise model is tested against: weighted when the fit
    /// was.
    #[must_use]
    pub fn test_rms(&self) -> Real {
        self.weighted_rms.unwrap_or(self.rms)
    }
}

/// Relative weights `wᵢ = (σ/σᵢ)²` of per-point σᵢ, σ the noise model's
/// sensor σ (1 for noise from the residuals): a weighted fit minimises
/// `Σ wᵢ rᵢ²`, so `σ² (Σ wᵢ gᵢ gᵢᵀ)⁻¹ = (Σ gᵢ gᵢᵀ/σᵢ²)⁻¹` is the
/// covariance of weighted least squares and `Σ wᵢ rᵢ²/σ² = Σ rᵢ²/σᵢ²` its χ².
///
/// # Errors
/// [`FitError::Degenerate`] for a count that is not the points' or a σᵢ
/// that is not a positive number.
pub(crate) fn relative_weights(
    model: &'static str,
    sigma: &[Real],
    n: usize,
    noise: NoiseModel,
) -> Result<Vec<Real>, FitError> {
    if sigma.len() != n {
        return Err(FitError::Degenerate {
            model,
            reason: format!("{} per-point σ for {n} points", sigma.len()),
        });
    }
    if let Some((i, s)) = sigma.iter().enumerate().find(|(_, s)| !(s.is_finite() && **s > 0.0)) {
        return Err(FitError::Degenerate {
            model,
            reason: format!("point {i}: σ {s} is not a positive number"),
        });
    }
    let reference = match noise {
        NoiseModel::Sensor { sigma_mm } => sigma_mm,
        NoiseModel::FromResiduals => 1.0,
    };
    Ok(sigma.iter().map(|s| (reference / s).powi(2)).collect())
}

/// Where the noise level for the covariance comes from.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum NoiseModel {
    /// σ̂² = Σ r² / (N − p) from the residuals. Default.
    #[default]
    FromResiduals,
    /// A known isotropic sensor σ in mm (0.1 mm for the thesis' FP7000,
    /// Appendix F / §5.1).
    Sensor {
        /// Standard deviation per coordinate, mm.
        sigma_mm: Real,
    },
}

impl NoiseModel {
    /// The variance to scale `(JᵀJ)⁻¹` with.
    #[must_use]
    pub fn variance(&self, sum_sq: Real, dof: usize) -> Real {
        match *self {
            NoiseModel::FromResiduals => sum_sq / dof.max(1) as Real,
            NoiseModel::Sensor { sigma_mm } => sigma_mm * sigma_mm,
        }
    }
}

/// Options shared by all fits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
pub struct FitOptions {
    /// Robust loss. Default: none (plain least squares).
    pub robust: RobustLossOption,
    /// Noise level for the covariance. Default: from the residuals.
    pub noise: NoiseModel,
}

/// Serializable wrapper so `FitOptions` can derive `Default`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RobustLossOption(pub RobustLoss);

impl Default for RobustLossOption {
    fn default() -> Self {
        Self(RobustLoss::None)
    }
}

/// Check finiteness and count distinct points; return the duplicate warning.
///
/// # Errors
/// [`FitError::NonFinite`], [`FitError::NotEnoughPoints`].
pub(crate) fn validate_points(
    points: &[Point3],
    model: &'static str,
    need: usize,
) -> Result<Option<FitWarning>, FitError> {
    for (index, p) in points.iter().enumerate() {
        if !(p.x.is_finite() && p.y.is_finite() && p.z.is_finite()) {
            return Err(FitError::NonFinite { index, x: p.x, y: p.y, z: p.z });
        }
    }
    // Exact repeats (bit for bit, −0 = +0): the keys sorted in place, with
    // their indices beside them. Sorting indices by the points they name
    // was half of a 2-million-point fit (a random access per comparison),
    // and a hash set no better (a cache miss per insert).
    let key = |p: &Point3| [p.x, p.y, p.z].map(|c| if c == 0.0 { 0u64 } else { c.to_bits() });
    let mut keyed: Vec<([u64; 3], usize)> = points.iter().enumerate().map(|(i, p)| (key(p), i)).collect();
    if keyed.len() >= 50_000 {
        use rayon::slice::ParallelSliceMut as _;
        keyed.par_sort_unstable();
    } else {
        keyed.sort_unstable();
    }
    // Equal keys sit together in index order: every one after the first
    // is a repeat.
    let mut dups: Vec<usize> = keyed.windows(2).filter(|w| w[0].0 == w[1].0).map(|w| w[1].1).collect();
    dups.sort_unstable();
    let distinct = points.len() - dups.len();
    if distinct < need {
        return Err(FitError::NotEnoughPoints { model, got: distinct, need });
    }
    Ok((!dups.is_empty()).then_some(FitWarning::DuplicatePoints { indices: dups }))
}

/// The "diamond angle" of the direction `(x, y)`: a number in `[0, 4)`
/// that grows with the polar angle as `atan2` does (a quarter turn per
/// unit), from a division instead of an `atan2` — which was an eighth of a
/// 549-point cylinder fit. Within a quadrant it is `sin θ/(cos θ + sin θ)`,
/// whose slope lies in `[1/2, 1]` per radian, and the direction is
/// recovered from it exactly ([`diamond_direction`]).
#[inline]
#[must_use]
pub(crate) fn diamond_angle(x: Real, y: Real) -> Real {
    let r = x.abs() + y.abs();
    if r == 0.0 {
        return 0.0;
    }
    match (x >= 0.0, y >= 0.0) {
        (true, true) => y / r,
        (false, true) => 1.0 - x / r,
        (false, false) => 2.0 - y / r,
        (true, false) => 3.0 + x / r,
    }
}

/// A direction (not unit) at diamond angle `p`.
fn diamond_direction(p: Real) -> (Real, Real) {
    let k = p.floor().clamp(0.0, 3.0);
    let f = p - k;
    match k as u8 {
        0 => (1.0 - f, f),
        1 => (-f, 1.0 - f),
        2 => (f - 1.0, -f),
        _ => (f, f - 1.0),
    }
}

/// Angular coverage (degrees) of 2-D directions given by their
/// [`diamond_angle`]s: 360° minus the largest gap between consecutive
/// directions. The diamond angle's slope bounds a true gap by `[Δp, 2Δp]`,
/// so only the gaps of at least half the largest `Δp` can be the largest
/// true one (about √N of N for scattered points); their true angles are
/// taken from the directions, exactly.
#[must_use]
pub(crate) fn angular_coverage_deg(diamonds: &mut [Real]) -> Real {
    let n = diamonds.len();
    if n < 2 {
        return 0.0;
    }
    if n >= 50_000 {
        use rayon::slice::ParallelSliceMut as _;
        diamonds.par_sort_unstable_by(Real::total_cmp);
    } else {
        diamonds.sort_unstable_by(Real::total_cmp);
    }
    // Gap k runs from direction k to k + 1, the last one round to the first.
    let dp = |k: usize| {
        if k + 1 < n {
            diamonds[k + 1] - diamonds[k]
        } else {
            diamonds[0] + 4.0 - diamonds[n - 1]
        }
    };
    let largest = (0..n).map(dp).fold(0.0, Real::max);
    let mut gap: Real = 0.0;
    for k in (0..n).filter(|k| dp(*k) >= 0.5 * largest) {
        let (a, b) = (diamond_direction(diamonds[k]), diamond_direction(diamonds[(k + 1) % n]));
        let mut g = (a.0 * b.1 - a.1 * b.0).atan2(a.0 * b.0 + a.1 * b.1);
        // atan2 gives (−π, π]; the gap is the turn in [Δp, 2Δp], which may
        // be past half a turn (or a whole one, for one direction alone).
        if g < dp(k) - 1e-9 {
            g += std::f64::consts::TAU;
        }
        gap = gap.max(g);
    }
    (std::f64::consts::TAU - gap).max(0.0).to_degrees()
}

/// Warn when a radius suggests metres or inches instead of millimetres.
/// Robot tools and flanges have radii between about 1 mm and 1 m.
#[must_use]
pub(crate) fn unit_warning(radius: Real) -> Option<FitWarning> {
    if radius < 0.5 {
        Some(FitWarning::SuspiciousUnits {
            radius,
            hint: "below 0.5 mm; millimetres are expected — are the data in metres?".into(),
        })
    } else if radius > 5000.0 {
        Some(FitWarning::SuspiciousUnits {
            radius,
            hint: "above 5 m; is this really a circle or cylinder in millimetres?".into(),
        })
    } else {
        None
    }
}

/// The checks every round fit ends with: refuse an arc so short that the
/// radius 1σ exceeds 10% of the radius, and warn about short arcs,
/// rejected points, suspicious units and residuals far above the sensor σ.
///
/// # Errors
/// [`FitError::ArcTooShort`].
#[allow(clippy::too_many_arguments)]
pub(crate) fn finish_checks(
    model: &'static str,
    arc_deg: Real,
    radius: Real,
    radius_sd: Real,
    rejected: usize,
    rms: Real,
    noise: NoiseModel,
    warnings: &mut Vec<FitWarning>,
) -> Result<(), FitError> {
    if radius_sd > 0.1 * radius.abs() {
        return Err(FitError::ArcTooShort { model, arc_deg, radius_mm: radius, radius_sd_mm: radius_sd });
    }
    if arc_deg < 180.0 {
        warnings.push(FitWarning::ShortArc { arc_deg, radius_sd_mm: radius_sd });
    }
    if rejected > 0 {
        warnings.push(FitWarning::RejectedPoints { count: rejected });
    }
    warnings.extend(unit_warning(radius));
    if let NoiseModel::Sensor { sigma_mm } = noise {
        if rms > 3.0 * sigma_mm {
            warnings.push(FitWarning::ResidualAboveSensor { rms_mm: rms, sensor_sigma_mm: sigma_mm });
        }
    }
    Ok(())
}

/// Rejections from final residuals (mm), robust weights and the robust
/// scale. With per-point relative weights `relative` (the fit saw
/// `√wᵢ·rᵢ`), a point's threshold in mm is `t·scale/√wᵢ`.
pub(crate) fn rejections(
    residuals: &[Real],
    weights: &[Real],
    loss: RobustLoss,
    scale: Real,
    relative: Option<&[Real]>,
) -> Vec<Rejection> {
    let Some(t) = loss.rejection_threshold() else {
        return Vec::new();
    };
    residuals
        .iter()
        .zip(weights)
        .enumerate()
        .filter_map(|(index, (r, w))| {
            let threshold_mm = t * scale / relative.map_or(1.0, |rw| rw[index].sqrt());
            (r.abs() > threshold_mm || *w == 0.0).then_some(Rejection {
                index,
                residual_mm: *r,
                threshold_mm,
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The coverage from diamond angles is the coverage from `atan2`:
    /// scattered directions, arcs short and long, one direction, two, and
    /// directions on the quadrant boundaries.
    #[test]
    fn the_coverage_from_diamond_angles_is_the_coverage_from_atan2() {
        use rand::{Rng as _, SeedableRng as _};
        let exact = |angles: &[Real]| {
            let mut a: Vec<Real> = angles.iter().map(|t| t.sin().atan2(t.cos())).collect();
            a.sort_unstable_by(Real::total_cmp);
            let mut gap: Real = a[0] + std::f64::consts::TAU - a[a.len() - 1];
            for w in a.windows(2) {
                gap = gap.max(w[1] - w[0]);
            }
            (std::f64::consts::TAU - gap).to_degrees()
        };
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(9);
        let mut cases: Vec<Vec<Real>> = vec![
            vec![0.3],
            vec![0.3, 0.3],
            vec![0.0, std::f64::consts::PI],
            vec![0.0, std::f64::consts::FRAC_PI_2, std::f64::consts::PI, -std::f64::consts::FRAC_PI_2],
            vec![-0.1, 0.1],
        ];
        for arc_deg in [5.0, 45.0, 90.0, 179.0, 181.0, 270.0, 359.0, 360.0] {
            for n in [3, 58, 549] {
                let start: Real = rng.gen_range(-3.0..3.0);
                let arc = f64::to_radians(arc_deg);
                cases.push((0..n).map(|_| start + rng.gen_range(0.0..arc)).collect());
            }
        }
        for angles in cases {
            let mut d: Vec<Real> = angles.iter().map(|t| diamond_angle(t.cos(), t.sin())).collect();
            let (got, want) =
                (angular_coverage_deg(&mut d), if angles.len() < 2 { 0.0 } else { exact(&angles) });
            assert!((got - want).abs() < 1e-9, "{} directions: {got} vs {want}", angles.len());
        }
    }

    #[test]
    fn a_long_duplicate_list_is_summarised() {
        let w = FitWarning::DuplicatePoints { indices: (0..549).collect() };
        assert_eq!(
            w.to_string(),
            "549 duplicate point(s) at index 0, 1, 2, 3, 4, 5, 6, 7, 8, 9 and 539 more"
        );
        let two = FitWarning::DuplicatePoints { indices: vec![3, 7] };
        assert_eq!(two.to_string(), "2 duplicate point(s) at index 3, 7");
    }
}
