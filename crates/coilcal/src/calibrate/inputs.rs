//! From the files' records (responses, excitations, channels) to the calibration's inputs, checking
//! that they fit together: every response names a known excitation, every excitation known coils.

use std::collections::{HashMap, HashSet};

use super::{Channel, Excitation, Nominal, Response};
use crate::field::CoilField;
use crate::types::{ChannelInfo, Excitations, Responses};
use crate::Error;

/// The calibration's inputs and the warnings met while assembling them.
#[derive(Clone, Debug)]
pub struct Assembled {
    /// Every excitation the responses use, with its field coefficients.
    pub excitations: Vec<Excitation>,
    /// One entry per channel of the responses, in their order.
    pub channels: Vec<Channel>,
    /// Things worth telling the user that do not stop the calibration.
    pub warnings: Vec<String>,
}

/// Builds the inputs. Each coil of the model is an implicit excitation (1 A in it, responses in V/A);
/// `excitations` adds named current patterns; `channels` adds sensors, nominal geometry and exclusions.
/// In order: the known excitations (`known_excitations`), the responses' columns among them
/// (`response_columns`), the warnings about channels.tsv (`channel_warnings`), and each
/// channel of the responses (`assemble_channel`).
pub fn assemble(
    model: &dyn CoilField,
    responses: &Responses,
    excitations: Option<&Excitations>,
    channels: Option<&[ChannelInfo]>,
) -> Result<Assembled, Error> {
    let mut warnings = Vec::new();
    let known = known_excitations(model, excitations, &mut warnings)?;
    let (list, column_to_excitation) = response_columns(responses, &known, excitations.is_some())?;
    let info: HashMap<&str, &ChannelInfo> = channels
        .unwrap_or(&[])
        .iter()
        .map(|c| (c.channel.as_str(), c))
        .collect();
    if let Some(chs) = channels {
        warnings.extend(channel_warnings(responses, chs, &info));
    }
    let channels = responses
        .channels
        .iter()
        .enumerate()
        .map(|(i, name)| assemble_channel(responses, i, name, &info, &column_to_excitation))
        .collect();
    Ok(Assembled {
        excitations: list,
        channels,
        warnings,
    })
}

/// The excitations by name: one per coil of the model (1 A in it), and the rows of `excitations`
/// (coils it does not give taken at 0 A, with a warning); an error for a coil the model does not
/// have or a row named as a coil.
fn known_excitations(
    model: &dyn CoilField,
    excitations: Option<&Excitations>,
    warnings: &mut Vec<String>,
) -> Result<HashMap<String, Excitation>, Error> {
    let mut known: HashMap<String, Excitation> = Excitation::single_coils(model)
        .into_iter()
        .map(|e| (e.name.clone(), e))
        .collect();
    let Some(exc) = excitations else {
        return Ok(known);
    };
    let mut coil_index = Vec::new();
    let mut unknown = Vec::new();
    for name in &exc.coils {
        match model.coils().iter().position(|c| c == name) {
            Some(i) => coil_index.push(i),
            None => unknown.push(name.clone()),
        }
    }
    if !unknown.is_empty() {
        return Err(Error::Inconsistent(format!(
            "excitations name coils the model does not have: {}; the model's coils are {}",
            unknown.join(", "),
            model.coils().join(", ")
        )));
    }
    let absent: Vec<&String> = model
        .coils()
        .iter()
        .filter(|c| !exc.coils.contains(c))
        .collect();
    if !absent.is_empty() {
        warnings.push(format!(
            "excitations give no current for coils {}; taken as 0 A",
            absent
                .iter()
                .map(|s| s.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ));
    }
    for (e, name) in exc.names.iter().enumerate() {
        if known.contains_key(name) {
            return Err(Error::Inconsistent(format!(
                "excitation `{name}` has the name of a coil; coil names are reserved for single-coil responses (V/A)"
            )));
        }
        let mut currents = vec![0.0; model.coils().len()];
        for (j, &ci) in coil_index.iter().enumerate() {
            currents[ci] = exc.currents[e][j];
        }
        known.insert(
            name.clone(),
            Excitation::from_currents(model, name, &currents),
        );
    }
    Ok(known)
}

/// The excitations of the responses' columns, in order, and each column's index among them; an
/// error naming the columns that are not `known` (`with_file`: whether an excitations file was
/// given).
fn response_columns(
    responses: &Responses,
    known: &HashMap<String, Excitation>,
    with_file: bool,
) -> Result<(Vec<Excitation>, Vec<usize>), Error> {
    let mut list = Vec::new();
    let mut column_to_excitation = Vec::new();
    let mut unknown = Vec::new();
    for name in &responses.excitations {
        match known.get(name) {
            Some(excitation) => {
                column_to_excitation.push(list.len());
                list.push(excitation.clone());
            }
            None => unknown.push(name.clone()),
        }
    }
    if !unknown.is_empty() {
        let mut names: Vec<&String> = known.keys().collect();
        names.sort();
        return Err(Error::Inconsistent(format!(
            "responses name excitations that are neither coils of the model nor rows of the excitations file: {}; known: {}{}",
            unknown.join(", "),
            names.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
            if !with_file { " (give the excitations file, excitations.tsv, for designed excitations)" } else { "" }
        )));
    }
    Ok((list, column_to_excitation))
}

/// The warnings about channels.tsv (`chs`, by name in `info`): channels it lists without
/// responses, and channels of the responses it does not list.
fn channel_warnings(
    responses: &Responses,
    chs: &[ChannelInfo],
    info: &HashMap<&str, &ChannelInfo>,
) -> Vec<String> {
    let mut warnings = Vec::new();
    // A set, not `Vec::contains`: 10^5 channels must not take quadratic time.
    let with_responses: HashSet<&str> = responses.channels.iter().map(String::as_str).collect();
    let missing: Vec<&str> = chs
        .iter()
        .map(|c| c.channel.as_str())
        .filter(|c| !with_responses.contains(c))
        .collect();
    if !missing.is_empty() {
        warnings.push(format!(
            "channels.tsv lists {} channels without responses: {}",
            missing.len(),
            name_list(&missing)
        ));
    }
    let unlisted: Vec<&str> = responses
        .channels
        .iter()
        .map(|s| s.as_str())
        .filter(|c| !info.contains_key(c))
        .collect();
    if !unlisted.is_empty() {
        warnings.push(format!(
            "{} channels missing from channels.tsv (each fitted as its own sensor): {}",
            unlisted.len(),
            name_list(&unlisted)
        ));
    }
    warnings
}

/// Channel `i` of the responses, `name`: its responses (columns renumbered to the excitations by
/// `column_to_excitation`), and its sensor, nominal geometry and exclusion from channels.tsv
/// (`info`; its own sensor where not listed).
fn assemble_channel(
    responses: &Responses,
    i: usize,
    name: &str,
    info: &HashMap<&str, &ChannelInfo>,
    column_to_excitation: &[usize],
) -> Channel {
    let meta = info.get(name);
    // Allocated once at its final size: 10^5 channels' responses are most of the memory.
    let row = &responses.values[i];
    let mut list = Vec::with_capacity(row.iter().flatten().count());
    list.extend(row.iter().enumerate().filter_map(|(j, v)| {
        v.map(|value| Response {
            excitation: column_to_excitation[j],
            value,
            sd: responses.sd.as_ref().and_then(|sd| sd[i][j]),
        })
    }));
    Channel {
        name: name.to_string(),
        sensor: meta
            .and_then(|m| m.sensor.clone())
            .unwrap_or_else(|| name.to_string()),
        responses: list,
        nominal: meta.and_then(|m| match (m.nominal_position, m.nominal_axis) {
            (Some(position), Some(axis)) => Some(Nominal { position, axis }),
            _ => None,
        }),
        excluded: meta.is_some_and(|m| m.bad),
    }
}

/// The measurement sessions of a list of channels (channels.tsv's `session` names, one per
/// channel) as indices 0.. in the order the names first appear, and the names in that order:
/// `names[i]` is session `sessions[i]`'s. The one mapping from session names to indices, for
/// `calibrate --coil-scales` ([`super::scales`]) and `self-calibrate --sessions`
/// ([`super::selfcal::SelfCalParams::sessions`]).
pub fn session_indices<S: AsRef<str>>(names: &[S]) -> (Vec<usize>, Vec<String>) {
    let mut index: HashMap<&str, usize> = HashMap::new();
    let mut distinct = Vec::new();
    let sessions = names
        .iter()
        .map(|n| {
            *index.entry(n.as_ref()).or_insert_with(|| {
                distinct.push(n.as_ref().to_string());
                distinct.len() - 1
            })
        })
        .collect();
    (sessions, distinct)
}

/// At most the first ten of `names`, then how many more: a warning about 10^5 channels stays one line.
fn name_list(names: &[&str]) -> String {
    const SHOWN: usize = 10;
    if names.len() > SHOWN {
        format!(
            "{} and {} more",
            names[..SHOWN].join(", "),
            names.len() - SHOWN
        )
    } else {
        names.join(", ")
    }
}

#[cfg(test)]
mod tests {
    use super::session_indices;

    #[test]
    fn sessions_are_numbered_in_order_of_first_appearance() {
        let (idx, names) = session_indices(&["b", "a", "b", "c", "a"]);
        assert_eq!(idx, vec![0, 1, 0, 2, 1]);
        assert_eq!(names, vec!["b", "a", "c"]);
        let (idx, names) = session_indices::<String>(&[]);
        assert!(idx.is_empty() && names.is_empty());
    }
}
