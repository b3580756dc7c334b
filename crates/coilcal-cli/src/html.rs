//! A self-contained HTML report: tables and figures inlined in one page.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{bail, Context, Result};
use coilcal::io::Outputs;

use crate::figures::Drawn;

/// A table of the report; cells are plain text (escaped when written).
#[derive(Clone)]
pub struct ReportTable {
    pub title: String,
    pub header: Vec<String>,
    pub rows: Vec<Vec<String>>,
}

/// Writes one self-contained page (no external files or network): the title,
/// a short intro paragraph, the tables, and every figure inlined (SVG text
/// inline, PNG as a base64 data URI), each with its caption.
pub fn write_report(
    tx: &mut Outputs,
    path: &Path,
    title: &str,
    intro: &str,
    tables: &[ReportTable],
    figures: &[(Drawn, String)],
) -> Result<()> {
    let mut out = String::new();
    let t = escape(title);
    // Writing into a String cannot fail.
    let _ = write!(
        out,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n\
         <title>{t}</title>\n<style>\n{STYLE}</style>\n</head>\n<body>\n<main>\n<h1>{t}</h1>\n"
    );
    for para in intro.split("\n\n").filter(|p| !p.trim().is_empty()) {
        let _ = writeln!(out, "<p>{}</p>", escape(para.trim()));
    }
    for table in tables {
        write_table(&mut out, table);
    }
    for (i, (fig, caption)) in figures.iter().enumerate() {
        let body = inline_figure(fig)?;
        let _ = write!(
            out,
            "<figure id=\"figure-{n}\">\n{body}\n<figcaption><strong>Figure {n}.</strong> {}</figcaption>\n</figure>\n",
            escape(caption),
            n = i + 1
        );
    }
    out.push_str("</main>\n</body>\n</html>\n");
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        tx.create_folder(parent)?;
    }
    tx.stage(path, |w| w.write_all(out.as_bytes()))?;
    Ok(())
}

const STYLE: &str = "body { font-family: 'DejaVu Sans', 'Helvetica Neue', Arial, sans-serif; \
color: #222; background: #fff; margin: 0; line-height: 1.45; }
main { max-width: 1080px; margin: 0 auto; padding: 1.5em 1.5em 4em; }
h1 { font-size: 1.8em; margin-bottom: 0.4em; }
h2 { font-size: 1.25em; margin: 1.6em 0 0.5em; }
table { border-collapse: collapse; margin: 0.5em 0 1.5em; font-size: 0.95em; }
th, td { padding: 0.3em 0.8em; border-bottom: 1px solid #ddd; text-align: left; }
th { border-bottom: 2px solid #888; background: #f5f5f5; }
td.num { text-align: right; font-variant-numeric: tabular-nums; }
tbody tr:nth-child(even) { background: #fafafa; }
figure { margin: 2em 0; }
figure svg, figure img { display: block; max-width: 100%; height: auto; border: 1px solid #eee; }
figcaption { margin-top: 0.5em; font-size: 0.95em; color: #444; }
";

fn write_table(out: &mut String, table: &ReportTable) {
    let _ = writeln!(out, "<h2>{}</h2>\n<table>", escape(&table.title));
    if !table.header.is_empty() {
        out.push_str("<thead><tr>");
        for h in &table.header {
            let _ = write!(out, "<th>{}</th>", escape(h));
        }
        out.push_str("</tr></thead>\n");
    }
    out.push_str("<tbody>\n");
    for row in &table.rows {
        out.push_str("<tr>");
        for cell in row {
            if looks_numeric(cell) {
                let _ = write!(out, "<td class=\"num\">{}</td>", escape(cell));
            } else {
                let _ = write!(out, "<td>{}</td>", escape(cell));
            }
        }
        out.push_str("</tr>\n");
    }
    out.push_str("</tbody>\n</table>\n");
}

/// A number, optionally with a unit or a range ("0.8 %", "1.1–5.7 mm", "-3e-4").
fn looks_numeric(cell: &str) -> bool {
    let c = cell.trim();
    c.chars().next().is_some_and(|ch| {
        ch.is_ascii_digit() || ((ch == '-' || ch == '+' || ch == '−') && c.len() > 1)
    }) && c.chars().filter(|ch| ch.is_alphabetic()).count() <= 3
}

fn inline_figure(fig: &Drawn) -> Result<String> {
    let path = &fig.path;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase());
    match ext.as_deref() {
        Some("svg") => {
            let text = std::str::from_utf8(&fig.bytes)
                .with_context(|| format!("{} is not UTF-8 text", path.display()))?;
            // Drop any XML prolog or doctype; keep the <svg> element.
            let start = text
                .find("<svg")
                .with_context(|| format!("{} holds no <svg> element", path.display()))?;
            Ok(text[start..].trim_end().to_string())
        }
        Some("png") => {
            let alt = path
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or("figure");
            Ok(format!(
                "<img alt=\"{}\" src=\"data:image/png;base64,{}\">",
                escape(alt),
                base64(&fig.bytes)
            ))
        }
        _ => bail!(
            "cannot inline {}: only .svg and .png figures are supported",
            path.display()
        ),
    }
}

/// Escapes text for HTML element content and attribute values.
fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            _ => out.push(c),
        }
    }
    out
}

/// Standard base64 (RFC 4648) with padding.
fn base64(bytes: &[u8]) -> String {
    const ALPHABET: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            chunk.get(1).copied().unwrap_or(0),
            chunk.get(2).copied().unwrap_or(0),
        ];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for i in 0..4 {
            if i <= chunk.len() {
                out.push(char::from(ALPHABET[((n >> (18 - 6 * i)) & 63) as usize]));
            } else {
                out.push('=');
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc4648_vectors() {
        let cases = [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ];
        for (plain, enc) in cases {
            assert_eq!(base64(plain.as_bytes()), enc);
        }
    }

    #[test]
    fn escapes_markup() {
        assert_eq!(
            escape("a<b & \"c\" 'd'>"),
            "a&lt;b &amp; &quot;c&quot; &#39;d&#39;&gt;"
        );
    }

    #[test]
    fn numeric_cells() {
        assert!(looks_numeric("0.8 %"));
        assert!(looks_numeric("-3e-4"));
        assert!(looks_numeric("1.1–5.7 mm"));
        assert!(!looks_numeric("coil 3"));
        assert!(!looks_numeric("-"));
    }

    #[test]
    fn report_inlines_svg_and_rejects_other_files() {
        let dir = std::env::temp_dir().join(format!("coilcal-html-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let svg = Drawn {
            path: dir.join("f.svg"),
            bytes: b"<?xml version=\"1.0\"?>\n<svg width=\"1\"></svg>\n".to_vec(),
        };
        let page = dir.join("r.html");
        let table = ReportTable {
            title: "T<1>".into(),
            header: vec!["a".into()],
            rows: vec![vec!["1.0".into()]],
        };
        let mut tx = Outputs::new();
        write_report(
            &mut tx,
            &page,
            "R&D",
            "intro",
            &[table],
            &[(svg, "cap <x>".into())],
        )
        .unwrap();
        tx.commit().unwrap();
        let html = std::fs::read_to_string(&page).unwrap();
        assert!(html.contains("<svg width=\"1\"></svg>"));
        assert!(!html.contains("<?xml"));
        assert!(html.contains("R&amp;D") && html.contains("cap &lt;x&gt;"));
        assert!(html.contains("T&lt;1&gt;"));
        let bad = Drawn {
            path: dir.join("f.txt"),
            bytes: b"x".to_vec(),
        };
        let mut tx = Outputs::new();
        assert!(write_report(&mut tx, &page, "R", "", &[], &[(bad, String::new())]).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
