//! The motion system (rws.md §3): mechanical units, robtarget and
//! jointtarget through the IRB 4400/60 kinematics, the TCP calibration
//! service.

use super::*;

impl Controller {
    /// tool0 in the base frame, from the joints through the IRB 4400/60
    /// kinematics ([`crate::kinematics`]).
    #[must_use]
    pub fn base_from_flange(&self) -> Iso3 {
        self.arm.base_from_flange(&self.joints)
    }

    /// The joint angles, radians.
    #[must_use]
    pub fn joints(&self) -> Joints {
        self.joints
    }

    /// Put the robot at joint angles `q` (radians), as a finished move would.
    ///
    /// # Errors
    /// An angle outside the working range, or not finite.
    pub fn set_joints(&mut self, q: Joints) -> Result<(), KinematicsError> {
        self.arm.check_limits(&q)?;
        self.joints = q;
        Ok(())
    }

    /// Move tool0 to `base_from_flange`, choosing the joint solution nearest
    /// to the current joints (what a linear move ends in); returns it.
    ///
    /// # Errors
    /// Out of reach or outside the working range.
    pub fn move_flange_to(&mut self, base_from_flange: &Iso3) -> Result<Joints, KinematicsError> {
        let q = self.arm.nearest(base_from_flange, &self.joints)?;
        self.joints = q;
        Ok(q)
    }

    /// The current value of the data `name` of record type `R` (tooldata, wobjdata).
    pub(super) fn record<R: Record>(&self, name: &str) -> Option<R> {
        let s = self.symbols.iter().find(|s| s.name.eq_ignore_ascii_case(name) && s.type_name == R::TYPE)?;
        R::parse(&s.value).ok()
    }

    /// The cell has one mechanical unit, `ROB_1`.
    pub(super) fn check_mechunit(&self, req: &Request, unit: &str) -> Option<Response> {
        (unit != "ROB_1").then(|| {
            self.error(
                req,
                400,
                code::NO_SUCH_MECHUNIT,
                &format!("rws_motion.cpp[88] no mechanical unit {unit}"),
            )
        })
    }

    /// `GET /rw/motionsystem/mechunits/{unit}?resource=static|dynamic` (rws.md §3.3).
    pub(super) fn mechunit(&self, req: &Request, unit: &str) -> Response {
        if let Some(r) = self.check_mechunit(req, unit) {
            return r;
        }
        let fields: Vec<(&str, String)> = match req.query("resource") {
            Some("static") => vec![
                ("task-name", "T_ROB1".into()),
                ("is-integrated-unit", "".into()),
                ("has-integrated-unit", "".into()),
                ("type", "TCPRobot".into()),
                ("axes", "6".into()),
                ("axes-total", "6".into()),
            ],
            Some("dynamic") | None => vec![
                ("tool-name", "tool0".into()),
                ("wobj-name", "wobj0".into()),
                ("payload-name", "load0".into()),
                ("total-payload-name", "load0".into()),
                ("status", "Activated".into()),
                ("jog-mode", "Linear".into()),
                ("mode", "Activated".into()),
                ("coord-system", "Base".into()),
            ],
            Some(other) => {
                return self.error(
                    req,
                    400,
                    code::INVALIDARG,
                    &format!("rws_motion.cpp[60] resource {other:?}"),
                )
            }
        };
        self.state(req, "motionsystem", &[("ms-mechunit", "ROB_1", fields)])
    }

    pub(super) fn robtarget(&self, req: &Request, unit: &str) -> Response {
        if let Some(r) = self.check_mechunit(req, unit) {
            return r;
        }
        let tool = req.query("tool").unwrap_or("tool0");
        let Some(t) = self.record::<ToolData>(tool) else {
            return self.error(
                req,
                400,
                code::TOOL_ERROR,
                &format!("rws_motion.cpp[95] unknown tool {tool}"),
            );
        };
        let wobj_name = req.query("wobj").unwrap_or("wobj0");
        let Some(w) = self.record::<WobjData>(wobj_name) else {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_motion.cpp[99] unknown wobj {wobj_name}"),
            );
        };
        if !t.robhold || w.robhold || !w.ufprog || !w.ufmec.is_empty() {
            // A stationary tool or a user frame moved by a mechanical unit
            // needs a second unit this cell does not have.
            return self.error(
                req,
                400,
                code::TOOL_ERROR,
                &format!("rws_motion.cpp[101] {tool} with {wobj_name}: only robot-held tools and fixed work objects are simulated"),
            );
        }
        let (Some(base_from_tcp), Some(world_from_wobj)) = (
            t.tframe.to_iso().map(|tf| {
                // A controller that read the quaternion conjugated (the
                // convention error toolcal's TCP check exists for).
                let tf = if self.misread_tframe {
                    Iso3::from_parts(tf.translation, tf.rotation.inverse())
                } else {
                    tf
                };
                self.base_from_flange() * tf
            }),
            w.uframe.to_iso().zip(w.oframe.to_iso()).map(|(u, o)| u * o),
        ) else {
            return self.error(
                req,
                400,
                code::TOOL_ERROR,
                "rws_motion.cpp[104] tool or wobj orientation unusable",
            );
        };
        // `Word` is the documented spelling of World; `World` is a 400 as on
        // RW 6.16 (rws.md §3.1).
        let pose = match req.query("coordinate").unwrap_or("Base") {
            "Base" => base_from_tcp,
            "Word" => self.world_from_base * base_from_tcp,
            "Wobj" => world_from_wobj.inverse() * self.world_from_base * base_from_tcp,
            "Tool" => Iso3::identity(),
            other => {
                return self.error(
                    req,
                    400,
                    code::INVALIDARG,
                    &format!("rws_motion.cpp[110] invalid coordinate {other}"),
                )
            }
        };
        let q = AbbQuaternion::from_unit_quat(&pose.rotation).0;
        let p = pose.translation.vector;
        let mut fields: Vec<(&str, String)> = vec![("x", num(p.x)), ("y", num(p.y)), ("z", num(p.z))];
        for (k, n) in ["q1", "q2", "q3", "q4"].iter().enumerate() {
            fields.push((n, num(q[k])));
        }
        let cf = self.arm.confdata(&self.joints);
        for (k, n) in ["cf1", "cf4", "cf6", "cfx"].iter().enumerate() {
            fields.push((n, cf[k].to_string()));
        }
        for n in ["eax_a", "eax_b", "eax_c", "eax_d", "eax_e", "eax_f"] {
            fields.push((n, "9E+09".into()));
        }
        self.state(req, "motionsystem", &[("ms-robtargets", "ROB_1", fields)])
    }

    pub(super) fn jointtarget(&self, req: &Request, unit: &str) -> Response {
        if let Some(r) = self.check_mechunit(req, unit) {
            return r;
        }
        let mut fields: Vec<(&str, String)> = Vec::new();
        for (k, n) in ["rax_1", "rax_2", "rax_3", "rax_4", "rax_5", "rax_6"].iter().enumerate() {
            fields.push((n, num(self.joints[k].to_degrees())));
        }
        for n in ["eax_a", "eax_b", "eax_c", "eax_d", "eax_e", "eax_f"] {
            fields.push((n, "9E+09".into()));
        }
        self.state(req, "motionsystem", &[("ms-jointtarget", "ROB_1", fields)])
    }

    /// The controller's TCP calibration service (rws.md §3.3,
    /// rapid-tooldata.md §10.1): `method=TCP`, `type=POSE`, `tolerance`,
    /// `point1..point10` as flange poses `[x,y,z,q1,q2,q3,q4]`. Solved its own
    /// way — pairwise differences `(R_i − R_j) t = P_j − P_i`, which eliminate
    /// the fixed point — so that it cross-checks toolcal's pivot solver
    /// rather than repeating it.
    pub(super) fn calib_tcp(&self, req: &Request) -> Response {
        use nalgebra::{DMatrix, DVector};
        if req.form("method") != Some("TCP") || req.form("type") != Some("POSE") {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                "rws_calib.cpp[40] method=TCP and type=POSE are required",
            );
        }
        let Some(tol) = req.form("tolerance").and_then(|t| t.parse::<f64>().ok()) else {
            return self.error(req, 400, code::INVALIDARG, "rws_calib.cpp[44] tolerance is required");
        };
        let mut poses = Vec::new();
        for k in 1..=10 {
            let Some(p) = req.form(&format!("point{k}")) else { continue };
            let pose = crate::rapid::parse_value(p).ok().and_then(|v| match v.kind {
                crate::rapid::ValueKind::Agg(items) if items.len() == 7 => {
                    let n: Vec<f64> = items
                        .iter()
                        .filter_map(
                            |i| if let crate::rapid::ValueKind::Num(x) = i.kind { Some(x) } else { None },
                        )
                        .collect();
                    let q = AbbQuaternion([n.get(3)?.to_owned(), *n.get(4)?, *n.get(5)?, *n.get(6)?])
                        .to_unit_quat()?;
                    (n.len() == 7)
                        .then(|| Iso3::from_parts(crate::math::Vector3::new(n[0], n[1], n[2]).into(), q))
                }
                _ => None,
            });
            match pose {
                Some(p) => poses.push(p),
                None => {
                    return self.error(
                        req,
                        400,
                        code::INVALIDARG,
                        &format!("rws_calib.cpp[60] point{k} is not [x,y,z,q1,q2,q3,q4]"),
                    )
                }
            }
        }
        if poses.len() < 4 {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_calib.cpp[70] {} points; at least 4 are needed", poses.len()),
            );
        }
        let pairs: Vec<(usize, usize)> =
            (0..poses.len()).flat_map(|i| (i + 1..poses.len()).map(move |j| (i, j))).collect();
        let mut a = DMatrix::<f64>::zeros(3 * pairs.len(), 3);
        let mut b = DVector::<f64>::zeros(3 * pairs.len());
        for (row, (i, j)) in pairs.iter().enumerate() {
            let d = poses[*i].rotation.to_rotation_matrix().matrix()
                - poses[*j].rotation.to_rotation_matrix().matrix();
            let rhs = poses[*j].translation.vector - poses[*i].translation.vector;
            for r in 0..3 {
                for c in 0..3 {
                    a[(3 * row + r, c)] = d[(r, c)];
                }
                b[3 * row + r] = rhs[r];
            }
        }
        let Ok(t) = a.svd(true, true).solve(&b, 1e-9) else {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                "rws_calib.cpp[80] the poses do not determine the TCP",
            );
        };
        let tcp = crate::math::Point3::new(t[0], t[1], t[2]);
        let tips: Vec<crate::math::Point3> = poses.iter().map(|p| p * tcp).collect();
        let mean = tips.iter().fold(crate::math::Vector3::zeros(), |s, p| s + p.coords) / tips.len() as f64;
        let errs: Vec<f64> = tips.iter().map(|p| (p.coords - mean).norm()).collect();
        let max = errs.iter().copied().fold(0.0, f64::max);
        if max > tol {
            return self.error(
                req,
                400,
                code::INVALIDARG,
                &format!("rws_calib.cpp[90] max error {max:.3} mm above the tolerance {tol}"),
            );
        }
        let min = errs.iter().copied().fold(f64::INFINITY, f64::min);
        let avg = errs.iter().sum::<f64>() / errs.len() as f64;
        self.state(
            req,
            "rapid",
            &[(
                "rap-calib-tcp",
                "tcp",
                vec![
                    ("x", num(t[0])),
                    ("y", num(t[1])),
                    ("z", num(t[2])),
                    ("max-err", num(max)),
                    ("min-err", num(min)),
                    ("mean-err", num(avg)),
                ],
            )],
        )
    }
}
