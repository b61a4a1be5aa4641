//! Identification of the tool error `Δg` from measured and nominal tool
//! frames: the default exact least-squares solver on SE(3), the thesis'
//! linear formulation (§4.1) and its genetic algorithm (§4.2-4.3).
//!
//! Pure: no I/O.
//!
//! * [`solve_lm`] — Levenberg-Marquardt over the observable components of
//!   `Δg` with residuals `P(g) − P_m` (mm) and `log(R(g)ᵀR_m)` (rad) against
//!   the *rigid* projections of the frames. For one measured frame it lands
//!   on the closed form [`ToolError::between`] in one step; with several it
//!   is their least-squares compromise.
//! * [`solve_linear`] — thesis Eq. 4.11 Jacobian `J_E`, stacked over the
//!   measurements (Eq. 4.19-4.22), optionally normalised by Eq. 4.24, solved
//!   by SVD and iterated (Gauss-Newton) with the RMSE of `ΔX` per iteration
//!   (Fig. 6-8).
//! * [`solve_ga`] — thesis Eq. 4.30 fitness `w1‖P_m − P‖₂ + w2‖R_m − R‖₂` on
//!   the frames *as given* (not projected), where `‖·‖₂` of a matrix is the
//!   spectral norm (largest singular value, MATLAB's `norm`): that choice
//!   reproduces the thesis' best fitness 0.00141989 (Table 6-10) exactly;
//!   the Frobenius norm would give 0.0020066 (`docs/THESIS.md`).

use super::error_model::{Frame, ToolError};
use crate::math::{Matrix3, Vector3};
use crate::optimize::ga::{self, GaResult, GaSettings, GenerationStats};
use crate::optimize::lm::{self, Problem};
use nalgebra::{DMatrix, DVector, SMatrix, SVector};
use serde::Serialize;

/// Errors of the identification.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum IdentifyError {
    /// A frame is not usable.
    #[error("{which} frame: {source}")]
    Frame {
        /// `"nominal"` or `"measured #k"`.
        which: String,
        /// Why.
        source: crate::math::FrameError,
    },
    /// Nothing to identify.
    #[error("no degree of freedom is observable with these inputs")]
    NothingObservable,
    /// No measured frame.
    #[error("no measured frame given")]
    NoMeasurement,
    /// A GA setting is invalid.
    #[error("GA: {0}")]
    Ga(String),
}

/// Measured vs nominal tool frames and what they determine.
#[derive(Debug, Clone, PartialEq)]
pub struct IdentifyProblem {
    /// Nominal `flange_from_tool` (CAD or the controller's tooldata).
    pub nominal: Frame,
    /// One or more measured frames in the same reference frame.
    pub measured: Vec<Frame>,
    /// Which of `[dx dy dz rx ry rz]` the measurements determine; the
    /// others keep their nominal value (zero error).
    pub observable: [bool; 6],
    /// The lever arm from the flange to the TCP in the nominal tool frame,
    /// mm (Eq. 4.11 `P_Tip^E − P_T^E`; Appendix E: `[0, 0, 370.5]`).
    pub lever_arm_mm: Vector3,
    /// How far from orthonormal a matrix may be before it is refused.
    /// Default 1e-2 (the thesis' Table 6-4 matrices are off by 5.7e-3).
    pub orthonormal_tolerance: f64,
}

impl IdentifyProblem {
    /// A problem with all six DOF observable and the lever arm taken from
    /// the nominal position in the nominal tool frame.
    #[must_use]
    pub fn new(nominal: Frame, measured: Vec<Frame>) -> Self {
        let lever = nominal.rotation.try_inverse().map(|r| r * nominal.position).unwrap_or(nominal.position);
        Self { nominal, measured, observable: [true; 6], lever_arm_mm: lever, orthonormal_tolerance: 1e-2 }
    }

    /// A problem from the frames file `toolcal identify` reads (and
    /// `fixtures/thesis/table_6_4.json` is): `{"measured": {"rotation":
    /// [[..],[..],[..]], "position": [x,y,z]}, "nominal": {…},
    /// "lever_arm_mm": [x,y,z]?}`, mm. Without `lever_arm_mm` the lever arm
    /// is derived as in [`IdentifyProblem::new`].
    ///
    /// # Errors
    /// Malformed JSON or a missing/mistyped field (serde's message names it,
    /// with line and column).
    pub fn from_frames_json(text: &str) -> Result<Self, serde_json::Error> {
        #[derive(serde::Deserialize)]
        struct FrameJson {
            rotation: [[f64; 3]; 3],
            position: [f64; 3],
        }
        #[derive(serde::Deserialize)]
        struct FramesJson {
            measured: FrameJson,
            nominal: FrameJson,
            lever_arm_mm: Option<[f64; 3]>,
        }
        let frame = |f: &FrameJson| Frame {
            rotation: Matrix3::from_fn(|r, c| f.rotation[r][c]),
            position: Vector3::from(f.position),
        };
        let fj: FramesJson = serde_json::from_str(text)?;
        let mut problem = Self::new(frame(&fj.nominal), vec![frame(&fj.measured)]);
        if let Some(l) = fj.lever_arm_mm {
            problem.lever_arm_mm = Vector3::from(l);
        }
        Ok(problem)
    }

    fn rigid(
        &self,
    ) -> Result<(crate::math::Iso3, Vec<crate::math::Iso3>, OrthonormalityReport), IdentifyError> {
        if self.measured.is_empty() {
            return Err(IdentifyError::NoMeasurement);
        }
        let tol = self.orthonormal_tolerance;
        let (nom, on) = self
            .nominal
            .projected(tol)
            .map_err(|source| IdentifyError::Frame { which: "nominal".into(), source })?;
        let mut meas = Vec::new();
        let mut errors = Vec::new();
        for (k, m) in self.measured.iter().enumerate() {
            let (iso, o) = m
                .projected(tol)
                .map_err(|source| IdentifyError::Frame { which: format!("measured #{}", k + 1), source })?;
            meas.push(iso);
            errors.push(o.orthonormality_error);
        }
        Ok((nom, meas, OrthonormalityReport { nominal: on.orthonormality_error, measured: errors }))
    }
}

/// How far the input rotation matrices were from orthonormal (`max|MᵀM − I|`).
/// The LM and linear solvers use their nearest rotations; the GA uses them
/// as given, as the thesis did.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct OrthonormalityReport {
    /// Of the nominal matrix.
    pub nominal: f64,
    /// Of each measured matrix.
    pub measured: Vec<f64>,
}

/// Result of [`solve_lm`].
#[derive(Debug, Clone, Serialize)]
pub struct LmIdentification {
    /// The identified error (unobservable components are zero).
    pub error: ToolError,
    /// RMS position residual over the measured frames, mm.
    pub residual_position_mm: f64,
    /// RMS rotation residual, radians.
    pub residual_rotation_rad: f64,
    /// Iterations.
    pub iterations: usize,
    /// Cost per iteration.
    pub cost_trace: Vec<f64>,
    /// Orthonormality of the inputs.
    pub orthonormality: OrthonormalityReport,
}

struct SePoses<'a> {
    nominal: &'a crate::math::Iso3,
    measured: &'a [crate::math::Iso3],
    observable: [bool; 6],
    /// Scale of the rotation residual, mm per radian, so both parts weigh alike.
    lever: f64,
}

impl SePoses<'_> {
    fn eval(&self, g: &[f64; 6], out: &mut Vec<f64>) {
        let cal = ToolError::from_array(*g).apply_iso(self.nominal);
        for m in self.measured {
            let dp = cal.translation.vector - m.translation.vector;
            let dr = (cal.rotation.inverse() * m.rotation).scaled_axis() * self.lever;
            out.extend_from_slice(&[dp.x, dp.y, dp.z, dr.x, dr.y, dr.z]);
        }
    }
}

impl Problem<6> for SePoses<'_> {
    type State = [f64; 6];
    fn residuals(&self, g: &[f64; 6], r: &mut Vec<f64>, j: &mut Vec<SVector<f64, 6>>) {
        self.eval(g, r);
        let n = r.len();
        j.resize(n, SVector::zeros());
        let (mut plus, mut minus) = (Vec::with_capacity(n), Vec::with_capacity(n));
        for k in 0..6 {
            if !self.observable[k] {
                continue;
            }
            // Central differences: the model is cheap and smooth.
            let h = if k < 3 { 1e-6 } else { 1e-8 };
            let (mut gp, mut gm) = (*g, *g);
            gp[k] += h;
            gm[k] -= h;
            plus.clear();
            minus.clear();
            self.eval(&gp, &mut plus);
            self.eval(&gm, &mut minus);
            for i in 0..n {
                j[i][k] = (plus[i] - minus[i]) / (2.0 * h);
            }
        }
    }
    fn retract(&self, g: &[f64; 6], d: &SVector<f64, 6>) -> [f64; 6] {
        std::array::from_fn(|k| if self.observable[k] { g[k] + d[k] } else { 0.0 })
    }
}

/// The default solver: exact least squares on SE(3).
///
/// # Errors
/// Unusable frames or nothing observable.
pub fn solve_lm(problem: &IdentifyProblem) -> Result<LmIdentification, IdentifyError> {
    if !problem.observable.iter().any(|o| *o) {
        return Err(IdentifyError::NothingObservable);
    }
    let (nominal, measured, orthonormality) = problem.rigid()?;
    let lever = problem.lever_arm_mm.norm().max(1.0);
    let p = SePoses { nominal: &nominal, measured: &measured, observable: problem.observable, lever };
    // Start from the closed form of the first measurement, masked.
    let g0 = ToolError::between(&nominal, &measured[0]).to_array();
    let start: [f64; 6] = std::array::from_fn(|k| if problem.observable[k] { g0[k] } else { 0.0 });
    let settings = lm::Settings { max_iterations: 50, ..lm::Settings::default() };
    let sol = lm::solve(&p, start, None, &settings);
    let n = measured.len() as f64;
    let (mut sp, mut sr) = (0.0, 0.0);
    for chunk in sol.residuals.chunks(6) {
        sp += chunk[..3].iter().map(|x| x * x).sum::<f64>();
        sr += chunk[3..].iter().map(|x| (x / lever).powi(2)).sum::<f64>();
    }
    Ok(LmIdentification {
        error: ToolError::from_array(sol.state),
        residual_position_mm: (sp / n).sqrt(),
        residual_rotation_rad: (sr / n).sqrt(),
        iterations: sol.iterations,
        cost_trace: sol.cost_trace,
        orthonormality,
    })
}

/// Settings of the linear formulation.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LinearSettings {
    /// Normalise the lever arm (Eq. 4.24). Default: true.
    pub normalize: bool,
    /// Gauss-Newton iterations. Default: 10 (Fig. 6-8 converges in 4).
    pub max_iterations: usize,
    /// Stop when the RMSE of `ΔX` falls below this. Default: 1e-12.
    pub tolerance: f64,
}

impl Default for LinearSettings {
    fn default() -> Self {
        Self { normalize: true, max_iterations: 10, tolerance: 1e-12 }
    }
}

/// Result of [`solve_linear`].
#[derive(Debug, Clone, Serialize)]
pub struct LinearIdentification {
    /// The identified error.
    pub error: ToolError,
    /// RMSE of the stacked `ΔX` (mm and rad) before each iteration, and after the last.
    pub rmse_trace: Vec<f64>,
    /// `cond(J_E)` with the lever arm as is (thesis: about 1e5).
    pub condition_raw: f64,
    /// `cond(J_E)` after Eq. 4.24 (thesis: about 2.6).
    pub condition_normalized: f64,
    /// The Jacobian used (6×6, rows), for inspection (Appendix E).
    pub jacobian: [[f64; 6]; 6],
    /// Orthonormality of the inputs.
    pub orthonormality: OrthonormalityReport,
}

/// Eq. 4.11 in the nominal tool frame (`n, o, a` = unit axes):
/// `[[I, [e_i × L]], [0, I]]`.
#[must_use]
pub fn jacobian_e(lever: &Vector3) -> SMatrix<f64, 6, 6> {
    let mut j = SMatrix::<f64, 6, 6>::identity();
    for (i, e) in [Vector3::x(), Vector3::y(), Vector3::z()].iter().enumerate() {
        let c = e.cross(lever);
        j[(0, 3 + i)] = c.x;
        j[(1, 3 + i)] = c.y;
        j[(2, 3 + i)] = c.z;
    }
    j
}

fn condition(m: &SMatrix<f64, 6, 6>) -> f64 {
    let s = m.singular_values();
    s.max() / s.min()
}

/// The thesis' linear formulation, iterated.
///
/// `ΔX` of each measurement is expressed in the nominal tool frame:
/// `[R_nomᵀ(P_m − P(g)); R_nomᵀ log(R_m R(g)ᵀ)]`, so `diag(R_E^B)` of
/// Eq. 4.17 is the identity and `AᵀA = I` (Eq. 4.22).
///
/// # Errors
/// Unusable frames or nothing observable.
pub fn solve_linear(
    problem: &IdentifyProblem,
    settings: &LinearSettings,
) -> Result<LinearIdentification, IdentifyError> {
    let cols: Vec<usize> = (0..6).filter(|k| problem.observable[*k]).collect();
    if cols.is_empty() {
        return Err(IdentifyError::NothingObservable);
    }
    let (nominal, measured, orthonormality) = problem.rigid()?;
    let lever = problem.lever_arm_mm;
    let j_raw = jacobian_e(&lever);
    let j_norm = jacobian_e(&(lever / lever.norm().max(f64::MIN_POSITIVE)));
    let j = if settings.normalize { j_norm } else { j_raw };
    // Stacked, masked Jacobian (Eq. 4.20-4.21) with A = [I; I; …].
    let n = measured.len();
    let big = DMatrix::from_fn(6 * n, cols.len(), |r, c| j[(r % 6, cols[c])]);
    let svd = big.clone().svd(true, true);
    let r_nom_t = nominal.rotation.inverse();
    let mut g = [0.0; 6];
    let mut rmse_trace = Vec::new();
    let delta_x = |g: &[f64; 6]| -> DVector<f64> {
        let cal = ToolError::from_array(*g).apply_iso(&nominal);
        let mut v = Vec::with_capacity(6 * n);
        for m in &measured {
            let dp = r_nom_t * (m.translation.vector - cal.translation.vector);
            let dr = r_nom_t * (m.rotation * cal.rotation.inverse()).scaled_axis();
            v.extend_from_slice(&[dp.x, dp.y, dp.z, dr.x, dr.y, dr.z]);
        }
        DVector::from_vec(v)
    };
    for _ in 0..settings.max_iterations {
        let dx = delta_x(&g);
        let rmse = (dx.norm_squared() / dx.len() as f64).sqrt();
        rmse_trace.push(rmse);
        if rmse < settings.tolerance {
            break;
        }
        let step = svd.solve(&dx, 1e-12).expect("SVD with U and V");
        for (c, k) in cols.iter().enumerate() {
            g[*k] += step[c];
        }
    }
    let dx = delta_x(&g);
    rmse_trace.push((dx.norm_squared() / dx.len() as f64).sqrt());
    Ok(LinearIdentification {
        error: ToolError::from_array(g),
        rmse_trace,
        condition_raw: condition(&j_raw),
        condition_normalized: condition(&j_norm),
        jacobian: std::array::from_fn(|r| std::array::from_fn(|c| j[(r, c)])),
        orthonormality,
    })
}

/// Spectral norm (largest singular value) of a 3×3 matrix: the square root
/// of the largest eigenvalue of `MᵀM`, in closed form (Smith 1961,
/// "Eigenvalues of a symmetric 3 × 3 matrix", CACM 4(4)) — the GA evaluates
/// it 250 000 times per run.
#[must_use]
pub fn spectral_norm(m: &Matrix3) -> f64 {
    let a = m.transpose() * m;
    let p1 = a[(0, 1)].powi(2) + a[(0, 2)].powi(2) + a[(1, 2)].powi(2);
    let q = a.trace() / 3.0;
    let p2 = (a[(0, 0)] - q).powi(2) + (a[(1, 1)] - q).powi(2) + (a[(2, 2)] - q).powi(2) + 2.0 * p1;
    if p2 <= f64::MIN_POSITIVE {
        return q.max(0.0).sqrt();
    }
    let p = (p2 / 6.0).sqrt();
    let b = (a - Matrix3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let largest = q + 2.0 * p * (r.acos() / 3.0).cos();
    largest.max(0.0).sqrt()
}

/// Settings of the GA identification.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct GaIdentifySettings {
    /// GA settings (thesis §6.4-6.6: 500 generations, population 100-500).
    pub ga: GaSettings,
    /// Weights `(w1, w2)` of Eq. 4.30: (1,0) position only, (0,1)
    /// orientation only, (1,1) full pose.
    pub weights: (f64, f64),
    /// Search half-width for position errors, mm. Default: 10.
    pub position_bound_mm: f64,
    /// Search half-width for angle errors, degrees. Default: 5.
    pub angle_bound_deg: f64,
    /// Independent runs averaged as Eq. 5.8 (seeds `seed..seed+runs`). Default: 1.
    pub runs: usize,
}

impl Default for GaIdentifySettings {
    fn default() -> Self {
        Self {
            ga: GaSettings {
                population: 500,
                generations: 500,
                stall_generations: 500,
                ..GaSettings::default()
            },
            weights: (1.0, 1.0),
            position_bound_mm: 10.0,
            angle_bound_deg: 5.0,
            runs: 1,
        }
    }
}

/// Result of [`solve_ga`].
#[derive(Debug, Clone, Serialize)]
pub struct GaIdentification {
    /// The identified error (mean over runs); components the weights
    /// exclude are zero.
    pub error: ToolError,
    /// Best fitness of each run (Eq. 4.30).
    pub fitness: Vec<f64>,
    /// Fitness of the averaged error.
    pub fitness_of_mean: f64,
    /// Which components were searched.
    pub searched: [bool; 6],
    /// The matrix norm used.
    pub norm: &'static str,
    /// The GA runs (traces, settings, seeds).
    pub runs: Vec<GaResult>,
}

/// Eq. 4.30 on the frames as given.
#[must_use]
pub fn ga_fitness(problem: &IdentifyProblem, g: &ToolError, weights: (f64, f64)) -> f64 {
    let cal = g.apply(&problem.nominal);
    problem
        .measured
        .iter()
        .map(|m| {
            let p = (m.position - cal.position).norm();
            let r = if weights.1 != 0.0 { spectral_norm(&(m.rotation - cal.rotation)) } else { 0.0 };
            weights.0 * p + weights.1 * r
        })
        .sum()
}

/// The thesis' genetic-algorithm identification.
///
/// # Errors
/// No measurement, nothing observable and weighted, or invalid GA settings.
pub fn solve_ga(
    problem: &IdentifyProblem,
    settings: &GaIdentifySettings,
    mut on_generation: impl FnMut(usize, &GenerationStats),
) -> Result<GaIdentification, IdentifyError> {
    if problem.measured.is_empty() {
        return Err(IdentifyError::NoMeasurement);
    }
    let (w1, w2) = settings.weights;
    let searched: [bool; 6] =
        std::array::from_fn(|k| problem.observable[k] && if k < 3 { w1 != 0.0 } else { w2 != 0.0 });
    let genes: Vec<usize> = (0..6).filter(|k| searched[*k]).collect();
    if genes.is_empty() {
        return Err(IdentifyError::NothingObservable);
    }
    let bounds: Vec<(f64, f64)> = genes
        .iter()
        .map(|&k| {
            let b = if k < 3 { settings.position_bound_mm } else { settings.angle_bound_deg.to_radians() };
            (-b, b)
        })
        .collect();
    let expand = |x: &[f64]| -> ToolError {
        let mut g = [0.0; 6];
        for (i, &k) in genes.iter().enumerate() {
            g[k] = x[i];
        }
        ToolError::from_array(g)
    };
    let f = |x: &[f64]| ga_fitness(problem, &expand(x), settings.weights);
    let mut runs = Vec::new();
    for r in 0..settings.runs.max(1) {
        let s = GaSettings { seed: settings.ga.seed.wrapping_add(r as u64), ..settings.ga };
        let res = ga::minimize(&f, &bounds, &s, |st| on_generation(r, st))
            .map_err(|e| IdentifyError::Ga(e.to_string()))?;
        runs.push(res);
    }
    let dim = genes.len();
    let mean: Vec<f64> =
        (0..dim).map(|d| runs.iter().map(|r| r.best[d]).sum::<f64>() / runs.len() as f64).collect();
    let error = expand(&mean);
    Ok(GaIdentification {
        error,
        fitness: runs.iter().map(|r| r.best_fitness).collect(),
        fitness_of_mean: ga_fitness(problem, &error, settings.weights),
        searched,
        norm: "spectral (largest singular value; MATLAB norm)",
        runs,
    })
}

/// The calibrated frame of an identification on the nominal as given.
#[must_use]
pub fn calibrated_frame(problem: &IdentifyProblem, error: &ToolError) -> Frame {
    error.apply(&problem.nominal)
}

/// A rotation from the thesis' row-major printed matrix.
#[must_use]
pub fn matrix_from_rows(rows: [[f64; 3]; 3]) -> Matrix3 {
    Matrix3::from_fn(|r, c| rows[r][c])
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        /// The closed form equals the SVD's largest singular value.
        #[test]
        fn spectral_norm_matches_svd(v in proptest::collection::vec(-1.0f64..1.0, 9), scale in prop_oneof![Just(1.0), Just(1e-3), Just(1e3)]) {
            let m = Matrix3::from_iterator(v.into_iter().map(|x| x * scale));
            let s = m.singular_values().max();
            prop_assert!((spectral_norm(&m) - s).abs() <= 1e-9 * s.max(1e-300));
        }
    }

    #[test]
    fn spectral_norm_degenerate_cases() {
        assert_eq!(spectral_norm(&Matrix3::zeros()), 0.0);
        assert!((spectral_norm(&(Matrix3::identity() * 2.0)) - 2.0).abs() < 1e-12);
        let d = Matrix3::from_diagonal(&Vector3::new(1e-3, 1e-3, 5e-4));
        // Two equal largest values: acos near ±1 costs about half the digits,
        // still ~1e-8 relative — far below the GA's resolution.
        assert!((spectral_norm(&d) - 1e-3).abs() < 1e-10, "{}", spectral_norm(&d));
    }
}
