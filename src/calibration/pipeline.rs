//! From digitized point sets to a calibrated tooldata (thesis Fig. 4-3):
//! fits → frames from features (Eq. 3.11-3.15, §6.1-6.2) → identification
//! → uncertainty, observability and validation.
//!
//! Pure: takes parsed points and values, returns values.
//!
//! # Frames from features
//! * `vision_from_flange`: origin at the flange circle's centre, z along the
//!   circle normal oriented toward the tool, x toward the mean of the
//!   alignment digitizations projected into the flange plane (§6.1).
//! * Tool z: the barrel axis, oriented away from the flange (§6.2).
//! * Tool x (roll): from the mean of the roll-feature digitizations, if any;
//!   otherwise not observable and kept nominal (`δz = 0`).
//! * TCP: the mean of the tip digitizations, if any; otherwise the point of
//!   the measured axis in the plane through the nominal TCP perpendicular to
//!   the nominal tool axis, so the offset along the axis is not observable
//!   and kept nominal (`Δz = 0`).
//!
//! `flange_from_tool_measured = (vision_from_flange)⁻¹ · vision_from_tool`
//! (Eq. 3.12).
//!
//! # Uncertainty
//! The per-DOF 1σ is first-order propagation of the fit covariances (flange
//! circle centre and normal, barrel axis) and of the means of repeated
//! digitizations (σ/√n, σ the larger of the digitizer's and the observed
//! spread) through this construction, by central differences.

use super::error_model::{Frame, ToolError, DOF_NAMES};
use super::identify::{self, GaIdentifySettings, IdentifyProblem, LinearSettings};
use super::quality;
use crate::geometry::circle::{fit_circle_3d_weighted, CircleFit, CircleOptions};
use crate::geometry::cylinder::{fit_cylinder_weighted, CylinderFit, CylinderInit, CylinderOptions};
use crate::geometry::{FitError, FitOptions, FitWarning, RobustLossOption};
use crate::math::{
    centroid, iso_from_parts, rot_x, rot_y, rotation_from_axes, Dir3, Iso3, Point3, Rot3, Vector3,
};
use crate::optimize::lm::RobustLoss;
use crate::rapid::{Pose, ToolData};
use nalgebra::DMatrix;
use serde::Serialize;

/// Errors of a calibration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum CalibrationError {
    /// A fit failed.
    #[error("{set}: {source}")]
    Fit {
        /// The point set (file stem, e.g. `barrel_cylinder`).
        set: String,
        /// Why.
        source: FitError,
    },
    /// A point set is empty or its repeated digitizations disagree.
    #[error("{set}: {reason}")]
    PointSet {
        /// The point set.
        set: String,
        /// What is wrong, with the numbers.
        reason: String,
    },
    /// The geometry does not make sense for a tool on a flange.
    #[error("{0}")]
    Geometry(String),
    /// The nominal tool is unusable.
    #[error("nominal tool: {0}")]
    Nominal(String),
    /// The identification failed.
    #[error(transparent)]
    Identify(#[from] identify::IdentifyError),
    /// A quality gate refused the data (`quality`): too few points, too many
    /// stray points, residuals beyond the declared σ, wrong units.
    #[error("{set}: {reason}")]
    Quality {
        /// The point set.
        set: String,
        /// What is wrong, with the numbers and the likely causes.
        reason: String,
    },
}

/// The digitized point sets of one measurement (vision frame, mm).
#[derive(Debug, Clone, Copy)]
pub struct MeasurementSet<'a> {
    /// Points on the flange rim (`flange_circle.csv`).
    pub flange_circle: &'a [Point3],
    /// Repeated digitizations of a point on the flange x axis (`flange_x_point.csv`).
    pub flange_x_points: &'a [Point3],
    /// Points on the tool barrel (`barrel_cylinder.csv`).
    pub barrel_cylinder: &'a [Point3],
    /// Optional repeated digitizations of the tool tip (`tool_tip.csv`).
    pub tool_tip: Option<&'a [Point3]>,
    /// Optional repeated digitizations of a roll feature (`tool_roll_point.csv`).
    pub tool_roll: Option<&'a [Point3]>,
    /// Each set's per-point σ, where its file gives one.
    pub sigma: PointSigmas<'a>,
}

/// Per-point σ (mm, per coordinate) of each set, one per point, where the
/// file gives them (`pointset`); `None`: every point has
/// [`CalibrationSettings::sigma_mm`]. The fits then weigh each residual by
/// `1/σᵢ` and the χ² gate tests `Σ rᵢ²/σᵢ²`.
#[derive(Debug, Clone, Copy, Default)]
pub struct PointSigmas<'a> {
    /// Flange rim.
    pub flange_circle: Option<&'a [f64]>,
    /// Flange x mark.
    pub flange_x_points: Option<&'a [f64]>,
    /// Barrel.
    pub barrel_cylinder: Option<&'a [f64]>,
    /// Tip.
    pub tool_tip: Option<&'a [f64]>,
    /// Roll feature.
    pub tool_roll: Option<&'a [f64]>,
}

/// Identification method.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(tag = "name", rename_all = "lowercase")]
pub enum Method {
    /// Exact least squares on SE(3) (default).
    Lm,
    /// The thesis' linear formulation (§4.1).
    Linear(LinearSettings),
    /// The thesis' genetic algorithm (§4.2-4.3).
    Ga(GaIdentifySettings),
}

impl Method {
    /// Name for reports.
    #[must_use]
    pub fn name(&self) -> &'static str {
        match self {
            Method::Lm => "lm",
            Method::Linear(_) => "linear",
            Method::Ga(_) => "ga",
        }
    }
}

/// Bounds on the change from nominal beyond which a result is flagged and
/// write-back refuses without an explicit override.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct Bounds {
    /// Largest acceptable TCP position change, mm. Default: 5.
    pub position_mm: f64,
    /// Largest acceptable orientation change, degrees. Default: 2.
    pub angle_deg: f64,
}

impl Default for Bounds {
    fn default() -> Self {
        Self { position_mm: 5.0, angle_deg: 2.0 }
    }
}

/// Settings of a calibration.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CalibrationSettings {
    /// Digitizer σ per coordinate, mm (FP7000: 0.1, §5.1). Default: 0.1.
    pub sigma_mm: f64,
    /// Angle of the roll feature about the tool z axis, from tool x, radians.
    /// Default: 0.
    pub roll_feature_angle_rad: f64,
    /// Largest distance of the tip from the barrel axis before the
    /// calibration is refused, mm. Default: 2.
    pub max_tip_axis_mm: f64,
    /// Largest angle between the barrel axis and the nominal tool axis,
    /// degrees. Default: 20.
    pub max_axis_deviation_deg: f64,
    /// Repeated digitizations whose RMS spread exceeds this multiple of σ
    /// are refused. Default: 5.
    pub max_spread_sigmas: f64,
    /// Validation bounds.
    pub bounds: Bounds,
    /// Identification method. Default: LM.
    pub method: Method,
    /// The redescending loss that finds stray points in the flange and
    /// barrel sets before the least-squares fits (`quality`). Default:
    /// Tukey, c = 4.685 robust σ; `None` fits every point.
    #[serde(skip)]
    pub robust: RobustLoss,
}

impl Default for CalibrationSettings {
    fn default() -> Self {
        Self {
            sigma_mm: 0.1,
            roll_feature_angle_rad: 0.0,
            max_tip_axis_mm: 2.0,
            max_axis_deviation_deg: 20.0,
            max_spread_sigmas: 5.0,
            bounds: Bounds::default(),
            method: Method::Lm,
            robust: RobustLoss::Tukey { c: 4.685 },
        }
    }
}

/// Mean of repeated digitizations of one physical point.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, serde::Deserialize)]
pub struct PointGroup {
    /// Mean, mm.
    pub mean: Point3,
    /// RMS distance of the digitizations from their mean, mm.
    pub spread_rms_mm: f64,
    /// Count.
    pub n: usize,
    /// Standard deviation of the mean per coordinate, mm.
    pub sigma_of_mean_mm: f64,
}

fn group(
    set: &str,
    pts: &[Point3],
    sigma: Option<&[f64]>,
    settings: &CalibrationSettings,
) -> Result<PointGroup, CalibrationError> {
    if pts.is_empty() {
        return Err(CalibrationError::PointSet { set: set.into(), reason: "no points".into() });
    }
    check_sigma(set, sigma, pts.len())?;
    let n = pts.len();
    // With per-point σ the mean is the weighted one (weights 1/σᵢ²), whose
    // σ is (Σ 1/σᵢ²)^(-1/2); the digitizer's σ for the spread check is
    // their RMS.
    let (mean, sigma_of_mean, sigma_pt) = match sigma {
        Some(s) => {
            let w: Vec<f64> = s.iter().map(|x| 1.0 / (x * x)).collect();
            let total: f64 = w.iter().sum();
            let m = pts.iter().zip(&w).fold(Vector3::zeros(), |a, (p, w)| a + p.coords * *w) / total;
            let rms = (s.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt();
            (Point3::from(m), total.sqrt().recip(), rms)
        }
        None => (centroid(pts), settings.sigma_mm / (n as f64).sqrt(), settings.sigma_mm),
    };
    let spread = (pts.iter().map(|p| (p - mean).norm_squared()).sum::<f64>() / n as f64).sqrt();
    // A 3-D spread of repeated digitizations is about √3 σ.
    let limit = settings.max_spread_sigmas * sigma_pt * 3f64.sqrt();
    if n > 1 && spread > limit {
        return Err(CalibrationError::PointSet {
            set: set.into(),
            reason: format!(
                "the {n} repeated digitizations spread {spread:.3} mm RMS around their mean, more than \
                 {:.0}σ ({limit:.3} mm): not the same point, or the part moved",
                settings.max_spread_sigmas
            ),
        });
    }
    let per_coord = if n > 1 { spread / 3f64.sqrt() * (n as f64 / (n as f64 - 1.0)).sqrt() } else { 0.0 };
    let sigma_of_mean_mm = sigma_of_mean.max(per_coord / (n as f64).sqrt());
    Ok(PointGroup { mean, spread_rms_mm: spread, n, sigma_of_mean_mm })
}

/// A set's σ: one per point, each a positive number.
fn check_sigma(set: &str, sigma: Option<&[f64]>, n: usize) -> Result<(), CalibrationError> {
    let Some(s) = sigma else { return Ok(()) };
    let bad = |reason: String| Err(CalibrationError::PointSet { set: set.into(), reason });
    if s.len() != n {
        return bad(format!("{} per-point σ for {n} points", s.len()));
    }
    if let Some((i, v)) = s.iter().enumerate().find(|(_, v)| !(v.is_finite() && **v > 0.0)) {
        return bad(format!("point {i}: σ {v} is not a positive number of mm"));
    }
    Ok(())
}

/// The geometric features the frames are built from (perturbable for the
/// covariance propagation).
#[derive(Debug, Clone, Copy)]
struct Features {
    flange_center: Point3,
    flange_normal: Vector3,
    align: Point3,
    axis_point: Point3,
    axis_dir: Vector3,
    tip: Option<Point3>,
    roll: Option<Point3>,
}

/// What the features say about the tool, before identification.
#[derive(Debug, Clone, Copy)]
struct Measured {
    vision_from_flange: Iso3,
    flange_from_tool: Iso3,
    observable: [bool; 6],
}

fn measure(f: &Features, nominal: &Iso3, s: &CalibrationSettings) -> Result<Measured, CalibrationError> {
    let c = f.flange_center;
    let mut n = f.flange_normal.normalize();
    // The tool is in front of the flange: orient the normal toward the barrel.
    let to_barrel = f.axis_point - c;
    let along = n.dot(&to_barrel);
    if along.abs() < 5.0 {
        return Err(CalibrationError::Geometry(format!(
            "the barrel axis passes {along:.2} mm from the flange plane; the tool must stand in front of the flange \
             (wrong point sets, or a flange circle not on the flange?)"
        )));
    }
    if along < 0.0 {
        n = -n;
    }
    let a = f.align - c;
    let a_in_plane = a - n * n.dot(&a);
    let dist = a_in_plane.norm();
    if dist < 5.0 {
        return Err(CalibrationError::Geometry(format!(
            "the alignment point is {dist:.2} mm from the flange centre in the flange plane; it must mark the flange \
             x axis well off the centre (≥ 5 mm) to define it"
        )));
    }
    let x = a_in_plane / dist;
    let vision_from_flange = iso_from_parts(&rotation_from_axes(&x, &n.cross(&x), &n), &c.coords);
    let flange_from_vision = vision_from_flange.inverse();
    let mut w = f.axis_dir.normalize();
    if w.dot(&to_barrel) < 0.0 {
        w = -w;
    }
    let w_f = flange_from_vision.rotation * w;
    let c_f = flange_from_vision * f.axis_point;
    let r_nom = nominal.rotation.to_rotation_matrix();
    let a_nom = r_nom * Vector3::z();
    let deviation = crate::math::angle_between(&w_f, &a_nom).to_degrees();
    if deviation > s.max_axis_deviation_deg {
        return Err(CalibrationError::Geometry(format!(
            "the barrel axis is {deviation:.1}° from the nominal tool axis (limit {:.1}°): not this tool, wrong \
             nominal, or the barrel is not coaxial with the tool",
            s.max_axis_deviation_deg
        )));
    }
    // Orientation: z from the axis; x from the roll feature or nominal roll.
    let a_tool = r_nom.inverse() * w_f; // measured axis in the nominal tool frame
    let (rotation, rz_obs) = match f.roll {
        Some(roll) => {
            let r_f = flange_from_vision * roll;
            let d = r_f - c_f;
            let radial = d - w_f * w_f.dot(&d);
            if radial.norm() < 2.0 {
                return Err(CalibrationError::Geometry(format!(
                    "the roll feature is {:.2} mm from the barrel axis; it must be off the axis to define the roll",
                    radial.norm()
                )));
            }
            let wd = Dir3::new_normalize(w_f);
            let x_t = Rot3::from_axis_angle(&wd, -s.roll_feature_angle_rad) * radial.normalize();
            (rotation_from_axes(&x_t, &w_f.cross(&x_t), &w_f), true)
        }
        None => {
            // R = R_nom·Ry(δy)·Rx(δx) with R·e_z = w: a = (sin δy cos δx, −sin δx, cos δy cos δx).
            let dx = (-a_tool.y).clamp(-1.0, 1.0).asin();
            let dy = a_tool.x.atan2(a_tool.z);
            (Rot3::from_matrix_unchecked(r_nom.matrix() * rot_y(dy) * rot_x(dx)), false)
        }
    };
    let p_nom = nominal.translation.vector;
    let (tcp, dz_obs) = match f.tip {
        Some(tip) => {
            let t_f = flange_from_vision * tip;
            let off = t_f - c_f;
            let off_axis = (off - w_f * w_f.dot(&off)).norm();
            if off_axis > s.max_tip_axis_mm {
                return Err(CalibrationError::Geometry(format!(
                    "the digitized tip is {off_axis:.3} mm off the barrel axis (limit {:.3} mm): wrong point, bent \
                     tip, or a tool whose TCP is not on its barrel axis (raise max_tip_axis_mm)",
                    s.max_tip_axis_mm
                )));
            }
            (t_f.coords, true)
        }
        None => {
            // Where the measured axis crosses the plane ⊥ a_nom through the nominal TCP.
            let t = a_nom.dot(&(p_nom - c_f.coords)) / a_nom.dot(&w_f);
            ((c_f + w_f * t).coords, false)
        }
    };
    let flange_from_tool = iso_from_parts(&rotation, &tcp);
    Ok(Measured {
        vision_from_flange,
        flange_from_tool,
        observable: [true, true, dz_obs, true, true, rz_obs],
    })
}

/// One fit's summary in the result.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
pub struct FitSummary {
    /// Method label.
    pub method: String,
    /// Points.
    pub n_points: usize,
    /// RMS residual, mm.
    pub rms_mm: f64,
    /// Max residual, mm.
    pub max_residual_mm: f64,
    /// Radius and its 1σ, mm.
    pub radius_mm: f64,
    /// 1σ of the radius, mm.
    pub radius_sd_mm: f64,
    /// Angular coverage, degrees.
    pub arc_deg: f64,
    /// Indices (in the file's point order) of the points rejected as stray.
    pub rejected: Vec<usize>,
    /// Their residuals from the robust fit, mm (for a gross outlier, its
    /// distance from the set's coordinate-wise median point).
    #[serde(default)]
    pub rejected_residuals_mm: Vec<f64>,
    /// The χ² test of the residuals against the declared σ (`quality`).
    #[serde(default)]
    pub residual_test: Option<super::quality::ResidualTest>,
    /// The smallest and largest of the points' own σ, mm, when the file
    /// gave them and the fit weighed each residual by `1/σᵢ`; `None`: one σ
    /// for every point.
    #[serde(default)]
    pub point_sigma_mm: Option<[f64; 2]>,
    /// Warnings.
    pub warnings: Vec<FitWarning>,
    /// Circle centre or the cylinder's axis point closest to the data centroid, mm.
    pub point: [f64; 3],
    /// Circle normal or cylinder axis direction (as fitted, before orienting).
    pub direction: [f64; 3],
    /// Cylinder: extent of the points along the axis from `point`, mm; circle: `[0, 0]`.
    pub axial_extent: [f64; 2],
    /// The fit's covariance report.
    pub covariance: serde_json::Value,
}

impl FitSummary {
    /// The summary of a circle fit (no quality gate applied).
    #[must_use]
    pub fn circle(f: &CircleFit) -> Self {
        Self {
            method: f.method.clone(),
            n_points: f.n_points,
            rms_mm: f.residuals.rms,
            max_residual_mm: f.residuals.max_abs,
            radius_mm: f.radius,
            radius_sd_mm: f.radius_sd(),
            arc_deg: f.arc_deg,
            rejected: f.rejected.iter().map(|r| r.index).collect(),
            rejected_residuals_mm: f.rejected.iter().map(|r| r.residual_mm).collect(),
            residual_test: None,
            point_sigma_mm: None,
            warnings: f.warnings.clone(),
            point: [f.center.x, f.center.y, f.center.z],
            direction: [f.normal.x, f.normal.y, f.normal.z],
            axial_extent: [0.0, 0.0],
            covariance: serde_json::to_value(&f.covariance).unwrap_or_default(),
        }
    }
    /// The summary of a cylinder fit (no quality gate applied).
    #[must_use]
    pub fn cylinder(f: &CylinderFit) -> Self {
        Self {
            method: f.method.clone(),
            n_points: f.n_points,
            rms_mm: f.residuals.rms,
            max_residual_mm: f.residuals.max_abs,
            radius_mm: f.radius,
            radius_sd_mm: f.radius_sd(),
            arc_deg: f.arc_deg,
            rejected: f.rejected.iter().map(|r| r.index).collect(),
            rejected_residuals_mm: f.rejected.iter().map(|r| r.residual_mm).collect(),
            residual_test: None,
            point_sigma_mm: None,
            warnings: f.warnings.clone(),
            point: [f.axis_point.x, f.axis_point.y, f.axis_point.z],
            direction: [f.axis_direction.x, f.axis_direction.y, f.axis_direction.z],
            axial_extent: f.axial_extent,
            covariance: serde_json::to_value(&f.covariance).unwrap_or_default(),
        }
    }
}

/// The outcome of a calibration.
#[derive(Debug, Clone, Serialize)]
pub struct Calibration {
    /// `Δg`: unobservable components are zero (nominal kept).
    pub tool_error: ToolError,
    /// Which of `[dx dy dz rx ry rz]` the inputs determine.
    pub observable: [bool; 6],
    /// 1σ per DOF (mm, rad); `None` where not observable.
    pub stddev: [Option<f64>; 6],
    /// Covariance of `Δg` (mm, rad), first order.
    pub covariance: [[f64; 6]; 6],
    /// Ratio of the best- to the worst-determined direction among the
    /// observable DOF (angles scaled by the tool length).
    pub condition: f64,
    /// The calibrated tooldata (tload kept from the nominal).
    pub tooldata: ToolData,
    /// The nominal tooldata.
    pub nominal: ToolData,
    /// `flange_from_tool` as measured (before pinning unobservables it equals
    /// the calibrated one where observable).
    pub flange_from_tool_measured: Iso3,
    /// The calibrated `flange_from_tool`.
    pub flange_from_tool: Iso3,
    /// The flange frame in the vision frame.
    pub vision_from_flange: Iso3,
    /// Method used.
    pub method: String,
    /// Method details: iterations, RMSE trace, fitness, condition numbers.
    pub method_report: serde_json::Value,
    /// Flange circle fit.
    pub flange_fit: FitSummary,
    /// Barrel cylinder fit.
    pub barrel_fit: FitSummary,
    /// Alignment point group.
    pub alignment: PointGroup,
    /// Tip group, if digitized.
    pub tip: Option<PointGroup>,
    /// Roll group, if digitized.
    pub roll: Option<PointGroup>,
    /// Whether the change from nominal is within the bounds.
    pub within_bounds: bool,
    /// Position change of the TCP, mm, and orientation change, degrees.
    pub change: (f64, f64),
    /// Warnings for the operator.
    pub warnings: Vec<String>,
}

/// A fit of the kept points and the points the robust stage rejected.
#[derive(Debug, Clone)]
struct Gated<F> {
    fit: F,
    /// `(index in the file, residual mm)` of each rejected point.
    rejected: Vec<(usize, f64)>,
    /// The rejection threshold used, mm.
    threshold_mm: f64,
    /// The range of the points' own σ, mm, when the fit weighed them.
    point_sigma_mm: Option<[f64; 2]>,
}

impl<F> Gated<F> {
    /// The summary with the rejections in the file's numbering.
    fn summary(&self, s: FitSummary) -> FitSummary {
        FitSummary {
            n_points: s.n_points + self.rejected.len(),
            rejected: self.rejected.iter().map(|(i, _)| *i).collect(),
            rejected_residuals_mm: self.rejected.iter().map(|(_, r)| *r).collect(),
            point_sigma_mm: self.point_sigma_mm,
            ..s
        }
    }
}

/// Stray points: the robust fit's rejections that are also beyond `c·σ`
/// of the *declared* σ (a robust scale a little below σ by chance must not
/// reject a clean point). Too many of them refuse the set.
fn stray(
    set: &str,
    gross: &[(usize, f64)],
    rest: &[usize],
    rejected: &[crate::geometry::Rejection],
    sigma: Option<&[f64]>,
    settings: &CalibrationSettings,
) -> Result<(Vec<(usize, f64)>, f64), CalibrationError> {
    let n = gross.len() + rest.len();
    let Some(c) = settings.robust.rejection_threshold() else { return Ok((Vec::new(), 0.0)) };
    let floor = c * settings.sigma_mm;
    // A point with its own σ is stray beyond c·σᵢ, not c·sigma_mm.
    let floor_of = |i: usize| sigma.map_or(floor, |s| c * s[rest[i]]);
    let mut out: Vec<(usize, f64)> = rejected
        .iter()
        .filter(|r| r.residual_mm.abs() > floor_of(r.index).max(r.threshold_mm))
        .map(|r| (rest[r.index], r.residual_mm))
        .collect();
    out.extend_from_slice(gross);
    out.sort_by_key(|(i, _)| *i);
    let threshold = rejected.first().map_or(floor, |r| floor_of(r.index).max(r.threshold_mm));
    if out.len() as f64 > quality::MAX_REJECTED_FRACTION * n as f64 {
        return Err(CalibrationError::Quality {
            set: set.into(),
            reason: format!(
                "{} of {n} points are stray (beyond {threshold:.3} mm), more than {:.0}%: the rest cannot be trusted \
                 (the wrong feature digitized, a part that moved, or a σ declared far too small)",
                out.len(),
                quality::MAX_REJECTED_FRACTION * 100.0
            ),
        });
    }
    Ok((out, threshold))
}

/// Points so far from the set that they would drag the robust fit's start
/// away (a stray point a metre off, a typo in a coordinate): farther from
/// the coordinate-wise median than 4× the median distance to it. A rim or
/// a barrel has no point beyond 2× (a circle: every point at R; a barrel of
/// length L: at most √(r² + L²/4)). Returns `(index, distance mm)` of those
/// and the indices of the rest.
fn gross_outliers(points: &[Point3]) -> (Vec<(usize, f64)>, Vec<usize>) {
    let median = |mut v: Vec<f64>| {
        if v.is_empty() {
            return 0.0;
        }
        let mid = v.len() / 2;
        *v.select_nth_unstable_by(mid, f64::total_cmp).1
    };
    let m = Point3::new(
        median(points.iter().map(|p| p.x).collect()),
        median(points.iter().map(|p| p.y).collect()),
        median(points.iter().map(|p| p.z).collect()),
    );
    let d: Vec<f64> = points.iter().map(|p| (p - m).norm()).collect();
    let limit = 4.0 * median(d.clone());
    let (mut gross, mut rest) = (Vec::new(), Vec::new());
    for (i, di) in d.iter().enumerate() {
        if *di > limit && limit > 0.0 {
            gross.push((i, *di));
        } else {
            rest.push(i);
        }
    }
    (gross, rest)
}

fn check_extent(set: &str, points: &[Point3]) -> Result<(), CalibrationError> {
    if points.is_empty() {
        return Ok(());
    }
    let c = centroid(points);
    let r = points.iter().map(|p| (p - c).norm()).fold(0.0f64, f64::max);
    if r < 1.0 {
        return Err(CalibrationError::Quality {
            set: set.into(),
            reason: format!(
                "units: the {} points lie within {r:.5} of their centre, and a flange or barrel in millimetres is far \
                 larger; are the data in metres? toolcal expects millimetres",
                points.len()
            ),
        });
    }
    Ok(())
}

fn check_units(set: &str, warnings: &[FitWarning]) -> Result<(), CalibrationError> {
    for w in warnings {
        if let FitWarning::SuspiciousUnits { radius, hint } = w {
            return Err(CalibrationError::Quality {
                set: set.into(),
                reason: format!(
                    "units: the fitted radius is {radius:.6} ({hint}); toolcal expects millimetres"
                ),
            });
        }
    }
    Ok(())
}

fn gate(
    set: &str,
    t: quality::ResidualTest,
    rms: f64,
    sigma: f64,
    point_sigma: Option<[f64; 2]>,
) -> Result<(), CalibrationError> {
    if t.passed {
        return Ok(());
    }
    let declared = match point_sigma {
        Some([lo, hi]) => {
            format!("the points' own σ ({lo}–{hi} mm; weighted rms {rms:.4} mm at σ {sigma} mm)")
        }
        None => format!("the declared σ {sigma} mm"),
    };
    Err(CalibrationError::Quality {
        set: set.into(),
        reason: format!(
            "residual rms {rms:.4} mm is {:.2}× {declared} (χ² {:.0} on {} degrees of freedom, limit \
             {:.0} at p = {}): stray points the robust stage kept, a σ declared too small, a moved part, or the wrong \
             feature digitized",
            t.ratio,
            t.chi2,
            t.dof,
            t.upper,
            quality::CHI2_ALPHA
        ),
    })
}

/// What the gate needs of a round fit: the flange circle or the barrel
/// cylinder.
trait RoundFit: Sized {
    /// The point set's name.
    const SET: &'static str;
    /// Normal components of one point's residual (the distance from a circle
    /// has two, from a cylinder's surface one) and fitted parameters: the
    /// χ² degrees of freedom are `ROWS·N − PARAMS`.
    const ROWS: usize;
    /// Fitted parameters.
    const PARAMS: usize;
    fn fit(points: &[Point3], sigma: Option<&[f64]>, fit: FitOptions) -> Result<Self, FitError>;
    /// The least-squares fit of the kept points, starting where the robust
    /// fit of (nearly) the same points ended.
    fn refit(
        points: &[Point3],
        sigma: Option<&[f64]>,
        fit: FitOptions,
        _from: &Self,
    ) -> Result<Self, FitError> {
        Self::fit(points, sigma, fit)
    }
    fn rejected(&self) -> &[crate::geometry::Rejection];
    fn rms(&self) -> f64;
    fn warnings_mut(&mut self) -> &mut Vec<FitWarning>;
    /// Multiply every covariance by `k`.
    fn scale_covariance(&mut self, k: f64);
}

impl RoundFit for CircleFit {
    const SET: &'static str = "flange_circle";
    const ROWS: usize = 2;
    const PARAMS: usize = 6;
    fn fit(points: &[Point3], sigma: Option<&[f64]>, fit: FitOptions) -> Result<Self, FitError> {
        fit_circle_3d_weighted(points, sigma, &CircleOptions { fit, ..Default::default() })
    }
    fn rejected(&self) -> &[crate::geometry::Rejection] {
        &self.rejected
    }
    fn rms(&self) -> f64 {
        self.residuals.test_rms()
    }
    fn warnings_mut(&mut self) -> &mut Vec<FitWarning> {
        &mut self.warnings
    }
    fn scale_covariance(&mut self, k: f64) {
        let c = &mut self.covariance;
        c.matrix = c.matrix.map(|r| r.map(|x| x * k));
        c.center = c.center.map(|r| r.map(|x| x * k));
        c.normal = c.normal.map(|r| r.map(|x| x * k));
        c.radius *= k;
    }
}

impl RoundFit for CylinderFit {
    const SET: &'static str = "barrel_cylinder";
    const ROWS: usize = 1;
    const PARAMS: usize = 5;
    fn fit(points: &[Point3], sigma: Option<&[f64]>, fit: FitOptions) -> Result<Self, FitError> {
        fit_cylinder_weighted(points, sigma, &CylinderOptions { fit, ..Default::default() })
    }
    /// From the robust fit's axis: its start search (several axes screened,
    /// fitting.md §2.5) has already been made on the same points, and on a
    /// 2 M-point scan each LM step is a pass over all of them.
    fn refit(
        points: &[Point3],
        sigma: Option<&[f64]>,
        fit: FitOptions,
        from: &Self,
    ) -> Result<Self, FitError> {
        let direction = from.axis_direction.into_inner().into();
        let init = CylinderInit::Axis { direction };
        fit_cylinder_weighted(points, sigma, &CylinderOptions { fit, init, ..Default::default() })
    }
    fn rejected(&self) -> &[crate::geometry::Rejection] {
        &self.rejected
    }
    fn rms(&self) -> f64 {
        self.residuals.test_rms()
    }
    fn warnings_mut(&mut self) -> &mut Vec<FitWarning> {
        &mut self.warnings
    }
    fn scale_covariance(&mut self, k: f64) {
        let c = &mut self.covariance;
        c.matrix = c.matrix.map(|r| r.map(|x| x * k));
        c.axis_direction = c.axis_direction.map(|r| r.map(|x| x * k));
        c.axis_point = c.axis_point.map(|r| r.map(|x| x * k));
        c.radius *= k;
    }
}

/// One round feature through the gates (`quality`): the units check, the
/// gross-outlier guard and the robust stage that find stray points, least
/// squares on the rest with the declared σ, the χ² gate and the honest
/// covariance scale.
fn gated<F: RoundFit>(
    points: &[Point3],
    sigma_i: Option<&[f64]>,
    settings: &CalibrationSettings,
) -> Result<(Gated<F>, quality::ResidualTest), CalibrationError> {
    let set = F::SET;
    check_extent(set, points)?;
    check_sigma(set, sigma_i, points.len())?;
    let pick =
        |idx: &mut dyn Iterator<Item = usize>| sigma_i.map(|s| idx.map(|i| s[i]).collect::<Vec<f64>>());
    let fit_err = |source| CalibrationError::Fit { set: set.into(), source };
    let sigma = settings.sigma_mm;
    let noise = crate::geometry::NoiseModel::Sensor { sigma_mm: sigma };
    let (rejected, threshold_mm, robust) = if matches!(settings.robust, RobustLoss::None) {
        (Vec::new(), 0.0, None)
    } else {
        let (gross, rest) = gross_outliers(points);
        let sub: Vec<Point3> = rest.iter().map(|i| points[*i]).collect();
        let sub_sigma = pick(&mut rest.iter().copied());
        let det = F::fit(
            &sub,
            sub_sigma.as_deref(),
            FitOptions { robust: RobustLossOption(settings.robust), noise },
        )
        .map_err(fit_err)?;
        let (rejected, threshold_mm) = stray(set, &gross, &rest, det.rejected(), sigma_i, settings)?;
        (rejected, threshold_mm, Some(det))
    };
    // A mask, not a search of the rejections per point: a big scan's few
    // hundred stray points would cost N × hundreds of comparisons.
    let mut is_rejected = vec![false; points.len()];
    for (i, _) in &rejected {
        is_rejected[*i] = true;
    }
    let kept_idx: Vec<usize> = (0..points.len()).filter(|i| !is_rejected[*i]).collect();
    let kept: Vec<Point3> = kept_idx.iter().map(|i| points[*i]).collect();
    let kept_sigma = pick(&mut kept_idx.iter().copied());
    let plain = FitOptions { robust: RobustLossOption(RobustLoss::None), noise };
    let mut fit = match &robust {
        Some(det) => F::refit(&kept, kept_sigma.as_deref(), plain, det),
        None => F::fit(&kept, kept_sigma.as_deref(), plain),
    }
    .map_err(fit_err)?;
    check_units(set, fit.warnings_mut())?;
    let point_sigma_mm = kept_sigma
        .as_ref()
        .map(|s| [s.iter().copied().fold(f64::INFINITY, f64::min), s.iter().copied().fold(0.0, f64::max)]);
    let t = quality::residual_test(fit.rms(), kept.len(), F::ROWS, F::PARAMS, sigma);
    gate(set, t, fit.rms(), sigma, point_sigma_mm)?;
    fit.scale_covariance(t.covariance_scale);
    // The χ² gate replaces the fits' own "rms above the sensor σ" remark.
    fit.warnings_mut().retain(|w| !matches!(w, FitWarning::ResidualAboveSensor { .. }));
    Ok((Gated { fit, rejected, threshold_mm, point_sigma_mm }, t))
}

fn features_of(
    circle: &CircleFit,
    align: &PointGroup,
    cyl: &CylinderFit,
    tip: Option<&PointGroup>,
    roll: Option<&PointGroup>,
) -> Features {
    Features {
        flange_center: circle.center,
        flange_normal: circle.normal.into_inner(),
        align: align.mean,
        axis_point: cyl.axis_point,
        axis_dir: cyl.axis_direction.into_inner(),
        tip: tip.map(|t| t.mean),
        roll: roll.map(|r| r.mean),
    }
}

/// Perturb the features by `d` (layout: circle c_u,c_v,c_n,t_u,t_v; align
/// xyz; cylinder t_u,t_v,s_u,s_v; tip xyz; roll xyz).
fn perturb(f: &Features, circle: &CircleFit, cyl: &CylinderFit, d: &[f64]) -> Features {
    let (u, v) = (circle.u, circle.v);
    let n = circle.normal.into_inner();
    let mut g = *f;
    g.flange_center = f.flange_center + u * d[0] + v * d[1] + n * d[2];
    g.flange_normal = (f.flange_normal + u * d[3] + v * d[4]).normalize();
    g.align = f.align + Vector3::new(d[5], d[6], d[7]);
    let cu = Vector3::from(cyl.covariance.basis_u);
    let cv = Vector3::from(cyl.covariance.basis_v);
    g.axis_dir = (f.axis_dir + cu * d[8] + cv * d[9]).normalize();
    g.axis_point = f.axis_point + cu * d[10] + cv * d[11];
    let mut k = 12;
    if let Some(t) = f.tip {
        g.tip = Some(t + Vector3::new(d[k], d[k + 1], d[k + 2]));
        k += 3;
    }
    if let Some(r) = f.roll {
        g.roll = Some(r + Vector3::new(d[k], d[k + 1], d[k + 2]));
    }
    g
}

/// Run a calibration.
///
/// # Errors
/// A fit fails, a point set is inconsistent, the geometry is implausible,
/// the nominal is unusable, or the identification fails.
pub fn calibrate(
    m: &MeasurementSet<'_>,
    nominal: &ToolData,
    settings: &CalibrationSettings,
) -> Result<Calibration, CalibrationError> {
    let nominal_iso = nominal
        .tframe
        .to_iso()
        .ok_or_else(|| CalibrationError::Nominal("tframe.rot is zero or not finite".into()))?;
    if nominal.tframe.rot.norm_error() > 1e-3 {
        return Err(CalibrationError::Nominal(format!(
            "tframe.rot is not normalised (|‖q‖−1| = {:.2e}); fix the nominal before calibrating against it",
            nominal.tframe.rot.norm_error()
        )));
    }
    let quality = |set: &str, reason: String| CalibrationError::Quality { set: set.into(), reason };
    for (set, n, min) in [
        ("flange_circle", m.flange_circle.len(), quality::MIN_CIRCLE_POINTS),
        ("barrel_cylinder", m.barrel_cylinder.len(), quality::MIN_CYLINDER_POINTS),
        ("flange_x_point", m.flange_x_points.len(), quality::MIN_REPEATS),
        ("tool_tip", m.tool_tip.map_or(quality::MIN_REPEATS, <[Point3]>::len), quality::MIN_REPEATS),
        ("tool_roll_point", m.tool_roll.map_or(quality::MIN_REPEATS, <[Point3]>::len), quality::MIN_REPEATS),
    ] {
        if n < min {
            return Err(quality(
                set,
                format!(
                    "{n} point(s); the calibration needs at least {min} (docs/CALIBRATION.md: fewer cannot show a \
                     stray point, and the uncertainty they leave is larger than the tool frame can take)"
                ),
            ));
        }
    }
    let (circle_g, circle_test) = gated::<CircleFit>(m.flange_circle, m.sigma.flange_circle, settings)?;
    let (cyl_g, cyl_test) = gated::<CylinderFit>(m.barrel_cylinder, m.sigma.barrel_cylinder, settings)?;
    let (circle, cyl) = (circle_g.fit.clone(), cyl_g.fit.clone());
    let align = group("flange_x_point", m.flange_x_points, m.sigma.flange_x_points, settings)?;
    let tip = m.tool_tip.map(|t| group("tool_tip", t, m.sigma.tool_tip, settings)).transpose()?;
    let roll = m.tool_roll.map(|r| group("tool_roll_point", r, m.sigma.tool_roll, settings)).transpose()?;
    let f = features_of(&circle, &align, &cyl, tip.as_ref(), roll.as_ref());
    let meas = measure(&f, &nominal_iso, settings)?;

    // Identification.
    let mut problem =
        IdentifyProblem::new(Frame::from_iso(&nominal_iso), vec![Frame::from_iso(&meas.flange_from_tool)]);
    problem.observable = meas.observable;
    let (tool_error, method_report) = match &settings.method {
        Method::Lm => {
            let r = identify::solve_lm(&problem)?;
            (
                r.error,
                serde_json::json!({"iterations": r.iterations, "residual_position_mm": r.residual_position_mm, "residual_rotation_rad": r.residual_rotation_rad}),
            )
        }
        Method::Linear(ls) => {
            let r = identify::solve_linear(&problem, ls)?;
            (
                r.error,
                serde_json::json!({"rmse_trace": r.rmse_trace, "condition_raw": r.condition_raw, "condition_normalized": r.condition_normalized, "normalized": ls.normalize}),
            )
        }
        Method::Ga(gs) => {
            let r = identify::solve_ga(&problem, gs, |_, _| {})?;
            let trace: Vec<f64> =
                r.runs.first().map(|x| x.trace.iter().map(|t| t.best).collect()).unwrap_or_default();
            (
                r.error,
                serde_json::json!({"fitness": r.fitness, "norm": r.norm, "seed": gs.ga.seed, "population": gs.ga.population, "generations": gs.ga.generations, "weights": [gs.weights.0, gs.weights.1], "runs": gs.runs, "best_fitness_trace": trace}),
            )
        }
    };

    // Covariance propagation (closed form through the same construction).
    let k = 12 + if tip.is_some() { 3 } else { 0 } + if roll.is_some() { 3 } else { 0 };
    let mut sigma = DMatrix::<f64>::zeros(k, k);
    for i in 0..5 {
        for j in 0..5 {
            sigma[(i, j)] = circle.covariance.matrix[i][j];
        }
    }
    for i in 0..3 {
        sigma[(5 + i, 5 + i)] = align.sigma_of_mean_mm.powi(2);
    }
    for i in 0..4 {
        for j in 0..4 {
            sigma[(8 + i, 8 + j)] = cyl.covariance.matrix[i][j];
        }
    }
    let mut off = 12;
    for g in [tip.as_ref(), roll.as_ref()].into_iter().flatten() {
        for i in 0..3 {
            sigma[(off + i, off + i)] = g.sigma_of_mean_mm.powi(2);
        }
        off += 3;
    }
    let mut jac = DMatrix::<f64>::zeros(6, k);
    for c in 0..k {
        let h = 1e-5;
        let mut d = vec![0.0; k];
        d[c] = h;
        let plus = measure(&perturb(&f, &circle, &cyl, &d), &nominal_iso, settings)?;
        d[c] = -h;
        let minus = measure(&perturb(&f, &circle, &cyl, &d), &nominal_iso, settings)?;
        let gp = ToolError::between(&nominal_iso, &plus.flange_from_tool).to_array();
        let gm = ToolError::between(&nominal_iso, &minus.flange_from_tool).to_array();
        for r in 0..6 {
            jac[(r, c)] = if meas.observable[r] { (gp[r] - gm[r]) / (2.0 * h) } else { 0.0 };
        }
    }
    let cov = &jac * sigma * jac.transpose();
    let covariance: [[f64; 6]; 6] = std::array::from_fn(|i| std::array::from_fn(|j| cov[(i, j)]));
    let stddev: [Option<f64>; 6] =
        std::array::from_fn(|i| meas.observable[i].then(|| cov[(i, i)].max(0.0).sqrt()));
    let lever = nominal_iso.translation.vector.norm().max(1.0);
    let obs: Vec<usize> = (0..6).filter(|i| meas.observable[*i]).collect();
    let scaled = DMatrix::from_fn(obs.len(), obs.len(), |i, j| {
        let s = |k: usize| if k < 3 { 1.0 } else { lever };
        cov[(obs[i], obs[j])] * s(obs[i]) * s(obs[j])
    });
    let eig = scaled.symmetric_eigenvalues();
    let condition = (eig.max() / eig.min().max(f64::MIN_POSITIVE)).sqrt();

    let calibrated = tool_error.apply_iso(&nominal_iso);
    let tooldata =
        ToolData { robhold: nominal.robhold, tframe: Pose::from_iso(&calibrated), tload: nominal.tload };
    let (dp, dr) = tool_error.magnitudes();
    let within_bounds = dp <= settings.bounds.position_mm && dr.to_degrees() <= settings.bounds.angle_deg;

    let mut warnings: Vec<String> = Vec::new();
    for (set, ws) in [("flange_circle", &circle.warnings), ("barrel_cylinder", &cyl.warnings)] {
        for w in ws {
            warnings.push(format!("{set}: {w}"));
        }
    }
    for (set, g) in [
        ("flange_circle", (&circle_g.rejected, circle_g.threshold_mm)),
        ("barrel_cylinder", (&cyl_g.rejected, cyl_g.threshold_mm)),
    ] {
        let (rejected, threshold_mm) = g;
        if !rejected.is_empty() {
            warnings.push(format!(
                "{set}: {} stray point(s) rejected (points {:?}, residuals up to {:.3} mm; threshold {:.3} mm)",
                rejected.len(),
                rejected.iter().map(|(i, _)| i + 1).collect::<Vec<_>>(),
                rejected.iter().fold(0.0f64, |m, (_, r)| m.max(r.abs())),
                threshold_mm
            ));
        }
    }
    for (set, t) in [("flange_circle", &circle_test), ("barrel_cylinder", &cyl_test)] {
        if t.dof > 0 && t.chi2 < t.lower {
            warnings.push(format!(
                "{set}: residuals are {:.2}× the declared σ {} mm (χ² {:.0} on {} dof, below {:.0}): is σ declared too large? \
                 The reported uncertainty is then conservative",
                t.ratio, settings.sigma_mm, t.chi2, t.dof, t.lower
            ));
        }
    }
    let circle_summary = circle_g.summary(FitSummary::circle(&circle));
    let cyl_summary = cyl_g.summary(FitSummary::cylinder(&cyl));
    for (i, name) in DOF_NAMES.iter().enumerate() {
        if !meas.observable[i] {
            let why = if i == 2 {
                "no tip digitized (tool_tip.csv): the offset along the tool axis is kept nominal"
            } else {
                "no roll feature digitized (tool_roll_point.csv): the roll about the tool axis is kept nominal"
            };
            warnings.push(format!("{name} not observable: {why}"));
        }
    }
    if !within_bounds {
        warnings.push(format!(
            "the change from nominal ({dp:.3} mm, {:.3}°) exceeds the bounds ({} mm, {}°): check the nominal and the \
             measurement; write-back needs an explicit override",
            dr.to_degrees(),
            settings.bounds.position_mm,
            settings.bounds.angle_deg
        ));
    }
    Ok(Calibration {
        tool_error,
        observable: meas.observable,
        stddev,
        covariance,
        condition,
        tooldata,
        nominal: *nominal,
        flange_from_tool_measured: meas.flange_from_tool,
        flange_from_tool: calibrated,
        vision_from_flange: meas.vision_from_flange,
        method: settings.method.name().into(),
        method_report,
        flange_fit: FitSummary { residual_test: Some(circle_test), ..circle_summary },
        barrel_fit: FitSummary { residual_test: Some(cyl_test), ..cyl_summary },
        alignment: align,
        tip,
        roll,
        within_bounds,
        change: (dp, dr.to_degrees()),
        warnings,
    })
}

/// `base_from_vision = base_from_flange · (vision_from_flange)⁻¹` (Eq. 3.15
/// rearranged): registers the digitizer to the robot base from one pose.
#[must_use]
pub fn base_from_vision(base_from_flange: &Iso3, vision_from_flange: &Iso3) -> Iso3 {
    base_from_flange * vision_from_flange.inverse()
}
