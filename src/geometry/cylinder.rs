//! Cylinder fits: the default geometric Levenberg-Marquardt on the manifold
//! of lines, and a faithful reproduction of the thesis' GA formulation.
//!
//! Pure: no I/O.
//!
//! # Default: geometric LM (fitting.md §2.5-2.6)
//! Residual `d_i = |(p_i − c) × w| − r`. State: unit axis `w`, axis point `c`
//! (the point closest to the data centroid), radius `r`; data centred on
//! their centroid. Each step solves for `(α₁, α₂, β₁, β₂, δr)`: two tilts of
//! `w` in its tangent plane, two shifts of `c` perpendicular to `w`, and the
//! radius — a retraction with no coordinate singularity for any direction
//! and no lever arm for any distance from the origin, which is exactly what
//! the thesis' parametrisation lacked (§6.2). Initialised from PCA when the
//! point cloud is clearly elongated (`λ₁ ≥ 1.5 λ₂`, i.e. `L ≳ 3r`, a margin
//! over the `L > 2.45r` limit of §2.6), otherwise by a deterministic
//! hemisphere search of the algebraic cross-section error (Eberly).
//!
//! # Thesis reproduction (§5.3, Eq. 5.3-5.6, Appendix C)
//! Parameters `(x_c, y_c, r, θ, φ)`: the axis meets `z = 0` at `(x_c, y_c)`,
//! direction `(cosθ sinφ, sinθ sinφ, cosφ)`; fitness `‖A² + B² − r²‖₂`,
//! minimised by the GA, optionally in the intermediate frame of §6.2 (Eq. 5.7).
//! The printed Eq. 5.5/5.6 and A.C.7/A.C.11 carry typos (see `docs/THESIS.md`);
//! we use the rotation `R_Z(θ)R_Y(φ)` of Eq. A.C.4-A.C.6 that they derive from,
//! without which the thesis' own Table 5-3 could not have been obtained.

use super::circle::{fit_circle_2d, CircleMethod};
use super::{
    angular_coverage_deg, finish_checks, rejections, relative_weights, validate_points, FitError, FitOptions,
    FitWarning, NoiseModel, Rejection, Residuals,
};
use crate::math::{
    centroid, matrix3_rows, perpendicular_basis, scatter, sorted_symmetric_eigen, Dir3, Iso3, Point2, Point3,
    Real, Vector3,
};
use crate::optimize::ga::{self, GaResult, GaSettings};
use crate::optimize::lanes::{Lane, Lanes, Portable};
use crate::optimize::lm::{self, Problem, RobustLoss};
use nalgebra::{SMatrix, SVector};
use serde::Serialize;
use wide::{f64x4, CmpGt};

/// A cylinder: an infinite axis line and a radius.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Cylinder {
    /// A point on the axis, mm.
    pub axis_point: Point3,
    /// Unit axis direction.
    pub axis_direction: Dir3,
    /// Radius, mm.
    pub radius: Real,
}

impl Cylinder {
    /// Signed distance of `p` from the surface (positive outside).
    #[must_use]
    pub fn distance(&self, p: &Point3) -> Real {
        (p - self.axis_point).cross(&self.axis_direction).norm() - self.radius
    }

    /// The axis point closest to `p`.
    #[must_use]
    pub fn closest_axis_point(&self, p: &Point3) -> Point3 {
        let w = self.axis_direction.into_inner();
        self.axis_point + w * w.dot(&(p - self.axis_point))
    }
}

/// How the LM fit is started.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum CylinderInit {
    /// A clearly long cloud (largest principal variance ≥ 4× the next): its
    /// principal axis. Otherwise, up to 5000 points, every principal axis
    /// (and the hemisphere search's best when not elongated at all),
    /// screened by their cross-sections and a few LM steps; more points:
    /// the principal axis when elongated, the search otherwise. Default.
    #[default]
    Auto,
    /// Principal direction of the points.
    Pca,
    /// Deterministic hemisphere search of the algebraic error.
    Search,
    /// A given axis direction (e.g. the nominal tool axis).
    Axis {
        /// Direction (need not be unit).
        direction: [Real; 3],
    },
}

/// Options of the LM cylinder fit.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CylinderOptions {
    /// Robust loss and noise model.
    pub fit: FitOptions,
    /// Initialisation. Default: auto.
    pub init: CylinderInit,
    /// Orient the axis so that `axis · hint > 0` (e.g. away from the
    /// flange). Default: the component of largest magnitude is positive.
    pub direction_hint: Option<Vector3>,
}

/// Covariance of a cylinder fit.
#[derive(Debug, Clone, Serialize)]
pub struct CylinderCovariance {
    /// Parameter names of `matrix`.
    pub params: [&'static str; 5],
    /// Basis vector `u` ⊥ axis used by the tilts and shifts.
    pub basis_u: [Real; 3],
    /// Basis vector `v` = axis × u.
    pub basis_v: [Real; 3],
    /// `σ̂²(JᵀJ)⁻¹` in `(tilt_u, tilt_v [rad], shift_u, shift_v, r [mm])`.
    pub matrix: [[Real; 5]; 5],
    /// Covariance of the unit axis direction, data frame, rad².
    pub axis_direction: [[Real; 3]; 3],
    /// Covariance of `axis_point`, data frame, mm².
    pub axis_point: [[Real; 3]; 3],
    /// Variance of the radius, mm².
    pub radius: Real,
}

/// A fitted cylinder with its quality report.
#[derive(Debug, Clone, Serialize)]
pub struct CylinderFit {
    /// The axis point closest to the data centroid, mm.
    pub axis_point: Point3,
    /// Unit axis direction (sign: see [`CylinderOptions::direction_hint`]).
    pub axis_direction: Dir3,
    /// Radius, mm.
    pub radius: Real,
    /// Extent of the points along the axis relative to `axis_point`, mm.
    pub axial_extent: [Real; 2],
    /// Method label (`"lm"`, `"lm(tukey)"`, `"ga"`, …).
    pub method: String,
    /// Signed orthogonal distances, mm.
    pub residuals: Residuals,
    /// Points a robust loss rejected.
    pub rejected: Vec<Rejection>,
    /// Covariance.
    pub covariance: CylinderCovariance,
    /// Noise variance used, mm².
    pub sigma2: Real,
    /// Angular coverage of the points about the axis, degrees.
    pub arc_deg: Real,
    /// LM iterations (GA: generations).
    pub iterations: usize,
    /// Number of points.
    pub n_points: usize,
    /// Warnings.
    pub warnings: Vec<FitWarning>,
}

impl CylinderFit {
    /// The fitted cylinder.
    #[must_use]
    pub fn cylinder(&self) -> Cylinder {
        Cylinder { axis_point: self.axis_point, axis_direction: self.axis_direction, radius: self.radius }
    }

    /// 1σ of the radius, mm.
    #[must_use]
    pub fn radius_sd(&self) -> Real {
        self.covariance.radius.max(0.0).sqrt()
    }
}

#[derive(Debug, Clone, Copy)]
struct CylState {
    c: Vector3,
    w: Dir3,
    r: Real,
}

/// An axis whose cross-section error is below this fraction of the next
/// best is taken without screening by LM.
const CLEAR_AHEAD: Real = 0.05;

/// LM steps each candidate start gets before the best goes on.
const SCREEN_STEPS: usize = 2;

/// Up to this many points, the automatic start tries every candidate axis.
const MULTI_START_POINTS: usize = 5000;

/// Up to this many points (a short barrel digitized by hand), the automatic
/// start runs LM to the end from each principal axis and from
/// [`LATTICE_STARTS`] directions over the hemisphere, and keeps the lowest
/// cost: with a handful of degrees of freedom a short cylinder's cost has
/// several minima, and the screened start missed the lowest in 3 of 500
/// seeded 10-point trials of the study's Table 5-2 shape (and left 11
/// more refused as unconverged or as arcs too short, which the lowest
/// minimum was not).
const FULL_MULTI_START_POINTS: usize = 50;

/// Directions of the full multi-start (a Fibonacci lattice).
const LATTICE_STARTS: usize = 60;

/// Rows at which the residuals are computed on every core.
const PARALLEL_ROWS: usize = 50_000;

/// Above this many points the robust fit starts on a random subsample of
/// this many (`lm::solve_robust_sampled`), then goes on over every point.
const ROBUST_SAMPLE_POINTS: usize = 100_000;

/// Geometric residuals on centred points (fitting.md §2.5 Jacobian),
/// each scaled by `√wᵢ` when the points carry their own σ. The points are
/// held coordinate by coordinate, so that four rows' x, y and z load as
/// one vector each.
struct CylProblem {
    xyz: [Vec<Real>; 3],
    sqrt_w: Option<Vec<Real>>,
}

impl CylProblem {
    /// `points − mu`, by coordinate, with no point-by-point copy between.
    fn centred(points: &[Point3], mu: &Point3, sqrt_w: Option<Vec<Real>>) -> Self {
        let xyz = [0, 1, 2].map(|k| points.iter().map(|p| p[k] - mu[k]).collect());
        Self { xyz, sqrt_w }
    }

    /// The rows `idx` (a big scan's sample), by coordinate, with their σ
    /// weights.
    fn subset(&self, idx: &[usize]) -> Self {
        let pick = |v: &Vec<Real>| idx.iter().map(|&i| v[i]).collect();
        Self { xyz: [0, 1, 2].map(|k| pick(&self.xyz[k])), sqrt_w: self.sqrt_w.as_ref().map(pick) }
    }

    /// The points on the plane across `w`, in its basis `(u, v)`.
    fn across(&self, w: &Dir3) -> ((Vector3, Vector3), Vec<Point2>) {
        let (u, v) = perpendicular_basis(w);
        let [x, y, z] = &self.xyz;
        let pts = x
            .iter()
            .zip(y)
            .zip(z)
            .map(|((x, y), z)| Point2::new(x * u.x + y * u.y + z * u.z, x * v.x + y * v.y + z * v.z))
            .collect();
        ((u, v), pts)
    }

    fn len(&self) -> usize {
        self.xyz[0].len()
    }

    fn point(&self, i: usize) -> Vector3 {
        Vector3::new(self.xyz[0][i], self.xyz[1][i], self.xyz[2][i])
    }

    /// Row `i` at `s`: the (weighted) residual and its Jacobian row.
    #[inline(always)]
    fn row(&self, s: &CylState, (u, v): (Vector3, Vector3), i: usize) -> (Real, SVector<Real, 5>) {
        let d = self.point(i) - s.c;
        let (si, du, dv) = (d.dot(&s.w), d.dot(&u), d.dot(&v));
        // √ rather than hypot: coordinates are mm, far from overflow, and
        // hypot was a quarter of a 2-million-point fit's time.
        let rho = (du * du + dv * dv).sqrt().max(1e-300);
        let inv = 1.0 / rho;
        let (a, b) = (du * inv, dv * inv);
        let row = SVector::<Real, 5>::new(-si * a, -si * b, -a, -b, -1.0);
        match &self.sqrt_w {
            None => (rho - s.r, row),
            Some(w) => (w[i] * (rho - s.r), row * w[i]),
        }
    }

    /// Rows `i..i + 4` as [`CylProblem::row`] gives them, each quantity
    /// computed for the four at once (lane `l` is row `i + l`, for
    /// `lm::Normal4`), so that the square roots and divisions go four to a
    /// vector instruction.
    #[inline(always)]
    fn rows4<L: Lanes>(&self, l: L, s: &CylState, basis: (Vector3, Vector3), i: usize) -> (L::V, [L::V; 5]) {
        let load = |c: &[Real]| l.load(c[i..i + 4].try_into().expect("four rows"));
        let d: [L::V; 3] = std::array::from_fn(|k| load(&self.xyz[k]) - l.splat(s.c[k]));
        let Quad { mut r, mut j, .. } = Quad::new(l, &d, &s.w, basis, s.r);
        if let Some(w) = &self.sqrt_w {
            let w = load(w);
            r *= w;
            for row in &mut j {
                *row *= w;
            }
        }
        (r, j)
    }
}

/// Four points' offsets `d` from an axis point (lane `l` of `d[k]`:
/// coordinate `k` of point `l`), seen from the axis `w` with the
/// cross-section basis `(u, v)`: the residuals `ρ − R` and their Jacobian
/// rows, and the coordinates they came from.
struct Quad<V> {
    r: V,
    j: [V; 5],
    /// Along the axis.
    si: V,
    /// Across it, on `u` and `v`.
    du: V,
    dv: V,
}

impl<V: Lane> Quad<V> {
    // Always: in two callers LLVM kept it a call, and the lanes went
    // through memory.
    #[inline(always)]
    fn new<L: Lanes<V = V>>(l: L, d: &[V; 3], w: &Vector3, (u, v): (Vector3, Vector3), radius: Real) -> Self {
        let comp = |axis: &Vector3| d[0] * l.splat(axis.x) + d[1] * l.splat(axis.y) + d[2] * l.splat(axis.z);
        let (si, du, dv) = (comp(w), comp(&u), comp(&v));
        // As `row`: `(du² + dv²).sqrt().max(1e-300)`, lane by lane.
        let rho = (du * du + dv * dv).sqrt().max(l.splat(1e-300));
        let inv = l.splat(1.0) / rho;
        let (a, b) = (du * inv, dv * inv);
        let r = rho - l.splat(radius);
        let j = [-si * a, -si * b, -a, -b, l.splat(-1.0)];
        Self { r, j, si, du, dv }
    }
}

impl Problem<5> for CylProblem {
    type State = CylState;
    fn residuals(&self, s: &CylState, r: &mut Vec<Real>, j: &mut Vec<SVector<Real, 5>>) {
        let basis = perpendicular_basis(&s.w);
        for i in 0..self.len() {
            let (ri, ji) = self.row(s, basis, i);
            r.push(ri);
            j.push(ji);
        }
    }
    /// Fused: the Jacobian rows go straight into the normal equations, and
    /// a big scan's rows are summed on every core (a few hundred points are
    /// faster on one: no thread hand-off).
    fn normal_equations(
        &self,
        s: &CylState,
        w: Option<&[Real]>,
        r: &mut Vec<Real>,
    ) -> (SMatrix<Real, 5, 5>, SVector<Real, 5>, Real) {
        let basis = perpendicular_basis(&s.w);
        let n = self.len();
        r.resize(n, 0.0);
        let pass = Pass { problem: self, s, basis, w };
        let chunk = |start: usize, out: &mut [Real]| pass.sum_best(start, out);
        let acc = if n >= PARALLEL_ROWS {
            use rayon::prelude::*;
            const CHUNK: usize = 16_384;
            r.par_chunks_mut(CHUNK)
                .enumerate()
                .map(|(c, out)| chunk(c * CHUNK, out))
                .reduce(lm::Normal::default, lm::Normal::merge)
        } else {
            chunk(0, r)
        };
        acc.finish()
    }
    fn retract(&self, s: &CylState, d: &SVector<Real, 5>) -> CylState {
        let (u, v) = perpendicular_basis(&s.w);
        let w = Dir3::new_normalize(s.w.into_inner() + u * d[0] + v * d[1]);
        let c = s.c + u * d[2] + v * d[3];
        // Keep c the axis point closest to the centroid (the origin here).
        let c = c - w.into_inner() * c.dot(&w);
        CylState { c, w, r: s.r + d[4] }
    }
}

/// One LM pass over a problem's rows: at state `s` (cross-section basis
/// `basis`), with the solver's weights `w` (all 1 if `None`).
#[derive(Clone, Copy)]
struct Pass<'a> {
    problem: &'a CylProblem,
    s: &'a CylState,
    basis: (Vector3, Vector3),
    w: Option<&'a [Real]>,
}

impl Pass<'_> {
    /// The normal equations of rows `start..start + out.len()`, their
    /// residuals written to `out`: four rows at a time into four lanes
    /// (`lm::Normal4`), the rest one by one.
    #[inline(always)]
    fn sum<L: Lanes>(self, l: L, start: usize, out: &mut [Real]) -> lm::Normal<5> {
        let Self { problem, s, basis, w } = self;
        let weight = |i: usize| w.map_or(1.0, |w| w[i]);
        let mut lanes = lm::Normal4::<5, L::V>::new(l);
        let mut quads = out.chunks_exact_mut(4);
        let mut i = start;
        for q in quads.by_ref() {
            let (r, j) = problem.rows4(l, s, basis, i);
            q.copy_from_slice(&r.to_array());
            let wq = match w {
                Some(w) => l.load(w[i..i + 4].try_into().expect("four weights")),
                None => l.splat(1.0),
            };
            lanes.add(wq, r, &j);
            i += 4;
        }
        let mut acc = lanes.into_normal();
        for ri in quads.into_remainder() {
            let (res, jac) = problem.row(s, basis, i);
            *ri = res;
            acc.add(weight(i), res, &jac);
            i += 1;
        }
        acc
    }

    /// [`Pass::sum`] in one AVX register a lane set where the CPU has AVX
    /// (the passes took a third less time), in two SSE2 ones elsewhere;
    /// the same sums to the bit.
    fn sum_best(self, start: usize, out: &mut [Real]) -> lm::Normal<5> {
        #[cfg(target_arch = "x86_64")]
        if let Some(avx) = crate::optimize::lanes::Avx::detect() {
            #[target_feature(enable = "avx")]
            fn with_avx(
                pass: Pass<'_>,
                avx: crate::optimize::lanes::Avx,
                start: usize,
                out: &mut [Real],
            ) -> lm::Normal<5> {
                pass.sum(avx, start, out)
            }
            // SAFETY: `avx` proves the CPU has AVX, the one feature
            // `with_avx` is compiled for.
            #[allow(unsafe_code)]
            return unsafe { with_avx(self, avx, start, out) };
        }
        self.sum(Portable, start, out)
    }
}

/// Algebraic (Kasa) error of the cross-section for axis `w` (Eberly's
/// `G(W)`), and the cross-section circle, on the problem's centred points.
fn cross_section(problem: &CylProblem, w: &Dir3) -> Option<(Real, Vector3, Real)> {
    let ((u, v), pts) = problem.across(w);
    let c = fit_circle_2d(&pts, CircleMethod::Kasa).ok()?;
    let g = pts.iter().map(|p| ((p - c.center).norm_squared() - c.radius * c.radius).powi(2)).sum::<Real>();
    Some((g, u * c.center.x + v * c.center.y, c.radius))
}

/// Start state for a given axis: cross-section circle by Hyper.
fn start_for_axis(problem: &CylProblem, w: Dir3) -> Option<CylState> {
    let ((u, v), pts) = problem.across(&w);
    let c = fit_circle_2d(&pts, CircleMethod::Hyper).ok()?;
    Some(CylState { c: u * c.center.x + v * c.center.y, w, r: c.radius })
}

/// `count` directions on a Fibonacci lattice of the upper hemisphere.
fn lattice(count: usize) -> impl Iterator<Item = Dir3> {
    let golden = std::f64::consts::PI * (3.0 - 5.0_f64.sqrt());
    (0..count).map(move |i| {
        let z = 1.0 - (i as Real + 0.5) / count as Real; // (0, 1]
        let rxy = (1.0 - z * z).sqrt();
        let t = golden * i as Real;
        Dir3::new_normalize(Vector3::new(rxy * t.cos(), rxy * t.sin(), z))
    })
}

/// Deterministic search over a Fibonacci lattice of the upper hemisphere
/// (1000 directions), returning the few best by algebraic error.
fn hemisphere_candidates(problem: &CylProblem, keep: usize) -> Vec<Dir3> {
    let mut scored: Vec<(Real, Dir3)> =
        lattice(1000).filter_map(|w| cross_section(problem, &w).map(|(g, ..)| (g, w))).collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    scored.into_iter().take(keep).map(|(_, w)| w).collect()
}

fn canonical_sign(w: Dir3, hint: Option<Vector3>) -> Dir3 {
    let flip = match hint {
        Some(h) => w.dot(&h) < 0.0,
        None => {
            let i = w.iamax();
            w[i] < 0.0
        }
    };
    if flip {
        -w
    } else {
        w
    }
}

/// Fit a cylinder by geometric LM (the default, fitting.md §2.5).
///
/// # Errors
/// Fewer than 5 distinct points, non-finite input, coplanar or collinear
/// points, an arc so short that the radius 1σ exceeds 10% of the radius,
/// or no convergence.
pub fn fit_cylinder(points: &[Point3], options: &CylinderOptions) -> Result<CylinderFit, FitError> {
    fit_cylinder_weighted(points, None, options)
}

/// [`fit_cylinder`] with each point's own σ (mm): residual `i` weighs
/// `1/σᵢ` (weighted least squares; `sigma_mm` of the noise model is the
/// reference, see [`super::Residuals::weighted_rms`]).
///
/// # Errors
/// As [`fit_cylinder`]; a σ count that is not the points' or a σ that is
/// not positive.
pub fn fit_cylinder_weighted(
    points: &[Point3],
    sigma_mm: Option<&[Real]>,
    options: &CylinderOptions,
) -> Result<CylinderFit, FitError> {
    let dup = validate_points(points, "cylinder", 5)?;
    let relative =
        sigma_mm.map(|s| relative_weights("cylinder", s, points.len(), options.fit.noise)).transpose()?;
    let mu = centroid(points);
    let (vals, vecs) = sorted_symmetric_eigen(&scatter(points, &mu));
    let (l3, l2, l1) = (vals[0].max(0.0), vals[1].max(0.0), vals[2].max(0.0));
    if l2 <= 1e-12 * l1 {
        return Err(FitError::Degenerate { model: "cylinder", reason: "points are collinear".into() });
    }
    if l3 <= 1e-12 * l1 {
        return Err(FitError::Degenerate {
            model: "cylinder",
            reason: format!(
                "points are coplanar (out-of-plane spread {:.3e} mm); a cylinder needs points on a curved surface",
                l3.sqrt()
            ),
        });
    }
    // Centred once, by coordinate, for the starts and the solver alike.
    let problem =
        CylProblem::centred(points, &mu, relative.as_ref().map(|w| w.iter().map(|x| x.sqrt()).collect()));
    let settings = lm::Settings::default();
    let loss = options.fit.robust.0;
    let pca = |k: usize| Dir3::new_unchecked(vecs[k]);
    let small = matches!(options.init, CylinderInit::Auto) && points.len() <= FULL_MULTI_START_POINTS;
    let starts: Vec<Dir3> = match options.init {
        CylinderInit::Pca => vec![pca(2)],
        CylinderInit::Axis { direction } => vec![Dir3::new_normalize(Vector3::from(direction))],
        CylinderInit::Search => hemisphere_candidates(&problem, 3),
        // A handful of points: the full multi-start below, no screening.
        CylinderInit::Auto if small => Vec::new(),
        // Up to a few thousand points: every principal axis, screened. The
        // largest covers a long barrel, the smallest a short one whose
        // length is below its diameter (the thesis' Table 5-2 shape, where
        // the largest alone missed about a third of 20-point fits), the
        // middle a partial arc whose chord outspans the length. A cloud
        // that is not clearly long adds the hemisphere search's best.
        // Clearly long (a barrel: length 150 mm, radius 17, l1/l2 ≈ 12): its
        // principal axis, alone.
        CylinderInit::Auto if l1 >= 4.0 * l2 => vec![pca(2)],
        CylinderInit::Auto if points.len() <= MULTI_START_POINTS => {
            let mut v = vec![pca(2), pca(0), pca(1)];
            if l1 < 1.5 * l2 {
                for w in hemisphere_candidates(&problem, 3) {
                    if v.iter().all(|x| x.dot(&w).abs() < (5f64).to_radians().cos()) {
                        v.push(w);
                    }
                }
            }
            v
        }
        // A big scan: one start when the barrel is clearly long.
        CylinderInit::Auto if l1 >= 1.5 * l2 => vec![pca(2)],
        CylinderInit::Auto => {
            let mut v = hemisphere_candidates(&problem, 3);
            v.push(pca(0));
            v
        }
    };
    // Screen the candidate axes. First by the algebraic error of each
    // axis' cross-section (Eberly's G(w), a few µs each): a long barrel's
    // axis, or a short one's, is far ahead of the others, and LM starts
    // from it alone. When none is clearly ahead (a short barrel's noisy
    // points, a partial arc), a few plain LM steps from each decide, and
    // the lowest cost goes on to the full (robust) solve.
    let mut scored: Vec<(Real, Dir3)> = starts
        .iter()
        .filter_map(|w| Some((if starts.len() == 1 { 0.0 } else { cross_section(&problem, w)?.0 }, *w)))
        .collect();
    scored.sort_by(|a, b| a.0.total_cmp(&b.0));
    let clear = scored.len() == 1 || scored.len() >= 2 && scored[0].0 < CLEAR_AHEAD * scored[1].0;
    let start = if small {
        let mut axes = vec![pca(2), pca(0), pca(1)];
        axes.extend(lattice(LATTICE_STARTS));
        let solved: Vec<_> = axes
            .into_iter()
            .filter_map(|w| start_for_axis(&problem, w))
            .map(|s0| lm::solve(&problem, s0, None, &settings))
            .filter(|sol| sol.cost_trace.last().is_some_and(|c| c.is_finite()))
            .collect();
        // The lowest converged minimum; an unconverged run only when none did.
        let cost = |sol: &&lm::Solution<CylState, 5>| *sol.cost_trace.last().unwrap_or(&Real::INFINITY);
        let lowest =
            |a: &&lm::Solution<CylState, 5>, b: &&lm::Solution<CylState, 5>| cost(a).total_cmp(&cost(b));
        solved
            .iter()
            .filter(|s| s.converged)
            .min_by(lowest)
            .or_else(|| solved.iter().min_by(lowest))
            .map(|s| s.state)
    } else if clear {
        scored.first().and_then(|(_, w)| start_for_axis(&problem, *w))
    } else {
        let screen = lm::Settings { max_iterations: SCREEN_STEPS, ..settings };
        scored
            .into_iter()
            .filter_map(|(_, w)| start_for_axis(&problem, w))
            .map(|s0| {
                let sol = lm::solve(&problem, s0, None, &screen);
                (*sol.cost_trace.last().unwrap_or(&Real::INFINITY), sol.state)
            })
            .filter(|(c, _)| c.is_finite())
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .map(|(_, s)| s)
    };
    let Some(start) = start else {
        return Err(FitError::Degenerate {
            model: "cylinder",
            reason: "no cross-section circle could be fitted".into(),
        });
    };
    // A big scan's robust fit starts on a random subsample and ends with
    // one weighted solve on every point (lm::solve_robust_sampled): the
    // rounds on all of them from the start were over half of a
    // 2-million-point calibration.
    let sampled = points.len() > ROBUST_SAMPLE_POINTS && !matches!(loss, RobustLoss::None);
    let (sol, scale) = if sampled {
        use rand::SeedableRng as _;
        // Seeded by the count: the same file gives the same fit.
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(points.len() as u64);
        let mut idx = rand::seq::index::sample(&mut rng, points.len(), ROBUST_SAMPLE_POINTS).into_vec();
        idx.sort_unstable();
        let sample = problem.subset(&idx);
        lm::solve_robust_sampled(&problem, &sample, start, loss, 1, &settings)
    } else {
        lm::solve_robust(&problem, start, loss, 1, &settings)
    };
    if !sol.converged {
        let rms = (sol.residuals.iter().map(|r| r * r).sum::<Real>() / points.len() as Real).sqrt();
        return Err(FitError::NotConverged { model: "cylinder", iterations: sol.iterations, rms });
    }
    let mut s = sol.state;
    if s.r < 0.0 {
        s.r = -s.r;
    }
    let cyl = Cylinder {
        axis_point: mu + s.c,
        axis_direction: canonical_sign(s.w, options.direction_hint),
        radius: s.r,
    };
    let mut method = "lm".to_string();
    if !matches!(loss, RobustLoss::None) {
        method = format!("lm({})", if matches!(loss, RobustLoss::Tukey { .. }) { "tukey" } else { "huber" });
    }
    if relative.is_some() {
        method.push_str("+σᵢ");
    }
    if sampled {
        method.push_str(&format!(", started on {ROBUST_SAMPLE_POINTS} points"));
    }
    finish_cylinder(
        points,
        &cyl,
        method,
        &sol.weights,
        loss,
        scale,
        options.fit.noise,
        sol.iterations,
        dup,
        relative.as_deref(),
    )
}

/// Residuals, covariance, coverage and warnings of a cylinder on `points`
/// (shared by the LM fit and the GA reproduction).
#[allow(clippy::too_many_arguments)]
pub(crate) fn finish_cylinder(
    points: &[Point3],
    cyl: &Cylinder,
    method: String,
    weights: &[Real],
    loss: RobustLoss,
    scale: Real,
    noise: NoiseModel,
    iterations: usize,
    dup: Option<FitWarning>,
    relative: Option<&[Real]>,
) -> Result<CylinderFit, FitError> {
    let mu = centroid(points);
    let axis_point = cyl.closest_axis_point(&mu);
    let w = cyl.axis_direction;
    let (u, v) = perpendicular_basis(&w);
    let ones;
    let weights = if weights.len() == points.len() {
        weights
    } else {
        ones = vec![1.0; points.len()];
        &ones
    };
    // One pass over every point, four at a time (`Quad`, as the LM's):
    // the residuals, directions, axial extent and information matrix; when
    // the loss rejected some points, a second one with them weighed 0 (and
    // so left out of the extent), their directions dropped.
    let mut first = finish_pass(points, &axis_point, &w, (u, v), cyl.radius, relative);
    let rejected = rejections(&first.residuals, weights, loss, scale, relative);
    let mut keep = vec![true; points.len()];
    for r in &rejected {
        keep[r.index] = false;
    }
    let (normal, extent) = if rejected.is_empty() {
        (first.normal, first.extent)
    } else {
        let masked: Vec<Real> = keep
            .iter()
            .enumerate()
            .map(|(i, k)| if *k { relative.map_or(1.0, |w| w[i]) } else { 0.0 })
            .collect();
        let mut k = keep.iter();
        first.diamonds.retain(|_| *k.next().unwrap_or(&false));
        let kept = finish_pass(points, &axis_point, &w, (u, v), cyl.radius, Some(&masked));
        (kept.normal, kept.extent)
    };
    let (jtj, _, sum_sq) = normal;
    let [t_min, t_max] = extent;
    let per_point = first.residuals;
    let mut angles = first.diamonds;
    let kept = angles.len();
    let sigma2 = noise.variance(sum_sq, kept.saturating_sub(5));
    let cov = jtj.try_inverse().map(|m| m * sigma2).ok_or_else(|| FitError::Degenerate {
        model: "cylinder",
        reason: "the fitted cylinder's information matrix is singular".into(),
    })?;
    let tilt = nalgebra::Matrix3x2::from_columns(&[u, v]);
    let dir_cov = tilt * cov.fixed_view::<2, 2>(0, 0) * tilt.transpose();
    let pt_cov = tilt * cov.fixed_view::<2, 2>(2, 2) * tilt.transpose();
    let arc_deg = angular_coverage_deg(&mut angles);
    let radius_sd = cov[(4, 4)].max(0.0).sqrt();
    let mut warnings: Vec<FitWarning> = dup.into_iter().collect();
    let residuals = match relative {
        Some(w) => Residuals::weighted(per_point, &keep, w),
        None => Residuals::new(per_point, &keep),
    };
    finish_checks(
        "cylinder",
        arc_deg,
        cyl.radius,
        radius_sd,
        rejected.len(),
        residuals.test_rms(),
        noise,
        &mut warnings,
    )?;
    Ok(CylinderFit {
        axis_point,
        axis_direction: w,
        radius: cyl.radius,
        axial_extent: [t_min, t_max],
        method,
        residuals,
        rejected,
        covariance: CylinderCovariance {
            params: ["tilt_u_rad", "tilt_v_rad", "shift_u_mm", "shift_v_mm", "radius_mm"],
            basis_u: [u.x, u.y, u.z],
            basis_v: [v.x, v.y, v.z],
            matrix: std::array::from_fn(|i| std::array::from_fn(|j| cov[(i, j)])),
            axis_direction: matrix3_rows(&dir_cov),
            axis_point: matrix3_rows(&pt_cov),
            radius: cov[(4, 4)],
        },
        sigma2,
        arc_deg,
        iterations,
        n_points: points.len(),
        warnings,
    })
}

/// What one pass of [`finish_cylinder`] over the points gives.
struct FinishSums {
    /// `(JᵀWJ, JᵀWr, Σ w r²)` with the pass' weights.
    normal: (SMatrix<Real, 5, 5>, SVector<Real, 5>, Real),
    /// `ρ − R` of every point, mm.
    residuals: Vec<Real>,
    /// Direction of every point about the axis ([`super::diamond_angle`]).
    diamonds: Vec<Real>,
    /// Least and greatest coordinate along the axis of the points weighed
    /// more than 0, mm: the kept ones (a σ weight `(σ_ref/σᵢ)²` is 0 only
    /// past σᵢ ≈ 1e154 σ_ref).
    extent: [Real; 2],
}

/// One pass over `points` about the axis through `axis_point` along `w`
/// (cross-section basis `(u, v)`), the normal equations weighed by
/// `weights` (all 1 if `None`): four points at a time as the LM's pass
/// (`Quad`), the rest one by one.
fn finish_pass(
    points: &[Point3],
    axis_point: &Point3,
    w: &Vector3,
    basis: (Vector3, Vector3),
    radius: Real,
    weights: Option<&[Real]>,
) -> FinishSums {
    let n = points.len();
    let mut out = FinishSums {
        normal: Default::default(),
        residuals: Vec::with_capacity(n),
        diamonds: Vec::with_capacity(n),
        extent: [Real::INFINITY, Real::NEG_INFINITY],
    };
    let mut lanes = lm::Normal4::<5, f64x4>::new(Portable);
    let (mut lo, mut hi) = (f64x4::splat(Real::INFINITY), f64x4::splat(Real::NEG_INFINITY));
    let quads = n / 4 * 4;
    for i in (0..quads).step_by(4) {
        let p: &[Point3; 4] = points[i..i + 4].try_into().expect("four points");
        let d: [f64x4; 3] = std::array::from_fn(|k| {
            f64x4::from(std::array::from_fn::<Real, 4, _>(|l| p[l][k])) - f64x4::splat(axis_point[k])
        });
        let q = Quad::new(Portable, &d, w, basis, radius);
        let wq = match weights {
            Some(w) => f64x4::from(<[Real; 4]>::try_from(&w[i..i + 4]).expect("four weights")),
            None => f64x4::ONE,
        };
        lanes.add(wq, q.r, &q.j);
        let weighed = wq.cmp_gt(f64x4::ZERO);
        lo = lo.min(weighed.blend(q.si, f64x4::splat(Real::INFINITY)));
        hi = hi.max(weighed.blend(q.si, f64x4::splat(Real::NEG_INFINITY)));
        out.residuals.extend_from_slice(&q.r.to_array());
        out.diamonds.extend_from_slice(&super::diamond_angles4(q.du, q.dv).to_array());
    }
    let mut acc = lanes.into_normal();
    out.extent = [
        lo.to_array().into_iter().fold(Real::INFINITY, Real::min),
        hi.to_array().into_iter().fold(Real::NEG_INFINITY, Real::max),
    ];
    for (i, p) in points.iter().enumerate().skip(quads) {
        let d: [f64x4; 3] = std::array::from_fn(|k| f64x4::splat(p[k] - axis_point[k]));
        let q = Quad::new(Portable, &d, w, basis, radius);
        let first = |x: f64x4| x.to_array()[0];
        let (r, wi) = (first(q.r), weights.map_or(1.0, |w| w[i]));
        acc.add(wi, r, &SVector::from_fn(|k, _| first(q.j[k])));
        if wi > 0.0 {
            out.extent = [out.extent[0].min(first(q.si)), out.extent[1].max(first(q.si))];
        }
        out.residuals.push(r);
        out.diamonds.push(super::diamond_angle(first(q.du), first(q.dv)));
    }
    out.normal = acc.finish();
    out
}

// ---------------------------------------------------------------------------
// Thesis reproduction
// ---------------------------------------------------------------------------

/// The thesis' five cylinder parameters (§5.3.1), in the frame the GA ran in.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ThesisCylinderParams {
    /// Axis intersection with `z = 0`, x, mm.
    pub x_mm: Real,
    /// Axis intersection with `z = 0`, y, mm.
    pub y_mm: Real,
    /// Radius, mm.
    pub radius_mm: Real,
    /// Azimuth θ of the axis, degrees.
    pub theta_deg: Real,
    /// Polar angle φ of the axis from z, degrees.
    pub phi_deg: Real,
}

impl ThesisCylinderParams {
    /// Axis direction `R_Z(θ)R_Y(φ)·e_z = (cosθ sinφ, sinθ sinφ, cosφ)`.
    #[must_use]
    pub fn axis_direction(&self) -> Vector3 {
        let (t, f) = (self.theta_deg.to_radians(), self.phi_deg.to_radians());
        Vector3::new(t.cos() * f.sin(), t.sin() * f.sin(), f.cos())
    }

    /// The thesis parameters of a cylinder, if its axis meets `z = 0`.
    #[must_use]
    pub fn from_cylinder(c: &Cylinder) -> Option<Self> {
        let mut w = c.axis_direction.into_inner();
        if w.z < 0.0 {
            w = -w;
        }
        if w.z.abs() < 1e-12 {
            return None;
        }
        let t = -c.axis_point.z / w.z;
        let p = c.axis_point + w * t;
        Some(Self {
            x_mm: p.x,
            y_mm: p.y,
            radius_mm: c.radius,
            theta_deg: w.y.atan2(w.x).to_degrees(),
            phi_deg: w.z.clamp(-1.0, 1.0).acos().to_degrees(),
        })
    }
}

/// Eq. 5.4 with the corrected Eq. 5.5/5.6: `sqrt(Σ (A_i² + B_i² − r²)²)`,
/// parameters `[x_c, y_c, r, θ, φ]` (mm, mm, mm, rad, rad).
#[must_use]
pub fn thesis_cylinder_fitness(points: &[Vector3], g: &[Real]) -> Real {
    let (xc, yc, r) = (g[0], g[1], g[2]);
    let (st, ct) = g[3].sin_cos();
    let (sf, cf) = g[4].sin_cos();
    let r2 = r * r;
    let mut sum = 0.0;
    for p in points {
        let (x, y) = (p.x - xc, p.y - yc);
        // Rows 1 and 2 of (R_Z(θ) R_Y(φ))ᵀ, Eq. A.C.8-A.C.9.
        let a = x * ct * cf + y * st * cf - p.z * sf;
        let b = -x * st + y * ct;
        let e = a * a + b * b - r2;
        sum += e * e;
    }
    sum.sqrt()
}

/// Settings of the thesis GA cylinder fit.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ThesisGaOptions {
    /// GA settings. Default: population 500, 1000 generations, stall 1000 (§5.5).
    pub ga: GaSettings,
    /// Search box `[x, y, r]` in mm and `[θ, φ]` in degrees, as `(low, high)`.
    /// The thesis does not publish its bounds; the default (`x, y ∈ ±100 mm`,
    /// `r ∈ [0.1, 100] mm`, `θ ∈ ±180°`, `φ ∈ ±90°`) matches its remark that
    /// the GA fails beyond about 50 mm of offset (§6.2).
    pub bounds: [(Real, Real); 5],
    /// `vision_from_intermediate` of §6.2 (Eq. 5.7); `None` fits in the data
    /// frame as §5.3 does.
    pub intermediate: Option<Iso3>,
}

impl Default for ThesisGaOptions {
    fn default() -> Self {
        Self {
            ga: GaSettings::default(),
            bounds: [(-100.0, 100.0), (-100.0, 100.0), (0.1, 100.0), (-180.0, 180.0), (-90.0, 90.0)],
            intermediate: None,
        }
    }
}

/// The thesis' intermediate frame (§6.2): origin at the centroid of the
/// points, orientation given (the thesis used the flange frame's).
#[must_use]
pub fn intermediate_frame(points: &[Point3], vision_from_frame_rotation: &crate::math::Rot3) -> Iso3 {
    crate::math::iso_from_parts(vision_from_frame_rotation, &centroid(points).coords)
}

/// Result of the thesis GA reproduction.
#[derive(Debug, Clone, Serialize)]
pub struct ThesisGaFit {
    /// The five parameters in the frame the GA ran in.
    pub params: ThesisCylinderParams,
    /// Best fitness (Eq. 5.4), mm².
    pub fitness: Real,
    /// The GA run (trace, settings, seed).
    pub ga: GaResult,
    /// The same cylinder in the data frame, with residuals and covariance.
    pub fit: CylinderFit,
}

impl ThesisGaFit {
    /// The parameter the GA ended on the edge of its search box, if any —
    /// `(name, value, low, high)`: it did not find the minimum, it found the
    /// box (the thesis' remark of §6.2, GA failing beyond about 50 mm of
    /// offset). θ and φ wrap, so only x, y and r are checked; "on the edge"
    /// is within 0.5% of the range.
    #[must_use]
    pub fn at_search_limit(&self, opts: &ThesisGaOptions) -> Option<(&'static str, Real, Real, Real)> {
        let p = [self.params.x_mm, self.params.y_mm, self.params.radius_mm];
        ["x", "y", "radius"].into_iter().enumerate().find_map(|(k, name)| {
            let (lo, hi) = opts.bounds[k];
            let edge = 0.005 * (hi - lo);
            (p[k] - lo < edge || hi - p[k] < edge).then_some((name, p[k], lo, hi))
        })
    }
}

/// Reproduce the thesis' GA cylinder fit.
///
/// # Errors
/// Too few points, non-finite input, invalid GA settings, or a result the
/// geometric report refuses (e.g. [`FitError::ArcTooShort`]).
pub fn fit_cylinder_thesis_ga(
    points: &[Point3],
    options: &ThesisGaOptions,
    on_generation: impl FnMut(&ga::GenerationStats),
) -> Result<ThesisGaFit, FitError> {
    let dup = validate_points(points, "cylinder", 5)?;
    let frame_from_vision = options.intermediate.map(|i| i.inverse()).unwrap_or_else(Iso3::identity);
    let local: Vec<Vector3> = points.iter().map(|p| (frame_from_vision * p).coords).collect();
    let b = options.bounds;
    let bounds: Vec<(Real, Real)> = vec![
        b[0],
        b[1],
        b[2],
        (b[3].0.to_radians(), b[3].1.to_radians()),
        (b[4].0.to_radians(), b[4].1.to_radians()),
    ];
    let f = |g: &[Real]| thesis_cylinder_fitness(&local, g);
    let result = ga::minimize(&f, &bounds, &options.ga, on_generation)
        .map_err(|e| FitError::InvalidSetting(e.to_string()))?;
    let g = &result.best;
    // (θ, φ) and (θ + 180°, −φ) are the same line: report the form with
    // φ ≥ 0 and θ in (−180°, 180°].
    let (mut theta, mut phi) = (g[3].to_degrees(), g[4].to_degrees());
    if phi < 0.0 {
        phi = -phi;
        theta += 180.0;
    }
    if theta > 180.0 {
        theta -= 360.0;
    }
    let params =
        ThesisCylinderParams { x_mm: g[0], y_mm: g[1], radius_mm: g[2], theta_deg: theta, phi_deg: phi };
    let vision_from_frame = options.intermediate.unwrap_or_else(Iso3::identity);
    let cyl = Cylinder {
        axis_point: vision_from_frame * Point3::new(g[0], g[1], 0.0),
        axis_direction: Dir3::new_normalize(vision_from_frame * params.axis_direction()),
        radius: g[2].abs(),
    };
    let method = if options.intermediate.is_some() { "ga(intermediate frame)" } else { "ga" }.to_string();
    let fit = finish_cylinder(
        points,
        &cyl,
        method,
        &[],
        RobustLoss::None,
        0.0,
        NoiseModel::FromResiduals,
        result.generations,
        dup,
        None,
    )?;
    Ok(ThesisGaFit { params, fitness: result.best_fitness, ga: result, fit })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn surface(cyl: &Cylinder, n: usize, length: Real) -> Vec<Point3> {
        let w = cyl.axis_direction;
        let (u, v) = perpendicular_basis(&w);
        (0..n)
            .map(|i| {
                let t = length * ((i * 7) % n) as Real / n as Real;
                let a = std::f64::consts::TAU * (i as Real * 0.618_033_988_7).fract();
                cyl.axis_point + w.into_inner() * t + (u * a.cos() + v * a.sin()) * cyl.radius
            })
            .collect()
    }

    #[test]
    fn a_ga_that_ends_on_its_search_box_says_so() {
        let opts = ThesisGaOptions {
            ga: ga::GaSettings {
                population: 80,
                generations: 80,
                stall_generations: 80,
                seed: 1,
                ..Default::default()
            },
            ..Default::default()
        };
        let at = |x: Real| {
            let truth = Cylinder {
                axis_point: Point3::new(x, 5.0, 0.0),
                axis_direction: Dir3::new_normalize(Vector3::new(0.0, 0.05, 1.0)),
                radius: 17.44,
            };
            let r = fit_cylinder_thesis_ga(&surface(&truth, 300, 150.0), &opts, |_| {}).unwrap();
            r.at_search_limit(&opts)
        };
        // The axis 150 mm out: beyond the ±100 mm box, the GA stops on its edge.
        let hit = at(150.0).expect("at the limit");
        assert_eq!(hit.0, "x");
        assert!((hit.1 - 100.0).abs() < 1.0, "{hit:?}");
        // Inside the box: no limit reached.
        assert_eq!(at(10.0), None);
    }

    #[test]
    fn exact_cylinder_any_direction_far_away() {
        for dir in [Vector3::new(0.3, 0.2, 0.9), Vector3::new(1.0, 0.0, 0.0), Vector3::new(0.7, 0.7, 0.0001)]
        {
            let truth = Cylinder {
                axis_point: Point3::new(420.0, -310.0, 1930.0),
                axis_direction: Dir3::new_normalize(dir),
                radius: 17.44,
            };
            let pts = surface(&truth, 200, 150.0);
            let f = fit_cylinder(&pts, &CylinderOptions::default()).unwrap();
            assert!(crate::math::line_angle(&f.axis_direction, &truth.axis_direction) < 1e-10, "{dir:?}");
            assert!((f.radius - 17.44).abs() < 1e-9);
            // On the true axis: the distance from the surface is −r exactly
            // (the old `|d| − r < ε` passed for any point inside the barrel).
            assert!((truth.distance(&f.axis_point) + 17.44).abs() < 1e-8, "{dir:?}");
            assert!(f.residuals.max_abs < 1e-8);
        }
    }

    /// The full path's robust fit of every point (solve_robust from the
    /// least-squares fit): its rejected indices and radius.
    fn full_rounds(pts: &[Point3], sigma: Option<&[Real]>, noise: NoiseModel) -> (Vec<usize>, Real) {
        let plain = fit_cylinder_weighted(pts, sigma, &CylinderOptions::default()).unwrap();
        let mu = centroid(pts);
        let relative = sigma.map(|s| relative_weights("cylinder", s, pts.len(), noise).unwrap());
        let problem = CylProblem::centred(pts, &mu, relative.map(|w| w.iter().map(|x| x.sqrt()).collect()));
        let w = plain.axis_direction;
        let c = plain.axis_point - mu;
        let start = CylState { c: c - w.into_inner() * c.dot(&w), w, r: plain.radius };
        let tukey = RobustLoss::Tukey { c: 4.685 };
        let (sol, _) = lm::solve_robust(&problem, start, tukey, 1, &lm::Settings::default());
        let rejected = (0..pts.len()).filter(|i| sol.weights[*i] == 0.0).collect();
        (rejected, sol.state.r)
    }

    /// A big scan's robust fit starts on a random subsample and goes on
    /// over every point: it rejects what the full path's rounds over every
    /// point reject and finds their radius, with per-point σ, with stray
    /// points, and with two interleaved scanner heads a little apart (a
    /// regular subsample with an even stride would see one head only, take
    /// its scale, and reject the other head whole).
    #[test]
    fn a_big_scans_robust_fit_started_on_a_subsample_ends_where_the_full_rounds_do() {
        use rand::SeedableRng as _;
        use rand_distr::{Distribution as _, StandardNormal};
        let truth = Cylinder {
            axis_point: Point3::new(400.0, -300.0, 1900.0),
            axis_direction: Dir3::new_normalize(Vector3::new(0.1, 0.2, 1.0)),
            radius: 17.44,
        };
        let n = 2 * ROBUST_SAMPLE_POINTS + 1000;
        let noise = NoiseModel::Sensor { sigma_mm: 0.1 };
        let opts = CylinderOptions {
            fit: FitOptions {
                robust: crate::geometry::RobustLossOption(RobustLoss::Tukey { c: 4.685 }),
                noise,
            },
            ..Default::default()
        };
        let out = |p: &Point3| (p - truth.closest_axis_point(p)).normalize();
        for case in ["stray points, per-point σ", "two heads 0.6 mm apart"] {
            let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(5);
            let mut pts = surface(&truth, n, 150.0);
            // σ 0.1 and 0.15 mm on alternate points, or 0.1 on every one.
            let sigma: Vec<Real> =
                (0..n).map(|i| if case.starts_with("stray") && i % 2 == 1 { 0.15 } else { 0.1 }).collect();
            for (i, p) in pts.iter_mut().enumerate() {
                let z: Real = StandardNormal.sample(&mut rng);
                let head = if case.starts_with("two") && i % 2 == 1 { 0.6 } else { 0.0 };
                *p += out(p) * (sigma[i] * z + head);
            }
            let planted: Vec<usize> = if case.starts_with("stray") {
                (0..400).map(|k| k * (n / 400) + 3).collect()
            } else {
                Vec::new()
            };
            for &i in &planted {
                let o = out(&pts[i]) * 2.0;
                pts[i] += o;
            }
            let sig = case.starts_with("stray").then_some(sigma.as_slice());
            let f = fit_cylinder_weighted(&pts, sig, &opts).unwrap();
            assert!(f.method.contains("started on 100000 points"), "{case}: {}", f.method);
            let rejected: Vec<usize> = f.rejected.iter().map(|r| r.index).collect();
            let (full, full_r) = full_rounds(&pts, sig, noise);
            assert!(planted.iter().all(|i| rejected.contains(i)), "{case}: every stray point rejected");
            let differ = rejected.iter().filter(|i| !full.contains(i)).count()
                + full.iter().filter(|i| !rejected.contains(i)).count();
            assert!(differ <= 2, "{case}: {} rejected, {} by the full rounds", rejected.len(), full.len());
            assert!(rejected.len() <= planted.len() + 5, "{case}: {} rejected", rejected.len());
            assert!((f.radius - full_r).abs() < 0.05 * f.radius_sd(), "{case}: {} vs {full_r}", f.radius);
        }
    }

    /// The fused pass, four rows to a lane (`rows4`, `lm::Normal4`), sums
    /// the same normal equations as the rows one by one, with and without
    /// per-point weights, for counts that leave a remainder.
    #[test]
    fn the_four_lane_pass_sums_what_the_rows_one_by_one_do() {
        let truth = Cylinder {
            axis_point: Point3::new(4.0, -3.0, 19.0),
            axis_direction: Dir3::new_normalize(Vector3::new(0.1, 0.2, 1.0)),
            radius: 17.44,
        };
        // The last count takes the parallel path (PARALLEL_ROWS), in
        // chunks that start past zero.
        for n in [5usize, 7, 549, 3 * 16_384 + PARALLEL_ROWS + 7] {
            let pts = surface(&truth, n, 150.0);
            let mu = centroid(&pts);
            let state = CylState {
                c: Vector3::new(0.3, -0.2, 0.1),
                w: Dir3::new_normalize(Vector3::new(0.12, 0.18, 1.0)),
                r: 17.0,
            };
            for sqrt_w in [None, Some((0..n).map(|i| 1.0 + (i % 3) as Real * 0.5).collect::<Vec<_>>())] {
                let problem = CylProblem::centred(&pts, &mu, sqrt_w);
                let lm_w: Vec<Real> = (0..n).map(|i| if i % 5 == 0 { 0.0 } else { 0.7 }).collect();
                let mut r = Vec::new();
                let (jtj, jtr, cost) = problem.normal_equations(&state, Some(&lm_w), &mut r);
                let (mut r1, mut j1) = (Vec::new(), Vec::new());
                problem.residuals(&state, &mut r1, &mut j1);
                let mut acc = lm::Normal::<5>::default();
                for (k, (ri, ji)) in r1.iter().zip(&j1).enumerate() {
                    acc.add(lm_w[k], *ri, ji);
                }
                let (jtj1, jtr1, cost1) = acc.finish();
                assert_eq!(r, r1, "{n}: the same residuals");
                assert!((jtj - jtj1).norm() <= 1e-12 * jtj1.norm(), "{n}");
                assert!((jtr - jtr1).norm() <= 1e-12 * jtr1.norm().max(1e-300), "{n}");
                assert!((cost - cost1).abs() <= 1e-12 * cost1, "{n}");
                // Both lane kinds: the same residuals and sums, to the bit
                // (±0 aside: the portable negation is 0 − x).
                let basis = perpendicular_basis(&state.w);
                let mut r2 = vec![0.0; n];
                let pass = Pass { problem: &problem, s: &state, basis, w: Some(&lm_w) };
                let portable = pass.sum(Portable, 0, &mut r2).finish();
                assert_eq!(r2, r1, "{n}: portable residuals");
                #[cfg(target_arch = "x86_64")]
                if let Some(avx) = crate::optimize::lanes::Avx::detect() {
                    let mut r3 = vec![0.0; n];
                    let wide = pass.sum(avx, 0, &mut r3).finish();
                    assert_eq!(r3, r2, "{n}: AVX residuals");
                    assert_eq!(wide, portable, "{n}: AVX sums");
                }
            }
        }
    }

    /// The finish's four-lane pass gives what the points one by one give,
    /// with stray points rejected (one past each end of the barrel, where
    /// the extent would show it) and a remainder (551 = 4·137 + 3): every
    /// residual, the extent of the kept points and their coverage.
    #[test]
    fn the_finish_pass_agrees_with_the_points_one_by_one() {
        use rand::SeedableRng as _;
        use rand_distr::Distribution as _;
        let truth = Cylinder {
            axis_point: Point3::new(40.0, 200.0, -1900.0),
            axis_direction: Dir3::new_normalize(Vector3::new(0.0, 0.87, -0.5)),
            radius: 17.44,
        };
        let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(12);
        let noise = rand_distr::Normal::new(0.0, 0.05).unwrap();
        let mut pts: Vec<Point3> = surface(&truth, 549, 150.0)
            .into_iter()
            .map(|p| p + Vector3::from_fn(|_, _| noise.sample(&mut rng)))
            .collect();
        let (u, _) = perpendicular_basis(&truth.axis_direction);
        let w = truth.axis_direction.into_inner();
        pts.push(truth.axis_point + w * 200.0 + u * (truth.radius + 4.0));
        pts.push(truth.axis_point - w * 50.0 + u * (truth.radius - 3.0));
        let options = CylinderOptions {
            fit: FitOptions {
                robust: super::super::RobustLossOption(RobustLoss::Tukey { c: 4.685 }),
                ..Default::default()
            },
            ..Default::default()
        };
        let fit = fit_cylinder(&pts, &options).unwrap();
        let rejected: Vec<usize> = fit.rejected.iter().map(|r| r.index).collect();
        assert_eq!(rejected, vec![549, 550], "the two strays, and only they");
        let cyl = fit.cylinder();
        let along = |p: &Point3| (p - fit.axis_point).dot(&fit.axis_direction);
        let kept: Vec<&Point3> = pts.iter().take(549).collect();
        let lo = kept.iter().map(|p| along(p)).fold(Real::INFINITY, Real::min);
        let hi = kept.iter().map(|p| along(p)).fold(Real::NEG_INFINITY, Real::max);
        assert!((fit.axial_extent[0] - lo).abs() < 1e-9 && (fit.axial_extent[1] - hi).abs() < 1e-9);
        assert!(hi < 80.0, "the stray at +200 mm is not in the extent");
        for (i, p) in pts.iter().enumerate() {
            assert!((fit.residuals.per_point[i] - cyl.distance(p)).abs() < 1e-9, "residual {i}");
        }
        assert!(fit.arc_deg > 350.0, "{}", fit.arc_deg);
    }

    #[test]
    fn short_cylinder_uses_search() {
        let truth = Cylinder {
            axis_point: Point3::new(10.0, 20.0, 500.0),
            axis_direction: Dir3::new_normalize(Vector3::new(0.2, -0.5, 0.8)),
            radius: 30.0,
        };
        let pts = surface(&truth, 300, 20.0);
        let f = fit_cylinder(&pts, &CylinderOptions::default()).unwrap();
        assert!(crate::math::line_angle(&f.axis_direction, &truth.axis_direction) < 1e-8);
        assert!((f.radius - 30.0).abs() < 1e-8);
    }

    #[test]
    fn coplanar_and_collinear_refused() {
        let flat: Vec<Point3> = (0..50).map(|i| Point3::new((i % 7) as Real, (i / 7) as Real, 3.0)).collect();
        assert!(matches!(fit_cylinder(&flat, &CylinderOptions::default()), Err(FitError::Degenerate { .. })));
        let line: Vec<Point3> = (0..50).map(|i| Point3::new(i as Real, 0.0, 0.0)).collect();
        assert!(matches!(fit_cylinder(&line, &CylinderOptions::default()), Err(FitError::Degenerate { .. })));
    }

    #[test]
    fn thesis_params_round_trip() {
        let p = ThesisCylinderParams { x_mm: 2.6, y_mm: 6.1, radius_mm: 5.0, theta_deg: 30.0, phi_deg: 20.0 };
        let c = Cylinder {
            axis_point: Point3::new(2.6, 6.1, 0.0) + p.axis_direction() * 3.0,
            axis_direction: Dir3::new_normalize(p.axis_direction()),
            radius: 5.0,
        };
        let q = ThesisCylinderParams::from_cylinder(&c).unwrap();
        assert!(
            (q.x_mm - 2.6).abs() < 1e-12
                && (q.theta_deg - 30.0).abs() < 1e-12
                && (q.phi_deg - 20.0).abs() < 1e-12
        );
        let local: Vec<Vector3> = surface(&c, 50, 5.0).iter().map(|p| p.coords).collect();
        let g = [2.6, 6.1, 5.0, 30f64.to_radians(), 20f64.to_radians()];
        assert!(thesis_cylinder_fitness(&local, &g) < 1e-9);
    }
}
