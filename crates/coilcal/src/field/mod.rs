//! Coil field models as one interface: the field and Jacobian of coil c at r, per ampere.
//!
//! Two kinds of model describe a coil set ([`CoilField`]):
//!
//! - a **VSH model** ([`crate::model::Model`], `model.json`): coil c's field is a regular VSH expansion
//!   B_c(r) = Σ_k β_kc w_k(r − o), fitted to a mapping; it holds in a source-free ball about o, i.e. for
//!   large coils far from the array;
//! - a **geometric model** ([`crate::geometry::GeometricModel`], `geometry.json`): coil c is a set of
//!   loops, polylines and dipoles, its field the exact Biot–Savart law ([`biot_savart`]); it holds
//!   anywhere off the wires, i.e. also for small coils a few centimetres from the sensors.
//!
//! An excitation e drives the currents i_e (A, one per coil), and its field is linear in them:
//!
//! B_e(r) = Σ_c i_ec B_c(r),   J_e(r) = Σ_c i_ec J_c(r),   J = ∇B (symmetric and traceless).
//!
//! The fits evaluate many excitations at one r, so each model also exposes the *terms* of a linear
//! representation in which excitations combine: B_e(r) = Σ_k t_ek f_k(r). For a VSH model the terms are
//! the basis functions and t_e = Σ_c i_ec β_c its coefficients (the fast path: one basis evaluation and
//! one matrix product for every excitation); for a geometric model the terms are the coils and t_e = i_e.
//! [`crate::calibrate::Excitation::beta`] holds t_e.
//!
//! Only a VSH model has the homogeneous and gradient parts that the closed-form first-order estimate
//! needs (Eqs. 5–6) and a model-error estimate from its mapping ([`crate::model::ModelError`]):
//! [`CoilField::vsh`] gives access to them.

pub mod biot_savart;

use crate::model::Model;
use crate::{Mat3, Vec3};

/// Which kind of coil model a file or value holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ModelKind {
    /// Regular VSH expansions fitted to a mapping (`model.json`).
    Vsh,
    /// Coils described by their conductors, fields by Biot–Savart (`geometry.json`).
    Geometry,
}

impl ModelKind {
    /// The phrase used in messages.
    pub fn as_str(&self) -> &'static str {
        match self {
            ModelKind::Vsh => "VSH model",
            ModelKind::Geometry => "geometric model",
        }
    }
}

/// A coil set's field model: the field and Jacobian of coil c at r, per ampere (module doc).
pub trait CoilField: Send + Sync {
    /// The kind of model.
    fn kind(&self) -> ModelKind;

    /// Coil names, in model order.
    fn coils(&self) -> &[String];

    /// B_c (T/A) and J_c = ∇B_c (T/(A·m)) of coil `coil` at `r` (m, mapping frame).
    fn coil_field_and_jacobian(&self, coil: usize, r: &Vec3) -> (Vec3, Mat3);

    /// Number K of terms of the linear representation (module doc).
    fn terms(&self) -> usize;

    /// The terms t = Σ_c i_c t_c of the excitation that drives `currents` (A, one per coil).
    fn terms_for(&self, currents: &[f64]) -> Vec<f64>;

    /// The K term fields (T per unit term) and their Jacobians at `r`, into `w` and `j` (length K).
    fn term_fields_and_jacobians(&self, r: &Vec3, w: &mut [Vec3], j: &mut [Mat3]);

    /// The centre of the region where the model is meant to be used (m): a VSH model's origin.
    fn centre(&self) -> Vec3;

    /// The size of that region (m): a VSH model's reference radius. Fits measure positions in it, and a
    /// fitted position further than a few of it from [`CoilField::centre`] is outside the model.
    fn scale(&self) -> f64;

    /// The VSH model, when this is one: its homogeneous/gradient parts and error estimate.
    fn vsh(&self) -> Option<&Model> {
        None
    }

    /// Per coil, the relative RMS error of a model that states its coils' errors by their size
    /// alone (a geometric model, [`crate::geometry`]'s "The model's own error"; 0 for an exact coil).
    /// Such a model claims to be exact to within them: its fits are tested against the noise and
    /// these errors alone.
    fn coil_errors(&self) -> Option<&[f64]> {
        None
    }

    /// B (T) and J (T/m) at `r` of the excitation with terms `terms` ([`CoilField::terms_for`]).
    fn excitation_field_and_jacobian(&self, terms: &[f64], r: &Vec3) -> (Vec3, Mat3) {
        let k = self.terms();
        let (mut w, mut j) = (vec![Vec3::zeros(); k], vec![Mat3::zeros(); k]);
        self.term_fields_and_jacobians(r, &mut w, &mut j);
        let b = w.iter().zip(terms).map(|(w, t)| w * *t).sum();
        let jac = j.iter().zip(terms).map(|(j, t)| j * *t).sum();
        (b, jac)
    }

    /// B (T) at `r` of the excitation with terms `terms`.
    fn excitation_field(&self, terms: &[f64], r: &Vec3) -> Vec3 {
        self.excitation_field_and_jacobian(terms, r).0
    }

    /// One line saying what the model is, for the commands' output.
    fn describe(&self) -> String {
        format!("{} of {} coils", self.kind().as_str(), self.coils().len())
    }
}

impl CoilField for Model {
    fn kind(&self) -> ModelKind {
        ModelKind::Vsh
    }

    fn coils(&self) -> &[String] {
        &self.coils
    }

    fn coil_field_and_jacobian(&self, coil: usize, r: &Vec3) -> (Vec3, Mat3) {
        let beta: Vec<f64> = self.coefficients.column(coil).iter().copied().collect();
        self.field_and_jacobian(&beta, r)
    }

    fn terms(&self) -> usize {
        self.basis().len()
    }

    fn terms_for(&self, currents: &[f64]) -> Vec<f64> {
        self.coefficients_for(currents).iter().copied().collect()
    }

    fn term_fields_and_jacobians(&self, r: &Vec3, w: &mut [Vec3], j: &mut [Mat3]) {
        self.basis().fields_and_jacobians(&(r - self.origin), w, j);
    }

    fn centre(&self) -> Vec3 {
        self.origin
    }

    fn scale(&self) -> f64 {
        self.reference_radius
    }

    fn vsh(&self) -> Option<&Model> {
        Some(self)
    }

    fn excitation_field(&self, terms: &[f64], r: &Vec3) -> Vec3 {
        self.field(terms, r)
    }

    fn describe(&self) -> String {
        format!(
            "VSH model of {} coils (lmax {}, origin ({:.1}, {:.1}, {:.1}) mm, reference radius {:.1} mm)",
            self.coils.len(),
            self.lmax(),
            self.origin.x * 1e3,
            self.origin.y * 1e3,
            self.origin.z * 1e3,
            self.reference_radius * 1e3
        )
    }
}
