//! Value parsers and option words that several subcommands share. Each parser's message names the
//! range it wants; clap adds the option's name.

use clap::ValueEnum;
use coilcal::jobs::Words;

use crate::common::UsageError;

/// The library's value of a clap value: through the word clap spells it with, so that the
/// command line and the library share one spelling (the unit test below checks that every clap
/// value of every such enum is a library word, and every library word a clap value).
pub fn library_word<A: ValueEnum, T: Words>(a: A) -> T {
    let value = a
        .to_possible_value()
        .expect("no clap value of an option word is skipped");
    T::from_word(value.get_name()).unwrap_or_else(|e| panic!("{e}"))
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum PresetArg {
    /// The experiment of Iivanainen et al. 2022.
    Paper,
    /// The same lab with the error sources the paper names at the sizes it gives or implies.
    PaperRealistic,
    /// A head-mounted array of 24 small loops around an OPM array 3-5 cm away (HALO-like).
    Halo,
}

impl PresetArg {
    /// The simulator's preset.
    pub fn preset(self) -> coilcal_sim::simulate::Preset {
        library_word(self)
    }

    /// The paper lab's preset, or `None` for the head-mounted array (a lab of its own).
    pub fn paper(self) -> Option<coilcal_sim::paper::Preset> {
        self.preset().paper()
    }
}

/// `--line-frequency`: the mains frequency in Hz, or `none` for no mains fit.
pub fn line_frequency(text: &str) -> Result<Option<f64>, UsageError> {
    match text {
        "none" => Ok(None),
        text => text
            .parse::<f64>()
            .ok()
            .filter(|f| f.is_finite() && *f > 0.0)
            .map(Some)
            .ok_or_else(|| {
                UsageError(format!(
                    "--line-frequency must be a frequency in Hz (50, 60) or `none`, got `{text}`"
                ))
            }),
    }
}

pub fn parse_vec3(s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let bad =
        || format!("`{s}` is not three comma-separated numbers in metres, e.g. 0.01,-0.02,0.03");
    if parts.len() != 3 {
        return Err(bad());
    }
    let mut v = [0.0; 3];
    for (slot, p) in v.iter_mut().zip(parts) {
        *slot = p
            .parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(bad)?;
    }
    Ok(v)
}

/// `--lmax`-like options: a degree from 1 to [`coilcal::vsh::MAX_LMAX`].
pub fn degree_parser() -> clap::builder::RangedU64ValueParser<usize> {
    clap::builder::RangedU64ValueParser::<usize>::new().range(1..=coilcal::vsh::MAX_LMAX as u64)
}

/// A finite number in `range`, or a message that names the range (clap adds the option's name).
pub fn number_in(s: &str, ok: impl Fn(f64) -> bool, range: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(x) if x.is_finite() && ok(x) => Ok(x),
        Ok(_) => Err(format!("expected {range}")),
        Err(_) => Err(format!("not a number; expected {range}")),
    }
}

pub fn positive(s: &str) -> Result<f64, String> {
    number_in(s, |x| x > 0.0, "a finite number > 0 (SI units, e.g. 1e-9)")
}

pub fn non_negative(s: &str) -> Result<f64, String> {
    number_in(
        s,
        |x| x >= 0.0,
        "a finite number ≥ 0 (a fraction: 0.05 is 5 %)",
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cmd::{calibrate, design_mapping, scales, track};

    /// Every clap value parses with the library's `FromStr`, and every library word is a clap
    /// value: one spelling.
    fn same_words<A: ValueEnum, T>()
    where
        T: Words + std::str::FromStr + std::fmt::Debug,
        <T as std::str::FromStr>::Err: std::fmt::Debug,
    {
        let clap: Vec<String> = A::value_variants()
            .iter()
            .map(|v| v.to_possible_value().unwrap().get_name().to_string())
            .collect();
        for word in &clap {
            let parsed: T = word.parse().unwrap_or_else(|e| panic!("`{word}`: {e:?}"));
            assert_eq!(parsed.word(), word);
        }
        let library: Vec<String> = T::WORDS.iter().map(|(w, _, _)| w.to_string()).collect();
        let mut a = clap.clone();
        let mut b = library.clone();
        a.sort();
        b.sort();
        assert_eq!(a, b, "{}: clap {clap:?}, library {library:?}", T::WHAT);
        for v in A::value_variants() {
            let _: T = library_word(v.clone());
        }
    }

    #[test]
    fn every_option_word_is_spelled_as_the_library_spells_it() {
        use coilcal::calibrate::scales::DesignedScales;
        use coilcal::calibrate::{DesignedTilt, FinalFit, Stage};
        use coilcal::design::mapping::Criterion;
        use coilcal::track::{Prior, Update};
        same_words::<calibrate::StageArg, Stage>();
        same_words::<calibrate::FinalFitArg, FinalFit>();
        same_words::<calibrate::DesignedTiltArg, DesignedTilt>();
        same_words::<scales::DesignedArg, DesignedScales>();
        same_words::<track::UpdateArg, Update>();
        same_words::<track::PriorArg, Prior>();
        same_words::<design_mapping::CriterionArg, Criterion>();
        same_words::<PresetArg, coilcal_sim::simulate::Preset>();
    }
}
