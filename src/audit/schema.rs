//! Topics, schemas and message builders of the session audit log.
//!
//! Pure: builds JSON values; no I/O. Foxglove's well-known schemas are
//! vendored (`src/audit/schemas/foxglove/`, MIT) so that the Foxglove 3-D
//! panel shows a session; toolcal's own channels have their own schemas
//! (`src/audit/schemas/toolcal/`). Facts: `mcap-foxglove.md` (docs/SOURCES.md).
//!
//! Foxglove JSON conventions (mcap-foxglove.md §2.1): every field present,
//! enums as integers, quaternions `{x,y,z,w}`, times `{sec,nsec}`, binary as
//! base64. Lengths are converted from millimetres to **metres** for Foxglove
//! messages (its 3-D panel works in metres); toolcal's own channels stay in mm.

use crate::math::{Iso3, Point3, Vector3};
use base64::Engine as _;
use serde_json::{json, Value};

/// A channel: topic, schema name and schema text.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Channel {
    /// Topic.
    pub topic: &'static str,
    /// Schema name (the Foxglove name where one exists).
    pub schema_name: &'static str,
    /// JSON Schema text.
    pub schema: &'static str,
}

macro_rules! schema_file {
    ($dir:literal, $name:literal) => {
        include_str!(concat!("schemas/", $dir, "/", $name, ".json"))
    };
}

/// `/tf`: the frame tree.
pub const TF: Channel = Channel {
    topic: "/tf",
    schema_name: "foxglove.FrameTransforms",
    schema: schema_file!("foxglove", "FrameTransforms"),
};
/// `/robot/flange_pose`: the controller's flange pose.
pub const FLANGE_POSE: Channel = Channel {
    topic: "/robot/flange_pose",
    schema_name: "foxglove.PoseInFrame",
    schema: schema_file!("foxglove", "PoseInFrame"),
};
/// `/robot/flange_pose_abb`: the same as the controller reported it.
pub const FLANGE_POSE_ABB: Channel = Channel {
    topic: "/robot/flange_pose_abb",
    schema_name: "toolcal.FlangePoseAbb",
    schema: schema_file!("toolcal", "FlangePoseAbb"),
};
/// `/scene`: fitted primitives.
pub const SCENE: Channel = Channel {
    topic: "/scene",
    schema_name: "foxglove.SceneUpdate",
    schema: schema_file!("foxglove", "SceneUpdate"),
};
/// `/calibration/result`.
pub const RESULT: Channel = Channel {
    topic: "/calibration/result",
    schema_name: "toolcal.CalibrationResult",
    schema: schema_file!("toolcal", "CalibrationResult"),
};
/// `/rapid/tooldata`.
pub const TOOLDATA: Channel = Channel {
    topic: "/rapid/tooldata",
    schema_name: "toolcal.Tooldata",
    schema: schema_file!("toolcal", "Tooldata"),
};
/// `/rws/exchange`.
pub const RWS: Channel = Channel {
    topic: "/rws/exchange",
    schema_name: "toolcal.RwsExchange",
    schema: schema_file!("toolcal", "RwsExchange"),
};
/// `/events`.
pub const EVENTS: Channel = Channel {
    topic: "/events",
    schema_name: "toolcal.SessionEvent",
    schema: schema_file!("toolcal", "SessionEvent"),
};
/// `/log`.
pub const LOG: Channel =
    Channel { topic: "/log", schema_name: "foxglove.Log", schema: schema_file!("foxglove", "Log") };

/// `/vision/<set>`: a digitized point set.
#[must_use]
pub fn point_cloud_channel(topic: &'static str) -> Channel {
    Channel { topic, schema_name: "foxglove.PointCloud", schema: schema_file!("foxglove", "PointCloud") }
}

/// `/fit/<set>`: one fit.
#[must_use]
pub fn fit_channel(topic: &'static str) -> Channel {
    Channel { topic, schema_name: "toolcal.Fit", schema: schema_file!("toolcal", "Fit") }
}

/// Every schema the audit may use, by name (for `audit verify`).
#[must_use]
pub fn known_schema(name: &str) -> Option<&'static str> {
    [
        TF,
        FLANGE_POSE,
        FLANGE_POSE_ABB,
        SCENE,
        RESULT,
        TOOLDATA,
        RWS,
        EVENTS,
        LOG,
        point_cloud_channel("/vision"),
        fit_channel("/fit"),
    ]
    .into_iter()
    .find(|c| c.schema_name == name)
    .map(|c| c.schema)
}

/// Foxglove time from nanoseconds since the Unix epoch.
#[must_use]
pub fn time(ns: u64) -> Value {
    json!({"sec": ns / 1_000_000_000, "nsec": ns % 1_000_000_000})
}

const MM: f64 = 1e-3;

fn vec3_m(v: &Vector3) -> Value {
    json!({"x": v.x * MM, "y": v.y * MM, "z": v.z * MM})
}

fn quat(iso: &Iso3) -> Value {
    let q = iso.rotation;
    json!({"x": q.i, "y": q.j, "z": q.k, "w": q.w})
}

fn pose_m(iso: &Iso3) -> Value {
    json!({"position": vec3_m(&iso.translation.vector), "orientation": quat(iso)})
}

/// `foxglove.FrameTransforms` from `(parent, child, parent_from_child)`.
#[must_use]
pub fn frame_transforms(ns: u64, frames: &[(&str, &str, Iso3)]) -> Value {
    let transforms: Vec<Value> = frames
        .iter()
        .map(|(parent, child, iso)| {
            json!({
                "timestamp": time(ns),
                "parent_frame_id": parent,
                "child_frame_id": child,
                "translation": vec3_m(&iso.translation.vector),
                "rotation": quat(iso),
            })
        })
        .collect();
    json!({ "transforms": transforms })
}

/// `foxglove.PoseInFrame`.
#[must_use]
pub fn pose_in_frame(ns: u64, frame: &str, iso: &Iso3) -> Value {
    json!({"timestamp": time(ns), "frame_id": frame, "pose": pose_m(iso)})
}

/// `foxglove.PointCloud` of points in `frame`: float32 x, y, z in metres,
/// little-endian, stride 12, relative to the cloud's `pose` at the points'
/// centroid (translation only).
///
/// Why float32 relative to the centroid: a 2-million-point scan as float64
/// made a 64 MB message beside the scan's own file. A digitized feature is
/// at most a few hundred mm across, where float32 resolves ≤ 0.03 µm
/// (2⁻²⁴ × 0.5 m); even at 2 m from the centroid it resolves 0.12 µm, three
/// orders below the digitizer's σ. The exact points are the attached file
/// (replay reads that, never this channel); this channel is for viewing.
#[must_use]
pub fn point_cloud(ns: u64, frame: &str, points: &[Point3]) -> Value {
    let origin = if points.is_empty() { Point3::origin() } else { crate::math::centroid(points) };
    let mut bytes = Vec::with_capacity(points.len() * 12);
    for p in points {
        let d = p - origin;
        for c in [d.x, d.y, d.z] {
            bytes.extend_from_slice(&((c * MM) as f32).to_le_bytes());
        }
    }
    let pose =
        Iso3::from_parts(nalgebra::Translation3::from(origin.coords), nalgebra::UnitQuaternion::identity());
    json!({
        "timestamp": time(ns),
        "frame_id": frame,
        "pose": pose_m(&pose),
        "point_stride": 12,
        "fields": [
            {"name": "x", "offset": 0, "type": 7},
            {"name": "y", "offset": 4, "type": 7},
            {"name": "z", "offset": 8, "type": 7},
        ],
        "data": base64::engine::general_purpose::STANDARD.encode(bytes),
    })
}

fn color(r: f64, g: f64, b: f64, a: f64) -> Value {
    json!({"r": r, "g": g, "b": b, "a": a})
}

/// A scene entity with the given primitives (all other lists empty).
fn entity(
    ns: u64,
    frame: &str,
    id: &str,
    arrows: Vec<Value>,
    spheres: Vec<Value>,
    cylinders: Vec<Value>,
) -> Value {
    json!({
        "timestamp": time(ns),
        "frame_id": frame,
        "id": id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": true,
        "metadata": [],
        "arrows": arrows,
        "cubes": [],
        "spheres": spheres,
        "cylinders": cylinders,
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    })
}

/// A cylinder primitive whose axis is `axis` through `center` (mm in, m out).
fn cylinder(center: &Point3, axis: &Vector3, diameter_mm: f64, height_mm: f64, c: Value) -> Value {
    let rot = crate::math::UnitQuat::rotation_between(&Vector3::z(), axis)
        .unwrap_or_else(|| crate::math::UnitQuat::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI));
    let iso = Iso3::from_parts(center.coords.into(), rot);
    json!({
        "pose": pose_m(&iso),
        "size": {"x": diameter_mm * MM, "y": diameter_mm * MM, "z": height_mm * MM},
        "bottom_scale": 1.0,
        "top_scale": 1.0,
        "color": c,
    })
}

/// The fitted primitives of a calibration: flange disk, barrel cylinder,
/// barrel axis arrow (all in `vision`), nominal and calibrated TCP spheres
/// (in their tool frames).
#[must_use]
#[allow(clippy::too_many_arguments)]
pub fn calibration_scene(
    ns: u64,
    flange_center: &Point3,
    flange_normal: &Vector3,
    flange_radius_mm: f64,
    barrel_point: &Point3,
    barrel_axis: &Vector3,
    barrel_radius_mm: f64,
    barrel_extent_mm: [f64; 2],
) -> Value {
    let mid = barrel_point + barrel_axis * (0.5 * (barrel_extent_mm[0] + barrel_extent_mm[1]));
    let length = barrel_extent_mm[1] - barrel_extent_mm[0];
    let start = barrel_point + barrel_axis * barrel_extent_mm[0];
    let arrow_rot = crate::math::UnitQuat::rotation_between(&Vector3::x(), barrel_axis)
        .unwrap_or_else(crate::math::UnitQuat::identity);
    let arrow = json!({
        "pose": pose_m(&Iso3::from_parts(start.coords.into(), arrow_rot)),
        "shaft_length": (length + 60.0) * MM,
        "shaft_diameter": 2.0 * MM,
        "head_length": 20.0 * MM,
        "head_diameter": 8.0 * MM,
        "color": color(1.0, 0.8, 0.0, 1.0),
    });
    let sphere = |c: Value| json!({"pose": pose_m(&Iso3::identity()), "size": {"x": 0.01, "y": 0.01, "z": 0.01}, "color": c});
    json!({
        "deletions": [],
        "entities": [
            entity(ns, "vision", "flange_circle", vec![], vec![], vec![cylinder(flange_center, flange_normal, 2.0 * flange_radius_mm, 1.0, color(0.6, 0.6, 0.7, 0.6))]),
            entity(ns, "vision", "barrel_cylinder", vec![arrow], vec![], vec![cylinder(&mid, barrel_axis, 2.0 * barrel_radius_mm, length, color(0.2, 0.5, 1.0, 0.35))]),
            entity(ns, "tool_nominal", "tcp_nominal", vec![], vec![sphere(color(0.3, 0.3, 1.0, 1.0))], vec![]),
            entity(ns, "tool_calibrated", "tcp_calibrated", vec![], vec![sphere(color(0.1, 0.9, 0.2, 1.0))], vec![]),
        ],
    })
}

/// `foxglove.Log` levels.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LogLevel {
    /// 1.
    Debug = 1,
    /// 2.
    Info = 2,
    /// 3.
    Warning = 3,
    /// 4.
    Error = 4,
}

/// A `foxglove.Log` message.
#[must_use]
pub fn log(ns: u64, level: LogLevel, name: &str, message: &str, file: &str, line: u32) -> Value {
    json!({"timestamp": time(ns), "level": level as i64, "message": message, "name": name, "file": file, "line": line})
}

/// A `toolcal.SessionEvent`.
#[must_use]
pub fn event(step: u32, state: &str, detail: &str) -> Value {
    json!({"step": step, "state": state, "detail": detail})
}

/// The states a completed calibration session passes, in order.
pub const CALIBRATION_STEPS: &[&str] =
    &["session_started", "inputs_recorded", "fits_done", "calibrated", "session_finished"];

#[cfg(test)]
mod tests {
    use super::*;
    use crate::audit::validate::validate;

    fn schema(c: &Channel) -> Value {
        serde_json::from_str(c.schema).unwrap()
    }

    #[test]
    fn builders_match_their_schemas() {
        let iso = crate::math::PoseXyzEulerDeg { xyz_mm: [1150.8, 28.7, 1324.9], ezyx_deg: [0.0, 90.0, 0.0] }
            .to_iso();
        let ns = 1_765_000_000_123_456_789;
        validate(&schema(&TF), &frame_transforms(ns, &[("base", "flange", iso)])).unwrap();
        validate(&schema(&FLANGE_POSE), &pose_in_frame(ns, "base", &iso)).unwrap();
        let pts = [Point3::new(1.0, 2.0, 3.0), Point3::new(4.0, 5.0, 6.0)];
        validate(&schema(&point_cloud_channel("/vision/x")), &point_cloud(ns, "vision", &pts)).unwrap();
        let s = calibration_scene(
            ns,
            &Point3::origin(),
            &Vector3::z(),
            63.0,
            &Point3::new(0.0, 0.0, 100.0),
            &Vector3::z(),
            17.0,
            [-75.0, 75.0],
        );
        validate(&schema(&SCENE), &s).unwrap();
        validate(&schema(&LOG), &log(ns, LogLevel::Warning, "toolcal", "hello", "x.rs", 3)).unwrap();
        validate(&schema(&EVENTS), &event(1, "session_started", "")).unwrap();
        // An enum given as a string, as the foxglove crate's serde would, is refused.
        let mut bad = log(ns, LogLevel::Info, "n", "m", "f", 1);
        bad["level"] = json!("INFO");
        assert!(validate(&schema(&LOG), &bad).is_err());
    }

    #[test]
    fn point_cloud_data_is_float32_metres_about_the_centroid() {
        let pts = [Point3::new(1000.0, -2000.0, 500.0), Point3::new(1100.0, -2000.0, 500.0)];
        let v = point_cloud(0, "vision", &pts);
        let b = base64::engine::general_purpose::STANDARD.decode(v["data"].as_str().unwrap()).unwrap();
        assert_eq!(b.len(), 24);
        let f = |k: usize| f64::from(f32::from_le_bytes(b[4 * k..4 * k + 4].try_into().unwrap()));
        let origin = &v["pose"]["position"];
        assert_eq!((origin["x"].as_f64(), origin["y"].as_f64()), (Some(1.05), Some(-2.0)));
        // Each point back in mm, to float32's resolution.
        for (i, p) in pts.iter().enumerate() {
            let x = (origin["x"].as_f64().unwrap() + f(3 * i)) * 1e3;
            assert!((x - p.x).abs() < 1e-5, "{x} vs {}", p.x);
            assert!(f(3 * i + 1).abs() < 1e-12);
        }
    }
}
