//! The words of option values, one spelling for every front-end.

use crate::calibrate::scales::DesignedScales;
use crate::calibrate::{DesignedTilt, FinalFit, Stage};
use crate::compare::Alignment;
use crate::design::mapping::Criterion;
use crate::lockin::AmplitudeSlope;
use crate::track::{Prior, Update};

/// An option value spelled as a word: the words, each with its value and a one-line description.
pub trait Words: Sized + Copy + PartialEq + 'static {
    /// What the option is, in a message ("final fit").
    const WHAT: &'static str;
    /// (word, value, description), in the order a front-end lists them.
    const WORDS: &'static [(&'static str, Self, &'static str)];

    /// The word of a value.
    fn word(self) -> &'static str {
        Self::WORDS
            .iter()
            .find(|(_, v, _)| *v == self)
            .map_or("?", |(w, _, _)| w)
    }

    /// The value of a word (exact, case-sensitive), or what the words are.
    fn from_word(s: &str) -> Result<Self, UnknownWord> {
        Self::WORDS
            .iter()
            .find(|(w, _, _)| *w == s)
            .map(|(_, v, _)| *v)
            .ok_or_else(|| UnknownWord {
                what: Self::WHAT,
                given: s.to_string(),
                words: Self::WORDS.iter().map(|(w, _, _)| *w).collect(),
            })
    }
}

/// A word that names no value of its option.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("{what} must be one of {}, got `{given}`", words.join(", "))]
pub struct UnknownWord {
    /// What the option is.
    pub what: &'static str,
    /// The word given.
    pub given: String,
    /// The words it can be.
    pub words: Vec<&'static str>,
}

/// `FromStr` and `Display` through [`Words`].
macro_rules! spelled {
    ($($t:ty),*) => {$(
        impl std::str::FromStr for $t {
            type Err = UnknownWord;
            fn from_str(s: &str) -> Result<Self, UnknownWord> {
                <$t as Words>::from_word(s)
            }
        }
        impl std::fmt::Display for $t {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.word())
            }
        }
    )*};
}

spelled!(
    Stage,
    FinalFit,
    DesignedTilt,
    DesignedScales,
    Alignment,
    AmplitudeSlope,
    Update,
    Prior,
    Criterion
);

impl Words for Criterion {
    const WHAT: &'static str = "criterion";
    const WORDS: &'static [(&'static str, Self, &'static str)] = &[
        (
            "a",
            Criterion::A,
            "Minimise tr M⁻¹ (the model's field variance over the mapped ball).",
        ),
        ("d", Criterion::D, "Maximise det M."),
    ];
}

impl Words for Update {
    const WHAT: &'static str = "update";
    const WORDS: &'static [(&'static str, Self, &'static str)] = &[
        (
            "first-order",
            Update::FirstOrder,
            "Eqs. 5-6 with the models re-expanded about the previous position (LM where its estimate is \
             not the window's minimum).",
        ),
        (
            "lm",
            Update::Lm,
            "A few Levenberg-Marquardt iterations of Eq. 2 with the full models.",
        ),
    ];
}

impl Words for Prior {
    const WHAT: &'static str = "motion prior";
    const WORDS: &'static [(&'static str, Self, &'static str)] = &[
        ("none", Prior::None, "Each window on its own."),
        (
            "position",
            Prior::Position,
            "Constant position (random walk).",
        ),
        (
            "velocity",
            Prior::Velocity,
            "Constant velocity (white acceleration).",
        ),
    ];
}

impl Words for Stage {
    const WHAT: &'static str = "stage";
    const WORDS: &'static [(&'static str, Self, &'static str)] = &[
        (
            "first-order",
            Stage::FirstOrder,
            "The closed-form first-order estimate only (Eqs. 5-6).",
        ),
        ("full", Stage::Full, "The full nonlinear fit (Eq. 2)."),
    ];
}

impl Words for FinalFit {
    const WHAT: &'static str = "final fit";
    const WORDS: &'static [(&'static str, Self, &'static str)] = &[
        (
            "single-coils",
            FinalFit::SingleCoils,
            "The single-coil responses only (the paper's step 4); every response where those are too few.",
        ),
        (
            "all",
            FinalFit::AllResponses,
            "Every response: single coils and designed excitations.",
        ),
        (
            "auto",
            FinalFit::Auto,
            "Per sensor: every response where the designed responses are what the single coils predict \
             (noise and the coil models' error), the single coils alone where they are not.",
        ),
    ];
}

impl Words for DesignedTilt {
    const WHAT: &'static str = "designed tilt";
    const WORDS: &'static [(&'static str, Self, &'static str)] = &[
        ("off", DesignedTilt::Off, "No tilt."),
        (
            "on",
            DesignedTilt::On,
            "A tilt for every sensor whose designed responses determine it.",
        ),
        (
            "auto",
            DesignedTilt::Auto,
            "A tilt where the F-test of its residual reduction takes it (p < 1e-3).",
        ),
    ];
}

impl Words for DesignedScales {
    const WHAT: &'static str = "designed scales";
    const WORDS: &'static [(&'static str, Self, &'static str)] = &[
        (
            "per-excitation",
            DesignedScales::PerExcitation,
            "One scale per coil in each designed excitation and session (drift and DAC errors).",
        ),
        (
            "per-coil",
            DesignedScales::PerCoil,
            "One scale per coil and session, shared by the session's designed excitations (drift).",
        ),
        (
            "held",
            DesignedScales::Held,
            "None: the designed currents as given.",
        ),
    ];
}

impl Words for Alignment {
    const WHAT: &'static str = "alignment";
    const WORDS: &'static [(&'static str, Self, &'static str)] = &[
        ("none", Alignment::None, "Compare as given."),
        (
            "rigid",
            Alignment::Rigid,
            "Rotation and translation (Umeyama).",
        ),
        (
            "similarity",
            Alignment::Similarity,
            "Rotation, translation and scale.",
        ),
    ];
}

impl Words for AmplitudeSlope {
    const WHAT: &'static str = "amplitude slope";
    const WORDS: &'static [(&'static str, Self, &'static str)] = &[
        (
            "auto",
            AmplitudeSlope::Auto,
            "Only in windows where two or more drives are on together (multiplexed).",
        ),
        ("on", AmplitudeSlope::On, "In every window."),
        (
            "off",
            AmplitudeSlope::Off,
            "Never: amplitudes constant over each window.",
        ),
    ];
}

#[cfg(test)]
mod tests {
    use super::*;

    fn round_trip<
        T: Words + std::str::FromStr<Err = UnknownWord> + std::fmt::Display + std::fmt::Debug,
    >() {
        for (w, v, _) in T::WORDS {
            assert_eq!(w.parse::<T>().unwrap(), *v);
            assert_eq!(v.to_string(), *w);
        }
        let e = "nonsense".parse::<T>().unwrap_err();
        assert!(e.to_string().contains("nonsense") && e.to_string().contains(T::WORDS[0].0));
    }

    #[test]
    fn every_word_round_trips_and_a_wrong_one_lists_them() {
        round_trip::<Stage>();
        round_trip::<FinalFit>();
        round_trip::<DesignedTilt>();
        round_trip::<DesignedScales>();
        round_trip::<Alignment>();
        round_trip::<AmplitudeSlope>();
        round_trip::<Update>();
        round_trip::<Prior>();
        round_trip::<Criterion>();
    }
}
