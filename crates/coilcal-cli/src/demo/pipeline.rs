//! The calibration pipelines of the demo, each with its parameters spelled out, so that the rows
//! that carry a paper value do not move when coilcal's defaults do.
//!
//! **The paper's pipeline** (Iivanainen et al. 2022, Sec. 2.3 and 3.2). Sec. 3.2 applies one
//! methodology to both sensors: "We use the methodology summarized in Sec. 2.3 to estimate the
//! parameters of the fluxgate magnetometer channels and the OPM sensors". Its steps: the start by
//! Eqs. 5–6 from the responses to the first-order VSH fields; a "fine-tuning" of Eq. 2 on those
//! responses with the full VSH models; and "Last, the final sensor parameters are obtained by
//! optimizing Eq. 2 with the sensor responses to the 17 individual coil fields and full VSH models
//! of the coil fields". So the final estimate sees the single coils only (`FinalFit::SingleCoils`),
//! and nothing in the paper reads the designed sessions along another axis (`DesignedTilt::Off`).
//! The OPMs are fitted both ways the paper does (Sec. 3.4): jointly (a cell's B_x and B_y
//! channels share one position) and separately; the phantom is localized with the joint
//! parameters (Sec. 4.3), and with the separate ones for the Discussion's 3.3 against 4.0 mm.
//! The fluxgate's three stages are run one by one ([`fine_tune`], then [`paper`] from its result)
//! for the paper's Fig. 4; the OPMs' calibration runs [`paper`] in one call, whose final fit starts
//! from Eqs. 5–6 directly: the fine-tuning only moves the start of the same single-coil
//! minimization. (Measured on `paper-realistic`, seeds 2022–2026: the three stages and the one call
//! end within 2 nm of each other on every joint channel, and on every separate channel but two of
//! seed 2023, which fail in one of the two and not in the other.)
//!
//! **coilcal's default fit** (`CalibrateParams::default()`, what `coilcal calibrate` does without
//! options) is shown beside it on rows whose paper value is "n/a".

use coilcal::calibrate::{CalibrateParams, DesignedTilt, FinalFit, Stage};
use coilcal::jobs::calibrate::Options;

/// The paper's final fit: Eq. 2 on the single-coil responses, from the start of Eqs. 5–6, no tilt;
/// the broken excitations searched for as `coilcal calibrate` does.
pub fn paper(joint: bool) -> Options {
    Options {
        stage: Stage::Full,
        final_fit: FinalFit::SingleCoils,
        joint,
        designed_tilt: DesignedTilt::Off,
        tilt_gain: false,
        ..Options::default()
    }
}

/// The paper's fine-tuning: Eq. 2 on the responses given (the designed first-order fields only,
/// chosen by the caller) with the full models, from the start of Eqs. 5–6, no tilt, every
/// excitation kept.
pub fn fine_tune(joint: bool) -> Options {
    Options {
        final_fit: FinalFit::AllResponses,
        keep_all_excitations: true,
        ..paper(joint)
    }
}

/// The paper's start alone (Eqs. 5–6).
pub fn first_order(joint: bool) -> Options {
    Options {
        stage: Stage::FirstOrder,
        ..fine_tune(joint)
    }
}

/// The paper's final fit started from an earlier estimate (each channel's nominal geometry, the
/// fine-tuned one) rather than from Eqs. 5–6: the fluxgate's last stage. The calibrate job has no
/// such start, so this is the fit's own parameters.
pub fn from_start(joint: bool) -> CalibrateParams {
    CalibrateParams {
        stage: Stage::Full,
        final_fit: FinalFit::SingleCoils,
        joint,
        prefer_nominal: true,
        designed_tilt: DesignedTilt::Off,
        tilt_gain: false,
        ..CalibrateParams::default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_paper_pipeline_spells_out_what_the_paper_did() {
        for joint in [true, false] {
            let p = paper(joint);
            assert_eq!(p.final_fit, FinalFit::SingleCoils);
            assert_eq!(p.designed_tilt, DesignedTilt::Off);
            assert!(!p.tilt_gain && !p.keep_all_excitations);
            assert_eq!((p.stage, p.joint), (Stage::Full, joint));
            assert_eq!(fine_tune(joint).final_fit, FinalFit::AllResponses);
            assert!(fine_tune(joint).keep_all_excitations);
            assert_eq!(first_order(joint).stage, Stage::FirstOrder);
            let s = from_start(joint);
            assert!(s.prefer_nominal && !s.tilt_gain);
            assert_eq!((s.final_fit, s.joint), (FinalFit::SingleCoils, joint));
        }
    }
}
