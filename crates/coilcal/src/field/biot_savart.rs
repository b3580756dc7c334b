//! Magnetic fields and field Jacobians of line currents and dipoles in free space (Biot–Savart).
//!
//! # Maths
//!
//! All quantities are SI (m, A, T); J_ij = ∂B_i/∂x_j (T/m). Every source evaluates its field with
//! μ0 = [`crate::MU0`] = 4π·10⁻⁷ T·m/A (see [`MU0_CODATA`] for the value of the magpylib reference).
//! For a filament C carrying current I the law of Biot and Savart reads
//!
//! ```text
//! B(r) = μ0 I / (4π) ∮_C dl' × (r − r') / |r − r'|³ .
//! ```
//!
//! Away from the sources ∇·B = 0 and ∇×B = 0, so every Jacobian returned here is, up to rounding,
//! symmetric and traceless.
//!
//! ## Straight segment ([`Segment`])
//!
//! With the segment vector L = end − start, r₁ = r − start, r₂ = r − end, n_i = |r_i| and
//! c = L × r₁, the closed form of Hanson & Hirshman (2002) is
//!
//! ```text
//! B = μ0 I / (4π) · s · c,        s = (n₁ + n₂) / (n₁ n₂ h),        h = n₁ n₂ + r₁·r₂ .
//! ```
//!
//! Unlike the textbook (cos θ₁ − cos θ₂)/d form it is regular on the extension of the line beyond the
//! ends (where it is 0). Near the segment itself, h is a difference of nearly equal numbers and is
//! evaluated as h = |c|² / (n₁ n₂ − r₁·r₂) when r₁·r₂ < 0 (|r₁ × r₂| = |c|). Differentiating,
//! ∇n_i = r̂_i, ∇(n₁ n₂) = n₂ r̂₁ + n₁ r̂₂, ∇h = (n₁ + n₂)(r̂₁ + r̂₂), ∂c/∂r = \[L\]_× and
//!
//! ```text
//! J = μ0 I / (4π) · ( s [L]_×  +  c ∇sᵀ ),
//! ∇s = (r̂₁ + r̂₂)/(n₁ n₂ h) − s ( ∇(n₁ n₂)/(n₁ n₂) + ∇h/h ),
//! ```
//!
//! where \[L\]_× v = L × v. A [`Polyline`] is the sum of its segments.
//!
//! ## Circular loop ([`CircularLoop`])
//!
//! In the loop's frame (centre at the origin, normal n = ẑ, radius a, current counter-clockwise seen
//! from +ẑ) the observer is at cylindrical (ρ, φ, z). Lengths are scaled by a (ρ ← ρ/a, z ← z/a).
//! Substituting φ' = π − 2θ in the Biot–Savart integral gives |r − r'|² = x₀ (1 − m sin²θ) with
//!
//! ```text
//! x₀ = (1 + ρ)² + z²,    m = k² = 4ρ / x₀,    1 − m = ((1 − ρ)² + z²) / x₀,
//! ```
//!
//! and all fields and first derivatives become combinations of the integrals
//!
//! ```text
//! T_j^ν(m) = ∫₀^{π/2} sin^{2j}θ (1 − m sin²θ)^{−ν} dθ,     ν ∈ {3/2, 5/2}, j ∈ {0, 1, 2},
//! U^ν(m)   = ∫₀^{π/2} (2 sin²θ − 1)(1 − m sin²θ)^{−ν} dθ / m   (finite as m → 0).
//! ```
//!
//! With P = μ0 I/(4π a) (field) and P/a (Jacobian) as prefactors:
//!
//! ```text
//! B_z     = P · 4 x₀^{−3/2} [ (1+ρ) T₀ − 2ρ T₁ ]                     (ν = 3/2)
//! B_ρ / ρ = P · 16 z x₀^{−5/2} U^{3/2}                               (B_ρ = ρ · (B_ρ/ρ))
//! ∂_z B_z = −P · 12 z x₀^{−5/2} [ (1+ρ) T₀ − 2ρ T₁ ]                 (ν = 5/2)
//! ∂_z B_ρ = P [ 4 x₀^{−3/2} m U^{3/2} − 12 z² x₀^{−5/2} m U^{5/2} ]
//! ∂_ρ B_z = −P [ 4 x₀^{−3/2} m U^{3/2} + 12 x₀^{−5/2} ( 4ρ T₂ − (1+ρ)² m U^{5/2} ) ]
//! ∂_ρ B_ρ = −P · 12 z x₀^{−5/2} [ (1+ρ) m U^{5/2} − 2 (2 T₂ − T₁) ]  (ν = 5/2)
//! ```
//!
//! (the expressions for ∂_z B_ρ and ∂_ρ B_z, and for the trace, are computed independently, so
//! symmetry and tracelessness are genuine checks). In Cartesian form, with ρ̂ the radial unit vector,
//!
//! ```text
//! B = B_ρ ρ̂ + B_z n,
//! J = ∂_ρB_ρ ρ̂ρ̂ᵀ + (B_ρ/ρ)(I − nnᵀ − ρ̂ρ̂ᵀ) + ∂_zB_ρ ρ̂nᵀ + ∂_ρB_z nρ̂ᵀ + ∂_zB_z nnᵀ .
//! ```
//!
//! On the axis (ρ = 0) set ρ̂ = 0: B_ρ = ∂_zB_ρ = ∂_ρB_z = 0 and ∂_ρB_ρ = B_ρ/ρ, so the formula is the
//! exact limit. The integrals are evaluated in two regimes, which removes every cancellation that makes
//! the textbook formulas inaccurate near the axis:
//!
//! - **m < 0.4** (near the axis, far away): the hypergeometric series
//!   T_j^ν = (π/2) Σ_n (ν)_n/n! · c_{n+j} mⁿ and U^ν = (π/2) Σ_{n≥1} (ν)_n/n! · c_n n/(n+1) · m^{n−1},
//!   with c_k = (1/2)_k / k!, all terms positive; exact at m = 0, i.e. on the axis and at the centre.
//! - **m ≥ 0.4**: the reduction with D = 1 − m sin²θ, sin²θ = (1 − D)/m to
//!   L_p = ∫₀^{π/2} D^p dθ, for which L_{1/2} = E, L_{−1/2} = K, L_{−3/2} = E/(1−m),
//!   L_{−5/2} = (2(2−m)E − (1−m)K) / (3(1−m)²); K(m), E(m) are Bulirsch's `cel` evaluated at the
//!   complementary modulus k_c = √(1−m), computed without cancellation from ((1−ρ)² + z²)/x₀.
//!
//! On the axis this reduces exactly to B_z = μ0 I a² / (2 (a² + z²)^{3/2}). On the wire (ρ = a, z = 0)
//! the field is singular and the methods return non-finite values (∞ or NaN); they never panic. The
//! same happens closer than about 10⁻⁴⁰ a to the wire, where Bulirsch's iteration in `ellip` stops
//! converging; at 10⁻¹⁵ a the field still matches μ0 I/(2π d) to 2·10⁻¹⁶.
//!
//! ## Accuracy
//!
//! Against magpylib 6.3 (`tests/data/biot_savart_magpylib.tsv`, rescaled to the same μ0) the loop,
//! the closed square polyline and the dipole agree to ≤ 1·10⁻¹⁵ relative per point. The loop's
//! Jacobian is analytic; the integrals agree with a fine quadrature to 10⁻¹², the two evaluation
//! regimes agree to 10⁻¹³ where they meet, and the Jacobians of all sources match central finite
//! differences and are traceless (and symmetric, for closed circuits) to rounding. An open
//! [`Segment`] alone does not conserve current, so its Jacobian is traceless but *not* symmetric.
//!
//! ## Point dipole ([`Dipole`])
//!
//! ```text
//! B    = μ0/(4π) · ( 3 r (m·r)/|r|⁵ − m/|r|³ ),
//! J_ij = μ0/(4π) · ( 3 (δ_ij (m·r) + r_i m_j + m_i r_j)/|r|⁵ − 15 r_i r_j (m·r)/|r|⁷ ),
//! ```
//!
//! with r measured from the dipole; non-finite at the dipole itself.
//!
//! ## References
//!
//! - J. D. Jackson, *Classical Electrodynamics*, 3rd ed., §5.5 (loop) and §5.6 (dipole).
//! - J. D. Hanson, S. P. Hirshman, "Compact expressions for the Biot–Savart fields of a filamentary
//!   segment", Phys. Plasmas 9, 4410 (2002).
//! - J. Simpson et al., "Simple analytic expressions for the magnetic field of a circular current loop",
//!   NASA Tech. Rep. (2001).
//! - M. Ortner et al., "Numerically stable and computationally efficient expression for the magnetic
//!   field of a current loop", Magnetism 3, 11 (2023) — the formulation magpylib uses.
//! - R. Bulirsch, "Numerical calculation of elliptic integrals and elliptic functions III",
//!   Numer. Math. 13, 305 (1969); DLMF §19.5 (series) and §19.4 (derivatives).

use std::f64::consts::{FRAC_PI_2, PI};
use std::sync::Arc;

use rayon::prelude::*;

use crate::{Mat3, Vec3, MU0};

/// μ0 of CODATA 2022, 1.25663706127·10⁻⁶ T·m/A, i.e. `scipy.constants.mu_0` of SciPy ≥ 1.15.
///
/// magpylib 6.3 (which made `tests/data/biot_savart_magpylib.tsv`) multiplies its H-fields by
/// `scipy.constants.mu_0`, and the reference data match this value: the on-axis loop point agrees to
/// 4·10⁻¹⁶ with it, to 1.3·10⁻¹⁰ with 4π·10⁻⁷ and to 6.8·10⁻¹⁰ with CODATA 2018 (1.25663706212·10⁻⁶).
/// The sources of this module use [`crate::MU0`]; multiply by `MU0_CODATA / MU0` to compare with
/// magpylib.
pub const MU0_CODATA: f64 = 1.256_637_061_27e-6;

/// μ0/(4π).
const MU0_4PI: f64 = MU0 / (4.0 * PI);

/// A source of magnetic field.
pub trait FieldSource: Send + Sync {
    /// The flux density B (T) at `r` (m).
    fn field(&self, r: &Vec3) -> Vec3;

    /// B (T) and its Jacobian J_ij = ∂B_i/∂x_j (T/m) at `r` (m).
    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3);

    /// The Jacobian alone (T/m).
    fn jacobian(&self, r: &Vec3) -> Mat3 {
        self.field_and_jacobian(r).1
    }

    /// [`FieldSource::field`] at many points, in parallel (rayon).
    fn fields_at(&self, points: &[Vec3]) -> Vec<Vec3> {
        points.par_iter().map(|p| self.field(p)).collect()
    }

    /// [`FieldSource::field_and_jacobian`] at many points, in parallel (rayon).
    fn fields_and_jacobians_at(&self, points: &[Vec3]) -> Vec<(Vec3, Mat3)> {
        points
            .par_iter()
            .map(|p| self.field_and_jacobian(p))
            .collect()
    }
}

/// A finite straight filament from `start` to `end` carrying `current` (A) in that direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Segment {
    /// First end (m).
    pub start: Vec3,
    /// Second end (m); the current flows from `start` to `end`.
    pub end: Vec3,
    /// Current (A).
    pub current: f64,
}

impl Segment {
    /// A segment from `start` to `end` carrying `current` (A).
    pub fn new(start: Vec3, end: Vec3, current: f64) -> Self {
        Self {
            start,
            end,
            current,
        }
    }

    /// The geometric factors (c, s, r₁, r₂, n₁, n₂, n₁n₂, h) of the module docs, without μ0 I/(4π).
    #[inline]
    fn geometry(&self, r: &Vec3) -> SegmentGeometry {
        let l = self.end - self.start;
        let r1 = r - self.start;
        let r2 = r - self.end;
        let n1 = r1.norm();
        let n2 = r2.norm();
        let c = l.cross(&r1);
        let g = n1 * n2;
        let dot = r1.dot(&r2);
        let h = if dot < 0.0 {
            c.norm_squared() / (g - dot)
        } else {
            g + dot
        };
        let s = (n1 + n2) / (g * h);
        SegmentGeometry {
            l,
            r1,
            r2,
            n1,
            n2,
            c,
            g,
            h,
            s,
        }
    }
}

struct SegmentGeometry {
    l: Vec3,
    r1: Vec3,
    r2: Vec3,
    n1: f64,
    n2: f64,
    c: Vec3,
    g: f64,
    h: f64,
    s: f64,
}

impl FieldSource for Segment {
    fn field(&self, r: &Vec3) -> Vec3 {
        let geo = self.geometry(r);
        geo.c * (MU0_4PI * self.current * geo.s)
    }

    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        let SegmentGeometry {
            l,
            r1,
            r2,
            n1,
            n2,
            c,
            g,
            h,
            s,
        } = self.geometry(r);
        let k = MU0_4PI * self.current;
        let u1 = r1 / n1;
        let u2 = r2 / n2;
        let grad_g = u1 * n2 + u2 * n1;
        let grad_h = (u1 + u2) * (n1 + n2);
        let grad_s = (u1 + u2) / (g * h) - (grad_g / g + grad_h / h) * s;
        let jac = (l.cross_matrix() * s + c * grad_s.transpose()) * k;
        (c * (k * s), jac)
    }
}

/// A chain of straight segments through `vertices`, closed back to the first vertex if `closed`.
#[derive(Debug, Clone, PartialEq)]
pub struct Polyline {
    /// Vertices (m), in the direction of the current.
    pub vertices: Vec<Vec3>,
    /// Whether a last segment joins the last vertex to the first.
    pub closed: bool,
    /// Current (A).
    pub current: f64,
}

impl Polyline {
    /// A polyline through `vertices` carrying `current` (A) in vertex order.
    pub fn new(vertices: Vec<Vec3>, closed: bool, current: f64) -> Self {
        Self {
            vertices,
            closed,
            current,
        }
    }

    /// A closed planar rectangle (e.g. one loop of a saddle coil), `width` along `axis_u` and `height`
    /// along `axis_v`, centred on `centre`. The current circulates counter-clockwise seen from
    /// +(u × v), i.e. the vertices are centre + (∓w/2) u + (∓h/2) v in the order
    /// (−,−), (+,−), (+,+), (−,+).
    ///
    /// `axis_u` is normalised and `axis_v` made orthogonal to it (Gram–Schmidt) and normalised.
    ///
    /// # Errors
    /// [`crate::Error::InvalidOption`] if the axes are zero, non-finite or parallel, or the sizes are
    /// not finite and positive.
    pub fn rectangle(
        centre: Vec3,
        axis_u: Vec3,
        axis_v: Vec3,
        width: f64,
        height: f64,
        current: f64,
    ) -> crate::Result<Self> {
        if !(width.is_finite() && width > 0.0 && height.is_finite() && height > 0.0) {
            return Err(crate::Error::InvalidOption(format!(
                "rectangle: width {width} and height {height} must be finite and positive"
            )));
        }
        let u = unit(&axis_u, "rectangle axis_u")?;
        let v = unit(
            &(axis_v - u * u.dot(&axis_v)),
            "rectangle axis_v (orthogonal to axis_u)",
        )?;
        let (hu, hv) = (u * (0.5 * width), v * (0.5 * height));
        Ok(Self::new(
            vec![
                centre - hu - hv,
                centre + hu - hv,
                centre + hu + hv,
                centre - hu + hv,
            ],
            true,
            current,
        ))
    }

    /// A closed regular `sides`-gon inscribed in the circle of [`CircularLoop::new`]`(centre, normal,
    /// radius, current)`, with the same sense of circulation; its field tends to the loop's as
    /// 1/sides².
    ///
    /// # Errors
    /// [`crate::Error::InvalidOption`] if `normal` is zero or non-finite, `radius` not finite and
    /// positive, or `sides < 3`.
    pub fn regular_polygon(
        centre: Vec3,
        normal: Vec3,
        radius: f64,
        sides: usize,
        current: f64,
    ) -> crate::Result<Self> {
        if sides < 3 {
            return Err(crate::Error::InvalidOption(format!(
                "regular_polygon: needs at least 3 sides, got {sides}"
            )));
        }
        let lp = CircularLoop::new(centre, normal, radius, current)?;
        let (u, v) = perpendicular_basis(&lp.normal);
        let vertices = (0..sides)
            .map(|i| {
                let t = 2.0 * PI * (i as f64) / (sides as f64);
                centre + (u * t.cos() + v * t.sin()) * radius
            })
            .collect();
        Ok(Self::new(vertices, true, current))
    }

    /// The straight segments, including the closing one if `closed` (and the polyline has ≥ 2 vertices).
    pub fn segments(&self) -> impl Iterator<Item = Segment> + '_ {
        let n = self.vertices.len();
        let count = if self.closed && n > 1 {
            n
        } else {
            n.saturating_sub(1)
        };
        (0..count)
            .map(move |i| Segment::new(self.vertices[i], self.vertices[(i + 1) % n], self.current))
    }
}

impl FieldSource for Polyline {
    fn field(&self, r: &Vec3) -> Vec3 {
        self.segments().map(|s| s.field(r)).sum()
    }

    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        self.segments()
            .map(|s| s.field_and_jacobian(r))
            .fold((Vec3::zeros(), Mat3::zeros()), |(b, j), (db, dj)| {
                (b + db, j + dj)
            })
    }
}

/// A circular filament: `centre` (m), unit `normal`, `radius` (m), `current` (A) flowing
/// counter-clockwise seen from +`normal` (so the field at the centre points along +`normal` for
/// positive current). See the module docs for the formulas.
///
/// The fields assume `normal` is a unit vector ([`CircularLoop::new`] ensures it) and `radius > 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CircularLoop {
    /// Centre (m).
    pub centre: Vec3,
    /// Unit normal; the current is counter-clockwise seen from +normal.
    pub normal: Vec3,
    /// Radius (m).
    pub radius: f64,
    /// Current (A).
    pub current: f64,
}

/// Switch from the hypergeometric series to the K, E closed forms at m = k² = 0.4.
const SERIES_LIMIT: f64 = 0.4;

impl CircularLoop {
    /// A loop with the given centre, normal (normalised here), radius and current.
    ///
    /// # Errors
    /// [`crate::Error::InvalidOption`] if `normal` is zero or non-finite or `radius` is not finite and
    /// positive.
    pub fn new(centre: Vec3, normal: Vec3, radius: f64, current: f64) -> crate::Result<Self> {
        if !(radius.is_finite() && radius > 0.0) {
            return Err(crate::Error::InvalidOption(format!(
                "circular loop: radius {radius} must be finite and positive"
            )));
        }
        Ok(Self {
            centre,
            normal: unit(&normal, "circular loop normal")?,
            radius,
            current,
        })
    }

    /// The magnetic moment I π a² n (A m²) of the loop; its far field is that of a [`Dipole`].
    pub fn dipole_moment(&self) -> Vec3 {
        self.normal * (self.current * PI * self.radius * self.radius)
    }

    /// Cylindrical decomposition of `r` in the loop frame: (ρ̂ or 0 on the axis, ρ, z), lengths in m.
    #[inline]
    fn cylindrical(&self, r: &Vec3) -> (Vec3, f64, f64) {
        let d = r - self.centre;
        let z = self.normal.dot(&d);
        let rho_vec = d - self.normal * z;
        let rho = rho_vec.norm();
        let rho_hat = if rho > 0.0 {
            rho_vec / rho
        } else {
            Vec3::zeros()
        };
        (rho_hat, rho, z)
    }
}

impl FieldSource for CircularLoop {
    fn field(&self, r: &Vec3) -> Vec3 {
        let (rho_hat, rho, z) = self.cylindrical(r);
        let c = loop_cylindrical(rho / self.radius, z / self.radius, false);
        let p = MU0_4PI * self.current / self.radius;
        (rho_hat * c.b_rho + self.normal * c.b_z) * p
    }

    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        let (rho_hat, rho, z) = self.cylindrical(r);
        let c = loop_cylindrical(rho / self.radius, z / self.radius, true);
        let p = MU0_4PI * self.current / self.radius;
        let n = &self.normal;
        let b = (rho_hat * c.b_rho + n * c.b_z) * p;
        let rr = rho_hat * rho_hat.transpose();
        let nn = n * n.transpose();
        let jac = (rr * c.drho_b_rho
            + (Mat3::identity() - nn - rr) * c.b_rho_over_rho
            + rho_hat * n.transpose() * c.dz_b_rho
            + n * rho_hat.transpose() * c.drho_b_z
            + nn * c.dz_b_z)
            * (p / self.radius);
        (b, jac)
    }
}

/// Dimensionless loop field (unit radius, prefactor μ0 I/(4π a) omitted) in cylindrical components.
#[derive(Debug, Clone, Copy, Default)]
struct LoopCylindrical {
    b_rho_over_rho: f64,
    b_rho: f64,
    b_z: f64,
    drho_b_rho: f64,
    dz_b_rho: f64,
    drho_b_z: f64,
    dz_b_z: f64,
}

/// The integrals T_0, T_1, T_2 and U of the module docs for one exponent ν.
#[derive(Debug, Clone, Copy)]
struct LoopIntegrals {
    t0: f64,
    t1: f64,
    t2: f64,
    u: f64,
}

/// Placeholder for integrals that are not needed (field without Jacobian).
const UNUSED_INTEGRALS: LoopIntegrals = LoopIntegrals {
    t0: 0.0,
    t1: 0.0,
    t2: 0.0,
    u: 0.0,
};

/// T_j^ν and U^ν by their hypergeometric series; for m < [`SERIES_LIMIT`].
fn integrals_series(nu: f64, m: f64) -> LoopIntegrals {
    // a_n = (ν)_n/n! mⁿ, c_n = (1/2)_n/n!; all terms are positive.
    let (mut a, mut c) = (1.0_f64, 1.0_f64);
    let c1 = 0.5;
    let c2 = 0.375;
    let (mut t0, mut t1, mut t2, mut u) = (1.0, c1, c2, 0.0);
    // b_n = (ν)_n/n! m^{n-1}, the coefficients of U. Iteration n adds the terms of index k = n + 1.
    let mut b = 0.0_f64;
    for n in 0..400_u32 {
        let nf = f64::from(n);
        let ratio = (nu + nf) / (nf + 1.0);
        a *= ratio * m;
        b = if n == 0 { nu } else { b * ratio * m };
        c *= (nf + 0.5) / (nf + 1.0); // now c_{n+1}
        let c_1 = c * (nf + 1.5) / (nf + 2.0);
        let c_2 = c_1 * (nf + 2.5) / (nf + 3.0);
        let k = nf + 1.0;
        let d0 = a * c;
        t0 += d0;
        t1 += a * c_1;
        t2 += a * c_2;
        u += b * c * k / (k + 1.0);
        if d0 <= 1e-17 * t0 {
            break;
        }
    }
    LoopIntegrals {
        t0: FRAC_PI_2 * t0,
        t1: FRAC_PI_2 * t1,
        t2: FRAC_PI_2 * t2,
        u: FRAC_PI_2 * u,
    }
}

/// T_j^ν and U^ν for ν = 3/2 and 5/2 from K and E; for m ≥ [`SERIES_LIMIT`]. `mc` = 1 − m.
fn integrals_closed(m: f64, mc: f64) -> (LoopIntegrals, LoopIntegrals) {
    let kc = mc.sqrt();
    let big_k = ellip::cel1(kc).unwrap_or(f64::INFINITY);
    let big_e = ellip::cel2(kc, 1.0, mc).unwrap_or(f64::NAN);
    let l_p05 = big_e;
    let l_m05 = big_k;
    let l_m15 = big_e / mc;
    let l_m25 = (2.0 * (1.0 + mc) * big_e - mc * big_k) / (3.0 * mc * mc);
    let make = |l0: f64, l1: f64, l2: f64| {
        let t0 = l0;
        let t1 = (l0 - l1) / m;
        let t2 = (l0 - 2.0 * l1 + l2) / (m * m);
        LoopIntegrals {
            t0,
            t1,
            t2,
            u: (2.0 * t1 - t0) / m,
        }
    };
    (make(l_m15, l_m05, l_p05), make(l_m25, l_m15, l_m05))
}

/// The dimensionless loop field at (ρ, z) in units of the radius (see the module docs).
fn loop_cylindrical(rho: f64, z: f64, with_jacobian: bool) -> LoopCylindrical {
    let x0 = (1.0 + rho) * (1.0 + rho) + z * z;
    if x0.is_infinite() && !z.is_nan() {
        // Infinitely far away (or beyond the range of f64): no field.
        return LoopCylindrical::default();
    }
    let m = 4.0 * rho / x0;
    let mc = ((1.0 - rho) * (1.0 - rho) + z * z) / x0;
    let (i3, i5) = if m < SERIES_LIMIT {
        (
            integrals_series(1.5, m),
            if with_jacobian {
                integrals_series(2.5, m)
            } else {
                UNUSED_INTEGRALS
            },
        )
    } else {
        integrals_closed(m, mc)
    };
    let x15 = x0.powf(-1.5);
    let x25 = x15 / x0;
    let mut out = LoopCylindrical {
        b_rho_over_rho: 16.0 * z * x25 * i3.u,
        b_rho: 16.0 * z * x25 * i3.u * rho,
        b_z: 4.0 * x15 * ((1.0 + rho) * i3.t0 - 2.0 * rho * i3.t1),
        ..LoopCylindrical::default()
    };
    if with_jacobian {
        out.dz_b_z = -12.0 * z * x25 * ((1.0 + rho) * i5.t0 - 2.0 * rho * i5.t1);
        out.dz_b_rho = 4.0 * x15 * m * i3.u - 12.0 * z * z * x25 * m * i5.u;
        out.drho_b_z = -(4.0 * x15 * m * i3.u
            + 12.0 * x25 * (4.0 * rho * i5.t2 - (1.0 + rho) * (1.0 + rho) * m * i5.u));
        out.drho_b_rho = -12.0 * z * x25 * ((1.0 + rho) * m * i5.u - 2.0 * (2.0 * i5.t2 - i5.t1));
    }
    out
}

/// A point magnetic dipole with `moment` (A m²) at `position` (m).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Dipole {
    /// Position (m).
    pub position: Vec3,
    /// Magnetic moment (A m²).
    pub moment: Vec3,
}

impl Dipole {
    /// A dipole with `moment` (A m²) at `position` (m).
    pub fn new(position: Vec3, moment: Vec3) -> Self {
        Self { position, moment }
    }
}

impl FieldSource for Dipole {
    fn field(&self, r: &Vec3) -> Vec3 {
        let d = r - self.position;
        let r2 = d.norm_squared();
        let inv3 = 1.0 / (r2 * r2.sqrt());
        (d * (3.0 * self.moment.dot(&d) / r2) - self.moment) * (MU0_4PI * inv3)
    }

    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        let d = r - self.position;
        let m = &self.moment;
        let r2 = d.norm_squared();
        let inv3 = 1.0 / (r2 * r2.sqrt());
        let inv5 = inv3 / r2;
        let md = m.dot(&d);
        let b = (d * (3.0 * md / r2) - m) * (MU0_4PI * inv3);
        let jac = ((Mat3::identity() * md + d * m.transpose() + m * d.transpose()) * (3.0 * inv5)
            - d * d.transpose() * (15.0 * md * inv5 / r2))
            * MU0_4PI;
        (b, jac)
    }
}

/// The sum of several sources.
#[derive(Default)]
pub struct Superposition(pub Vec<Box<dyn FieldSource>>);

impl Superposition {
    /// No sources (zero field).
    pub fn new() -> Self {
        Self(Vec::new())
    }

    /// Adds a source.
    pub fn push<S: FieldSource + 'static>(&mut self, source: S) {
        self.0.push(Box::new(source));
    }

    /// Adds a source, builder style.
    pub fn with<S: FieldSource + 'static>(mut self, source: S) -> Self {
        self.push(source);
        self
    }

    /// Number of sources.
    pub fn len(&self) -> usize {
        self.0.len()
    }

    /// Whether there are no sources.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

impl std::fmt::Debug for Superposition {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Superposition({} sources)", self.0.len())
    }
}

impl FromIterator<Box<dyn FieldSource>> for Superposition {
    fn from_iter<T: IntoIterator<Item = Box<dyn FieldSource>>>(iter: T) -> Self {
        Self(iter.into_iter().collect())
    }
}

impl FieldSource for Superposition {
    fn field(&self, r: &Vec3) -> Vec3 {
        self.0.as_slice().field(r)
    }

    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        self.0.as_slice().field_and_jacobian(r)
    }
}

impl<S: FieldSource> FieldSource for [S] {
    fn field(&self, r: &Vec3) -> Vec3 {
        self.iter().map(|s| s.field(r)).sum()
    }

    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        self.iter()
            .map(|s| s.field_and_jacobian(r))
            .fold((Vec3::zeros(), Mat3::zeros()), |(b, j), (db, dj)| {
                (b + db, j + dj)
            })
    }
}

impl<S: FieldSource> FieldSource for Vec<S> {
    fn field(&self, r: &Vec3) -> Vec3 {
        self.as_slice().field(r)
    }

    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        self.as_slice().field_and_jacobian(r)
    }
}

impl<S: FieldSource + ?Sized> FieldSource for Box<S> {
    fn field(&self, r: &Vec3) -> Vec3 {
        (**self).field(r)
    }

    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        (**self).field_and_jacobian(r)
    }
}

impl<S: FieldSource + ?Sized> FieldSource for Arc<S> {
    fn field(&self, r: &Vec3) -> Vec3 {
        (**self).field(r)
    }

    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        (**self).field_and_jacobian(r)
    }
}

impl<S: FieldSource + ?Sized> FieldSource for &S {
    fn field(&self, r: &Vec3) -> Vec3 {
        (**self).field(r)
    }

    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        (**self).field_and_jacobian(r)
    }
}

/// `v / |v|`, or an error naming `what` if `v` is zero or not finite.
fn unit(v: &Vec3, what: &str) -> crate::Result<Vec3> {
    let n = v.norm();
    if n.is_finite() && n > 0.0 {
        Ok(v / n)
    } else {
        Err(crate::Error::InvalidOption(format!(
            "{what} must be a finite non-zero vector, got ({}, {}, {})",
            v.x, v.y, v.z
        )))
    }
}

/// Two unit vectors u, v with (u, v, n) right-handed and orthonormal, for a unit `n`.
fn perpendicular_basis(n: &Vec3) -> (Vec3, Vec3) {
    // Cross with the coordinate axis least aligned with n.
    let a = if n.x.abs() <= n.y.abs() && n.x.abs() <= n.z.abs() {
        Vec3::x()
    } else if n.y.abs() <= n.z.abs() {
        Vec3::y()
    } else {
        Vec3::z()
    };
    let u = a.cross(n).normalize();
    (u, n.cross(&u))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The series and the closed forms agree where they meet, and on either side of the switch.
    #[test]
    fn series_matches_closed_form() {
        for &m in &[0.2, 0.3, SERIES_LIMIT, 0.5, 0.6] {
            let (c3, c5) = integrals_closed(m, 1.0 - m);
            for (nu, c) in [(1.5, c3), (2.5, c5)] {
                let s = integrals_series(nu, m);
                for (a, b) in [(s.t0, c.t0), (s.t1, c.t1), (s.t2, c.t2), (s.u, c.u)] {
                    assert!(
                        (a - b).abs() <= 1e-13 * a.abs(),
                        "m {m} nu {nu}: {a} vs {b}"
                    );
                }
            }
        }
    }

    /// The integrals against a fine midpoint rule (the integrand is smooth and periodic).
    #[test]
    fn integrals_against_quadrature() {
        for &m in &[0.0, 0.1, 0.39, 0.41, 0.8, 0.95] {
            for nu in [1.5, 2.5] {
                let n = 4000;
                let h = FRAC_PI_2 / f64::from(n);
                let mut q = [0.0; 3];
                let mut qu = 0.0;
                for i in 0..n {
                    let s = ((f64::from(i) + 0.5) * h).sin().powi(2);
                    let w = (1.0 - m * s).powf(-nu) * h;
                    q[0] += w;
                    q[1] += s * w;
                    q[2] += s * s * w;
                    qu += (2.0 * s - 1.0) * w;
                }
                let got = if m < SERIES_LIMIT {
                    integrals_series(nu, m)
                } else if nu == 1.5 {
                    integrals_closed(m, 1.0 - m).0
                } else {
                    integrals_closed(m, 1.0 - m).1
                };
                for (a, b) in [(got.t0, q[0]), (got.t1, q[1]), (got.t2, q[2])] {
                    assert!(
                        (a - b).abs() <= 1e-12 * b.abs(),
                        "m {m} nu {nu}: {a} vs {b}"
                    );
                }
                if m > 0.0 {
                    assert!((got.u * m - qu).abs() <= 1e-12 * q[0], "U at m {m}");
                }
            }
        }
    }
}
