//! The binary and structured scan formats: PLY (`ply-rs-bw`, ASCII and
//! binary) and E57 (`e57`). Both read from a byte slice: no file I/O.

use super::{truncate, Format, PointSetError, Raw, Units};
use crate::math::Point3;
use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{Property, PropertyAccess, PropertyAccessResult};
use std::io::Cursor;

/// One PLY vertex: x y z and an optional σ (`sigma`, or `sx sy sz`).
#[derive(Debug, Default)]
struct Vertex {
    xyz: [f64; 3],
    set: u8,
    sigma: Option<f64>,
    sxyz: [Option<f64>; 3],
}

fn scalar(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Float(v) => f64::from(v),
        Property::Double(v) => v,
        Property::Char(v) => f64::from(v),
        Property::UChar(v) => f64::from(v),
        Property::Short(v) => f64::from(v),
        Property::UShort(v) => f64::from(v),
        Property::Int(v) => f64::from(v),
        Property::UInt(v) => f64::from(v),
        _ => return None,
    })
}

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Self::default()
    }
    fn set_property(&mut self, key: &str, property: Property) -> PropertyAccessResult {
        let slot = match key {
            "x" => 0,
            "y" => 1,
            "z" => 2,
            "sigma" | "sd" | "uncertainty" => 3,
            "sx" | "sigma_x" => 4,
            "sy" | "sigma_y" => 5,
            "sz" | "sigma_z" => 6,
            _ => return PropertyAccessResult::Ignored,
        };
        let Some(v) = scalar(&property) else { return PropertyAccessResult::UnsupportedType };
        match slot {
            0..=2 => {
                self.xyz[slot] = v;
                self.set |= 1 << slot;
            }
            3 => self.sigma = Some(v),
            _ => self.sxyz[slot - 4] = Some(v),
        }
        PropertyAccessResult::Set
    }
}

fn malformed(format: Format, reason: impl std::fmt::Display) -> PointSetError {
    // A parser may echo a whole (megabyte) line: the cause, not the data.
    let reason: String = reason.to_string().chars().take(300).collect();
    PointSetError::Malformed { format, reason }
}

/// Refuse a PLY header that names a property twice in one element.
fn check_duplicate_properties(bytes: &[u8]) -> Result<(), PointSetError> {
    let end = bytes.windows(10).position(|w| w == b"end_header").unwrap_or(bytes.len().min(64 * 1024));
    let header = String::from_utf8_lossy(&bytes[..end]);
    let mut element = String::new();
    let mut seen: Vec<String> = Vec::new();
    for line in header.lines() {
        let mut words = line.split_whitespace();
        match words.next() {
            Some("element") => {
                element = words.next().unwrap_or("").to_string();
                seen.clear();
            }
            Some("property") => {
                let name = words.last().unwrap_or("").to_string();
                if seen.contains(&name) {
                    return Err(malformed(
                        Format::Ply,
                        format!("element {element:?} names property {name:?} twice"),
                    ));
                }
                seen.push(name);
            }
            _ => {}
        }
    }
    Ok(())
}

/// `comment units mm`, `comment Units: m` in a PLY header (the whole
/// comment a statement, as for text).
fn ply_units(comments: &[String]) -> Result<Option<(Units, String)>, PointSetError> {
    let mut units = None;
    for c in comments {
        match super::units_statement(c) {
            None => {}
            Some(Ok(u)) => super::state_units(&mut units, u, format!("header comment {:?}", truncate(c)))?,
            Some(Err(super::UnknownUnit(text))) => {
                return Err(PointSetError::UnknownUnits {
                    where_: format!("header comment {:?}", truncate(c)),
                    text,
                })
            }
        }
    }
    Ok(units)
}

/// Stanford PLY, ASCII or binary: the `vertex` element's x y z (float or
/// double), and `sigma` (or `sx sy sz`, their RMS) where present.
pub(super) fn ply(bytes: &[u8]) -> Result<Raw, PointSetError> {
    let parser = Parser::<Vertex>::new();
    let mut reader = ply_rs_bw::parser::Reader::new(Cursor::new(bytes));
    let header =
        parser.read_header(&mut reader).map_err(|e| malformed(Format::Ply, format!("header: {e}")))?;
    let mut raw = Raw { units: ply_units(&header.comments)?, ..Raw::default() };
    // A property named twice in one element: the map keeps one, the payload
    // has both, and every record after would be read shifted.
    check_duplicate_properties(bytes)?;
    let mut found = false;
    for (name, element) in &header.elements {
        let vertices = parser.read_payload_for_element(&mut reader, element, &header).map_err(|e| {
            malformed(Format::Ply, format!("element {name:?} ({} declared): {e}", element.count))
        })?;
        if name != "vertex" {
            continue;
        }
        found = true;
        for axis in ["x", "y", "z"] {
            if !element.properties.contains_key(axis) {
                return Err(malformed(Format::Ply, format!("the vertex element has no property {axis}")));
            }
        }
        let sx = ["sx", "sy", "sz"].iter().all(|k| element.properties.contains_key(*k))
            || ["sigma_x", "sigma_y", "sigma_z"].iter().all(|k| element.properties.contains_key(*k));
        let has_sigma = vertices.first().is_some_and(|v| v.sigma.is_some()) || sx;
        let mut sigma = Vec::with_capacity(if has_sigma { vertices.len() } else { 0 });
        raw.points.reserve(vertices.len());
        for (i, v) in vertices.iter().enumerate() {
            let record = i + 1;
            if v.set != 0b111 {
                return Err(malformed(Format::Ply, format!("vertex {record}: x, y or z missing")));
            }
            if !v.xyz.iter().all(|c| c.is_finite()) {
                return Err(malformed(Format::Ply, format!("vertex {record}: {:?} is not finite", v.xyz)));
            }
            raw.points.push(Point3::new(v.xyz[0], v.xyz[1], v.xyz[2]));
            raw.lines.push(record);
            if has_sigma {
                let s = match (v.sigma, v.sxyz) {
                    (Some(s), _) => s,
                    (None, [Some(a), Some(b), Some(c)]) if a > 0.0 && b > 0.0 && c > 0.0 => {
                        ((a * a + b * b + c * c) / 3.0).sqrt()
                    }
                    (None, [a, b, c]) => a.unwrap_or(0.0).min(b.unwrap_or(0.0)).min(c.unwrap_or(0.0)),
                };
                if !(s.is_finite() && s > 0.0) {
                    return Err(PointSetError::BadSigma { line: record, value: s });
                }
                sigma.push(s);
            }
        }
        if has_sigma {
            raw.sigma = Some(sigma);
        }
    }
    if !found {
        return Err(malformed(Format::Ply, "no vertex element"));
    }
    Ok(raw)
}

/// ASTM E57: every scan's valid points, spherical ones converted, each
/// scan's pose applied (`p = R·p_local + t`). E57 coordinates are metres
/// by the standard.
pub(super) fn e57(bytes: &[u8]) -> Result<Raw, PointSetError> {
    let mut reader = e57::E57Reader::new(Cursor::new(bytes)).map_err(|e| malformed(Format::E57, e))?;
    let clouds = reader.pointclouds();
    let mut raw =
        Raw { units: Some((Units::M, "the E57 standard: coordinates in metres".into())), ..Raw::default() };
    let mut invalid = 0usize;
    let mut record = 0usize;
    for (k, pc) in clouds.iter().enumerate() {
        let scan = pc.name.clone().unwrap_or_else(|| format!("scan {}", k + 1));
        // The reader applies a scan's pose as given: a quaternion that is
        // not unit would scale the points (×|q|²), a zero one collapse them.
        if let Some(t) = &pc.transform {
            let q = &t.rotation;
            let norm = (q.w * q.w + q.x * q.x + q.y * q.y + q.z * q.z).sqrt();
            let tr = &t.translation;
            if !(norm.is_finite() && (norm - 1.0).abs() <= 1e-6) {
                return Err(malformed(
                    Format::E57,
                    format!("{scan}: the pose's quaternion has norm {norm} (a rotation's is 1 within 1e-6)"),
                ));
            }
            if !(tr.x.is_finite() && tr.y.is_finite() && tr.z.is_finite()) {
                return Err(malformed(Format::E57, format!("{scan}: the pose's translation is not finite")));
            }
        }
        let iter =
            reader.pointcloud_simple(pc).map_err(|e| malformed(Format::E57, format!("{scan}: {e}")))?;
        for p in iter {
            record += 1;
            let p = p.map_err(|e| malformed(Format::E57, format!("{scan}, point {record}: {e}")))?;
            match p.cartesian {
                e57::CartesianCoordinate::Valid { x, y, z }
                    if x.is_finite() && y.is_finite() && z.is_finite() =>
                {
                    raw.points.push(Point3::new(x, y, z));
                    raw.lines.push(record);
                }
                _ => invalid += 1,
            }
        }
    }
    if clouds.is_empty() {
        return Err(malformed(Format::E57, "the file holds no point cloud"));
    }
    if invalid > 0 {
        raw.warnings.push(format!("{invalid} point(s) without a valid Cartesian position skipped"));
    }
    Ok(raw)
}
