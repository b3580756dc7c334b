//! Comparison of estimated geometry with a reference: per-record position, orientation and gain errors,
//! optionally after aligning the estimate to the reference ([`crate::align::umeyama`]).
//!
//! Records are matched by name. With alignment, the transform T (rigid, or with a scale) that best
//! maps the estimated positions onto the reference ones is found first, then
//!
//! - position error ‖T(r̂) − r‖ (m),
//! - orientation error ∠(R n̂, n) (rad), R the rotation of T,
//! - gain error |ĝ − g| / g (relative),
//!
//! as in the paper's Sec. 3.4, where the OPM positions were aligned to the CAD model with the
//! Umeyama algorithm before the distances were taken.
//!
//! # What the summary counts
//!
//! Only matched records whose estimate has status `ok` (or no status) enter the alignment and the
//! statistics: a channel that failed (`outside-model`, `poor-fit`, …) or a source that was not
//! cleanly localized says its own position is not to be trusted, and one such row would otherwise
//! dominate the mean. They are still compared one by one ([`Comparison::errors`]) and listed in
//! [`Comparison::excluded`]. Records with a non-finite position (`n/a`, a failed fit) cannot be
//! compared at all and are listed in [`Comparison::no_position`], estimate and reference alike.
//! Matching is by hashing the names, so a comparison is linear in the number of records.

use std::collections::HashMap;

use crate::align::{rigid_with_axes, umeyama, Similarity};
use crate::{Error, Vec3};

/// One record to compare: a channel (position, axis, gain) or a dipole (position, moment as `axis`
/// direction and its magnitude as `gain`).
#[derive(Clone, Debug)]
pub struct Record {
    /// Channel or source name.
    pub name: String,
    /// Position (m).
    pub position: Vec3,
    /// Unit direction (sensitive axis or moment direction), if known.
    pub axis: Option<Vec3>,
    /// Gain (V/T) or moment magnitude (A m²), if known.
    pub gain: Option<f64>,
    /// Status of the estimate (`ok`, or what went wrong), if the table has one; `None` counts as ok.
    pub status: Option<String>,
}

impl Record {
    /// A channel's nominal geometry from channels.tsv (`x y z nx ny nz`: the CAD), or `None` where
    /// it has no nominal position (no gain, no status: it counts as ok).
    pub fn nominal(c: &crate::types::ChannelInfo) -> Option<Record> {
        Some(Record {
            name: c.channel.clone(),
            position: c.nominal_position?,
            axis: c.nominal_axis,
            gain: None,
            status: None,
        })
    }

    /// Whether the record's status is `ok` or absent.
    pub fn is_ok(&self) -> bool {
        self.status.as_deref().is_none_or(|s| s == "ok")
    }
}

/// How to align the estimate to the reference before comparing.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum Alignment {
    /// Compare in the given frames.
    #[default]
    None,
    /// Rotation and translation.
    Rigid,
    /// Rotation, translation and a common scale.
    Similarity,
}

/// The errors of one matched record.
#[derive(Clone, Debug)]
pub struct RecordError {
    /// Record name.
    pub name: String,
    /// Position error (m).
    pub position: f64,
    /// Orientation error (rad), when both have a direction.
    pub angle: Option<f64>,
    /// Relative gain error, when both have a gain.
    pub gain: Option<f64>,
    /// The estimate's status (`ok` when it has none); only `ok` records enter the statistics.
    pub status: String,
}

/// Mean, RMS and largest value of a set of errors.
#[derive(Clone, Copy, Debug)]
pub struct Stats {
    /// Arithmetic mean.
    pub mean: f64,
    /// Root mean square.
    pub rms: f64,
    /// Largest value.
    pub max: f64,
    /// Number of values.
    pub count: usize,
}

impl Stats {
    /// Statistics of `values` (NaN for an empty set).
    pub fn of(values: impl IntoIterator<Item = f64>) -> Stats {
        let v: Vec<f64> = values.into_iter().collect();
        let n = v.len();
        if n == 0 {
            return Stats {
                mean: f64::NAN,
                rms: f64::NAN,
                max: f64::NAN,
                count: 0,
            };
        }
        Stats {
            mean: v.iter().sum::<f64>() / n as f64,
            rms: (v.iter().map(|x| x * x).sum::<f64>() / n as f64).sqrt(),
            max: v.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
            count: n,
        }
    }
}

/// The result of [`compare`].
#[derive(Clone, Debug)]
pub struct Comparison {
    /// Per matched record, in the order of the estimate.
    pub errors: Vec<RecordError>,
    /// The alignment applied (identity for [`Alignment::None`]).
    pub transform: Similarity,
    /// Names in the estimate without a reference, and in the reference without an estimate.
    pub unmatched: (Vec<String>, Vec<String>),
    /// Matched records left out of the alignment and the statistics: (name, status), status not ok.
    pub excluded: Vec<(String, String)>,
    /// Records with a non-finite position: in the estimate, and in the reference.
    pub no_position: (Vec<String>, Vec<String>),
}

impl Comparison {
    fn ok(&self) -> impl Iterator<Item = &RecordError> {
        self.errors.iter().filter(|e| e.status == "ok")
    }
    /// Statistics of the position errors of the `ok` records (m).
    pub fn position(&self) -> Stats {
        Stats::of(self.ok().map(|e| e.position))
    }
    /// Statistics of the orientation errors of the `ok` records (rad).
    pub fn angle(&self) -> Stats {
        Stats::of(self.ok().filter_map(|e| e.angle))
    }
    /// Statistics of the relative gain errors of the `ok` records.
    pub fn gain(&self) -> Stats {
        Stats::of(self.ok().filter_map(|e| e.gain))
    }
}

/// Compares `estimated` with `reference`, matching records by name (module docs: which records
/// the alignment and the statistics use).
///
/// # Errors
/// [`Error::Inconsistent`] if no record with a finite position matches, or if a name repeats.
pub fn compare(
    estimated: &[Record],
    reference: &[Record],
    alignment: Alignment,
) -> Result<Comparison, Error> {
    let finite = |r: &Record| r.position.iter().all(|v| v.is_finite());
    let index = |records: &[Record], which: &str| -> Result<HashMap<String, usize>, Error> {
        let mut map = HashMap::with_capacity(records.len());
        for (i, r) in records.iter().enumerate() {
            if map.insert(r.name.clone(), i).is_some() {
                return Err(Error::Inconsistent(format!(
                    "the {which} names `{}` twice; names must be unique",
                    r.name
                )));
            }
        }
        Ok(map)
    };
    let ref_index = index(reference, "reference")?;
    let est_index = index(estimated, "estimate")?;
    let mut pairs = Vec::new();
    let mut missing_ref = Vec::new();
    let mut no_position = (Vec::new(), Vec::new());
    for e in estimated {
        match ref_index.get(&e.name).map(|&i| &reference[i]) {
            None => missing_ref.push(e.name.clone()),
            Some(_) if !finite(e) => no_position.0.push(e.name.clone()),
            Some(r) if !finite(r) => no_position.1.push(r.name.clone()),
            Some(r) => pairs.push((e, r)),
        }
    }
    let missing_est: Vec<String> = reference
        .iter()
        .filter(|r| !est_index.contains_key(&r.name))
        .map(|r| r.name.clone())
        .collect();
    if pairs.is_empty() {
        return Err(Error::Inconsistent(
            "no record of the estimate with a position has a reference of the same name (names \
             must match exactly)"
                .into(),
        ));
    }
    let excluded: Vec<(String, String)> = pairs
        .iter()
        .filter(|(e, _)| !e.is_ok())
        .map(|(e, _)| (e.name.clone(), e.status.clone().unwrap_or_default()))
        .collect();
    let transform = match alignment {
        Alignment::None => Similarity::identity(),
        Alignment::Rigid | Alignment::Similarity => {
            // Align on the ok records; all of them if there are too few for a transform.
            let ok: Vec<_> = pairs.iter().filter(|(e, _)| e.is_ok()).collect();
            let use_pairs: Vec<_> = if ok.len() >= 3 {
                ok
            } else {
                pairs.iter().collect()
            };
            let src: Vec<Vec3> = use_pairs.iter().map(|(e, _)| e.position).collect();
            let dst: Vec<Vec3> = use_pairs.iter().map(|(_, r)| r.position).collect();
            umeyama(&src, &dst, alignment == Alignment::Similarity)?
        }
    };
    let errors = pairs
        .iter()
        .map(|(e, r)| RecordError {
            name: e.name.clone(),
            position: (transform.apply(&e.position) - r.position).norm(),
            angle: match (e.axis, r.axis) {
                (Some(a), Some(b)) if a.iter().chain(b.iter()).all(|v| v.is_finite()) => Some(
                    transform
                        .rotate(&a)
                        .normalize()
                        .dot(&b.normalize())
                        .clamp(-1.0, 1.0)
                        .acos(),
                ),
                _ => None,
            },
            gain: match (e.gain, r.gain) {
                (Some(a), Some(b)) if a.is_finite() && b.is_finite() && b != 0.0 => {
                    Some((a - b).abs() / b.abs())
                }
                _ => None,
            },
            status: e.status.clone().unwrap_or_else(|| "ok".into()),
        })
        .collect();
    Ok(Comparison {
        errors,
        transform,
        unmatched: (missing_ref, missing_est),
        excluded,
        no_position,
    })
}

/// Compares `estimated` with `reference` rigid body by rigid body: the records whose names `group`
/// maps to one key (the three channels of one fluxgate placement) are aligned on their own, by
/// [`rigid_with_axes`] on their positions and axes (`axis_length` ℓ weighs the axes), and then
/// compared as by [`compare`] without alignment. What is left is the error of the bodies' *relative*
/// geometry — the distances and angles between the channels of a body — which a reference that
/// knows only each body's own shape (a probe's element spacing and axes, not where it was placed)
/// can check: the paper's fluxgate validation (Sec. 3.3: "the known gains and relative
/// positions/orientations of the fluxgate channels are used to estimate the calibration error").
///
/// Only `ok` records with an axis on both sides enter a body's alignment; a body whose records do
/// not fix a rotation (one channel left) is not aligned and its records are counted as excluded with
/// status `unaligned`. Returns the comparison (its `transform` is the identity) and each aligned
/// body's transform, by key in first-seen order.
///
/// # Errors
/// As [`compare`]; an alignment that fails numerically.
pub fn compare_per_body(
    estimated: &[Record],
    reference: &[Record],
    group: impl Fn(&str) -> String,
    axis_length: f64,
) -> Result<(Comparison, Vec<(String, Similarity)>), Error> {
    let by_name: HashMap<&str, &Record> = reference.iter().map(|r| (r.name.as_str(), r)).collect();
    let finite = |v: &Vec3| v.iter().all(|x| x.is_finite());
    let mut keys: Vec<String> = Vec::new();
    let mut members: HashMap<String, Vec<usize>> = HashMap::new();
    for (i, e) in estimated.iter().enumerate() {
        let Some(r) = by_name.get(e.name.as_str()) else {
            continue;
        };
        let usable = e.is_ok()
            && finite(&e.position)
            && finite(&r.position)
            && matches!((e.axis, r.axis), (Some(a), Some(b)) if finite(&a) && finite(&b));
        if usable {
            let key = group(&e.name);
            if !members.contains_key(&key) {
                keys.push(key.clone());
            }
            members.entry(key).or_default().push(i);
        }
    }
    let mut moved: Vec<Record> = estimated
        .iter()
        .map(|e| Record {
            status: Some(e.status.clone().unwrap_or_else(|| "ok".into())),
            ..e.clone()
        })
        .collect();
    // Until its body is aligned, a record is `unaligned` (or keeps its own non-ok status).
    for m in moved.iter_mut().filter(|m| m.is_ok()) {
        m.status = Some("unaligned".into());
    }
    let mut transforms = Vec::new();
    for key in keys {
        let idx = &members[&key];
        let src: Vec<Vec3> = idx.iter().map(|&i| estimated[i].position).collect();
        let src_axes: Vec<Vec3> = idx
            .iter()
            .map(|&i| estimated[i].axis.unwrap_or_default().normalize())
            .collect();
        let refs: Vec<&Record> = idx
            .iter()
            .map(|&i| by_name[estimated[i].name.as_str()])
            .collect();
        let dst: Vec<Vec3> = refs.iter().map(|r| r.position).collect();
        let dst_axes: Vec<Vec3> = refs
            .iter()
            .map(|r| r.axis.unwrap_or_default().normalize())
            .collect();
        let t = match rigid_with_axes(&src, &src_axes, &dst, &dst_axes, axis_length) {
            Ok(t) => t,
            Err(Error::Unidentifiable(_)) => continue,
            Err(e) => return Err(e),
        };
        for &i in idx {
            let e = &estimated[i];
            moved[i].position = t.apply(&e.position);
            moved[i].axis = e.axis.map(|a| t.rotate(&a));
            moved[i].status = Some("ok".into());
        }
        transforms.push((key, t));
    }
    let comparison = compare(&moved, reference, Alignment::None)?;
    Ok((comparison, transforms))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Vector3};

    fn rec(name: &str, p: Vec3, n: Vec3, g: f64) -> Record {
        Record {
            name: name.into(),
            position: p,
            axis: Some(n),
            gain: Some(g),
            status: None,
        }
    }

    #[test]
    fn rigid_alignment_removes_a_frame_change_and_keeps_real_errors() {
        let rot = *Rotation3::from_axis_angle(&Vector3::y_axis(), 0.3).matrix();
        let t = Vec3::new(0.1, -0.2, 0.05);
        let pts = [
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(0.05, 0.0, 0.0),
            Vec3::new(0.0, 0.04, 0.0),
            Vec3::new(0.0, 0.0, 0.03),
        ];
        let reference: Vec<Record> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| rec(&format!("c{i}"), *p, Vec3::x(), 1.0))
            .collect();
        // The estimate: the same geometry in another frame, with a 2 % gain error on one channel.
        let estimated: Vec<Record> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| {
                rec(
                    &format!("c{i}"),
                    rot * p + t,
                    rot * Vec3::x(),
                    if i == 2 { 1.02 } else { 1.0 },
                )
            })
            .collect();
        let c = compare(&estimated, &reference, Alignment::Rigid).unwrap();
        assert!(c.position().max < 1e-12 && c.angle().max < 1e-7);
        assert!((c.gain().max - 0.02).abs() < 1e-12);
        let raw = compare(&estimated, &reference, Alignment::None).unwrap();
        assert!(raw.position().mean > 0.05);
    }

    #[test]
    fn unmatched_names_are_reported_and_failed_records_skipped() {
        let reference = vec![
            rec("a", Vec3::zeros(), Vec3::z(), 1.0),
            rec("b", Vec3::x(), Vec3::z(), 1.0),
        ];
        let estimated = vec![
            rec("a", Vec3::zeros(), Vec3::z(), 1.0),
            rec("c", Vec3::repeat(f64::NAN), Vec3::z(), 1.0),
            rec("d", Vec3::y(), Vec3::z(), 1.0),
        ];
        let c = compare(&estimated, &reference, Alignment::None).unwrap();
        assert_eq!(c.errors.len(), 1);
        assert_eq!(
            c.unmatched,
            (
                vec!["c".to_string(), "d".to_string()],
                vec!["b".to_string()]
            )
        );
        assert!(compare(&estimated[1..], &reference, Alignment::None).is_err());
    }

    /// Regression: one `outside-model` row 0.1 m off turned a 0.24 mm mean into 21 mm.
    #[test]
    fn rows_not_ok_and_rows_without_position_stay_out_of_the_summary_by_name() {
        let mut reference = Vec::new();
        let mut estimated = Vec::new();
        for i in 0..8 {
            let p = Vec3::new(
                i as f64 * 0.01,
                (i * i) as f64 * 0.003,
                (i % 3) as f64 * 0.01,
            );
            reference.push(rec(&format!("c{i}"), p, Vec3::z(), 1.0));
            estimated.push(rec(
                &format!("c{i}"),
                p + Vec3::new(2.4e-4, 0.0, 0.0),
                Vec3::z(),
                1.0,
            ));
        }
        estimated[3].position.y += 0.1;
        estimated[3].status = Some("outside-model".into());
        estimated[4].position = Vec3::repeat(f64::NAN);
        reference[1].position = Vec3::repeat(f64::NAN);
        for alignment in [Alignment::None, Alignment::Rigid] {
            let c = compare(&estimated, &reference, alignment).unwrap();
            let s = c.position();
            assert_eq!(s.count, 5, "{alignment:?}");
            if alignment == Alignment::None {
                assert!((s.mean - 2.4e-4).abs() < 1e-12, "{}", s.mean);
            }
            assert_eq!(
                c.excluded,
                vec![("c3".to_string(), "outside-model".to_string())]
            );
            assert_eq!(
                c.no_position,
                (vec!["c4".to_string()], vec!["c1".to_string()])
            );
            // The excluded row is still compared on its own.
            assert!(c.errors.iter().any(|e| e.name == "c3" && e.position > 0.09));
        }
        let mut twice = estimated.clone();
        twice.push(rec("c0", Vec3::zeros(), Vec3::z(), 1.0));
        assert!(compare(&twice, &reference, Alignment::None).is_err());
    }
}
