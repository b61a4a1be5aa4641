//! The virtual cell: synthetic digitizer measurements of known geometry.
//!
//! Pure: no I/O; randomness is injected (`R: rand::Rng`). This module
//! depends only on [`crate::math`] — never on the fits or the calibration —
//! so synthetic data cannot share a bug with the estimators they test
//! (the "independent oracle" rule of the house style).
//!
//! Sampling follows thesis §5.4-5.5: points uniform over the circumference
//! (and along the axis for a cylinder), noise normal with standard
//! deviation σ per coordinate (the FP7000's 0.1 mm, §5.1), or anisotropic
//! along the line of sight to the sensor.

use crate::math::{perpendicular_basis, Dir3, Point3, Real, Vector3};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

/// Measurement noise of the simulated digitizer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Noise {
    /// No noise.
    None,
    /// Isotropic Gaussian, σ per coordinate, mm.
    Isotropic(Real),
    /// Gaussian with `lateral` σ across and `depth` σ along the line of sight
    /// from `sensor` (mm).
    LineOfSight {
        /// Sensor position.
        sensor: Point3,
        /// σ across the line of sight.
        lateral: Real,
        /// σ along it.
        depth: Real,
    },
}

impl Noise {
    /// Add noise to `p`.
    pub fn apply<R: Rng + ?Sized>(&self, rng: &mut R, p: Point3) -> Point3 {
        let mut g = || -> Real { StandardNormal.sample(rng) };
        match *self {
            Noise::None => p,
            Noise::Isotropic(s) => p + Vector3::new(g(), g(), g()) * s,
            Noise::LineOfSight { sensor, lateral, depth } => {
                let los = Dir3::new_normalize(p - sensor);
                let (u, v) = perpendicular_basis(&los);
                p + (u * g() + v * g()) * lateral + los.into_inner() * (g() * depth)
            }
        }
    }
}

/// Which part of a circumference is digitized.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Arc {
    /// Total angular span, radians (`2π` = full circle).
    pub span: Real,
    /// Direction (perpendicular to the axis or normal after projection) at
    /// the middle of the arc; `None` faces the sensor at the origin.
    pub facing: Option<Vector3>,
}

impl Arc {
    /// The full circumference.
    #[must_use]
    pub fn full() -> Self {
        Self { span: std::f64::consts::TAU, facing: None }
    }

    /// An arc of `degrees` facing the sensor at the origin.
    #[must_use]
    pub fn facing_origin(degrees: Real) -> Self {
        Self { span: degrees.to_radians(), facing: None }
    }
}

/// Orthonormal `(a, b)` ⊥ `axis` with `a` the arc's middle direction.
fn arc_basis(axis: &Dir3, at: &Point3, arc: &Arc) -> (Vector3, Vector3) {
    let facing = arc.facing.unwrap_or(-at.coords);
    let a = facing - axis.into_inner() * axis.dot(&facing);
    let a = if a.norm() > 1e-9 { a.normalize() } else { perpendicular_basis(axis).0 };
    (a, axis.cross(&a))
}

/// `n` points on a circle (centre, unit normal, radius), uniform in angle
/// over `arc`, with noise.
pub fn circle_points<R: Rng + ?Sized>(
    rng: &mut R,
    center: Point3,
    normal: Dir3,
    radius: Real,
    n: usize,
    arc: Arc,
    noise: Noise,
) -> Vec<Point3> {
    let (a, b) = arc_basis(&normal, &center, &arc);
    (0..n)
        .map(|_| {
            let t = arc.span * (rng.gen::<Real>() - 0.5);
            noise.apply(rng, center + (a * t.cos() + b * t.sin()) * radius)
        })
        .collect()
}

/// `n` points on a cylinder's lateral surface around `mid` (the axis point
/// at mid-length), uniform in height over `length` and in angle over `arc`.
#[allow(clippy::too_many_arguments)]
pub fn cylinder_points<R: Rng + ?Sized>(
    rng: &mut R,
    mid: Point3,
    axis: Dir3,
    radius: Real,
    length: Real,
    n: usize,
    arc: Arc,
    noise: Noise,
) -> Vec<Point3> {
    let (a, b) = arc_basis(&axis, &mid, &arc);
    (0..n)
        .map(|_| {
            let t = length * (rng.gen::<Real>() - 0.5);
            let phi = arc.span * (rng.gen::<Real>() - 0.5);
            noise.apply(rng, mid + axis.into_inner() * t + (a * phi.cos() + b * phi.sin()) * radius)
        })
        .collect()
}

/// Unit direction with `elevation` above the XY plane and `azimuth` about z
/// (radians): the cylinder orientations of the acceptance tests.
#[must_use]
pub fn direction(azimuth: Real, elevation: Real) -> Dir3 {
    Dir3::new_normalize(Vector3::new(
        elevation.cos() * azimuth.cos(),
        elevation.cos() * azimuth.sin(),
        elevation.sin(),
    ))
}

/// A virtual cell scene after the thesis' set-up (§3.1, §6.1-6.2): a
/// digitizer at the vision-frame origin, the IRB4400 flange disk, and a tool
/// whose barrel is a cylinder about the tool z axis, mounted with a known
/// geometric error.
///
/// The default is built from the thesis' own numbers: flange centre of
/// Table 6-1, flange orientation = the nominal tool rotation of Table 6-4
/// (the nominal tool frame is aligned with the flange, §6.2), nominal tool
/// length 370.5 mm (Appendix E), barrel radius 17.44 mm (Table 6-2),
/// 58 flange points (§6.1) and 549 barrel points (§6.2), σ = 0.1 mm (§5.1).
#[derive(Debug, Clone, PartialEq)]
pub struct Scene {
    /// True pose of the flange in the vision frame.
    pub vision_from_flange: crate::math::Iso3,
    /// True pose of the tool (TCP) frame in the flange frame.
    pub flange_from_tool: crate::math::Iso3,
    /// Flange rim radius (as digitized, probe centre), mm.
    pub flange_radius: Real,
    /// Distance of the alignment point from the flange centre along flange x, mm.
    pub alignment_radius: Real,
    /// Barrel radius (as digitized, probe centre), mm.
    pub barrel_radius: Real,
    /// Barrel start and end along the tool z axis, in the tool frame, mm.
    pub barrel_z: [Real; 2],
    /// Flange rim points.
    pub n_flange: usize,
    /// Repeated digitizations of the alignment point.
    pub n_alignment: usize,
    /// Barrel points.
    pub n_barrel: usize,
    /// Repeated digitizations of the tool tip (0 = none).
    pub n_tip: usize,
    /// A roll feature on the tool (tool frame, mm), e.g. a mark on the
    /// barrel's +x side.
    pub roll_point: Point3,
    /// Repeated digitizations of the roll feature (0 = none).
    pub n_roll: usize,
    /// Digitizer noise.
    pub noise: Noise,
}

/// The point sets a technician digitizes, in the vision frame (mm).
#[derive(Debug, Clone, PartialEq)]
pub struct Measurements {
    /// Points on the flange rim.
    pub flange_circle: Vec<Point3>,
    /// Repeated digitizations of a point on the flange x axis.
    pub flange_x_points: Vec<Point3>,
    /// Points on the tool barrel.
    pub barrel_cylinder: Vec<Point3>,
    /// Repeated digitizations of the tool tip (may be empty).
    pub tool_tip: Vec<Point3>,
    /// Repeated digitizations of the roll feature (may be empty).
    pub tool_roll: Vec<Point3>,
}

impl Scene {
    /// The thesis-like scene with a tool error of
    /// `Δ = (−0.7, −0.5, +0.3) mm, (−1.15°, −0.03°, +0.22°)`, magnitudes like
    /// the thesis' Table 6-16 (applied as `R = R_nom·Rz·Ry·Rx`, `P = P_nom + R_nom·Δp`).
    #[must_use]
    pub fn thesis_like() -> Self {
        use crate::math::{iso_from_parts, rotation_from_euler_zyx_deg, Matrix3, Rot3};
        // Table 6-4 nominal rotation (≈ vision_from_flange; orthonormalised).
        let m = Matrix3::new(
            0.99963924,
            0.02683525,
            0.00171706,
            0.01393145,
            -0.48241207,
            0.87586855,
            0.02296312,
            -0.87552865,
            -0.48254672,
        );
        let svd = m.svd(true, true);
        let r = Rot3::from_matrix_unchecked(svd.u.expect("u") * svd.v_t.expect("v_t"));
        let vision_from_flange = iso_from_parts(&r, &Vector3::new(50.797, 6.385, -1801.83));
        let err = rotation_from_euler_zyx_deg(0.22, -0.03, -1.15);
        let flange_from_tool = iso_from_parts(&err, &Vector3::new(-0.7, -0.5, 370.5 + 0.3));
        Self {
            vision_from_flange,
            flange_from_tool,
            flange_radius: 63.0,
            alignment_radius: 50.0,
            barrel_radius: 17.44,
            barrel_z: [-220.5, -70.5],
            n_flange: 58,
            n_alignment: 5,
            n_barrel: 549,
            n_tip: 5,
            roll_point: Point3::new(30.0, 0.0, -150.0),
            n_roll: 0,
            noise: Noise::Isotropic(0.1),
        }
    }

    /// Digitize the scene.
    pub fn measure<R: Rng + ?Sized>(&self, rng: &mut R) -> Measurements {
        let vf = self.vision_from_flange;
        let vt = vf * self.flange_from_tool;
        let flange_z = Dir3::new_normalize(vf.rotation * Vector3::z());
        let flange_x = vf.rotation * Vector3::x();
        let flange_circle = circle_points(
            rng,
            vf * Point3::origin(),
            flange_z,
            self.flange_radius,
            self.n_flange,
            Arc { span: std::f64::consts::TAU, facing: Some(flange_x) },
            self.noise,
        );
        let align = vf * Point3::new(self.alignment_radius, 0.0, 0.0);
        let flange_x_points = (0..self.n_alignment).map(|_| self.noise.apply(rng, align)).collect();
        let tool_z = Dir3::new_normalize(vt.rotation * Vector3::z());
        let [z0, z1] = self.barrel_z;
        let barrel_cylinder = cylinder_points(
            rng,
            vt * Point3::new(0.0, 0.0, 0.5 * (z0 + z1)),
            tool_z,
            self.barrel_radius,
            z1 - z0,
            self.n_barrel,
            Arc::full(),
            self.noise,
        );
        let tip = vt * Point3::origin();
        let tool_tip = (0..self.n_tip).map(|_| self.noise.apply(rng, tip)).collect();
        let roll = vt * self.roll_point;
        let tool_roll = (0..self.n_roll).map(|_| self.noise.apply(rng, roll)).collect();
        Measurements { flange_circle, flange_x_points, barrel_cylinder, tool_tip, tool_roll }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    #[test]
    fn noise_free_points_lie_on_the_shapes() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(0);
        let n = direction(0.3, 0.4);
        let c = Point3::new(250.0, -150.0, 1776.0);
        for p in circle_points(&mut rng, c, n, 63.0, 50, Arc::facing_origin(90.0), Noise::None) {
            assert!(((p - c).norm() - 63.0).abs() < 1e-9 && n.dot(&(p - c)).abs() < 1e-9);
            // The arc faces the origin: within ±45° of the direction to it.
            let to_origin = -c.coords - n.into_inner() * n.dot(&-c.coords);
            assert!(crate::math::angle_between(&(p - c), &to_origin) <= 45f64.to_radians() + 1e-9);
        }
        for p in cylinder_points(&mut rng, c, n, 17.44, 150.0, 50, Arc::full(), Noise::None) {
            let d = p - c;
            assert!((d.cross(&n).norm() - 17.44).abs() < 1e-9 && n.dot(&d).abs() <= 75.0);
        }
    }

    #[test]
    fn noise_has_the_stated_sigma() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let p = Point3::new(0.0, 0.0, 1000.0);
        let noise = Noise::LineOfSight { sensor: Point3::origin(), lateral: 0.1, depth: 0.3 };
        let m = 20000;
        let (mut sz, mut sx) = (0.0, 0.0);
        for _ in 0..m {
            let q = noise.apply(&mut rng, p) - p;
            sz += q.z * q.z;
            sx += q.x * q.x;
        }
        assert!(((sz / m as Real).sqrt() - 0.3).abs() < 0.01);
        assert!(((sx / m as Real).sqrt() - 0.1).abs() < 0.005);
    }
}
