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
        let (mut sum, mut n, mut max_abs) = (0.0, 0usize, 0.0);
        for (r, _) in per_point.iter().zip(keep).filter(|(_, k)| **k) {
            sum += r * r;
            n += 1;
            max_abs = Real::max(max_abs, r.abs());
        }
        let rms = (sum / n.max(1) as Real).sqrt();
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
    let dups = duplicate_indices(points);
    let distinct = points.len() - dups.len();
    if distinct < need {
        return Err(FitError::NotEnoughPoints { model, got: distinct, need });
    }
    Ok((!dups.is_empty()).then_some(FitWarning::DuplicatePoints { indices: dups }))
}

/// The bits of a point, with −0 = +0: equal keys are exact repeats.
fn point_key(p: &Point3) -> [u64; 3] {
    // `−0 + 0 = +0`, and `c + 0 = c` for every other finite `c`: no branch.
    [p.x, p.y, p.z].map(|c| (c + 0.0).to_bits())
}

/// Below this many points the repeats are found in a hash table, which
/// fits in the cache; from it, by sorting.
const HASHED_DUPLICATES: usize = 50_000;

/// Indices of the exact repeats of earlier points, ascending.
fn duplicate_indices(points: &[Point3]) -> Vec<usize> {
    if points.len() < HASHED_DUPLICATES {
        if let Some(dups) = hashed_duplicates(points, 8 * points.len()) {
            return dups;
        }
    }
    sorted_duplicates(points)
}

/// [`duplicate_indices`] by open addressing (linear probing) in a table
/// of at least twice the points (a power of two), in index order, so that
/// each repeat is found after its first occurrence and the list comes out
/// ascending. Sorting 549 keys of 24 bytes was a sixth of a cylinder fit.
/// `None` past `max_probes` collisions (keys crafted to collide): the sort
/// then decides, in `O(n log n)` whatever the keys.
fn hashed_duplicates(points: &[Point3], max_probes: usize) -> Option<Vec<usize>> {
    let n = points.len();
    debug_assert!(n < u32::MAX as usize, "indices are u32 (HASHED_DUPLICATES)");
    let bits = (2 * n).next_power_of_two().max(8).trailing_zeros();
    let mut table = vec![u32::MAX; 1 << bits];
    let mask = table.len() - 1;
    let mut dups = Vec::new();
    let mut probes = 0usize;
    for (i, p) in points.iter().enumerate() {
        let k = point_key(p);
        let mut h = k[0].wrapping_mul(0x9E37_79B9_7F4A_7C15);
        h = (h ^ k[1]).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
        h = (h ^ k[2]).wrapping_mul(0x1656_67B1_9E37_79F9);
        // The top bits: a product's bit j depends only on its factors'
        // bits up to j, so only the top ones see every bit of the keys
        // (the sign, exponent and leading mantissa of round coordinates).
        let mut slot = (h >> (64 - bits)) as usize;
        loop {
            let first = table[slot];
            if first == u32::MAX {
                table[slot] = i as u32;
                break;
            }
            if point_key(&points[first as usize]) == k {
                dups.push(i);
                break;
            }
            probes += 1;
            if probes > max_probes {
                return None;
            }
            slot = (slot + 1) & mask;
        }
    }
    Some(dups)
}

/// [`duplicate_indices`] by sorting: the keys sorted in place, with their
/// indices beside them. Sorting indices by the points they name was half
/// of a 2-million-point fit (a random access per comparison), and a hash
/// set of 2 million no better (a cache miss per insert).
fn sorted_duplicates(points: &[Point3]) -> Vec<usize> {
    let mut keyed: Vec<([u64; 3], usize)> =
        points.iter().enumerate().map(|(i, p)| (point_key(p), i)).collect();
    if keyed.len() >= HASHED_DUPLICATES {
        use rayon::slice::ParallelSliceMut as _;
        keyed.par_sort_unstable();
    } else {
        keyed.sort_unstable();
    }
    // Equal keys sit together in index order: every one after the first
    // is a repeat.
    let mut dups: Vec<usize> = keyed.windows(2).filter(|w| w[0].0 == w[1].0).map(|w| w[1].1).collect();
    dups.sort_unstable();
    dups
}

/// The "diamond angle" of the direction `(x, y)`: a number in `[0, 4]`
/// (or −0 for `(x > 0, −0)`, the same direction as 0)
/// that grows with the polar angle as `atan2` does (a quarter turn per
/// unit), from a division instead of an `atan2` — which was an eighth of a
/// 549-point cylinder fit. Within a quadrant it is `sin θ/(cos θ + sin θ)`,
/// whose slope lies in `[1/2, 1]` per radian, and the direction is
/// recovered from it exactly ([`diamond_direction`]). From the one
/// quotient `t = y/(|x| + |y|)`: `t` in the first quadrant, `2 − t` in the
/// second and third, `4 + t` in the fourth (which may round to 4, the
/// direction of 0), so that [`diamond_angles4`] computes it lane by lane
/// without a branch, to the bit.
#[inline]
#[must_use]
pub(crate) fn diamond_angle(x: Real, y: Real) -> Real {
    let r = x.abs() + y.abs();
    if r == 0.0 {
        return 0.0;
    }
    let t = y / r;
    if x < 0.0 {
        2.0 - t
    } else if y < 0.0 {
        4.0 + t
    } else {
        t
    }
}

/// [`diamond_angle`] of four directions at once.
#[inline(always)]
#[must_use]
pub(crate) fn diamond_angles4(x: wide::f64x4, y: wide::f64x4) -> wide::f64x4 {
    use wide::{f64x4, CmpEq as _, CmpLt as _};
    let r = x.abs() + y.abs();
    let t = y / r;
    let zero = f64x4::ZERO;
    let turned = y.cmp_lt(zero).blend(f64x4::splat(4.0) + t, t);
    let d = x.cmp_lt(zero).blend(f64x4::splat(2.0) - t, turned);
    r.cmp_eq(zero).blend(zero, d)
}

/// A direction (not unit) at diamond angle `p`.
fn diamond_direction(p: Real) -> (Real, Real) {
    // Truncation is the floor of p ≥ 0 (a cast, where `floor` is a call
    // into libm on plain x86-64).
    let k = (p.max(0.0) as u8).min(3);
    let f = p - Real::from(k);
    match k {
        0 => (1.0 - f, f),
        1 => (-f, 1.0 - f),
        2 => (f - 1.0, -f),
        _ => (f, f - 1.0),
    }
}

/// Angular coverage (degrees) of 2-D directions given by their
/// [`diamond_angle`]s: 360° minus the largest gap between consecutive
/// directions. The diamond angle's slope bounds a true gap by `[Δp, 2Δp]`,
/// so only the gaps whose `Δp` is at least half the true turn of the
/// largest `Δp` can be the largest true one (about √N of N for scattered
/// points, hundreds for an even scan all round); of these the widest is
/// told by a pseudo-angle and its true turn taken from the directions,
/// exactly.
///
/// From [`BUCKETED_COVERAGE`] up to [`SORTED_COVERAGE`] directions no sort
/// is needed (fewer sort in place, more on every core; the linear-time
/// maximum-gap method, Gonzalez 1975): the `n` gaps round the circle sum to
/// 4, so the largest `Δp` is at least `4/n`; in `2n + 2` buckets of width
/// under `2/n` a gap inside one bucket is under half of that and can be no
/// candidate, so the candidates are the gaps from each non-empty bucket's
/// largest value to the next non-empty bucket's smallest — the same pairs,
/// with the same differences, as the sorted values give. A sort was a
/// seventh of a 549-point cylinder fit.
#[must_use]
pub(crate) fn angular_coverage_deg(diamonds: &mut [Real]) -> Real {
    // A handful sorts in place (no allocation); a big scan sorts on every
    // core; between, the buckets.
    let n = diamonds.len();
    coverage(diamonds, !(BUCKETED_COVERAGE..SORTED_COVERAGE).contains(&n))
}

/// [`angular_coverage_deg`], its gaps from sorted values or from buckets.
fn coverage(diamonds: &mut [Real], sort: bool) -> Real {
    let n = diamonds.len();
    // A NaN direction is a fit that is not finite: it covers nothing, by
    // either method.
    if n < 2 || diamonds.iter().any(|d| d.is_nan()) {
        return 0.0;
    }
    // Consecutive directions `(a, b)` and their `Δp` (round to the first
    // for the last gap, `+ 4`).
    if sort {
        use rayon::slice::ParallelSliceMut as _;
        if n >= SORTED_COVERAGE {
            diamonds.par_sort_unstable_by_key(|p| (p + 0.0).to_bits());
        } else {
            // Diamond angles are in [0, 4] (−0 made +0): their bits sort as
            // the numbers do, an integer compare for `total_cmp`'s four
            // operations on each side.
            diamonds.sort_unstable_by_key(|p| (p + 0.0).to_bits());
        }
        // Read from the sorted values, not gathered (24 bytes a point of a
        // big scan).
        let wrap = (diamonds[n - 1], diamonds[0], diamonds[0] + 4.0 - diamonds[n - 1]);
        return widest_gap(
            diamonds.windows(2).map(|w| (w[0], w[1], w[1] - w[0])).chain(std::iter::once(wrap)),
        );
    }
    let mut pairs: Vec<(Real, Real, Real)> = Vec::with_capacity(n);
    // Two more than 2n: a gap inside a bucket is then short of half the
    // least largest gap by far more than the rounding of `p · width`.
    let buckets = 2 * n + 2;
    let width = buckets as Real / 4.0;
    let (mut lo, mut hi) = (vec![Real::INFINITY; buckets], vec![Real::NEG_INFINITY; buckets]);
    for &p in diamonds.iter() {
        // `p` is in [0, 4]; a rounding to 4 goes in the last bucket.
        let b = ((p * width) as usize).min(buckets - 1);
        // No NaN here (refused above): plain comparisons.
        if p < lo[b] {
            lo[b] = p;
        }
        if p > hi[b] {
            hi[b] = p;
        }
    }
    // From the first non-empty bucket round to it again (there is one:
    // n ≥ 2 directions, none NaN).
    let Some(first) = lo.iter().position(|l| *l <= 4.0) else {
        return 0.0;
    };
    let mut last = hi[first];
    for b in first + 1..buckets {
        if lo[b] <= 4.0 {
            pairs.push((last, lo[b], lo[b] - last));
            last = hi[b];
        }
    }
    pairs.push((last, lo[first], lo[first] + 4.0 - last));
    widest_gap(pairs.iter().copied())
}

/// The coverage, degrees, from the consecutive directions `(a, b, Δp)`.
fn widest_gap(pairs: impl Iterator<Item = (Real, Real, Real)> + Clone) -> Real {
    // The turn from direction a to b: its (cross, dot) products, and its
    // angle (atan2 gives (−π, π]; the gap is the turn in [Δp, 2Δp], which
    // may be past half a turn, or a whole one for directions that all
    // coincide).
    let turn = |a: Real, b: Real| {
        let (a, b) = (diamond_direction(a), diamond_direction(b));
        (a.0 * b.1 - a.1 * b.0, a.0 * b.0 + a.1 * b.1)
    };
    let angle = |a: Real, b: Real, dp: Real| {
        let (cross, dot) = turn(a, b);
        let g = cross.atan2(dot);
        if g < dp - 1e-9 {
            g + std::f64::consts::TAU
        } else {
            g
        }
    };
    // The largest Δp's turn is at least Δp; a gap under half of that turn
    // cannot outdo it.
    let Some((a0, b0, largest)) = pairs.clone().max_by(|x, y| x.2.total_cmp(&y.2)) else {
        return 0.0;
    };
    let least = angle(a0, b0, largest).max(largest);
    // Of the candidates, the largest turn, told without a division (an
    // atan2 each was a tenth of a cylinder fit; a scan all round has
    // hundreds of candidates): by the half-turn its (dot, cross) falls in,
    // then by the sign of the cross product of two turns in the same half.
    // A zero cross with Δp > 0 is the whole turn of directions that all
    // coincide, above every other. Ties go to the later gap.
    let half = |cross: Real, dot: Real, dp: Real| -> u8 {
        if cross > 0.0 || (cross == 0.0 && dot >= 0.0) {
            if cross == 0.0 && dp > 1e-9 {
                2
            } else {
                0
            }
        } else {
            1
        }
    };
    let mut best: Option<(u8, Real, Real, Real, Real, Real)> = None;
    for (a, b, dp) in pairs.filter(|p| p.2 >= 0.5 * least) {
        let (cross, dot) = turn(a, b);
        let h = half(cross, dot, dp);
        let wider = best
            .is_none_or(|(bh, bc, bd, ..)| h > bh || (h == bh && (h == 2 || bd * cross - bc * dot >= 0.0)));
        if wider {
            best = Some((h, cross, dot, a, b, dp));
        }
    }
    let gap = best.map_or(0.0, |(.., a, b, dp)| angle(a, b, dp));
    (std::f64::consts::TAU - gap).max(0.0).to_degrees()
}

/// From this many directions the coverage sorts them (on every core): the
/// buckets of the linear method would be 32 bytes a point of a big scan.
const SORTED_COVERAGE: usize = 50_000;

/// Below this many directions (a flange's rim) the coverage sorts them in
/// place: three allocations of the buckets cost more than the sort.
const BUCKETED_COVERAGE: usize = 128;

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
        // Evenly spaced (every gap a candidate) and clustered directions.
        for n in [4, 8, 360, 1000] {
            cases.push((0..n).map(|k| Real::from(k) * std::f64::consts::TAU / Real::from(n)).collect());
            cases.push((0..n).map(|k| Real::from(k % 3) * 1e-9 + Real::from(k % 2) * 2.0).collect());
        }
        for angles in cases {
            let mut d: Vec<Real> = angles.iter().map(|t| diamond_angle(t.cos(), t.sin())).collect();
            let mut sorted = d.clone();
            let (got, want) =
                (angular_coverage_deg(&mut d), if angles.len() < 2 { 0.0 } else { exact(&angles) });
            assert!((got - want).abs() < 1e-9, "{} directions: {got} vs {want}", angles.len());
            // The buckets find the gaps the sorted values do, to the bit.
            let by_sort = coverage(&mut sorted, true);
            assert_eq!(got.to_bits(), by_sort.to_bits(), "{} directions: {got} vs {by_sort}", angles.len());
        }
        // A fit that is not finite covers nothing, by either method.
        for d in [vec![Real::NAN; 5], vec![0.5, Real::NAN, 1.5, 2.5, 3.5]] {
            assert_eq!(coverage(&mut d.clone(), false), 0.0);
            assert_eq!(coverage(&mut d.clone(), true), 0.0);
        }
    }

    /// The hash table finds the repeats the sort does: none, a few, all
    /// one point, ±0, and keys that differ in one coordinate's last bit.
    #[test]
    fn the_hashed_repeats_are_the_sorted_ones() {
        use rand::{Rng as _, SeedableRng as _};
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(4);
        let mut sets: Vec<Vec<Point3>> = vec![
            vec![Point3::new(0.0, -0.0, 1.0), Point3::new(-0.0, 0.0, 1.0)],
            vec![Point3::new(1.0, 2.0, 3.0); 40],
        ];
        for n in [5, 58, 549, 3000] {
            let mut pts: Vec<Point3> =
                (0..n).map(|_| Point3::new(rng.gen_range(-1.0..1.0), rng.gen(), rng.gen())).collect();
            for _ in 0..n / 5 {
                let (a, b) = (rng.gen_range(0..n), rng.gen_range(0..n));
                pts[a] = pts[b];
            }
            let mut near = pts[0];
            near.z = f64::from_bits(near.z.to_bits() + 1);
            pts.push(near);
            sets.push(pts);
        }
        // Round coordinates: a 0.5 mm grid, integers along one line.
        sets.push(
            (0..1600).map(|k| Point3::new(Real::from(k % 40) * 0.5, Real::from(k / 40) * 0.5, 3.0)).collect(),
        );
        sets.push((0..1000).map(|k| Point3::new(1.0, 2.0, Real::from(k))).collect());
        for pts in sets {
            let hashed = hashed_duplicates(&pts, 8 * pts.len()).expect("these keys probe briefly");
            assert_eq!(hashed, sorted_duplicates(&pts), "{} points", pts.len());
            assert_eq!(duplicate_indices(&pts), hashed);
        }
        // Past its probe budget the table gives up (and the sort decides).
        let crowded: Vec<Point3> = (0..64).map(|k| Point3::new(Real::from(k), 0.0, 0.0)).collect();
        assert_eq!(hashed_duplicates(&crowded, 0), None, "64 keys in 128 slots collide at least once");
    }

    /// The four-lane diamond angles are the scalar ones, to the bit, on
    /// the axes, the diagonals, ±0 and at random.
    #[test]
    fn the_four_lane_diamond_angles_are_the_scalar_ones() {
        use rand::{Rng as _, SeedableRng as _};
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(5);
        let mut xy: Vec<(Real, Real)> = vec![(0.0, 0.0), (-0.0, 0.0), (0.0, -0.0), (-0.0, -0.0)];
        for (x, y) in
            [(1.0, 0.0), (0.0, 1.0), (-1.0, 0.0), (0.0, -1.0), (1.0, 1.0), (-1.0, -1.0), (1.0, -1e-300)]
        {
            xy.push((x, y));
            xy.push((x * 17.4, y * 17.4));
        }
        xy.extend((0..4000).map(|_| (rng.gen_range(-20.0..20.0), rng.gen_range(-20.0..20.0))));
        for q in xy.chunks_exact(4) {
            let lanes = |f: fn(&(Real, Real)) -> Real| {
                wide::f64x4::from(std::array::from_fn::<Real, 4, _>(|l| f(&q[l])))
            };
            let got = diamond_angles4(lanes(|p| p.0), lanes(|p| p.1)).to_array();
            for (l, (x, y)) in q.iter().enumerate() {
                assert_eq!(got[l].to_bits(), diamond_angle(*x, *y).to_bits(), "({x}, {y})");
            }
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
