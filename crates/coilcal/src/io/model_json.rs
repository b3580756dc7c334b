//! `model.json`: the fitted coil field models, in exactly the layout of `FORMATS.md`.
//!
//! Reading checks the `format` and `basis` strings first (a different format version says so), then every
//! field's type and shape, reporting the JSON path of the offending value (e.g. `coefficients[3][1]`), or
//! serde's line and column for malformed JSON. Unknown keys are ignored. A `null` in `fit.nrmse` (how JSON
//! writes NaN) reads as NaN.

use std::collections::HashSet;
use std::io::Write;
use std::path::Path;

use serde::Serialize;

use super::tsv::read_text;
use super::{FileError, Outputs};
use crate::num::fmt_num;
use crate::types::{
    ModelErrorInfo, ModelFile, ModelFitInfo, ModelRefinementInfo, MODEL_BASIS, MODEL_FORMAT,
};

/// An error at a JSON path: (path, message, hint).
pub(super) type JsonErr = (String, String, Option<String>);

pub(super) fn err(at: impl Into<String>, msg: impl Into<String>) -> JsonErr {
    (at.into(), msg.into(), None)
}

/// A JSON value that keeps each number's text, so that it can be parsed exactly: `serde_json` (without its
/// `float_roundtrip` feature) may be off by one ulp, and model files must read back bit for bit.
#[derive(Debug, Clone, PartialEq)]
pub(super) enum J {
    Null,
    Bool(bool),
    Num(String),
    Str(String),
    Arr(Vec<J>),
    Obj(Vec<(String, J)>),
}

/// A parser for JSON text that `serde_json` has already accepted and [`check_depth`] bounded in depth;
/// returns `None` on anything unexpected rather than panicking.
pub(super) struct Parser<'a> {
    pub(super) text: &'a str,
    pub(super) i: usize,
}

impl Parser<'_> {
    fn peek(&self) -> Option<u8> {
        self.text.as_bytes().get(self.i).copied()
    }

    fn ws(&mut self) {
        while matches!(self.peek(), Some(b' ' | b'\t' | b'\n' | b'\r')) {
            self.i += 1;
        }
    }

    fn literal(&mut self, word: &str, v: J) -> Option<J> {
        if self.text.get(self.i..)?.starts_with(word) {
            self.i += word.len();
            Some(v)
        } else {
            None
        }
    }

    fn string(&mut self) -> Option<String> {
        let start = self.i;
        self.i += 1;
        loop {
            match self.peek()? {
                b'\\' => self.i += 2,
                b'"' => {
                    self.i += 1;
                    break;
                }
                _ => self.i += 1,
            }
        }
        serde_json::from_str(self.text.get(start..self.i)?).ok()
    }

    pub(super) fn value(&mut self) -> Option<J> {
        self.ws();
        match self.peek()? {
            b'{' => {
                self.i += 1;
                let mut members = Vec::new();
                self.ws();
                if self.peek()? == b'}' {
                    self.i += 1;
                    return Some(J::Obj(members));
                }
                loop {
                    self.ws();
                    let key = self.string()?;
                    self.ws();
                    (self.peek()? == b':').then_some(())?;
                    self.i += 1;
                    members.push((key, self.value()?));
                    self.ws();
                    match self.peek()? {
                        b',' => self.i += 1,
                        b'}' => {
                            self.i += 1;
                            return Some(J::Obj(members));
                        }
                        _ => return None,
                    }
                }
            }
            b'[' => {
                self.i += 1;
                let mut items = Vec::new();
                self.ws();
                if self.peek()? == b']' {
                    self.i += 1;
                    return Some(J::Arr(items));
                }
                loop {
                    items.push(self.value()?);
                    self.ws();
                    match self.peek()? {
                        b',' => self.i += 1,
                        b']' => {
                            self.i += 1;
                            return Some(J::Arr(items));
                        }
                        _ => return None,
                    }
                }
            }
            b'"' => self.string().map(J::Str),
            b't' => self.literal("true", J::Bool(true)),
            b'f' => self.literal("false", J::Bool(false)),
            b'n' => self.literal("null", J::Null),
            b'-' | b'0'..=b'9' => {
                let start = self.i;
                while matches!(
                    self.peek(),
                    Some(b'0'..=b'9' | b'-' | b'+' | b'.' | b'e' | b'E')
                ) {
                    self.i += 1;
                }
                Some(J::Num(self.text.get(start..self.i)?.to_string()))
            }
            _ => None,
        }
    }
}

pub(super) fn kind(v: &J) -> String {
    match v {
        J::Null => "null".into(),
        J::Bool(b) => format!("`{b}`"),
        J::Num(n) => format!("the number {n}"),
        J::Str(s) if s.chars().count() > 40 => "a string".into(),
        J::Str(s) => format!("the string {s:?}"),
        J::Arr(a) => format!("an array of {} elements", a.len()),
        J::Obj(_) => "an object".into(),
    }
}

pub(super) type Obj = [(String, J)];

pub(super) fn join(parent: &str, key: &str) -> String {
    if parent.is_empty() {
        key.to_string()
    } else {
        format!("{parent}.{key}")
    }
}

/// The member `key` of an object, if present; a key given twice is an error.
pub(super) fn find<'a>(o: &'a Obj, parent: &str, key: &str) -> Result<Option<&'a J>, JsonErr> {
    let mut it = o.iter().filter(|(k, _)| k == key);
    let first = it.next().map(|(_, v)| v);
    if it.next().is_some() {
        return Err(err(join(parent, key), format!("key `{key}` appears twice")));
    }
    Ok(first)
}

pub(super) fn get<'a>(o: &'a Obj, parent: &str, key: &str) -> Result<&'a J, JsonErr> {
    find(o, parent, key)?.ok_or_else(|| err(join(parent, key), format!("missing key `{key}`")))
}

pub(super) fn as_str<'a>(v: &'a J, at: &str) -> Result<&'a str, JsonErr> {
    match v {
        J::Str(s) => Ok(s),
        _ => Err(err(at, format!("expected a string, found {}", kind(v)))),
    }
}

pub(super) fn as_f64(v: &J, at: &str) -> Result<f64, JsonErr> {
    match v {
        J::Num(s) => match s.parse::<f64>() {
            Ok(x) if x.is_finite() => Ok(x),
            _ => Err(err(
                at,
                format!("expected a finite number, found {}", kind(v)),
            )),
        },
        _ => Err(err(
            at,
            format!("expected a finite number, found {}", kind(v)),
        )),
    }
}

pub(super) fn as_f64_or_null(v: &J, at: &str) -> Result<f64, JsonErr> {
    if *v == J::Null {
        Ok(f64::NAN)
    } else {
        as_f64(v, at)
    }
}

pub(super) fn as_usize(v: &J, at: &str) -> Result<usize, JsonErr> {
    match v {
        J::Num(s) => s.parse::<usize>().ok(),
        _ => None,
    }
    .ok_or_else(|| {
        err(
            at,
            format!("expected a whole number ≥ 0, found {}", kind(v)),
        )
    })
}

pub(super) fn as_array<'a>(v: &'a J, at: &str) -> Result<&'a [J], JsonErr> {
    match v {
        J::Arr(a) => Ok(a),
        _ => Err(err(at, format!("expected an array, found {}", kind(v)))),
    }
}

pub(super) fn as_object<'a>(v: &'a J, at: &str) -> Result<&'a Obj, JsonErr> {
    match v {
        J::Obj(o) => Ok(o),
        _ => Err(err(at, format!("expected an object, found {}", kind(v)))),
    }
}

fn check_tag(o: &Obj, key: &str, expected: &str) -> Result<(), JsonErr> {
    let found = as_str(get(o, "", key)?, key)?;
    check_tag_value(key, found, expected)
}

fn check_tag_value(key: &str, found: &str, expected: &str) -> Result<(), JsonErr> {
    if found == expected {
        return Ok(());
    }
    let family = expected.split('/').next().unwrap_or(expected);
    if key == "format" && found.starts_with(&format!("{family}/")) {
        Err((
            key.into(),
            format!("`{found}` is a different version of the model format; this coilcal reads `{expected}`"),
            Some("use the coilcal version that wrote the file, or fit the model again with this one".into()),
        ))
    } else {
        Err((
            key.into(),
            format!("unknown {key} `{found}`; expected `{expected}`"),
            Some(if key == "format" {
                "this does not look like a coilcal model.json; `coilcal fit-model` writes one"
                    .into()
            } else {
                "coilcal only reads models in this basis; fit the model again with coilcal".into()
            }),
        ))
    }
}

fn from_value(v: &J) -> Result<ModelFile, JsonErr> {
    let o = as_object(v, "").map_err(|(_, m, _)| {
        err(
            "",
            format!("the top level {}", m.replacen("expected", "should be", 1)),
        )
    })?;
    check_tag(o, "format", MODEL_FORMAT)?;
    check_tag(o, "basis", MODEL_BASIS)?;

    let ov = as_array(get(o, "", "origin")?, "origin")?;
    if ov.len() != 3 {
        return Err(err(
            "origin",
            format!("expected 3 numbers [x, y, z] (m), found {}", ov.len()),
        ));
    }
    let mut origin = [0.0; 3];
    for (i, x) in ov.iter().enumerate() {
        origin[i] = as_f64(x, &format!("origin[{i}]"))?;
    }
    let lmax = as_usize(get(o, "", "lmax")?, "lmax")?;
    let coils = as_array(get(o, "", "coils")?, "coils")?
        .iter()
        .enumerate()
        .map(|(i, c)| as_str(c, &format!("coils[{i}]")).map(str::to_string))
        .collect::<Result<Vec<_>, _>>()?;
    let coefficients = as_array(get(o, "", "coefficients")?, "coefficients")?
        .iter()
        .enumerate()
        .map(|(k, row)| {
            let at = format!("coefficients[{k}]");
            as_array(row, &at)?
                .iter()
                .enumerate()
                .map(|(c, x)| as_f64(x, &format!("{at}[{c}]")))
                .collect::<Result<Vec<_>, _>>()
        })
        .collect::<Result<Vec<_>, _>>()?;
    let fo = as_object(get(o, "", "fit")?, "fit")?;
    let nrmse = as_array(get(fo, "fit", "nrmse")?, "fit.nrmse")?
        .iter()
        .enumerate()
        .map(|(i, x)| as_f64_or_null(x, &format!("fit.nrmse[{i}]")))
        .collect::<Result<Vec<_>, _>>()?;
    let points = as_usize(get(fo, "fit", "points")?, "fit.points")?;
    let opt = |key: &str| -> Result<Option<f64>, JsonErr> {
        match find(fo, "fit", key)? {
            None | Some(J::Null) => Ok(None),
            Some(x) => as_f64(x, &format!("fit.{key}")).map(Some),
        }
    };
    let error = match find(fo, "fit", "error")? {
        None | Some(J::Null) => None,
        Some(ev) => Some(error_from_value(ev)?),
    };
    let refinement = match find(fo, "fit", "refinement")? {
        None | Some(J::Null) => None,
        Some(rv) => Some(refinement_from_value(rv)?),
    };
    let m = ModelFile {
        format: MODEL_FORMAT.into(),
        basis: MODEL_BASIS.into(),
        origin,
        lmax,
        coils,
        coefficients,
        fit: ModelFitInfo {
            nrmse,
            points,
            reference_radius: opt("reference_radius")?,
            condition: opt("condition")?,
            error,
            refinement,
        },
    };
    validate(&m)?;
    Ok(m)
}

/// A matrix of numbers at `at` (rows of arrays).
fn matrix_from_value(v: &J, at: &str) -> Result<Vec<Vec<f64>>, JsonErr> {
    as_array(v, at)?
        .iter()
        .enumerate()
        .map(|(i, row)| {
            let at = format!("{at}[{i}]");
            as_array(row, &at)?
                .iter()
                .enumerate()
                .map(|(j, x)| as_f64(x, &format!("{at}[{j}]")))
                .collect::<Result<Vec<_>, _>>()
        })
        .collect()
}

fn error_from_value(v: &J) -> Result<ModelErrorInfo, JsonErr> {
    let eo = as_object(v, "fit.error")?;
    let cv_nrmse = as_array(get(eo, "fit.error", "cv_nrmse")?, "fit.error.cv_nrmse")?
        .iter()
        .enumerate()
        .map(|(i, x)| as_f64_or_null(x, &format!("fit.error.cv_nrmse[{i}]")))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(ModelErrorInfo {
        covariance: matrix_from_value(get(eo, "fit.error", "covariance")?, "fit.error.covariance")?,
        gram_inverse: matrix_from_value(
            get(eo, "fit.error", "gram_inverse")?,
            "fit.error.gram_inverse",
        )?,
        cv_nrmse,
        point_share: as_f64(
            get(eo, "fit.error", "point_share")?,
            "fit.error.point_share",
        )?,
    })
}

fn refinement_from_value(v: &J) -> Result<ModelRefinementInfo, JsonErr> {
    let at = "fit.refinement";
    let o = as_object(v, at)?;
    let path = |k: &str| format!("{at}.{k}");
    let number = |k: &str| as_f64(get(o, at, k)?, &path(k));
    let maybe = |k: &str| -> Result<Option<f64>, JsonErr> {
        match find(o, at, k)? {
            None | Some(J::Null) => Ok(None),
            Some(x) => as_f64(x, &path(k)).map(Some),
        }
    };
    let reference = match find(o, at, "reference")? {
        None | Some(J::Null) => None,
        Some(x) => Some(as_str(x, &path("reference"))?.to_string()),
    };
    Ok(ModelRefinementInfo {
        placements: as_usize(get(o, at, "placements")?, &path("placements"))?,
        prior_position: number("prior_position")?,
        prior_angle: number("prior_angle")?,
        reference,
        rms_translation: number("rms_translation")?,
        rms_rotation: number("rms_rotation")?,
        scale_sd: maybe("scale_sd")?,
        scale_centre: fixed_array(o, at, "scale_centre", "x, y, z in m")?,
        frame_sd: fixed_array(o, at, "frame_sd", "translation in m, rotation in rad")?,
        frame_centre: fixed_array(o, at, "frame_centre", "x, y, z in m")?,
        nrmse_before: as_array(get(o, at, "nrmse_before")?, &path("nrmse_before"))?
            .iter()
            .enumerate()
            .map(|(i, x)| as_f64_or_null(x, &format!("{at}.nrmse_before[{i}]")))
            .collect::<Result<Vec<_>, _>>()?,
        cv_nrmse_before: maybe("cv_nrmse_before")?,
        cv_nrmse_after: maybe("cv_nrmse_after")?,
        prior_dominated: as_usize(get(o, at, "prior_dominated")?, &path("prior_dominated"))?,
    })
}

/// An optional array of exactly N numbers at `at.key` (`what` names them for the error).
fn fixed_array<const N: usize>(
    o: &Obj,
    at: &str,
    key: &str,
    what: &str,
) -> Result<Option<[f64; N]>, JsonErr> {
    match find(o, at, key)? {
        None | Some(J::Null) => Ok(None),
        Some(x) => {
            let a = as_array(x, &format!("{at}.{key}"))?;
            if a.len() != N {
                return Err(err(
                    format!("{at}.{key}"),
                    format!("{} numbers; expected {N} ({what})", a.len()),
                ));
            }
            let mut v = [0.0; N];
            for (i, x) in a.iter().enumerate() {
                v[i] = as_f64(x, &format!("{at}.{key}[{i}]"))?;
            }
            Ok(Some(v))
        }
    }
}

/// The shape and numbers of `fit.error`: C coils × coils and G K × K, both finite and symmetric
/// with a non-negative diagonal, τ in [0, 1].
fn validate_error(e: &ModelErrorInfo, nc: usize, k: usize) -> Result<(), JsonErr> {
    let hint = || {
        Some(
            "the file may have been edited by hand; fit the model again with `coilcal fit-model`"
                .to_string(),
        )
    };
    for (name, mat, n, what) in [
        (
            "covariance",
            &e.covariance,
            nc,
            "one row and column per coil",
        ),
        (
            "gram_inverse",
            &e.gram_inverse,
            k,
            "one row and column per coefficient",
        ),
    ] {
        let at = format!("fit.error.{name}");
        if mat.len() != n || mat.iter().any(|r| r.len() != n) {
            return Err((at, format!("expected a {n} × {n} matrix ({what})"), hint()));
        }
        for (i, row) in mat.iter().enumerate() {
            for (j, &x) in row.iter().enumerate() {
                if !x.is_finite() {
                    return Err(err(format!("{at}[{i}][{j}]"), "expected a finite number"));
                }
                let y = mat[j][i];
                if (x - y).abs() > 1e-9 * (x.abs() + y.abs()) {
                    return Err((
                        format!("{at}[{i}][{j}]"),
                        format!("{x} differs from its mirror [{j}][{i}] = {y}; the matrix must be symmetric"),
                        hint(),
                    ));
                }
            }
            if row[i] < 0.0 {
                return Err((
                    format!("{at}[{i}][{i}]"),
                    format!("a variance of {}; expected at least 0", row[i]),
                    hint(),
                ));
            }
        }
    }
    if e.cv_nrmse.len() != nc {
        return Err(err(
            "fit.error.cv_nrmse",
            format!("{} values; expected one per coil ({nc})", e.cv_nrmse.len()),
        ));
    }
    if !(0.0..=1.0).contains(&e.point_share) {
        return Err(err(
            "fit.error.point_share",
            format!("{}; expected a share between 0 and 1", e.point_share),
        ));
    }
    Ok(())
}

/// Largest |origin coordinate| (m) a model may have: coilcal works in metres about a lab-sized set-up.
pub const MAX_ORIGIN: f64 = 1e3;
/// The range of `fit.reference_radius` (m): the radius of the mapped volume.
pub const REFERENCE_RADIUS_RANGE: (f64, f64) = (1e-4, 1e3);
/// Largest |β_lm|·R^(l−1) of a coefficient (R the reference radius): the energy-normalised l = 1
/// function is ~5e-4 T per unit coefficient, so this is a field of the order of 1e8 T per ampere at
/// the rim of the mapped volume, beyond any coil in any unit (a mapping in nT/A read with
/// `--no-unit-check` gives ~1e6), while keeping every later product finite.
pub const MAX_SCALED_COEFFICIENT: f64 = 1e12;
/// Smallest largest-|β_lm|·R^(l−1) of a coil: about 5e-19 T per ampere, far below anything measurable.
pub const MIN_SCALED_COEFFICIENT: f64 = 1e-15;

/// The hint for numbers that only a hand edit (or another program) can have put in a model file.
const EDITED_HINT: &str =
    "the file may have been edited by hand; fit the model again with `coilcal fit-model`";

pub(super) fn with_hint(at: impl Into<String>, msg: impl Into<String>, hint: &str) -> JsonErr {
    (at.into(), msg.into(), Some(hint.into()))
}

/// The checks shared by reading and writing, in order: the tags, the origin, lmax and the
/// reference radius, the coils, the coefficients and each coil's size, the fit's record. Every
/// number is bounded, so that no later computation (field evaluation, excitation design, the
/// calibration's fits) meets an overflow or a degenerate model that it would report as an
/// unrelated failure, or spin on.
fn validate(m: &ModelFile) -> Result<(), JsonErr> {
    check_tag_value("format", &m.format, MODEL_FORMAT)?;
    check_tag_value("basis", &m.basis, MODEL_BASIS)?;
    check_origin(m)?;
    check_lmax_and_radius(m)?;
    check_coils(m)?;
    check_coefficients(m)?;
    check_coil_sizes(m)?;
    check_fit_record(m)
}

/// The expansion origin: finite, each coordinate within ±[`MAX_ORIGIN`] m.
fn check_origin(m: &ModelFile) -> Result<(), JsonErr> {
    for (i, x) in m.origin.iter().enumerate() {
        if !x.is_finite() {
            return Err(err(format!("origin[{i}]"), "expected a finite number"));
        }
        if x.abs() > MAX_ORIGIN {
            return Err(with_hint(
                format!("origin[{i}]"),
                format!(
                    "the expansion origin's coordinate {} m is outside the allowed range \
                     [-{MAX_ORIGIN:e}, {MAX_ORIGIN:e}] m (coilcal works in metres)",
                    fmt_num(*x)
                ),
                EDITED_HINT,
            ));
        }
    }
    Ok(())
}

/// lmax from 1 to [`crate::vsh::MAX_LMAX`], and a given reference radius within
/// [`REFERENCE_RADIUS_RANGE`].
fn check_lmax_and_radius(m: &ModelFile) -> Result<(), JsonErr> {
    if m.lmax < 1 || m.lmax > crate::vsh::MAX_LMAX {
        return Err(with_hint(
            "lmax",
            format!(
                "lmax is {}; expected a degree from 1 to {}",
                m.lmax,
                crate::vsh::MAX_LMAX
            ),
            EDITED_HINT,
        ));
    }
    let radius = m.fit.reference_radius;
    if let Some(r) = radius {
        let (lo, hi) = REFERENCE_RADIUS_RANGE;
        if !(lo..=hi).contains(&r) {
            return Err(with_hint(
                "fit.reference_radius",
                format!(
                    "the reference radius (of the mapped volume) is {} m; expected a radius from \
                     {lo:e} to {hi:e} m",
                    fmt_num(r)
                ),
                "the file may have been edited by hand; fit the model again with `coilcal fit-model`, \
                 or remove the key (then 0.1 m is used)",
            ));
        }
    }
    Ok(())
}

/// At least one coil, each named, no name twice.
fn check_coils(m: &ModelFile) -> Result<(), JsonErr> {
    let nc = m.coils.len();
    if nc == 0 {
        return Err(err("coils", "no coils; expected at least one coil name"));
    }
    let mut seen = HashSet::new();
    for (i, c) in m.coils.iter().enumerate() {
        if c.is_empty() {
            return Err(err(format!("coils[{i}]"), "empty coil name"));
        }
        if !seen.insert(c.as_str()) {
            return Err(err(
                format!("coils[{i}]"),
                format!("coil `{c}` appears twice; coil names must be unique"),
            ));
        }
    }
    Ok(())
}

/// lmax·(lmax + 2) coefficient rows of one finite number per coil, each |β_lm|·R^(l−1) at most
/// [`MAX_SCALED_COEFFICIENT`] (R the reference radius, 0.1 m where not given).
fn check_coefficients(m: &ModelFile) -> Result<(), JsonErr> {
    let (nc, radius) = (m.coils.len(), m.fit.reference_radius);
    let k = m.lmax.saturating_mul(m.lmax.saturating_add(2));
    if m.coefficients.len() != k {
        let (at, msg, _) = err(
            "coefficients",
            format!(
                "{} coefficient rows; lmax = {} needs lmax·(lmax+2) = {k}",
                m.coefficients.len(),
                m.lmax
            ),
        );
        return Err((
            at,
            msg,
            Some("the file may have been edited by hand or cut short; fit the model again".into()),
        ));
    }
    for (ki, row) in m.coefficients.iter().enumerate() {
        if row.len() != nc {
            return Err((
                format!("coefficients[{ki}]"),
                format!("{} numbers; expected one per coil ({nc})", row.len()),
                Some("the file may have been edited by hand or cut short; fit the model again with `coilcal fit-model`".into()),
            ));
        }
        if let Some(c) = row.iter().position(|x| !x.is_finite()) {
            return Err(err(
                format!("coefficients[{ki}][{c}]"),
                "expected a finite number",
            ));
        }
        // `lmax` and the row count are checked, so this is the row's degree l.
        let (l, _) = crate::vsh::degree_order(ki);
        let scale = radius.unwrap_or(0.1).powi(l as i32 - 1);
        if let Some(c) = row
            .iter()
            .position(|x| x.abs() * scale > MAX_SCALED_COEFFICIENT)
        {
            return Err(with_hint(
                format!("coefficients[{ki}][{c}]"),
                format!(
                    "coefficient {} of coil `{}` (degree l = {l}) is far too large: |β|·R^(l−1) = {} \
                     exceeds {MAX_SCALED_COEFFICIENT:e}, a field of the order of 1e8 T per ampere at the \
                     reference radius R = {} m{}, where coils make micro- to millitesla per ampere",
                    fmt_num(row[c]),
                    m.coils[c],
                    fmt_num(row[c].abs() * scale),
                    fmt_num(radius.unwrap_or(0.1)),
                    if radius.is_some() { " (fit.reference_radius)" } else { " (the default; the file has no fit.reference_radius)" }
                ),
                "the file may have been edited by hand, or the mapping was not in T/A; convert the \
                 mapping to T/A and fit the model again with `coilcal fit-model`",
            ));
        }
    }
    Ok(())
}

/// Every coil's largest |β_lm|·R^(l−1) at least [`MIN_SCALED_COEFFICIENT`]: a field that can be
/// measured.
fn check_coil_sizes(m: &ModelFile) -> Result<(), JsonErr> {
    let (nc, radius) = (m.coils.len(), m.fit.reference_radius);
    let scaled_max = |c: usize| {
        m.coefficients
            .iter()
            .enumerate()
            .map(|(k, row)| {
                let (l, _) = crate::vsh::degree_order(k);
                row[c].abs() * radius.unwrap_or(0.1).powi(l as i32 - 1)
            })
            .fold(0.0, f64::max)
    };
    if let Some(c) = (0..nc).find(|&c| scaled_max(c) < MIN_SCALED_COEFFICIENT) {
        let what = if scaled_max(c) == 0.0 {
            "every coefficient is 0".to_string()
        } else {
            format!(
                "its largest |β|·R^(l−1) is {}, below {MIN_SCALED_COEFFICIENT:e}",
                fmt_num(scaled_max(c))
            )
        };
        return Err(with_hint(
            format!("coefficients[*][{c}]"),
            format!(
                "coil `{}`: {what}: the model says this coil makes no measurable field, which \
                 cannot be calibrated with or designed for (the excitation currents would overflow)",
                m.coils[c]
            ),
            "the file may have been edited by hand, or the coil's mapping column was all zero; \
             check the coil's mapping and fit the model again, or remove the coil from the model",
        ));
    }
    Ok(())
}

/// The fit's record: one nRMSE ≥ 0 (or null) per coil, a condition number ≥ 1, and the model
/// error's shapes ([`validate_error`]).
fn check_fit_record(m: &ModelFile) -> Result<(), JsonErr> {
    let nc = m.coils.len();
    let k = m.lmax.saturating_mul(m.lmax.saturating_add(2));
    if m.fit.nrmse.len() != nc {
        return Err(err(
            "fit.nrmse",
            format!("{} values; expected one per coil ({nc})", m.fit.nrmse.len()),
        ));
    }
    if let Some(i) = m.fit.nrmse.iter().position(|&e| e < 0.0) {
        return Err(with_hint(
            format!("fit.nrmse[{i}]"),
            format!(
                "the fit error of coil `{}` is {}; a normalised RMS error is ≥ 0 (or null)",
                m.coils[i],
                fmt_num(m.fit.nrmse[i])
            ),
            EDITED_HINT,
        ));
    }
    if let Some(c) = m.fit.condition.filter(|c| c.is_nan() || *c < 1.0) {
        return Err(with_hint(
            "fit.condition",
            format!(
                "the condition number is {}; a condition number is ≥ 1",
                fmt_num(c)
            ),
            EDITED_HINT,
        ));
    }
    if let Some(e) = &m.fit.error {
        validate_error(e, nc, k)?;
    }
    Ok(())
}

pub(super) fn to_file_error(path: &Path, (at, msg, hint): JsonErr) -> FileError {
    let mut e = FileError::new(path, msg);
    if !at.is_empty() {
        e = e.at_json(at);
    }
    match hint {
        Some(h) => e.with_hint(h),
        None => e,
    }
}

/// Reads and validates `model.json`: the `format` and `basis` strings (a different format version says
/// so), `lmax ≥ 1`, `lmax·(lmax+2)` coefficient rows of one finite number per coil, one `nrmse` per coil.
pub fn read_model(path: &Path) -> Result<ModelFile, FileError> {
    parse_model(path, &read_text(path)?)
}

/// Parses and validates the text of `model.json` (see [`read_model`]); `path` is only used in errors.
pub fn parse_model(path: &Path, text: &str) -> Result<ModelFile, FileError> {
    let v = parse_value(
        path,
        text,
        "the file is empty; expected a coilcal model (JSON)",
        "`coilcal fit-model` writes this file; it may have been interrupted",
        "the write was probably interrupted; fit the model again",
    )?;
    from_value(&v).map_err(|e| to_file_error(path, e))
}

/// The deepest nesting of arrays and objects a coilcal JSON file may have: its own files nest 4
/// deep. serde_json skips a value without a depth limit, and [`Parser`] recurses, so a file nested
/// 100,000 deep would overflow the stack.
pub const MAX_JSON_DEPTH: usize = 64;

/// Refuses JSON text (already valid) nested deeper than [`MAX_JSON_DEPTH`], at the line and column of
/// the bracket that goes too deep.
fn check_depth(path: &Path, text: &str) -> Result<(), FileError> {
    let (mut depth, mut line, mut column) = (0usize, 1usize, 0usize);
    let (mut in_string, mut escaped) = (false, false);
    for b in text.bytes() {
        if b == b'\n' {
            (line, column) = (line + 1, 0);
        } else if b & 0xC0 != 0x80 {
            column += 1;
        }
        if in_string {
            match (escaped, b) {
                (true, _) => escaped = false,
                (false, b'\\') => escaped = true,
                (false, b'"') => in_string = false,
                _ => {}
            }
            continue;
        }
        match b {
            b'"' => in_string = true,
            b'[' | b'{' => {
                depth += 1;
                if depth > MAX_JSON_DEPTH {
                    return Err(FileError::new(
                        path,
                        format!("the JSON nests arrays and objects more than {MAX_JSON_DEPTH} deep"),
                    )
                    .at_cell(line, column, None)
                    .with_hint("coilcal's files nest a few levels deep; this is not a coil model or geometry (check how it was written)"));
                }
            }
            b']' | b'}' => depth = depth.saturating_sub(1),
            _ => {}
        }
    }
    Ok(())
}

/// JSON text as a [`J`] value: an error for empty text (`empty`, `empty_hint`), for malformed JSON at
/// serde's line and column (`truncated_hint` when it ends early).
pub(super) fn parse_value(
    path: &Path,
    text: &str,
    empty: &str,
    empty_hint: &str,
    truncated_hint: &str,
) -> Result<J, FileError> {
    if text.trim().is_empty() {
        return Err(FileError::new(path, empty).with_hint(empty_hint));
    }
    if let Err(e) = serde_json::from_str::<serde::de::IgnoredAny>(text) {
        return Err(super::json_syntax_error(path, &e, truncated_hint));
    }
    check_depth(path, text)?;
    let mut parser = Parser { text, i: 0 };
    parser.value().ok_or_else(|| {
        FileError::new(
            path,
            "could not parse the JSON (internal parser disagreement)",
        )
    })
}

fn json<T: Serialize + ?Sized>(x: &T) -> std::io::Result<String> {
    serde_json::to_string(x).map_err(std::io::Error::other)
}

/// Writes `model.json` atomically: pretty-printed, one coefficient row per line. Refuses a model that
/// [`read_model`] would reject.
pub fn write_model(path: &Path, m: &ModelFile) -> Result<(), FileError> {
    Outputs::atomically(|tx| tx.stage_model(path, m))
}

impl Outputs {
    /// Stages `model.json` (see [`write_model`]) in this transaction.
    pub fn stage_model(&mut self, path: &Path, m: &ModelFile) -> Result<(), FileError> {
        validate(m).map_err(|(at, msg, hint)| {
            let mut e = to_file_error(path, (at, msg, hint));
            e.message = format!("cannot write an invalid model: {}", e.message);
            e
        })?;
        self.stage(path, |w| render(w, m))
    }
}

/// The text [`write_model`] writes, without its checks: for tests and fuzzing, which compare what is
/// read back with what was written.
pub fn model_text(m: &ModelFile) -> String {
    let mut out = Vec::new();
    // Writing into a `Vec` cannot fail, and `serde_json` writes NaN as `null` rather than failing.
    let _ = render(&mut out, m);
    String::from_utf8_lossy(&out).into_owned()
}

fn render(w: &mut dyn Write, m: &ModelFile) -> std::io::Result<()> {
    writeln!(w, "{{")?;
    writeln!(w, "  \"format\": {},", json(&m.format)?)?;
    writeln!(w, "  \"basis\": {},", json(&m.basis)?)?;
    writeln!(w, "  \"origin\": {},", json(&m.origin)?.replace(',', ", "))?;
    writeln!(w, "  \"lmax\": {},", m.lmax)?;
    let coils: Vec<String> = m.coils.iter().map(json).collect::<Result<_, _>>()?;
    writeln!(w, "  \"coils\": [{}],", coils.join(", "))?;
    writeln!(w, "  \"coefficients\": [")?;
    for (k, row) in m.coefficients.iter().enumerate() {
        let nums: Vec<String> = row.iter().map(json).collect::<Result<_, _>>()?;
        let sep = if k + 1 < m.coefficients.len() {
            ","
        } else {
            ""
        };
        writeln!(w, "    [{}]{sep}", nums.join(", "))?;
    }
    writeln!(w, "  ],")?;
    let nrmse: Vec<String> = m.fit.nrmse.iter().map(json).collect::<Result<_, _>>()?;
    write!(
        w,
        "  \"fit\": {{\"nrmse\": [{}], \"points\": {}",
        nrmse.join(", "),
        m.fit.points
    )?;
    if let Some(r) = m.fit.reference_radius {
        write!(w, ", \"reference_radius\": {}", json(&r)?)?;
    }
    if let Some(c) = m.fit.condition {
        write!(w, ", \"condition\": {}", json(&c)?)?;
    }
    if let Some(e) = &m.fit.error {
        let cv: Vec<String> = e.cv_nrmse.iter().map(json).collect::<Result<_, _>>()?;
        write!(
            w,
            ",\n    \"error\": {{\"cv_nrmse\": [{}], \"point_share\": {},",
            cv.join(", "),
            json(&e.point_share)?
        )?;
        for (name, mat) in [
            ("covariance", &e.covariance),
            ("gram_inverse", &e.gram_inverse),
        ] {
            write!(w, "\n      \"{name}\": [")?;
            for (i, row) in mat.iter().enumerate() {
                let nums: Vec<String> = row.iter().map(json).collect::<Result<_, _>>()?;
                let sep = if i + 1 < mat.len() { "," } else { "" };
                write!(w, "\n        [{}]{sep}", nums.join(", "))?;
            }
            write!(w, "]{}", if name == "covariance" { "," } else { "" })?;
        }
        write!(w, "}}")?;
    }
    if let Some(r) = &m.fit.refinement {
        write!(w, ",\n    \"refinement\": {}", json(r)?)?;
    }
    writeln!(w, "}}")?;
    writeln!(w, "}}")?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::error::Location;
    use std::fs;
    use std::path::PathBuf;

    fn model(lmax: usize) -> ModelFile {
        let k = lmax * (lmax + 2);
        ModelFile {
            format: MODEL_FORMAT.into(),
            basis: MODEL_BASIS.into(),
            origin: [0.02, -0.05, 0.1 + 0.2],
            lmax,
            coils: vec!["coil01".into(), "z\"grad".into()],
            coefficients: (0..k)
                .map(|i| vec![(i as f64 + 0.1) * 1e-9 / 3.0, -(i as f64) * 7e-13 - 5e-324])
                .collect(),
            fit: ModelFitInfo {
                nrmse: vec![0.004, 1.0 / 3.0],
                points: 324,
                reference_radius: None,
                condition: Some(1.2345e7),
                error: None,
                refinement: None,
            },
        }
    }

    fn write(dir: &tempfile::TempDir, content: &str) -> PathBuf {
        let p = dir.path().join("model.json");
        fs::write(&p, content).unwrap();
        p
    }

    fn json_at(e: &FileError) -> String {
        match &e.location {
            Some(Location::Json(p)) => p.clone(),
            other => panic!("expected a JSON path, got {other:?} in {e}"),
        }
    }

    fn has(e: &FileError, words: &[&str]) {
        let s = e.to_string();
        for w in words {
            assert!(s.contains(w), "`{w}` not in: {s}");
        }
    }

    fn bits(m: &ModelFile) -> Vec<u64> {
        m.origin
            .iter()
            .chain(m.coefficients.iter().flatten())
            .chain(m.fit.nrmse.iter())
            .chain(m.fit.reference_radius.iter())
            .chain(m.fit.condition.iter())
            .map(|x| x.to_bits())
            .collect()
    }

    /// The written file with `from` replaced by `to`.
    fn edited(from: &str, to: &str) -> String {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.json");
        write_model(&p, &model(2)).unwrap();
        let s = fs::read_to_string(&p).unwrap();
        assert!(s.contains(from), "{from} not in {s}");
        s.replacen(from, to, 1)
    }

    /// A hand-edited model whose numbers would make later steps overflow or spin (issue 7) is refused
    /// when read, at the field's JSON path, with the allowed range.
    #[test]
    fn hand_edited_out_of_range_model_numbers_are_refused_at_their_field() {
        let dir = tempfile::tempdir().unwrap();
        type Edit = Box<dyn Fn(&mut ModelFile)>;
        let cases: Vec<(Edit, &str, &[&str])> = vec![
            (
                Box::new(|m| m.fit.reference_radius = Some(1e100)),
                "fit.reference_radius",
                &["1e100", "1e-4 to 1e3 m"],
            ),
            (
                Box::new(|m| m.fit.reference_radius = Some(0.0)),
                "fit.reference_radius",
                &["is 0 m"],
            ),
            (
                Box::new(|m| m.fit.reference_radius = Some(-0.1)),
                "fit.reference_radius",
                &["-0.1"],
            ),
            (
                Box::new(|m| m.origin[2] = 1e30),
                "origin[2]",
                &["1e30", "metres"],
            ),
            (
                Box::new(|m| m.coefficients[4][1] = 1e300),
                "coefficients[4][1]",
                &["z\"grad", "degree l = 2", "far too large"],
            ),
            (
                Box::new(|m| m.coefficients.iter_mut().for_each(|r| r[0] = 0.0)),
                "coefficients[*][0]",
                &["coil01", "every coefficient is 0"],
            ),
            (
                Box::new(|m| m.coefficients.iter_mut().for_each(|r| r[1] *= 1e-300)),
                "coefficients[*][1]",
                &["no measurable field"],
            ),
            (
                Box::new(|m| m.fit.nrmse[1] = -0.5),
                "fit.nrmse[1]",
                &["-0.5", "≥ 0"],
            ),
            (
                Box::new(|m| m.fit.condition = Some(0.5)),
                "fit.condition",
                &["≥ 1"],
            ),
        ];
        for (edit, at, words) in cases {
            let mut m = model(2);
            m.fit.reference_radius = Some(0.1);
            edit(&mut m);
            let p = write(&dir, &model_text(&m));
            let e = read_model(&p).unwrap_err();
            assert_eq!(json_at(&e), at, "{e}");
            has(&e, words);
            assert!(e.hint.is_some(), "{e}");
            // The writer refuses what the reader refuses.
            assert!(write_model(&dir.path().join("w.json"), &m).is_err());
        }
        // lmax beyond the basis's range is named as such, not as a row-count mismatch.
        for lmax in ["61", "18446744073709551615"] {
            let p = write(&dir, &edited("\"lmax\": 2", &format!("\"lmax\": {lmax}")));
            let e = read_model(&p).unwrap_err();
            assert_eq!(json_at(&e), "lmax", "{e}");
            has(&e, &[lmax, "from 1 to 60"]);
        }
        // The bounds keep every later computation finite: the largest accepted model's field is.
        let mut m = model(3);
        m.fit.reference_radius = Some(REFERENCE_RADIUS_RANGE.1);
        m.origin = [MAX_ORIGIN; 3];
        for (k, row) in m.coefficients.iter_mut().enumerate() {
            let (l, _) = crate::vsh::degree_order(k);
            let largest = MAX_SCALED_COEFFICIENT / REFERENCE_RADIUS_RANGE.1.powi(l as i32 - 1);
            row.iter_mut().for_each(|x| *x = largest);
        }
        let p = write(&dir, &model_text(&m));
        let back = read_model(&p).unwrap();
        let model = crate::model::Model::from_file(&back).unwrap();
        let far = crate::Vec3::repeat(-MAX_ORIGIN);
        let beta: Vec<f64> = model.coefficients.column(0).iter().copied().collect();
        let (b, j) = model.field_and_jacobian(&beta, &far);
        assert!(b.iter().chain(j.iter()).all(|x| x.is_finite()), "{b} {j}");
    }

    #[test]
    fn round_trip_bitwise_and_layout() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("model.json");
        for lmax in [1, 3] {
            let mut m = model(lmax);
            if lmax == 3 {
                m.fit.reference_radius = Some(0.15);
                m.fit.condition = None;
            }
            write_model(&p, &m).unwrap();
            let back = read_model(&p).unwrap();
            assert_eq!(back, m);
            assert_eq!(bits(&back), bits(&m));
            // Plain serde reads it too (though without serde_json's `float_roundtrip`, not bit for bit).
            let via_serde: ModelFile =
                serde_json::from_str(&fs::read_to_string(&p).unwrap()).unwrap();
            assert_eq!((via_serde.lmax, &via_serde.coils), (m.lmax, &m.coils));
        }
        let text = fs::read_to_string(&p).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "{");
        assert_eq!(lines[1], "  \"format\": \"coilcal-model/1\",");
        assert_eq!(
            lines[3],
            "  \"origin\": [0.02, -0.05, 0.30000000000000004],"
        );
        assert_eq!(lines[6], "  \"coefficients\": [");
        assert_eq!(text.lines().filter(|l| l.starts_with("    [")).count(), 15);
    }

    proptest::proptest! {
        #[test]
        fn coefficients_round_trip_bitwise(raw in proptest::collection::vec(proptest::num::u64::ANY, 16)) {
            let dir = tempfile::tempdir().unwrap();
            let p = dir.path().join("model.json");
            let mut m = model(1);
            // Any bit pattern, brought into the allowed range exactly (`%` of finite numbers is exact).
            let within = |x: f64, hi: f64| if x.is_finite() { x % hi } else { 1e-3 };
            let xs: Vec<f64> = raw.iter().map(|&b| f64::from_bits(b)).collect();
            for (k, row) in m.coefficients.iter_mut().enumerate() {
                // lmax 1: |β|·R^0 ≤ MAX_SCALED_COEFFICIENT.
                row[0] = within(xs[2 * k], MAX_SCALED_COEFFICIENT);
                row[1] = within(xs[2 * k + 1], MAX_SCALED_COEFFICIENT);
                // Every coil needs a measurable field somewhere.
                if k == 0 {
                    for x in row.iter_mut().filter(|x| x.abs() < MIN_SCALED_COEFFICIENT) {
                        *x = 1.0;
                    }
                }
            }
            m.origin = [xs[6], xs[7], xs[8]].map(|x| within(x, MAX_ORIGIN));
            m.fit.nrmse = vec![within(xs[9], 1e300).abs(), within(xs[10], 1e300).abs()];
            m.fit.condition = Some(within(xs[11], 1e300).abs().max(1.0));
            let (lo, hi) = REFERENCE_RADIUS_RANGE;
            m.fit.reference_radius = Some(within(xs[12], hi).abs().max(lo));
            write_model(&p, &m).unwrap();
            let back = read_model(&p).unwrap();
            proptest::prop_assert_eq!(bits(&back), bits(&m));
        }
    }

    #[test]
    fn duplicate_keys_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(&dir, &edited("\"lmax\": 2", "\"lmax\": 2, \"lmax\": 3"));
        let e = read_model(&p).unwrap_err();
        assert_eq!(json_at(&e), "lmax");
        has(&e, &["appears twice"]);
    }

    #[test]
    fn nan_nrmse_reads_back_as_nan() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("model.json");
        let mut m = model(1);
        m.fit.nrmse[1] = f64::NAN;
        write_model(&p, &m).unwrap();
        assert!(fs::read_to_string(&p).unwrap().contains("null"));
        let back = read_model(&p).unwrap();
        assert!(back.fit.nrmse[1].is_nan());
        assert_eq!(back.fit.nrmse[0], 0.004);
    }

    #[test]
    fn version_and_basis_checked_first() {
        let dir = tempfile::tempdir().unwrap();
        let p = write(
            &dir,
            "{\"format\": \"coilcal-model/2\", \"something\": \"else\"}",
        );
        let e = read_model(&p).unwrap_err();
        assert_eq!(json_at(&e), "format");
        has(
            &e,
            &[
                "model.json, at `format`",
                "different version",
                "coilcal-model/1",
            ],
        );
        let p = write(&dir, &edited("\"coilcal-model/1\"", "\"other\""));
        has(
            &read_model(&p).unwrap_err(),
            &[
                "unknown format `other`",
                "does not look like a coilcal model",
            ],
        );
        let p = write(&dir, &edited(MODEL_BASIS, "vsh-irregular"));
        let e = read_model(&p).unwrap_err();
        assert_eq!(json_at(&e), "basis");
        has(&e, &["unknown basis `vsh-irregular`", MODEL_BASIS]);
        let p = write(&dir, "{\"basis\": \"x\"}");
        let e = read_model(&p).unwrap_err();
        assert_eq!(json_at(&e), "format");
        has(&e, &["missing key `format`"]);
        let p = write(&dir, "[1, 2]");
        has(
            &read_model(&p).unwrap_err(),
            &["top level should be an object"],
        );
    }

    #[test]
    fn shape_errors_carry_json_paths() {
        let dir = tempfile::tempdir().unwrap();
        let m = model(2);
        let c31 = serde_json::to_string(&m.coefficients[3][1]).unwrap();
        let cases: Vec<(String, &str, Vec<&str>)> = vec![
            (
                edited("\"lmax\": 2", "\"lmax\": 0"),
                "lmax",
                vec!["expected a degree from 1 to 60"],
            ),
            (
                edited("\"lmax\": 2", "\"lmax\": 1.5"),
                "lmax",
                vec!["whole number"],
            ),
            (
                edited("\"lmax\": 2", "\"lmax\": 3"),
                "coefficients",
                vec!["8 coefficient rows", "needs lmax·(lmax+2) = 15"],
            ),
            (
                edited(&c31, "\"abc\""),
                "coefficients[3][1]",
                vec!["expected a finite number, found the string \"abc\""],
            ),
            (
                edited(&c31, "null"),
                "coefficients[3][1]",
                vec!["found null"],
            ),
            (
                edited(&format!(", {c31}"), ""),
                "coefficients[3]",
                vec!["1 numbers; expected one per coil (2)"],
            ),
            (
                edited("[0.02, -0.05, ", "[0.02, "),
                "origin",
                vec!["expected 3 numbers"],
            ),
            (
                edited("\"points\": 324", "\"points\": -1"),
                "fit.points",
                vec!["whole number"],
            ),
            (
                edited("\"nrmse\": [0.004, ", "\"nrmse\": ["),
                "fit.nrmse",
                vec!["1 values; expected one per coil (2)"],
            ),
            (
                edited("\"points\": 324, ", ""),
                "fit.points",
                vec!["missing key `points`"],
            ),
            (
                edited("\"z\\\"grad\"", "\"coil01\""),
                "coils[1]",
                vec!["appears twice"],
            ),
            (
                edited("\"z\\\"grad\"", "7"),
                "coils[1]",
                vec!["expected a string, found the number 7"],
            ),
            (
                edited("\"condition\": 12345000.0", "\"condition\": \"high\""),
                "fit.condition",
                vec!["finite number"],
            ),
        ];
        for (text, at, words) in cases {
            let p = write(&dir, &text);
            let e = read_model(&p).unwrap_err();
            assert_eq!(json_at(&e), at, "{e}");
            has(&e, &words);
            has(&e, &[&format!("at `{at}`")]);
        }
        // Unknown keys are ignored; null optional fields are None.
        let p = write(
            &dir,
            &edited(
                "\"lmax\": 2",
                "\"comment\": {\"by\": \"hand\"}, \"lmax\": 2",
            ),
        );
        assert_eq!(read_model(&p).unwrap(), m);
    }

    #[test]
    fn malformed_json_has_line_and_column() {
        let dir = tempfile::tempdir().unwrap();
        let full = edited("", "");
        let p = write(&dir, &full[..full.len() / 2]);
        let e = read_model(&p).unwrap_err();
        has(&e, &["truncated"]);
        assert!(
            matches!(e.location, Some(Location::Cell { name: None, .. })),
            "{e:?}"
        );
        let p = write(&dir, &edited("\"lmax\": 2,", "\"lmax\": 2,,"));
        let e = read_model(&p).unwrap_err();
        assert_eq!(
            e.location,
            Some(Location::Cell {
                line: 5,
                column: 13,
                name: None
            }),
            "{e}"
        );
        has(&e, &["model.json:5:13", "not valid JSON", "commas"]);
        assert!(!e.message.contains(" at line "), "{e}");
        let p = write(&dir, "  \n");
        has(&read_model(&p).unwrap_err(), &["empty"]);
        let p = dir.path().join("absent.json");
        has(&read_model(&p).unwrap_err(), &["absent.json", "not found"]);
        let p = dir.path().join("bad.json");
        fs::write(&p, b"{\"format\": \"\xFF\"}").unwrap();
        has(
            &read_model(&p).unwrap_err(),
            &["bad.json:1", "not valid UTF-8"],
        );
    }

    #[test]
    fn write_refuses_invalid_models() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("model.json");
        let mut m = model(2);
        m.coefficients[4][0] = f64::NAN;
        let e = write_model(&p, &m).unwrap_err();
        assert_eq!(json_at(&e), "coefficients[4][0]");
        has(&e, &["cannot write an invalid model"]);
        let mut m = model(2);
        m.coefficients.pop();
        assert_eq!(json_at(&write_model(&p, &m).unwrap_err()), "coefficients");
        let mut m = model(2);
        m.format = "coilcal-model/0".into();
        assert_eq!(json_at(&write_model(&p, &m).unwrap_err()), "format");
        assert!(!p.exists());
    }
}
