//! Geometric coil models: coils described by their conductors, fields by the exact Biot–Savart law.
//!
//! Coil c is a list of elements, each per ampere in the coil ([`Element`]):
//!
//! - a circular **loop** of `turns` filaments (centre, unit normal, radius): B = n_t · B_loop, by
//!   elliptic integrals ([`crate::field::biot_savart::CircularLoop`]);
//! - a **polyline** of straight segments, `turns` times, open or closed (closed form of Hanson &
//!   Hirshman, [`crate::field::biot_savart::Polyline`]);
//! - a point **dipole** of moment m (A·m² per A) ([`crate::field::biot_savart::Dipole`]).
//!
//! Its field and Jacobian are the sums over its elements ([`crate::field::CoilField`]); they hold
//! anywhere off the wires, so a geometric model serves small coils a few centimetres from the sensors,
//! where no VSH expansion converges.
//!
//! ## Pose of a coil ([`Pose`])
//!
//! A built coil differs from its drawing by a rigid motion and a winding error. With the coil's anchor
//! a (the mean of its elements' centres), a pose (t, ω, s) maps every point p of the drawing to
//! a + t + R(ω)(p − a), every direction d to R(ω) d, and every current (turns, moment) by the factor s,
//! R(ω) = exp(\[ω\]_×) the rotation by |ω| about ω/|ω|. The field of the posed coil is
//!
//! B'(r) = s R B(Rᵀ(r − a − t) + a),
//!
//! and its derivatives at any pose ([`Coil::pose_jacobian`]), with B, J the posed coil's field and
//! Jacobian at r and a' = a + t:
//!
//! ∂B'/∂t = −J,   ∂B'/∂φ_k = e_k × B − J (e_k × (r − a')),   ∂B'/∂s = B/s,
//!
//! where φ is a small rotation applied after R(ω) about a'. Since δ(R v) = (J_l(ω) δω) × R v with the
//! left Jacobian of SO(3), J_l(ω) = I + (1 − cos θ)/θ² \[ω\]_× + (θ − sin θ)/θ³ \[ω\]_×², θ = |ω|, the
//! derivative with respect to ω is ∂B'/∂φ · J_l(ω). A coil whose elements are all loops and dipoles on
//! one axis ([`Coil::axis`]) does not change under rotation about that axis; its pose uses the two
//! rotations about axes perpendicular to it.
//!
//! ## Shield images ([`Shield`])
//!
//! Near the wall of a magnetically shielded room, a coil's field includes that of its image in the
//! high-permeability wall. For a plane wall through p with unit normal n, the reflection
//! x ↦ M x + b (M = I − 2nnᵀ, b = 2(n·p)n) maps each conductor to its image, which carries κ times
//! the current along the mirrored path (κ = (μ_r − 1)/(μ_r + 1); κ = 1, μ_r → ∞, is exact for an
//! infinite plane and makes the tangential field vanish on it). A loop's image has centre Mc + b and
//! normal −Mn, a dipole's moment −κMm (pseudovectors). Only single reflections are modelled (no images
//! of images between two walls). The image of the posed coil is the image coil posed by
//! (Mt, −Mω, s) about its own anchor Ma + b (M R(ω) M = R(−Mω)), so its pose derivatives are those of
//! the image coil times M (translation) and −M (rotation).
//!
//! The effective moment of a coil is m = Σ turns·π a² n (loops) + Σ turns·½ Σ_i v_i × v_{i+1}
//! (closed polylines) + Σ m (dipoles) per ampere ([`Coil::moment`]).
//!
//! ## The model's own error ([`GeometricModel::model_errors`])
//!
//! No drawing is the coil: a winding, a lead, a wall not modelled, a finite coil drawn as a point
//! dipole. Coil c's model error at r, δB_c(r) = B_c(r) − B̂_c(r), is taken as a zero-mean random
//! vector, independent between coils, of relative RMS size ε_c:
//!
//! E[δB_c(r) δB_c'(r)ᵀ] = δ_cc' ε_c² |B̂_c(r)|² I₃ / 3,
//!
//! so that ε_c is the nRMSE a mapping of coil c along random axes would show (E(n·δB)² = ε_c²|B̂|²/3
//! against E(n·B̂)² = |B̂|²/3). It is the geometric counterpart of a VSH model's
//! [`crate::model::ModelError`], and the calibration carries it the same way
//! ([`crate::calibrate::ErrorTerms`]): in the test of each fit's residual and in its covariance.
//! ε_c = 0 (the default) states that the drawing is exact; `geometry.json` may state ε per coil or for
//! every coil, and `fit-geometry` records the one its residuals show ([`refine`]).

pub mod refine;

use nalgebra::Rotation3;

use crate::field::biot_savart::{CircularLoop, Dipole, FieldSource, Polyline};
use crate::field::{CoilField, ModelKind};
use crate::{Error, Mat3, Vec3};

/// One conductor of a coil, per ampere in the coil (module doc).
#[derive(Clone, Debug, PartialEq)]
pub enum Element {
    /// A circular loop of `turns` filaments.
    Loop {
        /// Centre (m).
        centre: Vec3,
        /// Unit normal; the current is counter-clockwise seen from +normal.
        normal: Vec3,
        /// Radius (m).
        radius: f64,
        /// Number of turns (the current in the filament per ampere in the coil; may be fractional).
        turns: f64,
    },
    /// Straight segments through `points`, `turns` times, closed back to the first point if `closed`.
    Polyline {
        /// Vertices (m), in the direction of the current.
        points: Vec<Vec3>,
        /// Whether a last segment joins the last point to the first.
        closed: bool,
        /// Number of turns.
        turns: f64,
    },
    /// A point dipole.
    Dipole {
        /// Position (m).
        position: Vec3,
        /// Moment per ampere in the coil (A·m²/A).
        moment: Vec3,
    },
}

impl Element {
    /// The element's image in the plane wall `plane` with strength `kappa` (module doc).
    pub fn mirrored(&self, plane: &Plane, kappa: f64) -> Element {
        let m = plane.reflection();
        // An axial vector (normal, moment) under a reflection: −M v.
        let axial = |v: &Vec3| -(m * v);
        self.transformed(|p| plane.reflect(p), axial, axial, kappa)
    }

    /// The element with its points mapped by `point`, a loop's normal by `normal`, a dipole's moment
    /// by `moment`, and its turns and moment scaled by `factor`: the one shape of [`Self::mirrored`]
    /// and [`Self::posed`].
    fn transformed(
        &self,
        point: impl Fn(&Vec3) -> Vec3,
        normal: impl Fn(&Vec3) -> Vec3,
        moment: impl Fn(&Vec3) -> Vec3,
        factor: f64,
    ) -> Element {
        match self {
            Element::Loop {
                centre,
                normal: n,
                radius,
                turns,
            } => Element::Loop {
                centre: point(centre),
                normal: normal(n),
                radius: *radius,
                turns: turns * factor,
            },
            Element::Polyline {
                points,
                closed,
                turns,
            } => Element::Polyline {
                points: points.iter().map(point).collect(),
                closed: *closed,
                turns: turns * factor,
            },
            Element::Dipole {
                position,
                moment: v,
            } => Element::Dipole {
                position: point(position),
                moment: moment(v) * factor,
            },
        }
    }

    /// The element's Biot–Savart source at 1 A in the coil.
    fn source(&self) -> Source {
        match self {
            Element::Loop {
                centre,
                normal,
                radius,
                turns,
            } => Source::Loop(CircularLoop {
                centre: *centre,
                normal: *normal,
                radius: *radius,
                current: *turns,
            }),
            Element::Polyline {
                points,
                closed,
                turns,
            } => Source::Polyline(Polyline::new(points.clone(), *closed, *turns)),
            Element::Dipole { position, moment } => Source::Dipole(Dipole::new(*position, *moment)),
        }
    }

    /// The element's centre: a loop's centre, a dipole's position, a polyline's mean vertex.
    pub fn centre(&self) -> Vec3 {
        match self {
            Element::Loop { centre, .. } => *centre,
            Element::Dipole { position, .. } => *position,
            Element::Polyline { points, .. } => crate::model::mean(points),
        }
    }

    /// The element's magnetic moment per ampere (A·m²/A); an open polyline's is that of the closed
    /// one.
    pub fn moment(&self) -> Vec3 {
        match self {
            Element::Loop {
                normal,
                radius,
                turns,
                ..
            } => normal * (turns * std::f64::consts::PI * radius * radius),
            Element::Dipole { moment, .. } => *moment,
            Element::Polyline { points, turns, .. } => {
                let n = points.len();
                let a: Vec3 = (0..n).map(|i| points[i].cross(&points[(i + 1) % n])).sum();
                a * (0.5 * turns)
            }
        }
    }

    /// The element moved by `pose` about the anchor `anchor` (module doc).
    pub fn posed(&self, pose: &Pose, anchor: &Vec3) -> Element {
        let rot = pose.rotation();
        self.transformed(
            |p| anchor + pose.translation + rot * (p - anchor),
            |n| (rot * n).normalize(),
            |v| rot * v,
            pose.scale,
        )
    }
}

/// A Biot–Savart source of one element.
#[derive(Clone, Debug)]
enum Source {
    Loop(CircularLoop),
    Polyline(Polyline),
    Dipole(Dipole),
}

impl Source {
    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        match self {
            Source::Loop(s) => s.field_and_jacobian(r),
            Source::Polyline(s) => s.field_and_jacobian(r),
            Source::Dipole(s) => s.field_and_jacobian(r),
        }
    }
}

/// A rigid motion and winding factor of a coil (module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Pose {
    /// Translation t (m).
    pub translation: Vec3,
    /// Rotation vector ω (rad): the rotation by |ω| about ω/|ω|.
    pub rotation: Vec3,
    /// Current factor s (turns × area relative to the drawing).
    pub scale: f64,
}

impl Default for Pose {
    fn default() -> Self {
        Pose {
            translation: Vec3::zeros(),
            rotation: Vec3::zeros(),
            scale: 1.0,
        }
    }
}

impl Pose {
    /// R(ω).
    pub fn rotation(&self) -> Mat3 {
        *Rotation3::new(self.rotation).matrix()
    }

    /// The rotation angle |ω| (rad).
    pub fn angle(&self) -> f64 {
        self.rotation.norm()
    }
}

/// The left Jacobian of SO(3) at ω: δ(R(ω) v) = (J_l(ω) δω) × R(ω) v.
fn left_jacobian(w: &Vec3) -> Mat3 {
    let th = w.norm();
    let k = w.cross_matrix();
    if th < 1e-8 {
        return Mat3::identity() + k * 0.5 + k * k / 6.0;
    }
    Mat3::identity() + k * ((1.0 - th.cos()) / (th * th)) + k * k * ((th - th.sin()) / th.powi(3))
}

/// A plane wall of a magnetic shield: a point on it and its unit normal.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Plane {
    /// A point of the plane (m).
    pub point: Vec3,
    /// Unit normal.
    pub normal: Vec3,
}

impl Plane {
    /// M = I − 2nnᵀ.
    pub fn reflection(&self) -> Mat3 {
        Mat3::identity() - self.normal * self.normal.transpose() * 2.0
    }

    /// The mirror image of the point `p`.
    pub fn reflect(&self, p: &Vec3) -> Vec3 {
        p - self.normal * (2.0 * self.normal.dot(&(p - self.point)))
    }
}

/// The high-permeability walls whose images the coils' fields include (module doc).
#[derive(Clone, Debug, PartialEq)]
pub struct Shield {
    /// Image strength κ = (μ_r − 1)/(μ_r + 1), in [0, 1].
    pub kappa: f64,
    /// The walls.
    pub planes: Vec<Plane>,
}

/// One coil: a name and its elements, per ampere, and its shield images.
#[derive(Clone, Debug)]
pub struct Coil {
    /// Name, as in the responses and mappings.
    pub name: String,
    /// Its conductors.
    pub elements: Vec<Element>,
    sources: Vec<Source>,
    /// The shield the images are of, and per wall its reflection matrix and image coil.
    shield: Option<std::sync::Arc<Shield>>,
    images: Vec<(Mat3, Coil)>,
}

impl Coil {
    /// A coil from its elements, checked: at least one element, finite numbers, unit normals (made
    /// so), positive radii, polylines of at least two points.
    pub fn new(name: &str, elements: Vec<Element>) -> Result<Self, Error> {
        let bad = |what: String| Error::InvalidOption(format!("coil {name}: {what}"));
        if elements.is_empty() {
            return Err(bad("has no elements".into()));
        }
        let mut checked = Vec::with_capacity(elements.len());
        for (i, e) in elements.into_iter().enumerate() {
            let finite = |v: &Vec3| v.iter().all(|x| x.is_finite());
            match e {
                Element::Loop {
                    centre,
                    normal,
                    radius,
                    turns,
                } => {
                    let n = normal.norm();
                    if !(finite(&centre) && finite(&normal) && n > 0.0) {
                        return Err(bad(format!(
                            "element {i}: loop centre and normal must be finite, the normal non-zero"
                        )));
                    }
                    if !(radius.is_finite() && radius > 0.0 && turns.is_finite()) {
                        return Err(bad(format!(
                            "element {i}: loop radius {radius} must be positive, turns {turns} finite"
                        )));
                    }
                    checked.push(Element::Loop {
                        centre,
                        normal: normal / n,
                        radius,
                        turns,
                    });
                }
                Element::Polyline {
                    ref points, turns, ..
                } => {
                    if points.len() < 2 || !points.iter().all(finite) || !turns.is_finite() {
                        return Err(bad(format!(
                            "element {i}: a polyline needs at least 2 finite points and finite turns"
                        )));
                    }
                    checked.push(e);
                }
                Element::Dipole { position, moment } => {
                    if !(finite(&position) && finite(&moment)) {
                        return Err(bad(format!(
                            "element {i}: dipole position and moment must be finite"
                        )));
                    }
                    checked.push(e);
                }
            }
        }
        Ok(Coil::assemble(name, checked, None))
    }

    /// A coil of checked elements, with the images of `shield`.
    fn assemble(
        name: &str,
        elements: Vec<Element>,
        shield: Option<std::sync::Arc<Shield>>,
    ) -> Coil {
        let sources = elements.iter().map(Element::source).collect();
        let images = shield
            .iter()
            .flat_map(|s| {
                s.planes.iter().map(|plane| {
                    let mirrored: Vec<Element> = elements
                        .iter()
                        .map(|e| e.mirrored(plane, s.kappa))
                        .collect();
                    (plane.reflection(), Coil::assemble(name, mirrored, None))
                })
            })
            .collect();
        Coil {
            name: name.to_string(),
            elements,
            sources,
            shield,
            images,
        }
    }

    /// The coil with the images of `shield` (replacing any it had).
    pub fn with_shield(&self, shield: Option<std::sync::Arc<Shield>>) -> Coil {
        Coil::assemble(&self.name, self.elements.clone(), shield)
    }

    /// The shield whose images the coil's field includes.
    pub fn shield(&self) -> Option<&Shield> {
        self.shield.as_deref()
    }

    /// B (T/A) and J (T/(A·m)) at `r`, shield images included.
    pub fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        let (mut b, mut j) = self.own_field_and_jacobian(r);
        for (_, image) in &self.images {
            let (db, dj) = image.field_and_jacobian(r);
            b += db;
            j += dj;
        }
        (b, j)
    }

    /// B and J of the coil's own conductors, without images.
    fn own_field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        self.sources
            .iter()
            .map(|s| s.field_and_jacobian(r))
            .fold((Vec3::zeros(), Mat3::zeros()), |(b, j), (db, dj)| {
                (b + db, j + dj)
            })
    }

    /// The anchor a: the mean of the elements' centres.
    pub fn anchor(&self) -> Vec3 {
        let c: Vec<Vec3> = self.elements.iter().map(Element::centre).collect();
        crate::model::mean(&c)
    }

    /// The effective moment per ampere (A·m²/A, module doc).
    pub fn moment(&self) -> Vec3 {
        self.elements.iter().map(Element::moment).sum()
    }

    /// The symmetry axis, if every element is a loop or dipole centred on one line along its own
    /// (parallel) axis: the coil does not change under rotation about it.
    pub fn axis(&self) -> Option<Vec3> {
        let a = self.anchor();
        let dir = |e: &Element| match e {
            Element::Loop { normal, .. } => Some(*normal),
            Element::Dipole { moment, .. } => (moment.norm() > 0.0).then(|| moment.normalize()),
            Element::Polyline { .. } => None,
        };
        let n = dir(&self.elements[0])?;
        let scale = self
            .elements
            .iter()
            .map(|e| match e {
                Element::Loop { radius, .. } => *radius,
                _ => 0.0,
            })
            .fold(1e-6, f64::max);
        for e in &self.elements {
            let d = dir(e)?;
            let off = e.centre() - a;
            if d.cross(&n).norm() > 1e-9 || off.cross(&n).norm() > 1e-9 * scale {
                return None;
            }
        }
        Some(n)
    }

    /// The coil moved by `pose` about its anchor.
    pub fn posed(&self, pose: &Pose) -> Coil {
        let a = self.anchor();
        let elements: Vec<Element> = self.elements.iter().map(|e| e.posed(pose, &a)).collect();
        Coil::assemble(&self.name, elements, self.shield.clone())
    }

    /// At `r`, the field B' of the coil posed by `pose` (from this coil as drawn) and its derivatives
    /// with respect to (t, ω, s): 7 columns, module doc. `posed` must be `self.posed(pose)`, and the
    /// scale non-zero.
    pub fn pose_jacobian(&self, posed: &Coil, pose: &Pose, r: &Vec3) -> (Vec3, [Vec3; 7]) {
        let (mut b, mut cols) = self.own_pose_jacobian(posed, pose, r);
        // Each image is the image coil posed by (Mt, −Mω, s): chain rule through M and −M.
        for ((m, image), (_, posed_image)) in self.images.iter().zip(&posed.images) {
            let image_pose = Pose {
                translation: m * pose.translation,
                rotation: -(m * pose.rotation),
                scale: pose.scale,
            };
            let (bi, ci) = image.own_pose_jacobian(posed_image, &image_pose, r);
            b += bi;
            for k in 0..3 {
                for a in 0..3 {
                    cols[k] += ci[a] * m[(a, k)];
                    cols[3 + k] -= ci[3 + a] * m[(a, k)];
                }
            }
            cols[6] += ci[6];
        }
        (b, cols)
    }

    /// [`Coil::pose_jacobian`] of the coil's own conductors, without images.
    fn own_pose_jacobian(&self, posed: &Coil, pose: &Pose, r: &Vec3) -> (Vec3, [Vec3; 7]) {
        let (b, j) = posed.own_field_and_jacobian(r);
        let anchor = self.anchor() + pose.translation;
        let mut cols = [Vec3::zeros(); 7];
        for (k, col) in cols.iter_mut().take(3).enumerate() {
            *col = -j.column(k);
        }
        let d = r - anchor;
        // ∂B/∂φ as a 3 × 3 matrix, columns k = e_k × B − J (e_k × d).
        let mut dphi = Mat3::zeros();
        for k in 0..3 {
            let e = Vec3::ith(k, 1.0);
            dphi.set_column(k, &(e.cross(&b) - j * e.cross(&d)));
        }
        let domega = dphi * left_jacobian(&pose.rotation);
        for k in 0..3 {
            cols[3 + k] = domega.column(k).into_owned();
        }
        cols[6] = b / pose.scale;
        (b, cols)
    }
}

impl FieldSource for Coil {
    fn field(&self, r: &Vec3) -> Vec3 {
        self.field_and_jacobian(r).0
    }

    fn field_and_jacobian(&self, r: &Vec3) -> (Vec3, Mat3) {
        Coil::field_and_jacobian(self, r)
    }
}

/// The region a geometric model is meant for: where the sensors are (the mapped volume, or the
/// inside of the helmet).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Region {
    /// Centre (m).
    pub centre: Vec3,
    /// Radius (m).
    pub radius: f64,
}

/// A set of coils with their conductors ([`CoilField`] by Biot–Savart).
#[derive(Clone, Debug)]
pub struct GeometricModel {
    /// The coils, in model order.
    pub coils: Vec<Coil>,
    names: Vec<String>,
    /// The region given in the file, if any.
    pub region: Option<Region>,
    default_region: Region,
    /// Per coil, the relative RMS model error ε_c (module doc).
    model_errors: Vec<f64>,
}

impl GeometricModel {
    /// The model with every coil's field including the images of `shield` (module doc), or none.
    ///
    /// # Errors
    /// [`Error::InvalidOption`] for κ outside [0, 1], a zero or non-finite normal or point.
    pub fn with_shield(mut self, shield: Option<Shield>) -> Result<Self, Error> {
        let shield = match shield {
            Some(mut s) => {
                if !(0.0..=1.0).contains(&s.kappa) {
                    return Err(Error::InvalidOption(format!(
                        "shield kappa {} must be in [0, 1] (kappa = (mu_r - 1)/(mu_r + 1))",
                        s.kappa
                    )));
                }
                for p in &mut s.planes {
                    let n = p.normal.norm();
                    if !(n > 0.0 && n.is_finite() && p.point.iter().all(|x| x.is_finite())) {
                        return Err(Error::InvalidOption(
                            "a shield plane needs a finite point and a non-zero normal".into(),
                        ));
                    }
                    p.normal /= n;
                }
                Some(std::sync::Arc::new(s))
            }
            None => None,
        };
        self.coils = self
            .coils
            .iter()
            .map(|c| c.with_shield(shield.clone()))
            .collect();
        Ok(self)
    }

    /// The shield whose images the coils' fields include.
    pub fn shield(&self) -> Option<&Shield> {
        self.coils.first().and_then(|c| c.shield())
    }
}

impl GeometricModel {
    /// A model of `coils` (distinct names, at least one) and an optional region; without one, the
    /// region is the smallest ball about the coils' mean anchor that holds every anchor.
    pub fn new(coils: Vec<Coil>, region: Option<Region>) -> Result<Self, Error> {
        if coils.is_empty() {
            return Err(Error::InvalidOption(
                "a geometric model needs at least one coil".into(),
            ));
        }
        let names: Vec<String> = coils.iter().map(|c| c.name.clone()).collect();
        for (i, n) in names.iter().enumerate() {
            if names[..i].contains(n) {
                return Err(Error::InvalidOption(format!(
                    "coil name `{n}` appears twice"
                )));
            }
        }
        if let Some(r) = &region {
            if !(r.radius.is_finite() && r.radius > 0.0 && r.centre.iter().all(|x| x.is_finite())) {
                return Err(Error::InvalidOption(format!(
                    "region radius {} must be finite and positive, its centre finite",
                    r.radius
                )));
            }
        }
        let anchors: Vec<Vec3> = coils.iter().map(Coil::anchor).collect();
        let centre = crate::model::mean(&anchors);
        let extent = coils
            .iter()
            .flat_map(|c| c.elements.iter())
            .map(|e| match e {
                Element::Loop {
                    centre: c, radius, ..
                } => (c - centre).norm() + radius,
                Element::Polyline { points, .. } => points
                    .iter()
                    .map(|p| (p - centre).norm())
                    .fold(0.0, f64::max),
                Element::Dipole { position, .. } => (position - centre).norm(),
            })
            .fold(0.0, f64::max);
        let default_region = Region {
            centre,
            radius: if extent > 0.0 { extent } else { 1.0 },
        };
        Ok(GeometricModel {
            model_errors: vec![0.0; coils.len()],
            coils,
            names,
            region,
            default_region,
        })
    }

    /// Per coil, the relative RMS error ε_c of its field model (module doc; 0: exact).
    pub fn model_errors(&self) -> &[f64] {
        &self.model_errors
    }

    /// The model with the coils' relative model errors `errors` (one per coil, module doc).
    ///
    /// # Errors
    /// [`Error::InvalidOption`] for a count that is not the coils', or an ε that is negative, not
    /// finite, or 1 or more (a model whose error is its field's size says nothing).
    pub fn with_model_errors(mut self, errors: Vec<f64>) -> Result<Self, Error> {
        if errors.len() != self.coils.len() {
            return Err(Error::InvalidOption(format!(
                "{} model errors for {} coils",
                errors.len(),
                self.coils.len()
            )));
        }
        if let Some((c, e)) = errors
            .iter()
            .enumerate()
            .find(|(_, e)| !(0.0..1.0).contains(*e))
        {
            return Err(Error::InvalidOption(format!(
                "coil {}: model error {e} must be a relative RMS error in [0, 1) (e.g. 0.01 for 1 %)",
                self.names[c]
            )));
        }
        self.model_errors = errors;
        Ok(self)
    }

    /// The region in use: the given one, else the ball around the coils.
    pub fn region(&self) -> Region {
        self.region.unwrap_or(self.default_region)
    }

    /// The index of the coil named `name`.
    pub fn coil_index(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }
}

/// The model errors in a phrase: none, one for every coil, or their range.
fn describe_errors(errors: &[f64]) -> String {
    let (lo, hi) = errors
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(a, b), e| (a.min(*e), b.max(*e)));
    if hi == 0.0 {
        ", taken as exact (no model error)".into()
    } else if lo == hi {
        format!(", model error {:.3} %", 100.0 * hi)
    } else {
        format!(", model error {:.3}-{:.3} %", 100.0 * lo, 100.0 * hi)
    }
}

impl CoilField for GeometricModel {
    fn kind(&self) -> ModelKind {
        ModelKind::Geometry
    }

    fn coils(&self) -> &[String] {
        &self.names
    }

    fn coil_field_and_jacobian(&self, coil: usize, r: &Vec3) -> (Vec3, Mat3) {
        self.coils[coil].field_and_jacobian(r)
    }

    fn terms(&self) -> usize {
        self.coils.len()
    }

    fn terms_for(&self, currents: &[f64]) -> Vec<f64> {
        currents.to_vec()
    }

    fn term_fields_and_jacobians(&self, r: &Vec3, w: &mut [Vec3], j: &mut [Mat3]) {
        for (c, coil) in self.coils.iter().enumerate() {
            let (b, jac) = coil.field_and_jacobian(r);
            w[c] = b;
            j[c] = jac;
        }
    }

    /// Only the coils that carry current are evaluated (a single coil: one of them). The sum is
    /// the trait's, Σ_c t_c B_c from zero in coil order, less its zero terms: adding 0·B_c (±0)
    /// leaves every partial sum as it is (one started from +0 is never −0), so the result is the
    /// same to the bit wherever the coils' fields are finite.
    fn excitation_field_and_jacobian(&self, terms: &[f64], r: &Vec3) -> (Vec3, Mat3) {
        let (mut b, mut jac) = (Vec3::zeros(), Mat3::zeros());
        for (coil, &t) in self.coils.iter().zip(terms) {
            if t != 0.0 {
                let (w, j) = coil.field_and_jacobian(r);
                b += w * t;
                jac += j * t;
            }
        }
        (b, jac)
    }

    fn centre(&self) -> Vec3 {
        self.region().centre
    }

    fn scale(&self) -> f64 {
        self.region().radius
    }

    fn coil_errors(&self) -> Option<&[f64]> {
        Some(&self.model_errors)
    }

    fn describe(&self) -> String {
        let n: usize = self.coils.iter().map(|c| c.elements.len()).sum();
        let r = self.region();
        format!(
            "geometric model of {} coils ({n} elements, Biot-Savart), region centre ({:.1}, {:.1}, {:.1}) mm, radius {:.1} mm{}",
            self.coils.len(),
            r.centre.x * 1e3,
            r.centre.y * 1e3,
            r.centre.z * 1e3,
            r.radius * 1e3,
            if self.region.is_some() { "" } else { " (around the coils; no region in the file)" }
        ) + &self.shield().map_or(String::new(), |s| {
            format!(", with images in {} shield walls (kappa {})", s.planes.len(), s.kappa)
        }) + &describe_errors(&self.model_errors)
    }
}
