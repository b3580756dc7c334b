//! `coilcal demo --seeds A-B`: the demo on one lab for several seeds, each into its own folder
//! (`seed-S/`), and the rows of its summary that the paper reports, tabulated per seed with their mean
//! and the mean's ratio to the paper's value (printed, and `seeds.html`, `seeds.tsv`). One seed is one
//! simulated lab; the paper's numbers are one real lab's, so a preset is judged by its mean over seeds.
//! Every number of the table is a cell of one of the demos' summary tables.

use anyhow::{bail, Result};
use coilcal::io;

use super::{self as demo, DemoArgs};
use crate::common::{check_dataset_folder, commit, UsageError};
use crate::html::{self, ReportTable};
use crate::report::table;

/// At most this many seeds in one run (each demo takes about a second and writes ~10 MB).
pub const MAX_SEEDS: usize = 100;

/// Parses `A-B` (inclusive) or a comma-separated list of seeds.
pub fn parse_seeds(text: &str) -> Result<Vec<u64>> {
    let bad = || {
        UsageError(format!(
            "--seeds {text:?}: give a range A-B (A ≤ B) or a comma-separated list of seeds, at most {MAX_SEEDS}"
        ))
    };
    let seeds: Vec<u64> = match text.split_once('-') {
        Some((a, b)) => {
            let (a, b): (u64, u64) = (
                a.trim().parse().map_err(|_| bad())?,
                b.trim().parse().map_err(|_| bad())?,
            );
            if a > b || b - a >= MAX_SEEDS as u64 {
                return Err(bad().into());
            }
            (a..=b).collect()
        }
        None => text
            .split(',')
            .map(|s| s.trim().parse().map_err(|_| bad()))
            .collect::<Result<_, _>>()?,
    };
    if seeds.is_empty() || seeds.len() > MAX_SEEDS {
        return Err(bad().into());
    }
    // Each seed is a folder and a column of seeds.tsv: a repeat would run its demo again into the
    // same folder and then fail on the table, after every demo has run.
    if let Some(i) = (1..seeds.len()).find(|&i| seeds[..i].contains(&seeds[i])) {
        return Err(UsageError(format!(
            "--seeds {text:?}: seed {} is given twice; give each seed once",
            seeds[i]
        ))
        .into());
    }
    Ok(seeds)
}

/// The leading number of a summary cell ("1.738 (45, 18 ok)" → 1.738), if it has one.
fn leading_number(cell: &str) -> Option<f64> {
    cell.split_whitespace().next()?.parse().ok()
}

/// Runs the demo of `base` once per seed into `output/seed-S/` and writes the table.
pub fn run_seeds(base: &DemoArgs, seeds: &[u64]) -> Result<()> {
    check_dataset_folder(base.output, &[])?;
    let mut summaries = Vec::new();
    for (i, &seed) in seeds.iter().enumerate() {
        let folder = base.output.join(format!("seed-{seed}"));
        crate::out!(
            "[{}/{}] demo --seed {seed} into {}",
            i + 1,
            seeds.len(),
            folder.display()
        );
        summaries.push(demo::paper(DemoArgs {
            output: &folder,
            seed: Some(seed),
            quiet: true,
            ..*base
        })?);
    }
    let merged = tabulate(&summaries, seeds)?;
    crate::out!("\n{}:", merged.title);
    table(&merged.header, &merged.rows);
    let mut tx = io::Outputs::new();
    tx.stage_table(&base.output.join("seeds.tsv"), &merged.header, &merged.rows)?;
    let page = base.output.join("seeds.html");
    html::write_report(
        &mut tx,
        &page,
        "coilcal demo: one lab over several seeds",
        "The paper's experiment on the simulated lab, once per seed; the rows of the summary that the paper \
         reports, per seed, with their mean over the seeds and the ratio of that mean to the paper's value. \
         Each seed's demo, with its figures and dataset, is in the folder it names.",
        &[merged],
        &[],
    )?;
    commit(tx, &[])?;
    crate::out!("\nwrote {}", page.display());
    Ok(())
}

/// One row per summary row with a paper value: quantity, paper, one column per seed, mean,
/// mean/paper.
fn tabulate(summaries: &[ReportTable], seeds: &[u64]) -> Result<ReportTable> {
    let first = &summaries[0];
    if summaries.iter().any(|s| s.rows.len() != first.rows.len()) {
        bail!("the demos' summary tables differ in length: cannot tabulate them");
    }
    let mut header = vec!["quantity".to_string(), "paper".to_string()];
    header.extend(seeds.iter().map(|s| s.to_string()));
    header.extend(["mean", "mean/paper"].map(String::from));
    let mut rows = Vec::new();
    for (r, row) in first.rows.iter().enumerate() {
        let Some(paper) = leading_number(&row[1]) else {
            continue;
        };
        let values: Vec<Option<f64>> = summaries
            .iter()
            .map(|s| leading_number(&s.rows[r][2]))
            .collect();
        let mut out = vec![row[0].clone(), row[1].clone()];
        out.extend(
            values
                .iter()
                .map(|v| v.map_or("n/a".to_string(), |x| format!("{x:.3}"))),
        );
        let finite: Vec<f64> = values.iter().flatten().copied().collect();
        if finite.len() == values.len() {
            let mean = finite.iter().sum::<f64>() / finite.len() as f64;
            out.push(format!("{mean:.3}"));
            out.push(format!("{:.2}", mean / paper));
        } else {
            out.extend(["n/a".to_string(), "n/a".to_string()]);
        }
        rows.push(out);
    }
    Ok(ReportTable {
        title: format!(
            "The paper's results beside the simulation, seeds {}",
            seeds
                .iter()
                .map(u64::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
        header,
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(values: [&str; 3]) -> ReportTable {
        ReportTable {
            title: "t".into(),
            header: ["quantity", "paper", "simulated"]
                .map(String::from)
                .to_vec(),
            rows: vec![
                vec!["a (mm)".into(), "1.0".into(), values[0].into()],
                vec!["truth only (mm)".into(), "n/a".into(), values[1].into()],
                vec!["b (mm; ok)".into(), "4.0".into(), values[2].into()],
            ],
        }
    }

    #[test]
    fn seeds_parse_as_ranges_and_lists_and_refuse_the_rest() {
        assert_eq!(
            parse_seeds("2022-2026").unwrap(),
            (2022..=2026).collect::<Vec<_>>()
        );
        assert_eq!(parse_seeds("7, 3,9").unwrap(), [7, 3, 9]);
        assert_eq!(parse_seeds("5").unwrap(), [5]);
        for bad in ["", "3-1", "a-b", "1,,2", "0-100", "1-", "1,1", "4,2,4"] {
            assert!(parse_seeds(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn tabulate_keeps_the_paper_rows_and_averages_each() {
        let t = tabulate(
            &[
                summary(["1.0", "9", "3.0 (40, 2 ok)"]),
                summary(["2.0", "9", "5.0 (41, 3 ok)"]),
            ],
            &[1, 2],
        )
        .unwrap();
        assert_eq!(
            t.header,
            ["quantity", "paper", "1", "2", "mean", "mean/paper"]
        );
        assert_eq!(t.rows.len(), 2, "the row without a paper value is left out");
        assert_eq!(
            t.rows[0],
            ["a (mm)", "1.0", "1.000", "2.000", "1.500", "1.50"]
        );
        assert_eq!(
            t.rows[1],
            ["b (mm; ok)", "4.0", "3.000", "5.000", "4.000", "1.00"]
        );
    }
}
