//! Circle fits in 2-D and 3-D.
//!
//! Pure: no I/O.
//!
//! * 2-D algebraic fits (fitting.md §1.1): **Kasa** exactly as the thesis'
//!   Appendix B (linear least squares of `z + Bx + Cy + D = 0`, Eq. A.B.5-A.B.8),
//!   **Pratt**, **Taubin** and **Hyper** (Al-Sharadqah & Chernov 2009) as the
//!   generalized eigenproblem `M a = η K a`, solved through QR + SVD on
//!   centred, scaled data (Chernov's `*SVD` recipe), so 1800 mm offsets cost
//!   no digits. Hyper's radius includes the `−2η` term (it is the only one of
//!   these with zero essential bias).
//! * 2-D geometric Levenberg-Marquardt in `(a, b, R)`.
//! * 3-D circle = plane fit, projection, 2-D fit, back-transform (thesis §5.2,
//!   Fig. 5-5), which is KCR-efficient for isotropic noise (fitting.md §1.5);
//!   and a joint 3-D geometric refinement of centre, normal and radius that
//!   accepts anisotropic per-point noise (digitizers are worse in depth).
//!
//! The covariance of every 3-D fit comes from the 3-D geometric Jacobian at
//! the solution (`σ̂²(JᵀJ)⁻¹`), so it is the first-order (KCR) covariance
//! whatever the method.

use super::plane::plane_frame;
use super::{
    angular_coverage_deg, finish_checks, rejections, FitError, FitOptions, FitWarning, Rejection, Residuals,
};
use crate::math::{perpendicular_basis, Dir3, Matrix3, Point2, Point3, Real, Vector3};
use crate::optimize::lm::{self, Problem, RobustLoss};
use nalgebra::{DMatrix, Matrix4, SMatrix, SVector, Vector4};
use serde::Serialize;

/// A circle in a plane.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Circle2 {
    /// Centre, mm.
    pub center: Point2,
    /// Radius, mm.
    pub radius: Real,
}

/// A circle fit method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum CircleMethod {
    /// Kasa (1976), the thesis' method (Appendix B). Biased on arcs.
    Kasa,
    /// Pratt (1987).
    Pratt,
    /// Taubin (1991).
    Taubin,
    /// Hyper (Al-Sharadqah & Chernov 2009): no essential bias. Default.
    #[default]
    Hyper,
    /// Hyper followed by 2-D geometric Levenberg-Marquardt.
    Lm,
    /// Hyper followed by a joint 3-D geometric LM of centre, normal and
    /// radius, with anisotropic per-point noise if given.
    Lm3d,
}

impl CircleMethod {
    /// Name used on the command line and in JSON.
    #[must_use]
    pub fn name(&self) -> &'static str {
        match self {
            CircleMethod::Kasa => "kasa",
            CircleMethod::Pratt => "pratt",
            CircleMethod::Taubin => "taubin",
            CircleMethod::Hyper => "hyper",
            CircleMethod::Lm => "lm",
            CircleMethod::Lm3d => "lm3d",
        }
    }

    /// Parse a method name.
    ///
    /// # Errors
    /// An unknown name; the message lists the valid ones.
    pub fn parse(s: &str) -> Result<Self, FitError> {
        Ok(match s.to_ascii_lowercase().as_str() {
            "kasa" => Self::Kasa,
            "pratt" => Self::Pratt,
            "taubin" => Self::Taubin,
            "hyper" => Self::Hyper,
            "lm" | "hyper+lm" => Self::Lm,
            "lm3d" => Self::Lm3d,
            other => {
                return Err(FitError::InvalidSetting(format!(
                    "unknown circle method {other:?}; expected kasa, pratt, taubin, hyper, lm or lm3d"
                )))
            }
        })
    }
}

/// The algebraic fits' constraint matrix `K` for centred data
/// (fitting.md §1.1), in the parameter order `(A, B, C, D)`.
fn constraint(method: CircleMethod, mean_z: Real) -> Matrix4<Real> {
    let pratt =
        Matrix4::new(0.0, 0.0, 0.0, -2.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, -2.0, 0.0, 0.0, 0.0);
    let taubin =
        Matrix4::new(4.0 * mean_z, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    match method {
        CircleMethod::Pratt => pratt,
        CircleMethod::Taubin => taubin,
        _ => 2.0 * taubin - pratt,
    }
}

/// Fit a circle to 2-D points with an algebraic method.
///
/// `Lm`/`Lm3d` are treated as Hyper here (they start from it).
///
/// # Errors
/// Fewer than 3 points, non-finite input, or collinear points.
pub fn fit_circle_2d(points: &[Point2], method: CircleMethod) -> Result<Circle2, FitError> {
    if points.len() < 3 {
        return Err(FitError::NotEnoughPoints { model: "circle", got: points.len(), need: 3 });
    }
    let n = points.len() as Real;
    let mean = points.iter().fold(nalgebra::Vector2::zeros(), |a, p| a + p.coords) / n;
    // Centre and scale by the RMS distance (mandatory for conditioning, fitting.md §1.1).
    let rms = (points.iter().map(|p| (p.coords - mean).norm_squared()).sum::<Real>() / n).sqrt();
    if !rms.is_finite() || rms == 0.0 {
        return Err(FitError::Degenerate { model: "circle", reason: "all points coincide".into() });
    }
    // One division, then products: two divisions a point were a twelfth
    // of a cylinder fit's start.
    let inv = 1.0 / rms;
    if !inv.is_finite() {
        return Err(FitError::Degenerate { model: "circle", reason: "all points coincide".into() });
    }
    let xy: Vec<(Real, Real)> = points.iter().map(|p| ((p.x - mean.x) * inv, (p.y - mean.y) * inv)).collect();
    let circle = match method {
        CircleMethod::Kasa => kasa(&xy)?,
        CircleMethod::Pratt | CircleMethod::Taubin => generalized_eigen_fit(&xy, method)?,
        _ => match hyper_newton(&xy) {
            Some(c) => c,
            None => generalized_eigen_fit(&xy, CircleMethod::Hyper)?,
        },
    };
    Ok(Circle2 {
        center: Point2::new(circle.0 * rms + mean.x, circle.1 * rms + mean.y),
        radius: circle.2 * rms,
    })
}

/// Appendix B: minimise `Σ (z_i + B x_i + C y_i + D)²`, `z = x² + y²`
/// (Eq. A.B.6-A.B.7), then Eq. A.B.8. Solved by QR on centred data, which
/// gives the same circle as the raw normal equations (the Kasa objective is
/// translation invariant) without their loss of digits.
fn kasa(xy: &[(Real, Real)]) -> Result<(Real, Real, Real), FitError> {
    let a = DMatrix::from_fn(xy.len(), 3, |i, j| match j {
        0 => xy[i].0,
        1 => xy[i].1,
        _ => 1.0,
    });
    let rhs = nalgebra::DVector::from_fn(xy.len(), |i, _| -(xy[i].0.powi(2) + xy[i].1.powi(2)));
    let qr = a.qr();
    let (q, r) = (qr.q(), qr.r());
    if r.diagonal().iter().any(|d| d.abs() < 1e-12) {
        return Err(FitError::Degenerate { model: "circle", reason: "points are collinear".into() });
    }
    let sol = r
        .solve_upper_triangular(&(q.transpose() * rhs))
        .ok_or_else(|| FitError::Degenerate { model: "circle", reason: "points are collinear".into() })?;
    let (b, c, d) = (sol[0], sol[1], sol[2]);
    let r2 = b * b + c * c - 4.0 * d;
    if r2 <= 0.0 {
        return Err(FitError::Degenerate {
            model: "circle", reason: "no real circle (B²+C²−4D ≤ 0)".into()
        });
    }
    Ok((-b / 2.0, -c / 2.0, r2.sqrt() / 2.0))
}

/// Pratt, Taubin, Hyper: minimise `aᵀMa` subject to `aᵀKa = 1`.
/// With `Z/√N = U S Vᵀ` and `b = S Vᵀ a` this is `max eig(S⁻¹VᵀKVS⁻¹)`
/// (Chernov, *Circular and Linear Regression*, §7; fitting.md §1.1). QR first
/// reduces the N×4 SVD to a 4×4 one.
fn generalized_eigen_fit(xy: &[(Real, Real)], method: CircleMethod) -> Result<(Real, Real, Real), FitError> {
    let n = xy.len();
    let mean_z = xy.iter().map(|(x, y)| x * x + y * y).sum::<Real>() / n as Real;
    let z = DMatrix::from_fn(n, 4, |i, j| {
        let (x, y) = xy[i];
        match j {
            0 => x * x + y * y,
            1 => x,
            2 => y,
            _ => 1.0,
        }
    }) / (n as Real).sqrt();
    let r = z.qr().r();
    let r4 = Matrix4::from_fn(|i, j| if j >= i { r[(i, j)] } else { 0.0 });
    let svd = r4.svd(false, true);
    let v = svd.v_t.expect("v_t requested").transpose();
    let s = svd.singular_values;
    let (s_max, s_min, i_min) = {
        let (mut imin, mut smin, mut smax) = (0, Real::INFINITY, 0.0);
        for k in 0..4 {
            if s[k] < smin {
                smin = s[k];
                imin = k;
            }
            smax = Real::max(smax, s[k]);
        }
        (smax, smin, imin)
    };
    let a: Vector4<Real> = if s_min < 1e-12 * s_max {
        // Points on an exact circle (or line): the null vector is the answer.
        v.column(i_min).into_owned()
    } else {
        let k = constraint(method, mean_z);
        let s_inv = Matrix4::from_diagonal(&s.map(|x| 1.0 / x));
        let q = s_inv * v.transpose() * k * v * s_inv;
        let q = (q + q.transpose()) * 0.5;
        let eig = q.symmetric_eigen();
        let imax = eig.eigenvalues.imax();
        v * s_inv * eig.eigenvectors.column(imax)
    };
    let (aa, b, c, d) = (a[0], a[1], a[2], a[3]);
    if aa.abs() < 1e-12 * a.norm() {
        return Err(FitError::Degenerate {
            model: "circle",
            reason: "points lie on a line (the algebraic fit returned A ≈ 0)".into(),
        });
    }
    let r2 = b * b + c * c - 4.0 * aa * d;
    if r2 <= 0.0 {
        return Err(FitError::Degenerate {
            model: "circle",
            reason: "no real circle (B²+C²−4AD ≤ 0)".into(),
        });
    }
    Ok((-b / (2.0 * aa), -c / (2.0 * aa), r2.sqrt() / (2.0 * aa.abs())))
}

/// Hyper by Chernov's O(N) route (`CircleFitByHyper`, fitting.md §1.1):
/// centred moments, Newton from η = 0 on the characteristic polynomial
/// `A0 + A1 η + A2 η² + 4 η⁴`, then `centre = (Mxz(Myy−η) − Myz Mxy,
/// Myz(Mxx−η) − Mxz Mxy) / 2 DET` and `R = √(|c|² + Mz − 2η)`. `None` when
/// the iteration or the determinant degenerates; the caller then uses the
/// SVD form, which is exact for every input.
fn hyper_newton(xy: &[(Real, Real)]) -> Option<(Real, Real, Real)> {
    let n = xy.len() as Real;
    let (mx, my) = xy.iter().fold((0.0, 0.0), |(a, b), (x, y)| (a + x, b + y));
    let (mx, my) = (mx / n, my / n);
    let (mut mxx, mut myy, mut mxy, mut mxz, mut myz, mut mzz) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for (x, y) in xy {
        let (xi, yi) = (x - mx, y - my);
        let zi = xi * xi + yi * yi;
        mxx += xi * xi;
        myy += yi * yi;
        mxy += xi * yi;
        mxz += xi * zi;
        myz += yi * zi;
        mzz += zi * zi;
    }
    let (mxx, myy, mxy, mxz, myz, mzz) = (mxx / n, myy / n, mxy / n, mxz / n, myz / n, mzz / n);
    let mz = mxx + myy;
    let cov_xy = mxx * myy - mxy * mxy;
    let var_z = mzz - mz * mz;
    let a2 = 4.0 * cov_xy - 3.0 * mz * mz - mzz;
    let a1 = var_z * mz + 4.0 * cov_xy * mz - mxz * mxz - myz * myz;
    let a0 = mxz * (mxz * myy - myz * mxy) + myz * (myz * mxx - mxz * mxy) - var_z * cov_xy;
    let (mut x, mut y) = (0.0, a0);
    for _ in 0..99 {
        let dy = a1 + x * (2.0 * a2 + 16.0 * x * x);
        let x_new = x - y / dy;
        if x_new == x || !x_new.is_finite() {
            break;
        }
        let y_new = a0 + x_new * (a1 + x_new * (a2 + 4.0 * x_new * x_new));
        if y_new.abs() >= y.abs() {
            break;
        }
        x = x_new;
        y = y_new;
    }
    let det = x * x - x * mz + cov_xy;
    if det.abs() <= 1e-12 * mz * mz || !det.is_finite() {
        return None;
    }
    let xc = (mxz * (myy - x) - myz * mxy) / det / 2.0;
    let yc = (myz * (mxx - x) - mxz * mxy) / det / 2.0;
    let r2 = xc * xc + yc * yc + mz - 2.0 * x;
    (r2 > 0.0 && xc.is_finite() && yc.is_finite()).then(|| (xc + mx, yc + my, r2.sqrt()))
}

/// 2-D geometric circle: residual `|p − c| − R`.
struct Circle2Problem<'a> {
    points: &'a [Point2],
}

impl Problem<3> for Circle2Problem<'_> {
    type State = Circle2;
    fn residuals(&self, s: &Circle2, r: &mut Vec<Real>, j: &mut Vec<SVector<Real, 3>>) {
        for p in self.points {
            let d = p - s.center;
            let rho = d.norm().max(1e-300);
            r.push(rho - s.radius);
            j.push(SVector::<Real, 3>::new(-d.x / rho, -d.y / rho, -1.0));
        }
    }
    fn retract(&self, s: &Circle2, d: &SVector<Real, 3>) -> Circle2 {
        Circle2 { center: Point2::new(s.center.x + d[0], s.center.y + d[1]), radius: s.radius + d[2] }
    }
}

/// Geometric (orthogonal-distance) 2-D circle by LM from `start`.
#[must_use]
pub fn refine_circle_2d(
    points: &[Point2],
    start: Circle2,
    loss: RobustLoss,
) -> (Circle2, Vec<Real>, Vec<Real>, Real) {
    let (sol, scale) = lm::solve_robust(&Circle2Problem { points }, start, loss, 1, &lm::Settings::default());
    (sol.state, sol.residuals, sol.weights, scale)
}

/// Per-point noise for the joint 3-D refinement.
#[derive(Debug, Clone, PartialEq, Serialize, Default)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum SensorNoise {
    /// Same σ in every direction. Default.
    #[default]
    Isotropic,
    /// A triangulating sensor at `sensor_origin`: `lateral_mm` across the
    /// line of sight, `depth_mm` along it.
    LineOfSight {
        /// Sensor position in the data frame, mm (the vision frame origin: `[0,0,0]`).
        sensor_origin: [Real; 3],
        /// σ across the line of sight, mm.
        lateral_mm: Real,
        /// σ along the line of sight, mm.
        depth_mm: Real,
    },
}

impl SensorNoise {
    /// Inverse square root (whitening matrix) of the covariance at `p`, or
    /// `None` for isotropic noise.
    fn whitening(&self, p: &Point3) -> Option<Matrix3> {
        match self {
            SensorNoise::Isotropic => None,
            SensorNoise::LineOfSight { sensor_origin, lateral_mm, depth_mm } => {
                let los = (p - Point3::from(*sensor_origin)).normalize();
                let l = los * los.transpose();
                // Σ = lat²(I − llᵀ) + dep² llᵀ  →  Σ^{-1/2} = (I − llᵀ)/lat + llᵀ/dep.
                Some((Matrix3::identity() - l) / *lateral_mm + l / *depth_mm)
            }
        }
    }
}

/// State of a 3-D circle.
#[derive(Debug, Clone, Copy)]
struct Circle3State {
    center: Point3,
    normal: Dir3,
    radius: Real,
}

/// Joint 3-D geometric circle. Isotropic: two residuals per point, radial
/// `ρ − R` and out-of-plane `h`, whose squares sum to the squared orthogonal
/// distance. Anisotropic: the 3-vector `e = (ρ − R) q̂ + h n` whitened by
/// `Σ^{-1/2}` (Gauss-Newton Jacobian; the neglected terms are second order
/// in the residual). Local parameters `(c_u, c_v, c_n, tilt_u, tilt_v, R)`.
struct Circle3Problem<'a> {
    points: &'a [Point3],
    whitening: Option<Vec<Matrix3>>,
    /// `√wᵢ` of points with their own σ (weighted least squares).
    sqrt_w: Option<Vec<Real>>,
}

impl Circle3Problem<'_> {
    fn rows(
        s: &Circle3State,
        (u, v): (Vector3, Vector3),
        p: &Point3,
    ) -> (Real, Real, SVector<Real, 6>, SVector<Real, 6>, Vector3) {
        let n = s.normal.into_inner();
        let d = p - s.center;
        let h = n.dot(&d);
        let q = d - n * h;
        let rho = q.norm().max(1e-300);
        // One division, then products (three divisions were a tenth of a
        // flange fit's finish).
        let qh = q * (1.0 / rho);
        let (qu, qv) = (qh.dot(&u), qh.dot(&v));
        let j_rho = SVector::<Real, 6>::from_column_slice(&[-qu, -qv, 0.0, -h * qu, -h * qv, -1.0]);
        let j_h = SVector::<Real, 6>::from_column_slice(&[0.0, 0.0, -1.0, d.dot(&u), d.dot(&v), 0.0]);
        (rho - s.radius, h, j_rho, j_h, qh)
    }
}

impl Problem<6> for Circle3Problem<'_> {
    type State = Circle3State;
    fn residuals(&self, s: &Circle3State, r: &mut Vec<Real>, j: &mut Vec<SVector<Real, 6>>) {
        let basis = perpendicular_basis(&s.normal);
        for (i, p) in self.points.iter().enumerate() {
            let (e_rho, h, j_rho, j_h, qh) = Self::rows(s, basis, p);
            let k = self.sqrt_w.as_ref().map_or(1.0, |w| w[i]);
            match &self.whitening {
                None => {
                    r.push(k * e_rho);
                    j.push(j_rho * k);
                    r.push(k * h);
                    j.push(j_h * k);
                }
                Some(w) => {
                    // Mahalanobis-closest point x(θ) = c + R(cos θ u + sin θ v):
                    // a few 1-D Gauss-Newton steps from the Euclidean foot
                    // point. At the optimum the whitened residual is
                    // orthogonal to the whitened tangent, so the Jacobian at
                    // fixed θ is the exact Gauss-Newton Jacobian (variable
                    // projection).
                    let (u, v) = basis;
                    let n = s.normal.into_inner();
                    let w = w[i] * k;
                    let mut theta = qh.dot(&v).atan2(qh.dot(&u));
                    for _ in 0..8 {
                        let (st, ct) = theta.sin_cos();
                        let d = w * (p - s.center - (u * ct + v * st) * s.radius);
                        let t = w * ((v * ct - u * st) * s.radius);
                        let step = d.dot(&t) / t.norm_squared().max(1e-300);
                        theta += step;
                        if step.abs() < 1e-12 {
                            break;
                        }
                    }
                    let (st, ct) = theta.sin_cos();
                    let radial = u * ct + v * st;
                    let e = w * (p - s.center - radial * s.radius);
                    // dx/d(c_u, c_v, c_n, tilt_u, tilt_v, R); tilting the normal
                    // by α toward u moves u by −α n.
                    let dx = [u, v, n, -n * (s.radius * ct), -n * (s.radius * st), radial];
                    let wdx: Vec<Vector3> = dx.iter().map(|d| w * d).collect();
                    for k in 0..3 {
                        r.push(e[k]);
                        j.push(SVector::<Real, 6>::from_fn(|m, _| -wdx[m][k]));
                    }
                }
            }
        }
    }
    fn retract(&self, s: &Circle3State, d: &SVector<Real, 6>) -> Circle3State {
        let (u, v) = perpendicular_basis(&s.normal);
        let n = s.normal.into_inner();
        let center = s.center + u * d[0] + v * d[1] + n * d[2];
        let normal = Dir3::new_normalize(n + u * d[3] + v * d[4]);
        Circle3State { center, normal, radius: s.radius + d[5] }
    }
}

/// Options of a 3-D circle fit.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct CircleOptions {
    /// Method. Default: Hyper.
    pub method: CircleMethod,
    /// Robust loss and noise model. A robust loss implies a geometric
    /// refinement after an algebraic method.
    pub fit: FitOptions,
    /// Orient the normal so that `normal · hint > 0`. Default: toward the
    /// sensor origin (as the plane fit does).
    pub normal_hint: Option<Vector3>,
    /// Per-point noise for `Lm3d`. Default: isotropic.
    pub sensor: SensorNoise,
}

/// Covariance of a 3-D circle fit.
#[derive(Debug, Clone, Serialize)]
pub struct CircleCovariance {
    /// Parameter names of `matrix`, in order.
    pub params: [&'static str; 6],
    /// `σ̂²(JᵀJ)⁻¹` in the local parameters `(c_u, c_v, c_n [mm], tilt_u,
    /// tilt_v [rad], R [mm])`, with `u, v` the fit's in-plane basis.
    pub matrix: [[Real; 6]; 6],
    /// Covariance of the centre in the data frame, mm².
    pub center: [[Real; 3]; 3],
    /// Covariance of the unit normal in the data frame, rad².
    pub normal: [[Real; 3]; 3],
    /// Variance of the radius, mm².
    pub radius: Real,
}

/// A fitted circle in 3-D.
#[derive(Debug, Clone, Serialize)]
pub struct CircleFit {
    /// Centre, mm.
    pub center: Point3,
    /// Unit normal of the circle's plane.
    pub normal: Dir3,
    /// Radius, mm.
    pub radius: Real,
    /// In-plane basis `u` (`(u, v, normal)` right-handed).
    pub u: Vector3,
    /// In-plane basis `v`.
    pub v: Vector3,
    /// Method label, e.g. `"hyper"` or `"hyper+lm(tukey)"`.
    pub method: String,
    /// Signed 3-D orthogonal distance of each point (sign of `ρ − R`), mm.
    pub residuals: Residuals,
    /// Points the robust loss rejected.
    pub rejected: Vec<Rejection>,
    /// Covariance.
    pub covariance: CircleCovariance,
    /// Noise variance used, mm².
    pub sigma2: Real,
    /// Angular coverage of the points about the centre, degrees.
    pub arc_deg: Real,
    /// Number of points given.
    pub n_points: usize,
    /// Warnings.
    pub warnings: Vec<FitWarning>,
}

impl CircleFit {
    /// 1σ of the radius, mm.
    #[must_use]
    pub fn radius_sd(&self) -> Real {
        self.covariance.radius.sqrt()
    }
}

/// Fit a circle to 3-D points (flange rim, thesis §5.2 / §6.1).
///
/// ```
/// use toolcal::geometry::circle::{fit_circle_3d, CircleOptions};
/// use toolcal::math::Point3;
/// // 12 points on a tilted circle of radius 63 mm around (100, 20, 1500).
/// let pts: Vec<Point3> = (0..12)
///     .map(|k| {
///         let a = f64::from(k) * std::f64::consts::TAU / 12.0;
///         Point3::new(100.0 + 63.0 * a.cos(), 20.0 + 63.0 * a.sin() * 0.8, 1500.0 + 63.0 * a.sin() * 0.6)
///     })
///     .collect();
/// let fit = fit_circle_3d(&pts, &CircleOptions::default()).unwrap();
/// assert!((fit.radius - 63.0).abs() < 1e-9);
/// assert!((fit.center - Point3::new(100.0, 20.0, 1500.0)).norm() < 1e-9);
/// ```
///
/// # Errors
/// Too few points (3), non-finite input, collinear points, an arc so short
/// that the radius 1σ exceeds 10% of the radius ([`FitError::ArcTooShort`]).
pub fn fit_circle_3d(points: &[Point3], options: &CircleOptions) -> Result<CircleFit, FitError> {
    fit_circle_3d_weighted(points, None, options)
}

/// [`fit_circle_3d`] with each point's own σ (mm): the fit is the joint
/// 3-D geometric one with residual `i` weighed by `1/σᵢ` (weighted least
/// squares; the algebraic method only starts it).
///
/// # Errors
/// As [`fit_circle_3d`]; a σ count that is not the points' or a σ that is
/// not positive.
pub fn fit_circle_3d_weighted(
    points: &[Point3],
    sigma_mm: Option<&[Real]>,
    options: &CircleOptions,
) -> Result<CircleFit, FitError> {
    let relative = match sigma_mm {
        Some(s) => Some(super::relative_weights("circle", s, points.len(), options.fit.noise)?),
        None => None,
    };
    // The plane's frame only: its residuals and covariance were an eighth
    // of a flange fit, and the circle's own finish gives both.
    let plane = plane_frame(points).map_err(|e| match e {
        FitError::NotEnoughPoints { got, need, .. } => {
            FitError::NotEnoughPoints { model: "circle", got, need }
        }
        FitError::Degenerate { reason, .. } => FitError::Degenerate { model: "circle", reason },
        other => other,
    })?;
    let warnings: Vec<FitWarning> = plane.duplicates.into_iter().collect();
    let (c0, u) = (plane.point, plane.u);
    let mut normal = plane.normal;
    if let Some(h) = options.normal_hint {
        if normal.dot(&h) < 0.0 {
            normal = -normal;
        }
    }
    // Keep (u, v, n) right-handed after a possible flip.
    let v = normal.cross(&u).normalize();
    let xy: Vec<Point2> = points.iter().map(|p| Point2::new((p - c0).dot(&u), (p - c0).dot(&v))).collect();
    let loss = options.fit.robust.0;
    let robust = !matches!(loss, RobustLoss::None);
    let c2 = fit_circle_2d(&xy, options.method)?;
    let mut method = options.method.name().to_string();
    let mut state =
        Circle3State { center: c0 + u * c2.center.x + v * c2.center.y, normal, radius: c2.radius };
    // Per-point norm of what the robust loss saw, the point's weight, and the scale.
    let mut norms: Vec<Real> = Vec::new();
    // Set with the norms (the 3-D refinement), read only with them.
    let mut weights: Vec<Real> = Vec::new();
    let mut scale = 0.0;
    if options.method == CircleMethod::Lm3d || robust || relative.is_some() {
        // Robust fits always refine jointly in 3-D, so that a point off the
        // flange plane is seen (the 2-D pipeline only sees radial errors).
        method = if options.method == CircleMethod::Lm3d {
            "hyper+lm3d".into()
        } else {
            format!("{}+lm3d", options.method.name())
        };
        let whitening: Option<Vec<Matrix3>> = match &options.sensor {
            SensorNoise::Isotropic => None,
            s => Some(points.iter().map(|p| s.whitening(p).expect("anisotropic")).collect()),
        };
        let rows = if whitening.is_some() { 3 } else { 2 };
        let sqrt_w: Option<Vec<Real>> = relative.as_ref().map(|w| w.iter().map(|x| x.sqrt()).collect());
        let problem = Circle3Problem { points, whitening, sqrt_w };
        let (sol, sc) = lm::solve_robust(&problem, state, loss, rows, &lm::Settings::default());
        state = sol.state;
        scale = sc;
        norms = lm::group_norms(&sol.residuals, rows);
        // What the loss saw was √wᵢ·|e|; the rejections speak in mm.
        if let Some(k) = &problem.sqrt_w {
            norms.iter_mut().zip(k).for_each(|(n, k)| *n /= k);
        }
        if relative.is_some() {
            method.push_str("+σᵢ");
        }
        weights = sol.weights.iter().step_by(rows).copied().collect();
    } else if options.method == CircleMethod::Lm {
        method = "hyper+lm".into();
        let (c, ..) = refine_circle_2d(&xy, c2, RobustLoss::None);
        state.center = c0 + u * c.center.x + v * c.center.y;
        state.radius = c.radius;
    }
    if robust {
        method =
            format!("{method}({})", if matches!(loss, RobustLoss::Tukey { .. }) { "tukey" } else { "huber" });
    }
    if !(state.radius.is_finite() && state.center.coords.iter().all(|x| x.is_finite())) {
        return Err(FitError::NotConverged { model: "circle", iterations: 0, rms: Real::NAN });
    }
    finish_circle(points, &norms, state, method, weights, loss, scale, options, warnings, relative.as_deref())
}

#[allow(clippy::too_many_arguments)]
fn finish_circle(
    points: &[Point3],
    norms: &[Real],
    state: Circle3State,
    method: String,
    weights: Vec<Real>,
    loss: RobustLoss,
    scale: Real,
    options: &CircleOptions,
    mut warnings: Vec<FitWarning>,
    relative: Option<&[Real]>,
) -> Result<CircleFit, FitError> {
    let (u, v) = perpendicular_basis(&state.normal);
    let mut per_point = Vec::with_capacity(points.len());
    // The upper triangle of JᵀWJ, and Σ w (e² + h²).
    let (mut m, mut sum_sq) = ([[0.0; 6]; 6], 0.0);
    let mut angles = Vec::with_capacity(points.len());
    let rejected = if norms.len() == points.len() {
        rejections(norms, &weights, loss, scale, relative)
    } else {
        Vec::new()
    };
    let mut keep = vec![true; points.len()];
    for r in &rejected {
        keep[r.index] = false;
    }
    for (i, p) in points.iter().enumerate() {
        let (e_rho, h, j_rho, j_h, qh) = Circle3Problem::rows(&state, (u, v), p);
        // √ rather than hypot: residuals of mm, far from overflow (hypot
        // was a twentieth of a 58-point fit).
        let dist = (e_rho * e_rho + h * h).sqrt();
        per_point.push(if e_rho < 0.0 { -dist } else { dist });
        if keep[i] {
            // The two rows' products, upper triangle, their structural
            // zeros skipped: j_ρ = (a₀, a₁, 0, a₃, a₄, −1) and
            // j_h = (0, 0, −1, b₃, b₄, 0) (`rows`) give 18 entries of the
            // 42 that two general rows would (a sixth of a flange fit).
            let w = relative.map_or(1.0, |w| w[i]);
            let [a0, a1, _, a3, a4, _] = j_rho.into();
            let [_, _, _, b3, b4, _] = j_h.into();
            let (wa0, wa1, wa3, wa4) = (w * a0, w * a1, w * a3, w * a4);
            let (wb3, wb4) = (w * b3, w * b4);
            for (entry, add) in [
                ((0, 0), wa0 * a0),
                ((0, 1), wa0 * a1),
                ((0, 3), wa0 * a3),
                ((0, 4), wa0 * a4),
                ((0, 5), -wa0),
                ((1, 1), wa1 * a1),
                ((1, 3), wa1 * a3),
                ((1, 4), wa1 * a4),
                ((1, 5), -wa1),
                ((2, 2), w),
                ((2, 3), -wb3),
                ((2, 4), -wb4),
                ((3, 3), wa3 * a3 + wb3 * b3),
                ((3, 4), wa3 * a4 + wb3 * b4),
                ((3, 5), -wa3),
                ((4, 4), wa4 * a4 + wb4 * b4),
                ((4, 5), -wa4),
                ((5, 5), w),
            ] {
                m[entry.0][entry.1] += add;
            }
            sum_sq += w * (e_rho * e_rho + h * h);
            angles.push(super::diamond_angle(qh.dot(&u), qh.dot(&v)));
        }
    }
    let jtj = SMatrix::<Real, 6, 6>::from_fn(|r, c| m[r.min(c)][r.max(c)]);
    let kept = angles.len();
    let sigma2 = options.fit.noise.variance(sum_sq, (2 * kept).saturating_sub(6));
    // JᵀWJ is symmetric and, for a fit that is determined, positive
    // definite: its inverse from the Cholesky factor (LU otherwise).
    let inverse = jtj.cholesky().map(|c| c.inverse()).or_else(|| jtj.try_inverse());
    let cov = inverse.map(|m| m * sigma2).ok_or_else(|| FitError::Degenerate {
        model: "circle",
        reason: "the fitted circle's information matrix is singular".into(),
    })?;
    let basis = Matrix3::from_columns(&[u, v, state.normal.into_inner()]);
    let c_cov = basis * cov.fixed_view::<3, 3>(0, 0) * basis.transpose();
    let tilt = nalgebra::Matrix3x2::from_columns(&[u, v]);
    let n_cov = tilt * cov.fixed_view::<2, 2>(3, 3) * tilt.transpose();
    let arc_deg = angular_coverage_deg(&mut angles);
    let radius_sd = cov[(5, 5)].max(0.0).sqrt();
    let residuals = match relative {
        Some(w) => Residuals::weighted(per_point, &keep, w),
        None => Residuals::new(per_point, &keep),
    };
    finish_checks(
        "circle",
        arc_deg,
        state.radius,
        radius_sd,
        rejected.len(),
        residuals.test_rms(),
        options.fit.noise,
        &mut warnings,
    )?;
    let m6: [[Real; 6]; 6] = std::array::from_fn(|i| std::array::from_fn(|j| cov[(i, j)]));
    Ok(CircleFit {
        center: state.center,
        normal: state.normal,
        radius: state.radius,
        u,
        v,
        method,
        residuals,
        rejected,
        covariance: CircleCovariance {
            params: ["center_u_mm", "center_v_mm", "center_n_mm", "tilt_u_rad", "tilt_v_rad", "radius_mm"],
            matrix: m6,
            center: crate::math::matrix3_rows(&c_cov),
            normal: crate::math::matrix3_rows(&n_cov),
            radius: cov[(5, 5)],
        },
        sigma2,
        arc_deg,
        n_points: points.len(),
        warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn circle_points(c: Point2, r: Real, n: usize, arc: Real) -> Vec<Point2> {
        (0..n)
            .map(|i| {
                let t = arc * (i as Real) / (n as Real);
                Point2::new(c.x + r * t.cos(), c.y + r * t.sin())
            })
            .collect()
    }

    /// Thesis Table 5-1: Kasa on the circle (3, 4, 5) gives 2.9999, 4.000, 4.999
    /// (printed to 4 digits); noise-free data reproduce it to that precision.
    #[test]
    fn table_5_1_kasa_row() {
        let pts = circle_points(Point2::new(3.0, 4.0), 5.0, 40, std::f64::consts::TAU);
        let c = fit_circle_2d(&pts, CircleMethod::Kasa).unwrap();
        assert!((c.center.x - 2.9999).abs() < 2e-4, "{c:?}");
        assert!((c.center.y - 4.000).abs() < 1e-3);
        assert!((c.radius - 4.999).abs() < 2e-3);
    }

    #[test]
    fn all_algebraic_fits_exact_on_exact_arc_far_away() {
        let pts = circle_points(Point2::new(1800.0, -1500.0), 63.0, 20, 1.2);
        for m in [CircleMethod::Kasa, CircleMethod::Pratt, CircleMethod::Taubin, CircleMethod::Hyper] {
            let c = fit_circle_2d(&pts, m).unwrap();
            assert!((c.center - Point2::new(1800.0, -1500.0)).norm() < 1e-8, "{m:?} {c:?}");
            assert!((c.radius - 63.0).abs() < 1e-8);
        }
    }

    /// Pratt, Taubin and Hyper differ from each other only at second order:
    /// on noisy data they agree far below the noise.
    #[test]
    fn algebraic_fits_agree_on_noisy_full_circle() {
        let mut pts = circle_points(Point2::new(10.0, 20.0), 63.0, 58, std::f64::consts::TAU);
        for (i, p) in pts.iter_mut().enumerate() {
            let e = 0.1 * (((i * 37) % 11) as Real / 5.0 - 1.0);
            p.x += e;
            p.y -= 0.7 * e;
        }
        let h = fit_circle_2d(&pts, CircleMethod::Hyper).unwrap();
        for m in [CircleMethod::Pratt, CircleMethod::Taubin] {
            let c = fit_circle_2d(&pts, m).unwrap();
            assert!((c.center - h.center).norm() < 1e-3 && (c.radius - h.radius).abs() < 1e-3, "{m:?}");
        }
        let (g, ..) = refine_circle_2d(&pts, h, RobustLoss::None);
        assert!((g.center - h.center).norm() < 1e-3);
    }

    /// The O(N) Newton form and the SVD generalized-eigen form are the same
    /// Hyper fit, on full circles and short noisy arcs.
    #[test]
    fn hyper_newton_equals_svd_form() {
        for (span, seed) in [(std::f64::consts::TAU, 1usize), (1.5, 2), (0.6, 3)] {
            let mut pts: Vec<(Real, Real)> = (0..58)
                .map(|i| {
                    let t = span * (i as Real) / 58.0;
                    (63.0 * t.cos() + 3.0, 63.0 * t.sin() - 1.0)
                })
                .collect();
            for (i, p) in pts.iter_mut().enumerate() {
                p.0 += 0.2 * ((((i + seed) * 37) % 11) as Real / 5.0 - 1.0);
                p.1 -= 0.2 * ((((i + seed) * 17) % 7) as Real / 3.0 - 1.0);
            }
            // Centred and scaled, as fit_circle_2d hands them over (the SVD
            // form's K assumes centred data).
            let (mx, my) = pts.iter().fold((0.0, 0.0), |(a, b), (x, y)| (a + x / 58.0, b + y / 58.0));
            let scaled: Vec<(Real, Real)> =
                pts.iter().map(|(x, y)| ((x - mx) / 40.0, (y - my) / 40.0)).collect();
            let a = hyper_newton(&scaled).unwrap();
            let b = generalized_eigen_fit(&scaled, CircleMethod::Hyper).unwrap();
            assert!(
                (a.0 - b.0).abs() < 1e-9 && (a.1 - b.1).abs() < 1e-9 && (a.2 - b.2).abs() < 1e-9,
                "{a:?} {b:?}"
            );
        }
    }

    #[test]
    fn collinear_points_refused() {
        let pts: Vec<Point2> = (0..10).map(|i| Point2::new(i as Real, 2.0 * i as Real)).collect();
        for m in [CircleMethod::Kasa, CircleMethod::Hyper] {
            assert!(matches!(fit_circle_2d(&pts, m), Err(FitError::Degenerate { .. })), "{m:?}");
        }
        let p3: Vec<Point3> = (0..10).map(|i| Point3::new(i as Real, 2.0 * i as Real, 1.0)).collect();
        assert!(matches!(fit_circle_3d(&p3, &CircleOptions::default()), Err(FitError::Degenerate { .. })));
    }

    /// The finish's information matrix, summed entry by entry with the
    /// rows' structural zeros skipped, is the one two general rows give
    /// (`lm::Normal`), with and without per-point σ.
    #[test]
    fn the_covariance_is_the_rows_information_inverted() {
        let pts: Vec<Point3> = (0..58)
            .map(|k| {
                let a = f64::from(k) * 0.1;
                let wobble = 0.05 * (f64::from(k) * 1.7).sin();
                Point3::new(
                    50.0 + (63.0 + wobble) * a.cos(),
                    6.0 + 63.0 * a.sin() * 0.94,
                    -1800.0 + 0.3 * wobble,
                )
            })
            .collect();
        let sigma: Vec<Real> = (0..58).map(|k| 0.05 + 0.01 * f64::from(k % 4)).collect();
        for sig in [None, Some(&sigma[..])] {
            let fit = fit_circle_3d_weighted(&pts, sig, &CircleOptions::default()).unwrap();
            let state = Circle3State { center: fit.center, normal: fit.normal, radius: fit.radius };
            let relative = sig.map(|s| {
                super::super::relative_weights("circle", s, 58, super::super::NoiseModel::default()).unwrap()
            });
            let mut normal = lm::Normal::<6>::default();
            for (i, p) in pts.iter().enumerate() {
                let (e_rho, h, j_rho, j_h, _) = Circle3Problem::rows(&state, (fit.u, fit.v), p);
                let w = relative.as_ref().map_or(1.0, |w| w[i]);
                normal.add(w, e_rho, &j_rho);
                normal.add(w, h, &j_h);
            }
            let (jtj, _, _) = normal.finish();
            let cov = SMatrix::<Real, 6, 6>::from_fn(|r, c| fit.covariance.matrix[r][c]) / fit.sigma2;
            let identity = cov * jtj;
            assert!((identity - SMatrix::<Real, 6, 6>::identity()).norm() < 1e-6, "{identity}");
        }
    }

    #[test]
    fn short_noisy_arc_refused_with_uncertainty() {
        // 3° of a 63 mm circle with 0.1 mm noise cannot give a radius.
        let mut pts: Vec<Point3> = (0..30)
            .map(|i| {
                let t = 0.05 * i as Real / 30.0;
                Point3::new(63.0 * t.cos(), 63.0 * t.sin(), 1000.0)
            })
            .collect();
        for (i, p) in pts.iter_mut().enumerate() {
            p.x += 0.1 * (((i * 13) % 7) as Real / 3.0 - 1.0);
            p.z += 0.1 * (((i * 5) % 3) as Real - 1.0);
        }
        match fit_circle_3d(&pts, &CircleOptions::default()) {
            Err(FitError::ArcTooShort { radius_sd_mm, .. }) => assert!(radius_sd_mm > 6.3),
            other => panic!("{other:?}"),
        }
    }
}
