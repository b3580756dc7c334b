//! `geometry.json`: geometric coil models (`coilcal-geometry/1`, FORMATS.md), read and written.
//!
//! Reading checks the `format` string first (a `model.json` or another version says so), then every
//! field's type, shape and range, reporting the JSON path of the offending value (e.g.
//! `coils[3].elements[0].radius`), or serde's line and column for malformed JSON. Unknown keys are
//! ignored. Numbers read back bit for bit.

use std::io::Write;
use std::path::Path;

use super::model_json::{
    as_array, as_f64, as_f64_or_null, as_object, as_str, err, find, get, parse_value,
    to_file_error, with_hint, JsonErr, Obj, J,
};
use super::tsv::read_text;
use super::{FileError, Outputs};
use crate::geometry::{Coil, Element, GeometricModel, Plane, Region, Shield};
use crate::Vec3;

/// The `format` string of the geometry files this version reads and writes.
pub const GEOMETRY_FORMAT: &str = "coilcal-geometry/1";

/// What `fit-geometry` recorded about one coil (the `fit` array of `geometry.json`).
#[derive(Clone, Debug, PartialEq)]
pub struct CoilFitInfo {
    /// Coil name.
    pub coil: String,
    /// `refined` or why not (`not-determined`, `not-converged`, `no-data`).
    pub status: String,
    /// nRMSE of the mapping against the coil as given, before the fit.
    pub nrmse_before: f64,
    /// nRMSE after (the same as before when not refined).
    pub nrmse_after: f64,
}

/// `geometry.json`: the model and what `fit-geometry` recorded, if it made the file.
#[derive(Clone, Debug)]
pub struct GeometryFile {
    /// The coils and region.
    pub model: GeometricModel,
    /// Per coil, the refinement record (empty for a drawn geometry).
    pub fit: Vec<CoilFitInfo>,
}

/// Reads and validates `geometry.json`.
pub fn read_geometry(path: &Path) -> Result<GeometryFile, FileError> {
    parse_geometry(path, &read_text(path)?)
}

/// Parses and validates the text of `geometry.json`; `path` is only used in errors.
pub fn parse_geometry(path: &Path, text: &str) -> Result<GeometryFile, FileError> {
    let v = parse_value(
        path,
        text,
        "the file is empty; expected a coilcal geometry (JSON)",
        "write the coils' loops, polylines and dipoles as in FORMATS.md (geometry.json)",
        "the write was probably interrupted; write or refine the geometry again",
    )?;
    from_value(&v).map_err(|e| to_file_error(path, e))
}

/// The kind of coil model in a JSON file, from its `format` string, without reading the rest:
/// `coilcal-model/…` or `coilcal-geometry/…`.
pub fn sniff_model_kind(path: &Path) -> Result<crate::field::ModelKind, FileError> {
    let text = read_text(path)?;
    let v = parse_value(
        path,
        &text,
        "the file is empty; expected a coil model (model.json or geometry.json)",
        "`coilcal fit-model` writes model.json; geometry.json is written by hand, by CAD export or by `coilcal fit-geometry`",
        "the write was probably interrupted",
    )?;
    let format = match &v {
        J::Obj(o) => find(o, "", "format").ok().flatten().and_then(|f| match f {
            J::Str(s) => Some(s.clone()),
            _ => None,
        }),
        _ => None,
    };
    match format.as_deref() {
        Some(f) if f.starts_with("coilcal-model/") => Ok(crate::field::ModelKind::Vsh),
        Some(f) if f.starts_with("coilcal-geometry/") => Ok(crate::field::ModelKind::Geometry),
        Some(f) => Err(FileError::new(
            path,
            format!("unknown format `{f}`; expected `{}` (model.json) or `{GEOMETRY_FORMAT}` (geometry.json)", crate::types::MODEL_FORMAT),
        )
        .at_json("format")),
        None => Err(FileError::new(
            path,
            "no `format` string: this is neither a coilcal model.json nor a geometry.json",
        )
        .at_json("format")
        .with_hint("the file must start with {\"format\": \"coilcal-model/1\", ...} or {\"format\": \"coilcal-geometry/1\", ...}")),
    }
}

fn vec3(v: &J, at: &str, what: &str) -> Result<Vec3, JsonErr> {
    let a = as_array(v, at)?;
    if a.len() != 3 {
        return Err(err(
            at,
            format!("expected 3 numbers [x, y, z] ({what}), found {}", a.len()),
        ));
    }
    let mut out = Vec3::zeros();
    for (i, x) in a.iter().enumerate() {
        out[i] = as_f64(x, &format!("{at}[{i}]"))?;
    }
    Ok(out)
}

fn positive(o: &Obj, parent: &str, key: &str, what: &str) -> Result<f64, JsonErr> {
    let at = format!("{parent}.{key}");
    let x = as_f64(get(o, parent, key)?, &at)?;
    if x > 0.0 {
        Ok(x)
    } else {
        Err(err(at, format!("{what} must be positive, found {x}")))
    }
}

fn turns(o: &Obj, parent: &str) -> Result<f64, JsonErr> {
    match find(o, parent, "turns")? {
        None => Ok(1.0),
        Some(v) => as_f64(v, &format!("{parent}.turns")),
    }
}

/// The optional `model_error` of `o` (at `parent`): a relative RMS error in [0, 1).
fn model_error(o: &Obj, parent: &str) -> Result<Option<f64>, JsonErr> {
    let Some(v) = find(o, parent, "model_error")? else {
        return Ok(None);
    };
    let at = if parent.is_empty() {
        "model_error".to_string()
    } else {
        format!("{parent}.model_error")
    };
    let x = as_f64(v, &at)?;
    if (0.0..1.0).contains(&x) {
        Ok(Some(x))
    } else {
        Err(with_hint(
            at,
            format!("a model error must be in [0, 1), found {x}"),
            "the coil field's relative RMS error: 0.01 for 1 %",
        ))
    }
}

fn element(v: &J, at: &str) -> Result<Element, JsonErr> {
    let o = as_object(v, at)?;
    let kind = as_str(get(o, at, "type")?, &format!("{at}.type"))?;
    match kind {
        "loop" => {
            let normal = vec3(
                get(o, at, "normal")?,
                &format!("{at}.normal"),
                "unit normal",
            )?;
            if normal.norm() == 0.0 {
                return Err(with_hint(
                    format!("{at}.normal"),
                    "the normal is zero",
                    "give the loop's axis; the current circulates counter-clockwise seen from +normal",
                ));
            }
            Ok(Element::Loop {
                centre: vec3(get(o, at, "centre")?, &format!("{at}.centre"), "m")?,
                normal: normal.normalize(),
                radius: positive(o, at, "radius", "the radius (m)")?,
                turns: turns(o, at)?,
            })
        }
        "polyline" => {
            let pts = as_array(get(o, at, "points")?, &format!("{at}.points"))?;
            if pts.len() < 2 {
                return Err(err(
                    format!("{at}.points"),
                    format!("a polyline needs at least 2 points, found {}", pts.len()),
                ));
            }
            let points = pts
                .iter()
                .enumerate()
                .map(|(i, p)| vec3(p, &format!("{at}.points[{i}]"), "m"))
                .collect::<Result<Vec<_>, _>>()?;
            let closed = match get(o, at, "closed")? {
                J::Bool(b) => *b,
                other => {
                    return Err(err(
                        format!("{at}.closed"),
                        format!(
                            "expected true or false, found {}",
                            super::model_json::kind(other)
                        ),
                    ))
                }
            };
            Ok(Element::Polyline {
                points,
                closed,
                turns: turns(o, at)?,
            })
        }
        "dipole" => Ok(Element::Dipole {
            position: vec3(get(o, at, "position")?, &format!("{at}.position"), "m")?,
            moment: vec3(
                get(o, at, "moment")?,
                &format!("{at}.moment"),
                "A m^2 per A",
            )?,
        }),
        other => Err(with_hint(
            format!("{at}.type"),
            format!("unknown element type `{other}`"),
            "an element is a \"loop\", a \"polyline\" or a \"dipole\"",
        )),
    }
}

/// The most field sources a geometry may hold: loops, dipoles and polyline vertices together. Every
/// field evaluation visits each of them, and a fit evaluates the field at every reading many times:
/// a million-vertex polyline ran for minutes.
pub const MAX_GEOMETRY_SOURCES: usize = 100_000;

/// Refuses a geometry whose coils hold more than [`MAX_GEOMETRY_SOURCES`] sources, naming the
/// largest coil, before any is built. Malformed entries are left to the full reading.
fn check_size(list: &[J]) -> Result<(), JsonErr> {
    let sources = |c: &J| -> usize {
        let J::Obj(co) = c else { return 0 };
        let Some((_, J::Arr(els))) = co.iter().find(|(k, _)| k == "elements") else {
            return 0;
        };
        els.iter()
            .map(|e| match e {
                J::Obj(eo) => match eo.iter().find(|(k, _)| k == "points") {
                    Some((_, J::Arr(p))) => p.len(),
                    _ => 1,
                },
                _ => 1,
            })
            .sum()
    };
    let counts: Vec<usize> = list.iter().map(sources).collect();
    let total: usize = counts.iter().sum();
    if total <= MAX_GEOMETRY_SOURCES {
        return Ok(());
    }
    let (worst, most) = counts
        .iter()
        .copied()
        .enumerate()
        .max_by_key(|&(_, n)| n)
        .unwrap_or((0, 0));
    Err(with_hint(
        format!("coils[{worst}]"),
        format!(
            "the coils hold {total} loops, dipoles and polyline vertices (this one {most}), more than the \
             {MAX_GEOMETRY_SOURCES} whose fields can be evaluated in reasonable time"
        ),
        "draw circular turns as `loop` elements (one each, exact) and polylines with fewer vertices (a few \
         hundred per turn follow a smooth wire to better than 1e-4)",
    ))
}

fn from_value(v: &J) -> Result<GeometryFile, JsonErr> {
    let o = as_object(v, "")?;
    let format = as_str(get(o, "", "format")?, "format")?;
    if format != GEOMETRY_FORMAT {
        let hint = if format.starts_with("coilcal-model/") {
            "this is a VSH model.json; read it as a coil model, not a geometry"
        } else if format.starts_with("coilcal-geometry/") {
            "a different version of the geometry format; use the coilcal version that wrote it"
        } else {
            "a geometry.json starts with {\"format\": \"coilcal-geometry/1\", ...}"
        };
        return Err(with_hint(
            "format",
            format!("unknown format `{format}`; expected `{GEOMETRY_FORMAT}`"),
            hint,
        ));
    }
    let region = match find(o, "", "region")? {
        None | Some(J::Null) => None,
        Some(r) => {
            let ro = as_object(r, "region")?;
            Some(Region {
                centre: vec3(get(ro, "region", "centre")?, "region.centre", "m")?,
                radius: positive(ro, "region", "radius", "the region radius (m)")?,
            })
        }
    };
    let default_error = model_error(o, "")?.unwrap_or(0.0);
    let mut errors = Vec::new();
    let list = as_array(get(o, "", "coils")?, "coils")?;
    if list.is_empty() {
        return Err(err("coils", "no coils; a geometry needs at least one"));
    }
    check_size(list)?;
    let mut coils: Vec<Coil> = Vec::with_capacity(list.len());
    for (i, c) in list.iter().enumerate() {
        let at = format!("coils[{i}]");
        let co = as_object(c, &at)?;
        let name = as_str(get(co, &at, "name")?, &format!("{at}.name"))?;
        if name.is_empty() || name.contains(['\t', '\n', '\r']) {
            return Err(err(
                format!("{at}.name"),
                "a coil name must be non-empty, without tabs or line breaks (it names a column of the tables)",
            ));
        }
        if coils.iter().any(|k| k.name == name) {
            return Err(err(
                format!("{at}.name"),
                format!("coil name `{name}` appears twice"),
            ));
        }
        let els = as_array(get(co, &at, "elements")?, &format!("{at}.elements"))?;
        if els.is_empty() {
            return Err(err(
                format!("{at}.elements"),
                "a coil needs at least one element",
            ));
        }
        let elements = els
            .iter()
            .enumerate()
            .map(|(k, e)| element(e, &format!("{at}.elements[{k}]")))
            .collect::<Result<Vec<_>, _>>()?;
        errors.push(model_error(co, &at)?.unwrap_or(default_error));
        coils.push(Coil::new(name, elements).map_err(|e| err(at.clone(), e.to_string()))?);
    }
    let mut fit = Vec::new();
    if let Some(f) = find(o, "", "fit")? {
        for (i, x) in as_array(f, "fit")?.iter().enumerate() {
            let at = format!("fit[{i}]");
            let fo = as_object(x, &at)?;
            fit.push(CoilFitInfo {
                coil: as_str(get(fo, &at, "coil")?, &format!("{at}.coil"))?.to_string(),
                status: as_str(get(fo, &at, "status")?, &format!("{at}.status"))?.to_string(),
                nrmse_before: as_f64_or_null(
                    get(fo, &at, "nrmse_before")?,
                    &format!("{at}.nrmse_before"),
                )?,
                nrmse_after: as_f64_or_null(
                    get(fo, &at, "nrmse_after")?,
                    &format!("{at}.nrmse_after"),
                )?,
            });
        }
    }
    let shield = match find(o, "", "shield")? {
        None | Some(J::Null) => None,
        Some(v) => {
            let so = as_object(v, "shield")?;
            let kappa = as_f64(get(so, "shield", "kappa")?, "shield.kappa")?;
            if !(0.0..=1.0).contains(&kappa) {
                return Err(with_hint(
                    "shield.kappa",
                    format!("kappa must be in [0, 1], found {kappa}"),
                    "kappa = (mu_r - 1)/(mu_r + 1): 1 for an ideal high-permeability wall",
                ));
            }
            let planes = as_array(get(so, "shield", "planes")?, "shield.planes")?
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    let at = format!("shield.planes[{i}]");
                    let po = as_object(p, &at)?;
                    let normal = vec3(
                        get(po, &at, "normal")?,
                        &format!("{at}.normal"),
                        "unit normal",
                    )?;
                    if normal.norm() == 0.0 {
                        return Err(err(format!("{at}.normal"), "the normal is zero"));
                    }
                    Ok(Plane {
                        point: vec3(get(po, &at, "point")?, &format!("{at}.point"), "m")?,
                        normal: normal.normalize(),
                    })
                })
                .collect::<Result<Vec<_>, _>>()?;
            Some(Shield { kappa, planes })
        }
    };
    let model = GeometricModel::new(coils, region)
        .and_then(|m| m.with_shield(shield))
        .and_then(|m| m.with_model_errors(errors))
        .map_err(|e| err("coils", e.to_string()))?;
    Ok(GeometryFile { model, fit })
}

fn json<T: serde::Serialize + ?Sized>(x: &T) -> std::io::Result<String> {
    serde_json::to_string(x).map_err(std::io::Error::other)
}

fn v3(v: &Vec3) -> std::io::Result<String> {
    Ok(format!(
        "[{}, {}, {}]",
        json(&v.x)?,
        json(&v.y)?,
        json(&v.z)?
    ))
}

fn render(w: &mut dyn Write, g: &GeometryFile) -> std::io::Result<()> {
    writeln!(w, "{{")?;
    writeln!(w, "  \"format\": {},", json(GEOMETRY_FORMAT)?)?;
    if let Some(r) = &g.model.region {
        writeln!(
            w,
            "  \"region\": {{\"centre\": {}, \"radius\": {}}},",
            v3(&r.centre)?,
            json(&r.radius)?
        )?;
    }
    if let Some(sh) = g.model.shield() {
        let planes: Vec<String> = sh
            .planes
            .iter()
            .map(|p| {
                Ok(format!(
                    "{{\"point\": {}, \"normal\": {}}}",
                    v3(&p.point)?,
                    v3(&p.normal)?
                ))
            })
            .collect::<std::io::Result<_>>()?;
        writeln!(
            w,
            "  \"shield\": {{\"kappa\": {}, \"planes\": [{}]}},",
            json(&sh.kappa)?,
            planes.join(", ")
        )?;
    }
    writeln!(w, "  \"coils\": [")?;
    for (i, (c, e)) in g.model.coils.iter().zip(g.model.model_errors()).enumerate() {
        let error = if *e > 0.0 {
            format!("\"model_error\": {}, ", json(e)?)
        } else {
            String::new()
        };
        writeln!(
            w,
            "    {{\"name\": {}, {error}\"elements\": [",
            json(&c.name)?
        )?;
        for (k, e) in c.elements.iter().enumerate() {
            let text = match e {
                Element::Loop {
                    centre,
                    normal,
                    radius,
                    turns,
                } => format!(
                    "{{\"type\": \"loop\", \"centre\": {}, \"normal\": {}, \"radius\": {}, \"turns\": {}}}",
                    v3(centre)?,
                    v3(normal)?,
                    json(radius)?,
                    json(turns)?
                ),
                Element::Polyline {
                    points,
                    closed,
                    turns,
                } => {
                    let pts: Vec<String> = points.iter().map(v3).collect::<Result<_, _>>()?;
                    format!(
                        "{{\"type\": \"polyline\", \"closed\": {closed}, \"turns\": {}, \"points\": [{}]}}",
                        json(turns)?,
                        pts.join(", ")
                    )
                }
                Element::Dipole { position, moment } => format!(
                    "{{\"type\": \"dipole\", \"position\": {}, \"moment\": {}}}",
                    v3(position)?,
                    v3(moment)?
                ),
            };
            let sep = if k + 1 < c.elements.len() { "," } else { "" };
            writeln!(w, "      {text}{sep}")?;
        }
        let sep = if i + 1 < g.model.coils.len() { "," } else { "" };
        writeln!(w, "    ]}}{sep}")?;
    }
    if g.fit.is_empty() {
        writeln!(w, "  ]")?;
    } else {
        writeln!(w, "  ],")?;
        writeln!(w, "  \"fit\": [")?;
        for (i, f) in g.fit.iter().enumerate() {
            let sep = if i + 1 < g.fit.len() { "," } else { "" };
            writeln!(
                w,
                "    {{\"coil\": {}, \"status\": {}, \"nrmse_before\": {}, \"nrmse_after\": {}}}{sep}",
                json(&f.coil)?,
                json(&f.status)?,
                json(&f.nrmse_before)?,
                json(&f.nrmse_after)?
            )?;
        }
        writeln!(w, "  ]")?;
    }
    writeln!(w, "}}")?;
    Ok(())
}

/// Writes `geometry.json` atomically, one element per line.
pub fn write_geometry(path: &Path, g: &GeometryFile) -> Result<(), FileError> {
    Outputs::atomically(|tx| tx.stage_geometry(path, g))
}

/// The text [`write_geometry`] writes.
pub fn geometry_text(g: &GeometryFile) -> String {
    let mut out = Vec::new();
    let _ = render(&mut out, g);
    String::from_utf8_lossy(&out).into_owned()
}

impl Outputs {
    /// Stages `geometry.json` (see [`write_geometry`]) in this transaction.
    pub fn stage_geometry(&mut self, path: &Path, g: &GeometryFile) -> Result<(), FileError> {
        self.stage(path, |w| render(w, g))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> GeometryFile {
        let coils = vec![
            Coil::new(
                "a",
                vec![Element::Loop {
                    centre: Vec3::new(0.1, -0.02, 0.3),
                    normal: Vec3::new(0.0, 0.6, 0.8),
                    radius: 0.008,
                    turns: 10.0,
                }],
            )
            .unwrap(),
            Coil::new(
                "b",
                vec![
                    Element::Polyline {
                        points: vec![
                            Vec3::new(0.0, 0.0, 0.0),
                            Vec3::new(0.1, 0.0, 0.0),
                            Vec3::new(0.1, 0.1, 1.0 / 3.0),
                        ],
                        closed: true,
                        turns: 2.0,
                    },
                    Element::Dipole {
                        position: Vec3::new(0.0, 0.2, 0.0),
                        moment: Vec3::new(1e-4, 0.0, -7e-5),
                    },
                ],
            )
            .unwrap(),
        ];
        GeometryFile {
            model: GeometricModel::new(
                coils,
                Some(Region {
                    centre: Vec3::new(0.0, 0.0, 0.01),
                    radius: 0.12,
                }),
            )
            .unwrap()
            .with_shield(Some(Shield {
                kappa: 0.998,
                planes: vec![Plane {
                    point: Vec3::new(0.0, 0.0, 0.4),
                    normal: Vec3::new(0.0, 0.0, 1.0),
                }],
            }))
            .and_then(|m| m.with_model_errors(vec![0.0, 0.025]))
            .unwrap(),
            fit: vec![CoilFitInfo {
                coil: "a".into(),
                status: "refined".into(),
                nrmse_before: 0.1,
                nrmse_after: f64::NAN,
            }],
        }
    }

    #[test]
    fn round_trip_is_bitwise() {
        let g = sample();
        let text = geometry_text(&g);
        let back = parse_geometry(Path::new("g.json"), &text).unwrap();
        for (a, b) in g.model.coils.iter().zip(&back.model.coils) {
            assert_eq!(a.name, b.name);
            assert_eq!(a.elements, b.elements);
        }
        assert_eq!(g.model.region, back.model.region);
        assert_eq!(g.model.shield(), back.model.shield());
        assert!(back.model.shield().is_some());
        assert_eq!(back.model.model_errors(), &[0.0, 0.025]);
        assert_eq!(back.fit[0].status, "refined");
        assert!(back.fit[0].nrmse_after.is_nan());
        assert_eq!(geometry_text(&back), text);
    }

    fn error_of(text: &str) -> String {
        parse_geometry(Path::new("geometry.json"), text)
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn bad_values_are_refused_at_their_json_path() {
        let good = geometry_text(&sample());
        let cases = [
            (
                "\"radius\": 0.008",
                "\"radius\": -0.008",
                "coils[0].elements[0].radius",
            ),
            (
                "\"normal\": [0.0, 0.6",
                "\"normal\": [0.0, 0.0, 0.0], \"x\": [0.0, 0.6",
                "normal is zero",
            ),
            (
                "\"type\": \"dipole\"",
                "\"type\": \"dipol\"",
                "coils[1].elements[1].type",
            ),
            ("\"name\": \"b\"", "\"name\": \"a\"", "appears twice"),
            (
                "\"closed\": true",
                "\"closed\": 1",
                "coils[1].elements[0].closed",
            ),
            ("coilcal-geometry/1", "coilcal-model/1", "VSH model.json"),
            (
                "\"model_error\": 0.025",
                "\"model_error\": 2.5",
                "coils[1].model_error",
            ),
        ];
        for (from, to, want) in cases {
            assert!(good.contains(from), "{from}");
            let msg = error_of(&good.replacen(from, to, 1));
            assert!(msg.contains(want), "{to}: {msg}");
            assert!(msg.contains("geometry.json"), "{msg}");
        }
        // Syntax errors carry line and column.
        let cut = &good[..good.len() / 2];
        let msg = error_of(cut);
        assert!(
            msg.contains("truncated") && msg.starts_with("geometry.json:"),
            "{msg}"
        );
        let msg = error_of(&good.replacen("\"coils\": [", "\"coils\": [,", 1));
        assert!(msg.starts_with("geometry.json:5:"), "{msg}");
    }
}
