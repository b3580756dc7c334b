//! Plain-text output for the terminal: the `out!` macro and right-aligned tables.

/// `println!` that never panics: when stdout is closed (`coilcal demo | head`), output is dropped and
/// the command goes on to write its files.
#[macro_export]
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($arg)*);
    }};
}

/// Prints `rows` under `header`, each column as wide as its widest cell.
pub fn table(header: &[String], rows: &[Vec<String>]) {
    let mut width: Vec<usize> = header.iter().map(|h| h.chars().count()).collect();
    for row in rows {
        for (w, cell) in width.iter_mut().zip(row) {
            *w = (*w).max(cell.chars().count());
        }
    }
    // The whole table in one write: stdout is line-buffered, a write per row costs a system call
    // each (1920 rows for a windowed lock-in).
    let mut text = String::new();
    let mut line = |cells: &[String]| {
        use std::fmt::Write as _;
        text.push_str("  ");
        for (i, (c, w)) in cells.iter().zip(&width).enumerate() {
            let _ = if i == 0 {
                write!(text, "{c:<w$}")
            } else {
                write!(text, "  {c:>w$}")
            };
        }
        text.push('\n');
    };
    line(header);
    for row in rows {
        line(row);
    }
    use std::io::Write as _;
    let _ = std::io::stdout().lock().write_all(text.as_bytes());
}

/// Formats a share (0..1) as a percentage with two decimals.
pub fn percent(x: f64) -> String {
    format!("{:.2}", 100.0 * x)
}

/// Formats a number in scientific notation with 3 significant digits; `n/a` for NaN.
pub fn sci(x: f64) -> String {
    if x.is_nan() {
        "n/a".into()
    } else {
        format!("{x:.3e}")
    }
}
