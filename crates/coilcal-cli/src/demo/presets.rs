//! `coilcal demo --compare-presets`: the demo on the `paper` and `paper-realistic` labs, each with the
//! coil models fitted plainly and with placement refinement, side by side in one table (printed, and
//! `compare.html`). Each run writes its own demo folder (`paper/`, `paper-refined/`,
//! `paper-realistic/`, `paper-realistic-refined/`) with its figures, report and dataset; every number
//! of the table is a cell of one of their summary tables.

use std::path::Path;

use anyhow::{bail, Result};
use coilcal::io;
use coilcal_sim::paper::Preset;

use super::{self as demo, DemoArgs};
use crate::common::{check_dataset_folder, commit};
use crate::html::{self, ReportTable};
use crate::report::table;

/// The runs, in the table's column order: (folder, preset, refinement).
const RUNS: [(&str, Preset, bool); 4] = [
    ("paper", Preset::Paper, false),
    ("paper-refined", Preset::Paper, true),
    ("paper-realistic", Preset::PaperRealistic, false),
    ("paper-realistic-refined", Preset::PaperRealistic, true),
];

/// Runs the four demos into `output`'s subfolders and writes the comparison.
pub fn compare_presets(output: &Path, seed: Option<u64>) -> Result<()> {
    check_dataset_folder(output, &[])?;
    let mut summaries = Vec::new();
    for (i, (folder, preset, refine)) in RUNS.iter().enumerate() {
        crate::out!(
            "[{}/{}] demo --preset {} {}into {}",
            i + 1,
            RUNS.len(),
            if *preset == Preset::Paper {
                "paper"
            } else {
                "paper-realistic"
            },
            if *refine { "--refine-placements " } else { "" },
            output.join(folder).display()
        );
        summaries.push(demo::paper(DemoArgs {
            output: &output.join(folder),
            config: None,
            seed,
            preset: *preset,
            refine_placements: *refine,
            quiet: true,
            refine_sensor: false,
            self_calibrate: false,
        })?);
    }
    let merged = merge(&summaries)?;
    crate::out!("\n{}:", merged.title);
    table(&merged.header, &merged.rows);
    let mut tx = io::Outputs::new();
    let page = output.join("compare.html");
    html::write_report(
        &mut tx,
        &page,
        "coilcal demo: presets side by side",
        "The paper's experiment on the simulated lab, as published (`paper`) and with the error sources the \
         paper names at their published or assumed sizes (`paper-realistic`, sources in `PaperConfig::paper_realistic`), \
         each with plain and placement-refined coil models. Each column's demo, with its figures and dataset, is in \
         the folder it names.",
        &[merged],
        &[],
    )?;
    commit(tx, &[])?;
    crate::out!("\nwrote {}", page.display());
    Ok(())
}

/// One table: the quantity and the paper's value, then one column per run. The runs' summaries
/// have the same rows; a quantity whose label differs between runs (it carries a count) keeps the
/// first run's label.
fn merge(summaries: &[ReportTable]) -> Result<ReportTable> {
    let first = &summaries[0];
    for s in summaries {
        if s.rows.len() != first.rows.len() {
            bail!("the demos' summary tables differ in length: cannot put them side by side");
        }
    }
    let mut header = vec!["quantity".to_string(), "paper".to_string()];
    header.extend(RUNS.iter().map(|(folder, _, _)| folder.to_string()));
    let rows = (0..first.rows.len())
        .map(|r| {
            let mut row = vec![first.rows[r][0].clone(), first.rows[r][1].clone()];
            row.extend(summaries.iter().map(|s| s.rows[r][2].clone()));
            row
        })
        .collect();
    Ok(ReportTable {
        title: "The paper's results beside the simulation, per preset and placement refinement"
            .into(),
        header,
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(values: [&str; 2]) -> ReportTable {
        ReportTable {
            title: "t".into(),
            header: ["quantity", "paper", "simulated"]
                .map(String::from)
                .to_vec(),
            rows: vec![
                vec!["a (mm)".into(), "1.0".into(), values[0].into()],
                vec!["b (deg)".into(), "0.2".into(), values[1].into()],
            ],
        }
    }

    #[test]
    fn merge_puts_each_run_in_its_column() {
        let runs: Vec<ReportTable> = (0..4)
            .map(|i| summary([["1", "2", "3", "4"][i], ["5", "6", "7", "8"][i]]))
            .collect();
        let m = merge(&runs).unwrap();
        assert_eq!(m.header.len(), 6);
        assert_eq!(m.header[2..], RUNS.map(|r| r.0.to_string()));
        assert_eq!(m.rows[0], ["a (mm)", "1.0", "1", "2", "3", "4"]);
        assert_eq!(m.rows[1], ["b (deg)", "0.2", "5", "6", "7", "8"]);
        let mut short = runs.clone();
        short[3].rows.pop();
        assert!(merge(&short).is_err());
    }
}
