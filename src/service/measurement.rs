//! A measurement set from named bytes: `measurement.toml` and the digitizer
//! exports it names (thesis §6.1-6.2: flange rim, flange x mark, barrel,
//! optional tip and roll feature).
//!
//! Pure: the caller supplies the bytes (a directory on disk, the
//! attachments of a session log, an upload through the API, the virtual
//! cell of `toolcal demo`), so every source is parsed and digested alike.

use super::SessionError;
use crate::calibration::CalibrationSettings;
use crate::math::{Iso3, Point3, PoseXyzEulerDeg};
use crate::pointset::{read_points, ColumnMap, Format, ReadOptions, Units};
use serde::Deserialize;
use sha2::{Digest, Sha256};

/// `measurement.toml`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeasurementToml {
    /// Digitizer σ per coordinate, mm.
    pub sigma_mm: Option<f64>,
    /// Stray-point rejection: `none`, `huber[:K]`, `tukey[:C]` (default `tukey:4.685`).
    pub robust: Option<String>,
    /// File names of the point sets.
    #[serde(default)]
    pub files: FilesToml,
    /// The tool measured.
    #[serde(default)]
    pub tool: ToolToml,
    /// The robot while digitizing.
    #[serde(default)]
    pub robot: RobotToml,
    /// Validation bounds.
    #[serde(default)]
    pub bounds: BoundsToml,
}

/// `[files]`: each role's file, a name or a table (`FileEntry`).
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilesToml {
    /// Flange rim points (default `flange_circle.csv`).
    #[serde(default, deserialize_with = "some_file_entry")]
    pub flange_circle: Option<FileEntry>,
    /// Flange x-mark digitizations (default `flange_x_point.csv`).
    #[serde(default, deserialize_with = "some_file_entry")]
    pub flange_x_point: Option<FileEntry>,
    /// Barrel points (default `barrel_cylinder.csv`).
    #[serde(default, deserialize_with = "some_file_entry")]
    pub barrel_cylinder: Option<FileEntry>,
    /// Tip digitizations (default `tool_tip.csv`, optional).
    #[serde(default, deserialize_with = "some_file_entry")]
    pub tool_tip: Option<FileEntry>,
    /// Roll-feature digitizations (default `tool_roll_point.csv`, optional).
    #[serde(default, deserialize_with = "some_file_entry")]
    pub tool_roll_point: Option<FileEntry>,
}

/// One role's file: `"name.csv"`, or
/// `{ path = "...", format = "...", units = "...", select = "GLOB", columns = { x = N, … } }`
/// (every key but `path` optional; `docs/CALIBRATION.md`, "Point files").
#[derive(Debug, Clone, Default, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileEntry {
    /// The file's name in the set.
    pub path: String,
    /// Its format; detected when absent.
    pub format: Option<Format>,
    /// Its units; the file's own statement, else millimetres, when absent.
    pub units: Option<Units>,
    /// Keep only the named points matching this glob.
    pub select: Option<String>,
    /// Column numbers of headerless text.
    pub columns: Option<ColumnMap>,
}

impl FileEntry {
    fn options(&self) -> ReadOptions {
        ReadOptions {
            format: self.format,
            units: self.units,
            select: self.select.clone(),
            columns: self.columns,
        }
    }
}

fn some_file_entry<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Option<FileEntry>, D::Error> {
    file_entry(d).map(Some)
}

/// A file entry from a string (the path) or a table; a table's unknown key
/// is refused by name (an untagged enum would only say "no variant matched").
fn file_entry<'de, D: serde::Deserializer<'de>>(d: D) -> Result<FileEntry, D::Error> {
    struct V;
    impl<'de> serde::de::Visitor<'de> for V {
        type Value = FileEntry;
        fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("a file name, or a table { path = \"...\", format, units, select, columns }")
        }
        fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<FileEntry, E> {
            Ok(FileEntry { path: v.to_string(), ..FileEntry::default() })
        }
        fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<FileEntry, A::Error> {
            FileEntry::deserialize(serde::de::value::MapAccessDeserializer::new(map))
        }
    }
    d.deserialize_any(V)
}

/// `[tool]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ToolToml {
    /// The tooldata's name on the controller.
    pub name: Option<String>,
    /// Nominal tooldata literal.
    pub nominal: Option<String>,
    /// Angle of the roll feature about tool z from tool x, degrees.
    pub roll_point_angle_deg: Option<f64>,
    /// Largest tip distance from the barrel axis, mm.
    pub max_tip_axis_distance_mm: Option<f64>,
    /// Largest barrel-axis deviation from the nominal tool axis, degrees.
    pub max_axis_deviation_deg: Option<f64>,
}

/// `[robot]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotToml {
    /// The flange pose X,Y,Z,EZ,EY,EX (mm, degrees) while digitizing.
    pub flange_pose: Option<Vec<f64>>,
}

/// `[bounds]`.
#[derive(Debug, Clone, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BoundsToml {
    /// Largest TCP change, mm.
    pub position_mm: Option<f64>,
    /// Largest orientation change, degrees.
    pub angle_deg: Option<f64>,
}

/// The roles of the files of a set, in digest order after `measurement.toml`.
const ROLES: [(&str, &str, bool); 5] = [
    ("flange_circle", "flange_circle.csv", true),
    ("flange_x_point", "flange_x_point.csv", true),
    ("barrel_cylinder", "barrel_cylinder.csv", true),
    ("tool_tip", "tool_tip.csv", false),
    ("tool_roll_point", "tool_roll_point.csv", false),
];

/// A parsed measurement set.
#[derive(Debug, Clone)]
pub struct MeasurementSet {
    /// Where it came from (a directory, `session log …`, `virtual cell`).
    pub source: String,
    /// `(name, bytes)` of every input file, in digest order (audit attachments).
    pub files: Vec<(String, Vec<u8>)>,
    /// Flange rim points, vision frame, mm.
    pub flange_circle: Vec<Point3>,
    /// Flange x-mark digitizations.
    pub flange_x: Vec<Point3>,
    /// Barrel points.
    pub barrel: Vec<Point3>,
    /// Tip digitizations, if any (and not ignored).
    pub tip: Option<Vec<Point3>>,
    /// Roll-feature digitizations, if any.
    pub roll: Option<Vec<Point3>>,
    /// Each role's per-point σ, mm, where its file carries one.
    pub sigma: RoleSigmas,
    /// What was read for each role, in role order.
    pub reads: Vec<RoleRead>,
    /// `sha256:` over the names and bytes of `files`.
    pub digest: String,
    /// The settings file (defaults when absent).
    pub config: MeasurementToml,
    /// Non-fatal remarks of the point parser, naming the file.
    pub warnings: Vec<String>,
}

fn text_of(source: &str, name: &str, bytes: &[u8]) -> Result<String, SessionError> {
    String::from_utf8(bytes.to_vec()).map_err(|e| {
        SessionError::Input(format!(
            "{source}/{name}: not UTF-8 text (byte {})",
            e.utf8_error().valid_up_to()
        ))
    })
}

/// Per-point σ of each role, mm (`None`: the file has none; `sigma_mm`
/// applies).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RoleSigmas {
    /// Flange rim.
    pub flange_circle: Option<Vec<f64>>,
    /// Flange x mark.
    pub flange_x: Option<Vec<f64>>,
    /// Barrel.
    pub barrel: Option<Vec<f64>>,
    /// Tip.
    pub tip: Option<Vec<f64>>,
    /// Roll feature.
    pub roll: Option<Vec<f64>>,
}

/// What one role's file gave (for the report and `toolcal points`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RoleRead {
    /// The role (`flange_circle`, …).
    pub role: String,
    /// The file.
    pub file: String,
    /// The format read.
    pub format: Format,
    /// The file's units (converted to mm).
    pub units: Units,
    /// Points kept.
    pub points: usize,
    /// Whether the points carry their own σ.
    pub sigma: bool,
    /// The glob that selected them, if any.
    pub select: Option<String>,
}

/// One role's points and their σ, if the file gave them.
type Role = (Vec<Point3>, Option<Vec<f64>>);

/// A name in `[files]` must be a file of the set itself: no directory, no
/// `..`, nothing absolute (the set is one directory, an upload, or a log's
/// attachments).
fn check_file_name(source: &str, role: &str, name: &str) -> Result<(), SessionError> {
    let bad = name.is_empty()
        || name == "."
        || name == ".."
        || name.contains(['/', '\\', '\0'])
        || name.chars().any(char::is_control)
        || name.starts_with('.');
    if bad {
        return Err(SessionError::Input(format!(
            "{source}/measurement.toml: files.{role} = {name:?} is not a file name of the set (no directories, \
             no leading '.')"
        )));
    }
    Ok(())
}

impl MeasurementSet {
    /// Parse a set: `lookup(name)` gives a file's bytes, `None` when it does
    /// not exist, `Some(Err(why))` when it cannot be read. `no_tip` ignores
    /// the tip digitizations.
    ///
    /// # Errors
    /// A missing required file, unreadable or malformed text (naming the file
    /// and line), an invalid `measurement.toml`.
    pub fn from_files(
        source: &str,
        mut lookup: impl FnMut(&str) -> Option<Result<Vec<u8>, super::files::SetFileError>>,
        no_tip: bool,
    ) -> Result<Self, SessionError> {
        let mut get = |name: &str| -> Result<Option<Vec<u8>>, SessionError> {
            match lookup(name) {
                None => Ok(None),
                Some(Ok(b)) => Ok(Some(b)),
                Some(Err(why)) => Err(SessionError::Input(format!("reading {source}/{name}: {why}"))),
            }
        };
        let mut files = Vec::new();
        let config: MeasurementToml = match get("measurement.toml")? {
            Some(bytes) => {
                let text = text_of(source, "measurement.toml", &bytes)?;
                let c = toml::from_str(&text)
                    .map_err(|e| SessionError::Input(format!("{source}/measurement.toml: {e}")))?;
                files.push(("measurement.toml".to_string(), bytes));
                c
            }
            None => MeasurementToml::default(),
        };
        let f = &config.files;
        let entries = [
            f.flange_circle.as_ref(),
            f.flange_x_point.as_ref(),
            f.barrel_cylinder.as_ref(),
            f.tool_tip.as_ref(),
            f.tool_roll_point.as_ref(),
        ];
        let mut sets: Vec<Option<Role>> = Vec::new();
        let mut warnings = Vec::new();
        let mut reads = Vec::new();
        for ((role, default, required), entry) in ROLES.iter().zip(entries) {
            if *role == "tool_tip" && no_tip {
                sets.push(None);
                continue;
            }
            let name = entry.map_or(*default, |e| e.path.as_str());
            check_file_name(source, role, name)?;
            // One export may serve several roles (`select`): read it once
            // for the log, parse it per role.
            let known = files.iter().find(|(n, _)| n == name).map(|(_, b)| b.clone());
            let bytes = match known.map_or_else(|| get(name), |b| Ok(Some(b)))? {
                Some(b) => b,
                // A file named in measurement.toml must exist, as must the
                // three the calibration cannot do without.
                None if *required || entry.is_some() => {
                    return Err(SessionError::Input(format!(
                        "{source}/{name}: missing ({role} points are {})",
                        if *required { "required" } else { "named in measurement.toml" }
                    )))
                }
                None => {
                    sets.push(None);
                    continue;
                }
            };
            let options = entry.map(FileEntry::options).unwrap_or_default();
            let parsed = read_points(name, &bytes, &options).map_err(|e| {
                SessionError::Input(format!("reading {role} points from {source}/{name}: {e}"))
            })?;
            warnings.extend(parsed.warnings.iter().map(|w| format!("{source}/{name}: {w}")));
            reads.push(RoleRead {
                role: (*role).to_string(),
                file: name.to_string(),
                format: parsed.format,
                units: parsed.units,
                points: parsed.points.len(),
                sigma: parsed.sigma_mm.is_some(),
                select: options.select.clone(),
            });
            if !files.iter().any(|(n, _)| n == name) {
                files.push((name.to_string(), bytes));
            }
            sets.push(Some((parsed.points, parsed.sigma_mm)));
        }
        let mut h = Sha256::new();
        for (name, bytes) in &files {
            h.update((name.len() as u64).to_le_bytes());
            h.update(name.as_bytes());
            h.update((bytes.len() as u64).to_le_bytes());
            h.update(bytes);
        }
        let digest = format!("sha256:{:x}", h.finalize());
        let mut it = sets.into_iter();
        let mut next = || it.next().flatten();
        let split = |s: Option<Role>| match s {
            Some((p, s)) => (Some(p), s),
            None => (None, None),
        };
        let (flange_circle, s_circle) = split(next());
        let (flange_x, s_x) = split(next());
        let (barrel, s_barrel) = split(next());
        let (tip, s_tip) = split(next());
        let (roll, s_roll) = split(next());
        let sigma =
            RoleSigmas { flange_circle: s_circle, flange_x: s_x, barrel: s_barrel, tip: s_tip, roll: s_roll };
        let (flange_circle, flange_x, barrel) =
            (flange_circle.unwrap_or_default(), flange_x.unwrap_or_default(), barrel.unwrap_or_default());
        Ok(Self {
            source: source.to_string(),
            files,
            flange_circle,
            flange_x,
            barrel,
            tip,
            roll,
            sigma,
            reads,
            digest,
            config,
            warnings,
        })
    }

    /// The points and their σ as the calibration takes them.
    #[must_use]
    pub fn calibration_input(&self) -> crate::calibration::MeasurementSet<'_> {
        crate::calibration::MeasurementSet {
            flange_circle: &self.flange_circle,
            flange_x_points: &self.flange_x,
            barrel_cylinder: &self.barrel,
            tool_tip: self.tip.as_deref(),
            tool_roll: self.roll.as_deref(),
            sigma: crate::calibration::PointSigmas {
                flange_circle: self.sigma.flange_circle.as_deref(),
                flange_x_points: self.sigma.flange_x.as_deref(),
                barrel_cylinder: self.sigma.barrel.as_deref(),
                tool_tip: self.sigma.tip.as_deref(),
                tool_roll: self.sigma.roll.as_deref(),
            },
        }
    }

    /// The settings of `measurement.toml` applied over `settings`.
    ///
    /// # Errors
    /// A σ that is not a positive number.
    pub fn apply_settings(&self, settings: &mut CalibrationSettings) -> Result<(), SessionError> {
        let c = &self.config;
        if let Some(s) = c.sigma_mm {
            if !(s.is_finite() && s > 0.0) {
                return Err(SessionError::Input(format!(
                    "{}/measurement.toml: sigma_mm = {s} must be positive",
                    self.source
                )));
            }
            settings.sigma_mm = s;
        }
        if let Some(r) = &c.robust {
            settings.robust = parse_robust(r)
                .map_err(|e| SessionError::Input(format!("{}/measurement.toml: {e}", self.source)))?;
        }
        if let Some(a) = c.tool.roll_point_angle_deg {
            settings.roll_feature_angle_rad = a.to_radians();
        }
        if let Some(d) = c.tool.max_tip_axis_distance_mm {
            settings.max_tip_axis_mm = d;
        }
        if let Some(d) = c.tool.max_axis_deviation_deg {
            settings.max_axis_deviation_deg = d;
        }
        if let Some(p) = c.bounds.position_mm {
            settings.bounds.position_mm = p;
        }
        if let Some(a) = c.bounds.angle_deg {
            settings.bounds.angle_deg = a;
        }
        Ok(())
    }

    /// `[robot] flange_pose`, if given.
    ///
    /// # Errors
    /// Not six finite numbers.
    pub fn flange_pose(&self) -> Result<Option<Iso3>, SessionError> {
        match &self.config.robot.flange_pose {
            None => Ok(None),
            Some(v) => pose_from_six(v).map(Some).ok_or_else(|| {
                SessionError::Input(format!(
                    "{}/measurement.toml: robot.flange_pose must be six numbers X,Y,Z,EZ,EY,EX",
                    self.source
                ))
            }),
        }
    }
}

/// Parse `none`, `huber[:K]` or `tukey[:C]`.
///
/// # Errors
/// Anything else, or a non-positive constant.
pub fn parse_robust(s: &str) -> Result<crate::optimize::lm::RobustLoss, SessionError> {
    use crate::optimize::lm::RobustLoss;
    let (name, k) = match s.split_once(':') {
        Some((n, k)) => (n, Some(k)),
        None => (s, None),
    };
    let k = match k.map(|k| k.trim().parse::<f64>()) {
        None => None,
        Some(Ok(k)) if k.is_finite() && k > 0.0 => Some(k),
        Some(_) => {
            return Err(SessionError::Usage(format!("robust {s:?}: the constant must be a positive number")))
        }
    };
    match name.trim() {
        "none" if k.is_none() => Ok(RobustLoss::None),
        "huber" => Ok(RobustLoss::Huber { k: k.unwrap_or(1.345) }),
        "tukey" => Ok(RobustLoss::Tukey { c: k.unwrap_or(4.685) }),
        _ => Err(SessionError::Usage(format!("robust {s:?}: expected none, huber[:K] or tukey[:C]"))),
    }
}

/// The text [`parse_robust`] reads back (recorded for replay).
#[must_use]
pub fn robust_text(loss: crate::optimize::lm::RobustLoss) -> String {
    use crate::optimize::lm::RobustLoss;
    match loss {
        RobustLoss::None => "none".into(),
        RobustLoss::Huber { k } => format!("huber:{k:?}"),
        RobustLoss::Tukey { c } => format!("tukey:{c:?}"),
    }
}

/// `X,Y,Z,EZ,EY,EX` (mm, degrees; Appendix D) as a transform, if six finite numbers.
#[must_use]
pub fn pose_from_six(v: &[f64]) -> Option<Iso3> {
    (v.len() == 6 && v.iter().all(|x| x.is_finite()))
        .then(|| PoseXyzEulerDeg { xyz_mm: [v[0], v[1], v[2]], ezyx_deg: [v[3], v[4], v[5]] }.to_iso())
}

/// Parse `"X,Y,Z,EZ,EY,EX"`.
///
/// # Errors
/// Not six finite comma-separated numbers.
pub fn parse_pose_text(s: &str) -> Result<Iso3, SessionError> {
    let v: Result<Vec<f64>, _> = s.split(',').map(|x| x.trim().parse::<f64>()).collect();
    v.ok().and_then(|v| pose_from_six(&v)).ok_or_else(|| {
        SessionError::Usage(format!("flange pose {s:?}: expected six finite numbers X,Y,Z,EZ,EY,EX"))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn set(files: &[(&str, &str)], no_tip: bool) -> Result<MeasurementSet, SessionError> {
        let m: BTreeMap<String, Vec<u8>> =
            files.iter().map(|(n, t)| ((*n).to_string(), t.as_bytes().to_vec())).collect();
        MeasurementSet::from_files("mem", |n| m.get(n).cloned().map(Ok), no_tip)
    }

    const PTS: &str = "1,2,3\n4,5,6\n";

    #[test]
    fn required_files_named_files_and_bad_text_are_refused_by_name() {
        let base = [("flange_circle.csv", PTS), ("flange_x_point.csv", PTS), ("barrel_cylinder.csv", PTS)];
        let ok = set(&base, false).unwrap();
        assert!(ok.tip.is_none() && ok.digest.starts_with("sha256:") && ok.files.len() == 3);
        let e = set(&base[..2], false).unwrap_err().to_string();
        assert!(e.contains("mem/barrel_cylinder.csv: missing"), "{e}");
        let mut named = base.to_vec();
        named.push(("measurement.toml", "[files]\ntool_tip = \"tip.csv\"\n"));
        let e = set(&named, false).unwrap_err().to_string();
        assert!(e.contains("tip.csv") && e.contains("named in measurement.toml"), "{e}");
        assert!(set(&named, true).is_ok(), "--no-tip ignores the named tip file");
        let mut bad = base.to_vec();
        bad[2] = ("barrel_cylinder.csv", "1,2,3\n4,x,6\n");
        let e = set(&bad, false).unwrap_err().to_string();
        assert!(e.contains("barrel_cylinder.csv") && e.contains("line 2"), "{e}");
        let mut toml = base.to_vec();
        toml.push(("measurement.toml", "sigma = 1\n"));
        assert!(set(&toml, false).unwrap_err().to_string().contains("measurement.toml"));
    }

    #[test]
    fn the_digest_depends_on_names_and_bytes() {
        let a = set(
            &[("flange_circle.csv", PTS), ("flange_x_point.csv", PTS), ("barrel_cylinder.csv", PTS)],
            false,
        )
        .unwrap();
        let b = set(
            &[("flange_circle.csv", PTS), ("flange_x_point.csv", PTS), ("barrel_cylinder.csv", "1,2,3\n")],
            false,
        )
        .unwrap();
        assert_ne!(a.digest, b.digest);
        assert!(parse_pose_text("1,2,3,0,90").is_err() && parse_pose_text("1,2,3,0,90,0").is_ok());
    }
}
