//! Multi-pose TCP: the FlexPendant's "TCP (default orient)", "TCP & Z" and
//! "TCP & Z,X" methods (ABB `MToolTCPCalib` / `MToolRotCalib`,
//! rapid-tooldata.md §10).
//!
//! Pure. From N ≥ 4 flange poses `base_from_flange_i` (tool0, as the
//! controller reports them) with the tool tip on one fixed point, solve
//! `R_i t + P_i = p` for the TCP `t` (flange frame) and the point `p` (base)
//! in least squares (`[R_i  −I][t; p] = −P_i`, by SVD). Optional elongator
//! poses give the tool z (and x) direction: in a `z` pose the fixed point
//! lies on the tool's +z axis, in an `x` pose on its +x axis.

use crate::math::{
    angle_between, rotation_from_axes, Iso3, Point3, PoseXyzEulerDeg, Rot3, UnitQuat, Vector3,
};
use nalgebra::{DMatrix, DVector};
use serde::Serialize;

/// What a pose is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum PoseKind {
    /// TCP on the fixed point.
    Tcp,
    /// The fixed point on the tool's +z axis (elongator).
    Z,
    /// The fixed point on the tool's +x axis.
    X,
}

/// One recorded flange pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PivotPose {
    /// Flange pose in the robot base frame.
    pub base_from_flange: Iso3,
    /// Its role.
    pub kind: PoseKind,
    /// 1-based line in the input file.
    pub line: usize,
}

/// Errors of the pivot calibration.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum PivotError {
    /// A line of the pose file is malformed.
    #[error("line {line}: {reason}")]
    Parse {
        /// 1-based line.
        line: usize,
        /// Why.
        reason: String,
    },
    /// Fewer than 4 TCP poses.
    #[error("need at least 4 TCP poses, got {got}")]
    TooFewPoses {
        /// How many.
        got: usize,
    },
    /// The poses do not determine the TCP.
    #[error("the poses do not determine the TCP: {0}")]
    Degenerate(String),
}

/// Parse a pose file: one pose per line, `X,Y,Z,EZ,EY,EX` (mm, degrees) or
/// `x,y,z,q1,q2,q3,q4`, separated by commas or white space, optionally
/// preceded by a tag `tcp`, `z` or `x`; `#` comments.
///
/// # Errors
/// The first malformed line, by number.
pub fn parse_poses(text: &str) -> Result<Vec<PivotPose>, PivotError> {
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = i + 1;
        let content = raw.split('#').next().unwrap_or("").trim();
        if content.is_empty() {
            continue;
        }
        let mut fields: Vec<&str> = content.split([',', ' ', '\t', ';']).filter(|f| !f.is_empty()).collect();
        let kind = match fields.first().map(|f| f.to_ascii_lowercase()) {
            Some(t) if t == "tcp" => Some(PoseKind::Tcp),
            Some(t) if t == "z" => Some(PoseKind::Z),
            Some(t) if t == "x" => Some(PoseKind::X),
            _ => None,
        };
        if kind.is_some() {
            fields.remove(0);
        }
        let vals: Vec<f64> = fields
            .iter()
            .enumerate()
            .map(|(k, f)| {
                f.parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| PivotError::Parse {
                    line,
                    reason: format!(
                        "field {} {:?} is not a finite number",
                        k + 1,
                        f.chars().take(30).collect::<String>()
                    ),
                })
            })
            .collect::<Result<_, _>>()?;
        let iso = match vals.len() {
            6 => {
                PoseXyzEulerDeg { xyz_mm: [vals[0], vals[1], vals[2]], ezyx_deg: [vals[3], vals[4], vals[5]] }
                    .to_iso()
            }
            7 => {
                let q = crate::math::AbbQuaternion([vals[3], vals[4], vals[5], vals[6]]);
                if (q.norm() - 1.0).abs() > 1e-3 {
                    return Err(PivotError::Parse {
                        line,
                        reason: format!("quaternion norm {:.6} is not 1", q.norm()),
                    });
                }
                let uq: UnitQuat = q.to_unit_quat().expect("norm checked");
                Iso3::from_parts(Vector3::new(vals[0], vals[1], vals[2]).into(), uq)
            }
            n => {
                return Err(PivotError::Parse {
                    line,
                    reason: format!("expected 6 values (X,Y,Z,EZ,EY,EX) or 7 (x,y,z,q1..q4), found {n}"),
                })
            }
        };
        out.push(PivotPose { base_from_flange: iso, kind: kind.unwrap_or(PoseKind::Tcp), line });
    }
    Ok(out)
}

/// Result of the pivot calibration.
#[derive(Debug, Clone, Serialize)]
pub struct PivotResult {
    /// TCP in the flange frame, mm (`tframe.trans`).
    pub tcp_in_flange: Vector3,
    /// The fixed point in the base frame, mm.
    pub point_in_base: Point3,
    /// Distance of each TCP pose's tip from the fixed point, mm.
    pub errors_mm: Vec<f64>,
    /// Largest, smallest and mean of `errors_mm` (as the FlexPendant reports).
    pub max_error_mm: f64,
    /// See `max_error_mm`.
    pub min_error_mm: f64,
    /// See `max_error_mm`.
    pub mean_error_mm: f64,
    /// 1σ of the TCP components, mm (σ̂ from the residuals).
    pub tcp_stddev_mm: [f64; 3],
    /// Largest angle between two TCP poses' orientations, degrees.
    pub orientation_spread_deg: f64,
    /// Tool orientation in the flange frame (`tframe.rot`), when z poses exist.
    pub tool_rotation: Option<Rot3>,
    /// Warnings.
    pub warnings: Vec<String>,
}

/// Solve the multi-pose TCP.
///
/// # Errors
/// Fewer than 4 TCP poses or a degenerate pose set.
pub fn solve_pivot(poses: &[PivotPose]) -> Result<PivotResult, PivotError> {
    let tcp: Vec<&PivotPose> = poses.iter().filter(|p| p.kind == PoseKind::Tcp).collect();
    if tcp.len() < 4 {
        return Err(PivotError::TooFewPoses { got: tcp.len() });
    }
    let n = tcp.len();
    let mut a = DMatrix::<f64>::zeros(3 * n, 6);
    let mut b = DVector::<f64>::zeros(3 * n);
    for (i, p) in tcp.iter().enumerate() {
        let r = p.base_from_flange.rotation.to_rotation_matrix();
        let t = p.base_from_flange.translation.vector;
        for row in 0..3 {
            for col in 0..3 {
                a[(3 * i + row, col)] = r[(row, col)];
            }
            a[(3 * i + row, 3 + row)] = -1.0;
            b[3 * i + row] = -t[row];
        }
    }
    let mut spread: f64 = 0.0;
    for i in 0..n {
        for j in i + 1..n {
            spread = spread.max(tcp[i].base_from_flange.rotation.angle_to(&tcp[j].base_from_flange.rotation));
        }
    }
    let svd = a.clone().svd(true, true);
    let s = &svd.singular_values;
    let (smax, smin) = (s.max(), s.min());
    if smin < 1e-6 * smax {
        return Err(PivotError::Degenerate(format!(
            "the orientations span too little (largest angle between poses {:.2}°, or all rotations about one axis): \
             singular value ratio {:.1e}; reorient the tool about at least two different axes",
            spread.to_degrees(),
            smin / smax
        )));
    }
    let x = svd.solve(&b, 1e-12).expect("U and V computed");
    let t = Vector3::new(x[0], x[1], x[2]);
    let p = Point3::new(x[3], x[4], x[5]);
    let errors: Vec<f64> = tcp.iter().map(|q| (q.base_from_flange * Point3::from(t) - p).norm()).collect();
    let res = &a * &x - &b;
    let dof = (3 * n).saturating_sub(6).max(1) as f64;
    let sigma2 = res.norm_squared() / dof;
    let cov = (a.transpose() * &a).try_inverse().map(|m| m * sigma2).unwrap_or_else(|| DMatrix::zeros(6, 6));
    let mut warnings = Vec::new();
    if spread.to_degrees() < 15.0 {
        warnings.push(format!(
            "the TCP poses differ by at most {:.1}° in orientation (< 15°): the TCP is poorly determined",
            spread.to_degrees()
        ));
    }
    let dir_to_point = |kind: PoseKind| -> Option<Vector3> {
        let v: Vec<Vector3> = poses
            .iter()
            .filter(|q| q.kind == kind)
            .map(|q| (q.base_from_flange.inverse() * p).coords - t)
            .collect();
        if v.is_empty() {
            return None;
        }
        Some(v.iter().fold(Vector3::zeros(), |s, d| s + d.normalize()).normalize())
    };
    let tool_rotation = dir_to_point(PoseKind::Z).map(|z| {
        let x_hint = dir_to_point(PoseKind::X).unwrap_or_else(Vector3::x);
        let mut x = x_hint - z * z.dot(&x_hint);
        if x.norm() < 1e-6 {
            x = Vector3::y() - z * z.y;
        }
        let x = x.normalize();
        if dir_to_point(PoseKind::X).is_some() && angle_between(&x_hint, &x).to_degrees() > 10.0 {
            warnings.push("the x elongator direction is more than 10° from perpendicular to z".into());
        }
        rotation_from_axes(&x, &z.cross(&x), &z)
    });
    Ok(PivotResult {
        tcp_in_flange: t,
        point_in_base: p,
        max_error_mm: errors.iter().copied().fold(0.0, f64::max),
        min_error_mm: errors.iter().copied().fold(f64::INFINITY, f64::min),
        mean_error_mm: errors.iter().sum::<f64>() / n as f64,
        errors_mm: errors,
        tcp_stddev_mm: [
            cov[(0, 0)].max(0.0).sqrt(),
            cov[(1, 1)].max(0.0).sqrt(),
            cov[(2, 2)].max(0.0).sqrt(),
        ],
        orientation_spread_deg: spread.to_degrees(),
        tool_rotation,
        warnings,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::math::rotation_from_euler_zyx_deg;

    fn poses_for(t: Vector3, p: Point3, orientations: &[[f64; 3]]) -> Vec<PivotPose> {
        orientations
            .iter()
            .enumerate()
            .map(|(i, e)| {
                let r = rotation_from_euler_zyx_deg(e[0], e[1], e[2]);
                let trans = p.coords - r * t;
                PivotPose {
                    base_from_flange: crate::math::iso_from_parts(&r, &trans),
                    kind: PoseKind::Tcp,
                    line: i + 1,
                }
            })
            .collect()
    }

    #[test]
    fn recovers_a_known_tcp() {
        let t = Vector3::new(1.2, -3.4, 370.5);
        let p = Point3::new(1200.0, 50.0, 800.0);
        let poses = poses_for(
            t,
            p,
            &[[0.0, 90.0, 0.0], [30.0, 80.0, 10.0], [-25.0, 100.0, -15.0], [10.0, 70.0, 40.0]],
        );
        let r = solve_pivot(&poses).unwrap();
        assert!((r.tcp_in_flange - t).norm() < 1e-9 && (r.point_in_base - p).norm() < 1e-9);
        assert!(r.max_error_mm < 1e-9);
        assert!(r.warnings.is_empty());
    }

    #[test]
    fn degenerate_and_small_spread() {
        let t = Vector3::new(0.0, 0.0, 200.0);
        let p = Point3::new(1000.0, 0.0, 500.0);
        // All rotations about the base z axis only: the TCP z is undetermined.
        let same_axis =
            poses_for(t, p, &[[0.0, 0.0, 0.0], [30.0, 0.0, 0.0], [60.0, 0.0, 0.0], [90.0, 0.0, 0.0]]);
        assert!(matches!(solve_pivot(&same_axis), Err(PivotError::Degenerate(_))));
        let small =
            poses_for(t, p, &[[0.0, 90.0, 0.0], [3.0, 91.0, 0.0], [-2.0, 89.0, 2.0], [1.0, 90.0, -3.0]]);
        let r = solve_pivot(&small).unwrap();
        assert!(r.warnings.iter().any(|w| w.contains("15°")));
        assert!(matches!(solve_pivot(&small[..3]), Err(PivotError::TooFewPoses { got: 3 })));
    }

    #[test]
    fn parse_formats_and_errors() {
        let p = parse_poses(
            "# poses\n1150.8,28.7,1324.9,0,90,0\ntcp 1 2 3 1 0 0 0\nz 1 2 3 0.7071068 0 0.7071068 0\n",
        )
        .unwrap();
        assert_eq!(p.len(), 3);
        assert_eq!(p[2].kind, PoseKind::Z);
        assert!(matches!(parse_poses("1,2,3,4,5\n"), Err(PivotError::Parse { line: 1, .. })));
        assert!(matches!(parse_poses("\n1,2,3,4,5,x\n"), Err(PivotError::Parse { line: 2, .. })));
        assert!(matches!(parse_poses("1 2 3 2 0 0 0\n"), Err(PivotError::Parse { .. })));
    }
}
