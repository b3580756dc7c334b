//! Every table's columns (`coilcal::schema`) are the ones its section of `docs/FORMATS.md` lists, in
//! order: the names in backticks in the first cell of each row of the section's `| column | meaning |`
//! table (`x y z` counts as three), after those of a leading `name name ...` span (`positions.tsv`,
//! `dipoles.tsv`) or the one after `writes` (the `basis` table in `points.tsv`'s section).

use coilcal::schema;

fn formats() -> String {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/FORMATS.md");
    std::fs::read_to_string(path).expect("docs/FORMATS.md is readable")
}

/// The text of the section whose heading starts with `### \`file\``, up to the next heading.
fn section<'a>(doc: &'a str, file: &str) -> &'a str {
    let heading = format!("### `{file}`");
    let start = doc
        .find(&heading)
        .unwrap_or_else(|| panic!("FORMATS.md has no section `{heading}`"));
    let body = &doc[start + heading.len()..];
    let body = &body[body.find('\n').map_or(body.len(), |i| i + 1)..];
    let end = body.find("\n#").map_or(body.len(), |i| i + 1);
    &body[..end]
}

/// The backtick spans of `text`, in order.
fn spans(text: &str) -> Vec<&str> {
    text.split('`').skip(1).step_by(2).collect()
}

fn words(span: &str) -> impl Iterator<Item = String> + '_ {
    span.split_whitespace().map(str::to_string)
}

/// The columns a section documents (see the module doc).
fn documented(section: &str) -> Vec<String> {
    let mut out = Vec::new();
    let lead = if section.starts_with('`') {
        spans(section).first().copied()
    } else {
        section
            .find("writes `")
            .map(|i| spans(&section[i + "writes ".len()..])[0])
    };
    out.extend(lead.into_iter().flat_map(words));
    let mut in_table = false;
    for line in section.lines() {
        if line.starts_with("| column |") {
            in_table = true;
        } else if in_table && line.starts_with("|---") {
        } else if in_table && line.starts_with('|') {
            let first = line.split('|').nth(1).unwrap_or("");
            out.extend(spans(first).into_iter().flat_map(words));
        } else if in_table {
            break;
        }
    }
    out
}

#[test]
fn every_table_has_the_columns_formats_md_lists() {
    let doc = formats();
    let tables: [(&str, &[&str]); 15] = [
        ("calibration.tsv", &schema::CALIBRATION_COLUMNS),
        ("fit.tsv", &schema::FIT_COLUMNS),
        ("scales.tsv", &schema::SCALES_COLUMNS),
        ("placements.tsv", &schema::PLACEMENTS_COLUMNS),
        ("sensor.tsv", &schema::SENSOR_COLUMNS),
        ("design.tsv", &schema::DESIGN_COLUMNS),
        ("design_mapping.tsv", &schema::DESIGN_MAPPING_COLUMNS),
        ("track.tsv", &schema::TRACK_COLUMNS),
        ("head.tsv", &schema::HEAD_COLUMNS),
        ("trajectory.tsv", &schema::TRAJECTORY_COLUMNS),
        ("dipoles.tsv", &schema::DIPOLES_COLUMNS),
        ("positions.tsv", &schema::POSITIONS_COLUMNS),
        ("points.tsv", &schema::BASIS_COLUMNS),
        ("NAME_phase.tsv", &schema::PHASE_COLUMNS),
        (
            "NAME_frequency_response.tsv",
            &schema::FREQUENCY_RESPONSE_COLUMNS,
        ),
    ];
    for (file, columns) in tables {
        assert_eq!(
            documented(section(&doc, file)),
            columns,
            "the columns of {file} and its section of FORMATS.md"
        );
    }
}
