//! A small dense Levenberg-Marquardt solver for problems with a handful of
//! parameters and many residuals, optionally with robust (IRLS) weights.
//!
//! Pure: no I/O. The problem supplies residuals with their analytic Jacobian
//! rows and an on-manifold `retract` (so directions stay unit vectors and no
//! parametrisation singularity exists); the solver accumulates the `P×P`
//! normal equations directly, never forming the `N×P` Jacobian, which is why a
//! 549-point cylinder costs microseconds per iteration.
//!
//! Damping follows Marquardt (1963): `(JᵀWJ + λ·diag(JᵀWJ)) δ = −JᵀWr`, λ
//! divided by 3 on success and multiplied by 4 on failure.

use super::lanes::Lane;
use nalgebra::{SMatrix, SVector};

/// A nonlinear least-squares problem with `P` local parameters.
pub trait Problem<const P: usize> {
    /// The model state (e.g. axis point, unit direction and radius).
    type State: Clone;

    /// Write every residual into `r` and its Jacobian row (with respect to
    /// the local parameters of [`Problem::retract`]) into `j`. Both vectors
    /// are cleared by the caller.
    fn residuals(&self, state: &Self::State, r: &mut Vec<f64>, j: &mut Vec<SVector<f64, P>>);

    /// Apply a local update `delta` to `state`.
    fn retract(&self, state: &Self::State, delta: &SVector<f64, P>) -> Self::State;

    /// The residuals into `r` (cleared by the caller) and the normal
    /// equations `(JᵀWJ, JᵀWr, Σ w r²)` at `state`, weights `w` per row (all
    /// ones when `None`). The default goes through [`Problem::residuals`];
    /// a problem with many rows may fuse the two so that no Jacobian is
    /// stored (a 2-million-point scan's is 80 MB per step).
    fn normal_equations(
        &self,
        state: &Self::State,
        w: Option<&[f64]>,
        r: &mut Vec<f64>,
    ) -> (SMatrix<f64, P, P>, SVector<f64, P>, f64) {
        let mut j = Vec::with_capacity(r.capacity());
        self.residuals(state, r, &mut j);
        let mut acc = Normal::default();
        for (k, (ri, ji)) in r.iter().zip(&j).enumerate() {
            acc.add(w.map_or(1.0, |w| w[k]), *ri, ji);
        }
        acc.finish()
    }
}

/// A running sum of the normal equations, row by row (upper triangle; the
/// lower is mirrored at the end).
#[derive(Debug, Clone, Copy)]
pub struct Normal<const P: usize> {
    jtj: SMatrix<f64, P, P>,
    jtr: SVector<f64, P>,
    cost: f64,
}

impl<const P: usize> Default for Normal<P> {
    fn default() -> Self {
        Self { jtj: SMatrix::zeros(), jtr: SVector::zeros(), cost: 0.0 }
    }
}

impl<const P: usize> Normal<P> {
    /// Add row `j` with residual `r` and weight `w`.
    #[inline(always)]
    pub fn add(&mut self, w: f64, r: f64, j: &SVector<f64, P>) {
        if w == 0.0 {
            return;
        }
        for a in 0..P {
            let wja = w * j[a];
            for b in a..P {
                self.jtj[(a, b)] += wja * j[b];
            }
            self.jtr[a] += wja * r;
        }
        self.cost += w * r * r;
    }

    /// The sum of two partial sums (a parallel reduction).
    #[must_use]
    pub fn merge(mut self, other: Self) -> Self {
        self.jtj += other.jtj;
        self.jtr += other.jtr;
        self.cost += other.cost;
        self
    }

    /// `(JᵀWJ, JᵀWr, Σ w r²)`.
    #[must_use]
    pub fn finish(mut self) -> (SMatrix<f64, P, P>, SVector<f64, P>, f64) {
        for a in 0..P {
            for b in 0..a {
                self.jtj[(a, b)] = self.jtj[(b, a)];
            }
        }
        (self.jtj, self.jtr, self.cost)
    }
}

/// [`Normal`] summed over four interleaved lanes, one four-lane vector
/// ([`super::lanes::Lane`]) per entry, so that four rows' products go to
/// one vector instruction (two on plain SSE2). The scalar sum is a chain of
/// dependent additions per entry, which does not vectorise; four lanes of
/// plain arrays did, but across the entries, with a shuffle per product.
/// The lanes are added together at the end, in lane order.
#[derive(Debug, Clone, Copy)]
pub struct Normal4<const P: usize, V> {
    jtj: [[V; P]; P],
    jtr: [V; P],
    cost: V,
}

impl<const P: usize, V: Lane> Normal4<P, V> {
    /// Empty sums, in the lanes `l` makes.
    #[inline(always)]
    pub fn new<L: super::lanes::Lanes<V = V>>(l: L) -> Self {
        let zero = l.splat(0.0);
        Self { jtj: [[zero; P]; P], jtr: [zero; P], cost: zero }
    }

    /// Add four rows with residuals `r` and weights `w`; lane `l` of
    /// `j[k]` is the `k`-th Jacobian entry of row `l`. A zero weight adds
    /// nothing, as in [`Normal::add`], for finite rows.
    #[inline(always)]
    pub fn add(&mut self, w: V, r: V, j: &[V; P]) {
        for a in 0..P {
            let wja = w * j[a];
            for (acc, jb) in self.jtj[a][a..].iter_mut().zip(&j[a..]) {
                *acc += wja * *jb;
            }
            self.jtr[a] += wja * r;
        }
        self.cost += w * r * r;
    }

    /// The lanes summed.
    #[must_use]
    #[inline(always)]
    pub fn into_normal(self) -> Normal<P> {
        let sum = |x: V| x.to_array().iter().sum();
        let mut n = Normal::default();
        for a in 0..P {
            for b in a..P {
                n.jtj[(a, b)] = sum(self.jtj[a][b]);
            }
            n.jtr[a] = sum(self.jtr[a]);
        }
        n.cost = sum(self.cost);
        n
    }
}

/// Robust loss for iteratively re-weighted least squares.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum RobustLoss {
    /// Plain least squares.
    None,
    /// Huber: quadratic within `k` robust standard deviations, linear outside.
    Huber {
        /// Threshold in robust standard deviations. Typical: 1.345.
        k: f64,
    },
    /// Tukey biweight: points beyond `c` robust standard deviations get
    /// weight zero (they are reported as rejected). Typical: 4.685.
    Tukey {
        /// Threshold in robust standard deviations.
        c: f64,
    },
}

impl RobustLoss {
    /// IRLS weight for a residual already divided by the robust scale.
    #[must_use]
    pub fn weight(&self, u: f64) -> f64 {
        match *self {
            RobustLoss::None => 1.0,
            RobustLoss::Huber { k } => {
                if u.abs() <= k {
                    1.0
                } else {
                    k / u.abs()
                }
            }
            RobustLoss::Tukey { c } => {
                if u.abs() >= c {
                    0.0
                } else {
                    let t = 1.0 - (u / c).powi(2);
                    t * t
                }
            }
        }
    }

    /// The threshold (in robust standard deviations) beyond which a point
    /// is reported as rejected: Tukey's `c`, or 3 × Huber's `k`.
    #[must_use]
    pub fn rejection_threshold(&self) -> Option<f64> {
        match *self {
            RobustLoss::None => None,
            RobustLoss::Huber { k } => Some(3.0 * k),
            RobustLoss::Tukey { c } => Some(c),
        }
    }
}

/// Solver settings.
#[derive(Debug, Clone, Copy)]
pub struct Settings {
    /// Maximum number of accepted or rejected steps. Default: 100.
    pub max_iterations: usize,
    /// Stop when the relative decrease of the cost is below this. Default: 1e-14.
    pub cost_tolerance: f64,
    /// Stop when every component of the step is below this (in the
    /// problem's local units). Default: 1e-12.
    pub step_tolerance: f64,
    /// Initial damping. Default: 1e-3.
    pub initial_lambda: f64,
}

impl Default for Settings {
    fn default() -> Self {
        Self { max_iterations: 100, cost_tolerance: 1e-14, step_tolerance: 1e-12, initial_lambda: 1e-3 }
    }
}

/// Outcome of a solve.
#[derive(Debug, Clone)]
pub struct Solution<S, const P: usize> {
    /// The final state.
    pub state: S,
    /// Residuals at the final state (unweighted).
    pub residuals: Vec<f64>,
    /// Weights used in the last iteration (all 1 without a robust loss).
    pub weights: Vec<f64>,
    /// `JᵀWJ` at the final state.
    pub normal_matrix: SMatrix<f64, P, P>,
    /// Iterations taken.
    pub iterations: usize,
    /// Whether a tolerance was met (as opposed to running out of iterations).
    pub converged: bool,
    /// `Σ w r²` per iteration, starting with the initial state.
    pub cost_trace: Vec<f64>,
}

/// Minimise `Σ w_i r_i²` from `start` with fixed weights `w` (all ones if
/// `None`).
#[must_use]
pub fn solve<Pb: Problem<P>, const P: usize>(
    problem: &Pb,
    start: Pb::State,
    weights: Option<&[f64]>,
    settings: &Settings,
) -> Solution<Pb::State, P> {
    let mut r = Vec::new();
    let (mut jtj, mut jtr, mut cost) = problem.normal_equations(&start, weights, &mut r);
    let w: Vec<f64> = match weights {
        Some(w) => w.to_vec(),
        None => vec![1.0; r.len()],
    };
    let mut state = start;
    let mut lambda = settings.initial_lambda;
    let mut cost_trace = vec![cost];
    let mut converged = false;
    let mut iterations = 0;
    let mut r_new = Vec::with_capacity(r.len());
    while iterations < settings.max_iterations {
        iterations += 1;
        let mut a = jtj;
        for k in 0..P {
            // Marquardt scaling; the floor keeps a zero column (an
            // unidentifiable parameter) from making the system singular.
            a[(k, k)] += lambda * jtj[(k, k)].max(1e-12);
        }
        let Some(chol) = a.cholesky() else {
            lambda *= 10.0;
            if lambda > 1e16 {
                break;
            }
            continue;
        };
        let delta = -chol.solve(&jtr);
        if !delta.iter().all(|d| d.is_finite()) {
            break;
        }
        let candidate = problem.retract(&state, &delta);
        r_new.clear();
        // One pass gives the candidate's cost and, if it is taken, its
        // normal equations: no second pass over the rows.
        let acc = problem.normal_equations(&candidate, Some(&w), &mut r_new);
        let new_cost = acc.2;
        if new_cost.is_finite() && new_cost <= cost {
            let decrease = cost - new_cost;
            state = candidate;
            std::mem::swap(&mut r, &mut r_new);
            jtj = acc.0;
            jtr = acc.1;
            cost = acc.2;
            cost_trace.push(cost);
            lambda = (lambda / 3.0).max(1e-12);
            let small_step = delta.iter().all(|d| d.abs() < settings.step_tolerance);
            if decrease <= settings.cost_tolerance * cost.max(1e-300) || small_step {
                converged = true;
                break;
            }
        } else if new_cost.is_finite() && new_cost - cost <= settings.cost_tolerance * cost.max(1e-300) {
            // A step that changes the cost by less than its rounding: the
            // minimum, to machine precision. Raising λ until it is
            // astronomical would only spend ~27 more passes over the rows
            // (seen on a full-circumference barrel: 37 iterations, 9 useful).
            converged = true;
            break;
        } else {
            lambda *= 4.0;
            if lambda > 1e16 {
                // No descent direction left: we are at a minimum to machine precision.
                converged = true;
                break;
            }
        }
    }
    Solution { state, residuals: r, weights: w, normal_matrix: jtj, iterations, converged, cost_trace }
}

/// Median of the chi distribution with `k` degrees of freedom: the median
/// norm of a `k`-vector of independent unit-variance Gaussian residuals.
fn chi_median(k: usize) -> f64 {
    match k {
        1 => 0.674_489_750_196_081_7,
        2 => 1.177_410_022_515_474_8,
        3 => 1.538_172_254_455_279,
        // Wilson-Hilferty approximation for larger groups.
        _ => {
            let k = k as f64;
            (k * (1.0 - 2.0 / (9.0 * k)).powi(3)).sqrt()
        }
    }
}

/// Norms of consecutive groups of `k` residuals (one group per data point).
#[must_use]
pub fn group_norms(residuals: &[f64], k: usize) -> Vec<f64> {
    residuals.chunks(k).map(|g| g.iter().map(|r| r * r).sum::<f64>().sqrt()).collect()
}

/// Robust noise scale from per-point residual norms of groups of `k` rows:
/// `median(norm) / median(chi_k)` — for `k = 1` the classic
/// 1.4826 × median absolute residual (about zero: the residuals of a
/// consistent fit have median ≈ 0).
#[must_use]
pub fn robust_scale(residuals: &[f64], k: usize) -> f64 {
    let mut a = group_norms(residuals, k.max(1));
    if a.is_empty() {
        return 0.0;
    }
    let mid = a.len() / 2;
    let (_, m, _) = a.select_nth_unstable_by(mid, f64::total_cmp);
    *m / chi_median(k.max(1))
}

/// [`robust_scale`] with a floor, which keeps noise-free data from
/// rejecting everything.
fn floored_scale(residuals: &[f64], k: usize) -> f64 {
    robust_scale(residuals, k).max(1e-9)
}

fn group_weights(residuals: &[f64], k: usize, loss: RobustLoss, scale: f64) -> Vec<f64> {
    group_norms(residuals, k)
        .into_iter()
        .flat_map(|n| std::iter::repeat_n(loss.weight(n / scale), k))
        .collect()
}

/// Least squares from `start`, then, with a robust loss, IRLS: re-weight
/// from the current residuals and a fixed robust scale (from the LS fit),
/// re-solve, until the weights settle (at most 20 rounds).
///
/// `rows_per_point` groups consecutive residuals that belong to one data
/// point (e.g. the radial and out-of-plane residual of a 3-D circle): the
/// loss sees the group's norm, so a point is kept or rejected as a whole.
///
/// Returns the solution and the robust scale used (0 without a loss).
#[must_use]
pub fn solve_robust<Pb: Problem<P>, const P: usize>(
    problem: &Pb,
    start: Pb::State,
    loss: RobustLoss,
    rows_per_point: usize,
    settings: &Settings,
) -> (Solution<Pb::State, P>, f64) {
    let k = rows_per_point.max(1);
    let sol = solve(problem, start, None, settings);
    if matches!(loss, RobustLoss::None) {
        return (sol, 0.0);
    }
    let scale = floored_scale(&sol.residuals, k);
    (irls(problem, sol, loss, k, scale, 20, settings).0, scale)
}

/// IRLS rounds from `sol` at a fixed `scale` until the weights settle (at
/// most `rounds`), the final weights matching the final residuals; with
/// the iterations of every round.
fn irls<Pb: Problem<P>, const P: usize>(
    problem: &Pb,
    mut sol: Solution<Pb::State, P>,
    loss: RobustLoss,
    k: usize,
    scale: f64,
    rounds: usize,
    settings: &Settings,
) -> (Solution<Pb::State, P>, usize) {
    let mut iterations = 0;
    let mut w = group_weights(&sol.residuals, k, loss, scale);
    for _ in 0..rounds {
        sol = solve(problem, sol.state.clone(), Some(&w), settings);
        iterations += sol.iterations;
        // The weights that match the new residuals: the settling test's,
        // the next round's and, at the end, the ones reported.
        let next = group_weights(&sol.residuals, k, loss, scale);
        let settled = next.iter().zip(&w).all(|(a, b)| (a - b).abs() < 1e-6);
        w = next;
        if settled {
            break;
        }
    }
    sol.weights = w;
    (sol, iterations)
}

/// IRLS rounds on every point after a sampled start: see
/// [`solve_robust_sampled`].
const FULL_ROUNDS: usize = 1;

/// [`solve_robust`] for a big set, started on `sample`: a subsample of
/// `problem`'s points (same state) drawn at random, so that no scan-line
/// period aliases with it. The least-squares fit and the IRLS rounds on
/// the sample give a start; the robust scale is then taken afresh from
/// *every* point's residual there, every point is weighed by it, and one
/// weighted solve on every point ends the fit, its weights re-evaluated at
/// the end as [`solve_robust`] reports them.
///
/// Why one round: the sample's state is within `σ/√(10⁵)` of the full
/// fixed point, so a second round over all 2·10⁶ points of a scan would
/// move the weights by far less than they are known; the full path's
/// least-squares solve and rounds over every point were over half of a
/// 2-million-point calibration. The scale and the weights are the whole
/// set's, so a feature of the data the sample under-represents (two
/// interleaved scanner heads a little apart) is weighed as the full path
/// weighs it. `geometry::cylinder`'s test holds the result to the full
/// path's: the same rejections (±2 points) and radius (to 0.05 σ).
///
/// Returns the solution — its `iterations` are the sample's last round's
/// plus the final solve's — and the scale.
#[must_use]
pub fn solve_robust_sampled<Pb, Sm, const P: usize>(
    problem: &Pb,
    sample: &Sm,
    start: Pb::State,
    loss: RobustLoss,
    rows_per_point: usize,
    settings: &Settings,
) -> (Solution<Pb::State, P>, f64)
where
    Pb: Problem<P>,
    Sm: Problem<P, State = Pb::State>,
{
    let k = rows_per_point.max(1);
    let (first, _) = solve_robust(sample, start, loss, k, settings);
    if matches!(loss, RobustLoss::None) {
        let mut sol = solve(problem, first.state, None, settings);
        sol.iterations += first.iterations;
        return (sol, 0.0);
    }
    let mut r = Vec::new();
    let _ = problem.normal_equations(&first.state, None, &mut r);
    let scale = floored_scale(&r, k);
    let before = first.iterations;
    let (mut sol, rounds) =
        irls(problem, Solution { residuals: r, ..first }, loss, k, scale, FULL_ROUNDS, settings);
    sol.iterations = before + rounds;
    (sol, scale)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Fit y = a·exp(b·x) to exact data: the solver must reach machine precision.
    struct Exp {
        x: Vec<f64>,
        y: Vec<f64>,
    }
    impl Problem<2> for Exp {
        type State = [f64; 2];
        fn residuals(&self, s: &[f64; 2], r: &mut Vec<f64>, j: &mut Vec<SVector<f64, 2>>) {
            for (x, y) in self.x.iter().zip(&self.y) {
                let e = (s[1] * x).exp();
                r.push(s[0] * e - y);
                j.push(SVector::<f64, 2>::new(e, s[0] * x * e));
            }
        }
        fn retract(&self, s: &[f64; 2], d: &SVector<f64, 2>) -> [f64; 2] {
            [s[0] + d[0], s[1] + d[1]]
        }
    }

    #[test]
    fn converges_on_exact_data() {
        let x: Vec<f64> = (0..20).map(|i| i as f64 * 0.1).collect();
        let y = x.iter().map(|x| 2.0 * (-1.3 * x).exp()).collect();
        let p = Exp { x, y };
        let s = solve(&p, [1.0, 0.0], None, &Settings::default());
        assert!(s.converged);
        assert!((s.state[0] - 2.0).abs() < 1e-10 && (s.state[1] + 1.3).abs() < 1e-10, "{:?}", s.state);
    }

    #[test]
    fn tukey_rejects_gross_outlier() {
        let x: Vec<f64> = (0..30).map(|i| i as f64 * 0.05).collect();
        let mut y: Vec<f64> = x.iter().map(|x| 2.0 * (-1.3 * x).exp()).collect();
        // Deterministic small noise so the robust scale is not zero.
        for (i, yi) in y.iter_mut().enumerate() {
            *yi += 1e-3 * ((i * 7919) % 13) as f64 / 13.0 - 5e-4;
        }
        y[7] += 5.0;
        let p = Exp { x, y };
        let (s, scale) =
            solve_robust(&p, [1.0, 0.0], RobustLoss::Tukey { c: 4.685 }, 1, &Settings::default());
        assert!(scale > 0.0);
        assert_eq!(s.weights[7], 0.0);
        assert!((s.state[0] - 2.0).abs() < 2e-3, "{:?}", s.state);
    }
}
