//! The NIH MEG Core's dipole jig: 37 coils on a hemisphere of radius 66 mm in rings of 1, 6, 12
//! and 18 (polar angles 0, 25°, 50°, 75°), each with a tangential moment of 2.06·10⁻⁴ A·m² per A,
//! alternately along its ring and along its meridian; and the layout of its 16 radial OPMs, a
//! golden-angle spiral over the upper sphere (87–96 mm from the centre, 21–30 mm above the coils).
//! How each coil is built (a point dipole, one loop, stacked loops) is the caller's.

use coilcal::geometry::{Coil, Element, GeometricModel, Region};
use coilcal::Vec3;
use rand::Rng;
use rand_distr::StandardNormal;

/// The jig's moment per coil (A·m² per A).
pub const MOMENT: f64 = 2.06e-4;

/// The jig's sensors.
pub const SENSORS: usize = 16;

/// The jig's 37 coils `c01`…`c37`, coil k built by `elements(position, axis, moment)` (position in
/// m, unit axis of the moment, moment in A·m² per A); the region is the ball of 110 mm about the
/// centre.
///
/// # Errors
/// As [`Coil::new`] for the elements given.
pub fn coils(
    elements: impl Fn(Vec3, Vec3, f64) -> Vec<Element>,
) -> Result<GeometricModel, coilcal::Error> {
    let mut coils = Vec::new();
    for (ring, (count, polar)) in [(1, 0.0f64), (6, 25.0), (12, 50.0), (18, 75.0)]
        .iter()
        .enumerate()
    {
        for k in 0..*count {
            let (t, p) = (
                polar.to_radians(),
                std::f64::consts::TAU * k as f64 / *count as f64,
            );
            let dir = Vec3::new(t.sin() * p.cos(), t.sin() * p.sin(), t.cos());
            let along = if (ring + k) % 2 == 0 {
                Vec3::new(-p.sin(), p.cos(), 0.0)
            } else {
                Vec3::new(t.cos() * p.cos(), t.cos() * p.sin(), -t.sin())
            };
            let name = format!("c{:02}", coils.len() + 1);
            coils.push(Coil::new(&name, elements(dir * 0.066, along, MOMENT))?);
        }
    }
    let region = Region {
        centre: Vec3::zeros(),
        radius: 0.11,
    };
    GeometricModel::new(coils, Some(region))
}

/// The jig as point dipoles.
pub fn dipoles() -> GeometricModel {
    coils(|position, axis, moment| {
        vec![Element::Dipole {
            position,
            moment: axis * moment,
        }]
    })
    .expect("point dipoles are valid coils")
}

/// The unit direction from the centre of sensor `s` (0..[`SENSORS`]) of the jig's layout.
pub fn sensor_direction(s: usize) -> Vec3 {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let z = 1.0 - 0.85 * (s as f64 + 0.5) / SENSORS as f64;
    let (rho, phi) = ((1.0 - z * z).sqrt(), golden * s as f64);
    Vec3::new(rho * phi.cos(), rho * phi.sin(), z)
}

/// A unit vector perpendicular to the unit `n`, at random.
pub fn random_perpendicular(n: &Vec3, rng: &mut impl Rng) -> Vec3 {
    let v = Vec3::new(
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
        rng.sample(StandardNormal),
    );
    (v - n * n.dot(&v)).normalize()
}
