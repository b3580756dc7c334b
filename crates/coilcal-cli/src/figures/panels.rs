//! The panels several figures share: histograms, VSH spectra, per-coil bars, equal-scale
//! projections with arrows, and legend rows.

use anyhow::Result;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::FontTransform;

use super::{
    chart_builder, degree_order, finite, fmt_num, font, mean, min_max, no_data, normalise,
    plot_size, pow10_label, titled, value_range, widen, Area, Bins, Chart2, Ctx, BLUE_C, SKY_C,
    VERMILION_C, XLAB,
};

/// One data set of a histogram panel.
pub(super) struct HistSet<'a> {
    pub label: &'a str,
    pub values: Vec<f64>,
    pub colour: RGBColor,
}

/// Histogram panel: side-by-side bars per bin, a dashed line at each mean.
/// With one set the mean is written next to its line, otherwise in a legend.
pub(super) fn hist_panel<DB: DrawingBackend>(
    area: &Area<DB>,
    title: Option<&str>,
    xlabel: &str,
    unit: &str,
    bins: Bins,
    sets: &[HistSet<'_>],
) -> Result<()> {
    let area = match title {
        Some(t) => titled(area, t, 18.0)?,
        None => area.clone(),
    };
    let counts: Vec<Vec<u32>> = sets.iter().map(|s| bins.counts(&s.values)).collect();
    let cmax = counts.iter().flatten().copied().max().unwrap_or(0);
    let ytop = (f64::from(cmax) * 1.35).ceil().max(f64::from(cmax) + 1.0);
    let mut chart = chart_builder(&area)
        .build_cartesian_2d(bins.lo..bins.hi(), 0.0..ytop)
        .ctx("histogram axes")?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .bold_line_style(BLACK.mix(0.12))
        .light_line_style(TRANSPARENT)
        .x_desc(xlabel)
        .y_desc("count")
        .y_labels(6)
        .y_label_formatter(&|v| {
            if (v - v.round()).abs() < 1e-9 {
                format!("{}", v.round())
            } else {
                String::new()
            }
        })
        .x_label_formatter(&|v| fmt_axis(*v))
        .label_style(font(15.0))
        .axis_desc_style(font(17.0))
        .draw()
        .ctx("histogram mesh")?;
    if sets
        .iter()
        .all(|s| finite(s.values.iter().copied()).is_empty())
    {
        return no_data(&area);
    }
    let nsets = sets.len().max(1) as f64;
    let sub = bins.width * 0.9 / nsets;
    for (si, (set, c)) in sets.iter().zip(&counts).enumerate() {
        let x0 = |i: usize| bins.lo + bins.width * (i as f64 + 0.05) + sub * si as f64;
        let series = chart
            .draw_series(c.iter().enumerate().filter(|(_, n)| **n > 0).map(|(i, n)| {
                Rectangle::new(
                    [(x0(i), 0.0), (x0(i) + sub, f64::from(*n))],
                    set.colour.mix(0.75).filled(),
                )
            }))
            .ctx("histogram bars")?;
        if let Some(m) = mean(&set.values) {
            if sets.len() > 1 {
                series.label(format!("{} (mean {})", set.label, with_unit(m, unit)));
                let col = set.colour;
                series.legend(move |(x, y)| {
                    Rectangle::new([(x, y - 6), (x + 18, y + 6)], col.mix(0.75).filled())
                });
            }
            chart
                .draw_series(DashedLineSeries::new(
                    [(m, 0.0), (m, ytop)],
                    9,
                    6,
                    set.colour.mix(0.95).stroke_width(2),
                ))
                .ctx("mean line")?;
            if sets.len() == 1 {
                let right = m > bins.lo + 0.62 * (bins.hi() - bins.lo);
                let (dx, h) = if right {
                    (-6, HPos::Right)
                } else {
                    (6, HPos::Left)
                };
                chart
                    .draw_series(std::iter::once(
                        EmptyElement::at((m, ytop))
                            + Text::new(
                                format!("mean {}", with_unit(m, unit)),
                                (dx, 4),
                                font(16.0).pos(Pos::new(h, VPos::Top)),
                            ),
                    ))
                    .ctx("mean label")?;
            }
        }
    }
    if sets.len() > 1 {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK.mix(0.3))
            .label_font(font(15.0))
            .draw()
            .ctx("legend")?;
    }
    Ok(())
}

/// A value with its unit ("0.81 %", "0.12°").
fn with_unit(v: f64, unit: &str) -> String {
    match unit {
        "" => fmt_num(v),
        "°" => format!("{}°", fmt_num(v)),
        _ => format!("{} {unit}", fmt_num(v)),
    }
}

/// Axis tick label without trailing noise ("0.30000000004" → "0.3").
pub(super) fn fmt_axis(v: f64) -> String {
    let s = format!("{:.6}", v);
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".to_string()
    } else {
        s.to_string()
    }
}

/// VSH spectrum panel: one bar per (l, m), grouped by l (each degree gets the
/// same width), as the fraction of the total energy on a log axis.
pub(super) fn spectrum_panel<DB: DrawingBackend>(
    area: &Area<DB>,
    title: &str,
    spectrum: &[f64],
    lmax: usize,
    wanted: Option<usize>,
) -> Result<()> {
    let area = titled(area, title, 18.0)?;
    let frac = normalise(spectrum);
    let lmax = frac
        .len()
        .checked_sub(1)
        .map(|k| degree_order(k).0)
        .unwrap_or(1)
        .max(lmax)
        .max(1);
    let positive: Vec<f64> = frac.iter().copied().filter(|v| *v > 0.0).collect();
    let (ylo, yhi) = match min_max(&positive) {
        None => (1e-6, 1.0),
        Some((lo, hi)) => {
            let lo = lo.max(hi * 1e-8).min(hi * 1e-3) * 0.5;
            (10f64.powf(lo.log10().floor()), hi * 6.0)
        }
    };
    let mut chart = chart_builder(&area)
        .build_cartesian_2d(0.5..lmax as f64 + 0.5, (ylo..yhi).log_scale())
        .ctx("spectrum axes")?;
    chart
        .configure_mesh()
        .disable_x_mesh()
        .bold_line_style(BLACK.mix(0.12))
        .light_line_style(TRANSPARENT)
        .x_labels(lmax.min(20))
        .x_label_formatter(&|v| {
            if (v - v.round()).abs() < 1e-6 {
                format!("{}", v.round())
            } else {
                String::new()
            }
        })
        .y_label_formatter(&pow10_label)
        .x_desc("VSH degree l (bars: orders m = −l … l)")
        .y_desc("energy fraction β²/Σβ²")
        .label_style(font(15.0))
        .axis_desc_style(font(17.0))
        .draw()
        .ctx("spectrum mesh")?;
    // Separators between the degrees.
    chart
        .draw_series((1..lmax).map(|l| {
            PathElement::new(
                vec![(l as f64 + 0.5, ylo), (l as f64 + 0.5, yhi)],
                BLACK.mix(0.15),
            )
        }))
        .ctx("degree separators")?;
    if positive.is_empty() {
        return no_data(&area);
    }
    let bar = |k: usize| {
        let (l, m) = degree_order(k);
        let w = 1.0 / (2 * l + 1) as f64;
        let x0 = l as f64 - 0.5 + (m + l as i64) as f64 * w;
        (l, x0 + 0.12 * w, x0 + 0.88 * w)
    };
    chart
        .draw_series(
            frac.iter()
                .enumerate()
                .filter(|(k, v)| **v > 0.0 && Some(*k) != wanted)
                .map(|(k, v)| {
                    let (l, a, b) = bar(k);
                    let c = if l % 2 == 1 { BLUE_C } else { SKY_C };
                    Rectangle::new([(a, ylo), (b, v.max(ylo))], c.filled())
                }),
        )
        .ctx("spectrum bars")?;
    if let Some(k) = wanted {
        if let Some(&v) = frac.get(k) {
            let (l, a, b) = bar(k);
            let (_, m) = degree_order(k);
            let top = v.max(ylo);
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(a, ylo), (b, top)],
                    VERMILION_C.filled(),
                )))
                .ctx("wanted bar")?;
            chart
                .draw_series(std::iter::once(
                    EmptyElement::at(((a + b) / 2.0, top))
                        + Polygon::new(vec![(-7, -18), (7, -18), (0, -4)], BLACK.filled()),
                ))
                .ctx("wanted marker")?;
            chart
                .draw_series(std::iter::once(
                    EmptyElement::at((lmax as f64 + 0.5, yhi))
                        + Text::new(
                            format!("wanted (l, m) = ({l}, {m}): {:.1} % of energy", 100.0 * v),
                            (-8, 6),
                            font(16.0).pos(Pos::new(HPos::Right, VPos::Top)),
                        ),
                ))
                .ctx("wanted label")?;
        }
    }
    Ok(())
}

/// Bar chart with one labelled bar per coil; the bar of `highlight` gets
/// another colour and, with `show_mean`, a dashed line marks the mean.
pub(super) fn coil_bar_panel<DB: DrawingBackend>(
    area: &Area<DB>,
    title: &str,
    ylabel: &str,
    unit: &str,
    bars: &[(String, f64)],
    highlight: Option<&str>,
    show_mean: bool,
) -> Result<()> {
    let area = titled(area, title, 18.0)?;
    let n = bars.len().max(1);
    let values = finite(bars.iter().map(|b| b.1));
    let (ylo, yhi) = value_range(&values, true, 0.1);
    // Headroom for the notes above the bars.
    let yhi = if show_mean || highlight.is_some() {
        yhi + 0.15 * (yhi - ylo)
    } else {
        yhi
    };
    let names: Vec<String> = bars.iter().map(|b| b.0.clone()).collect();
    let (pw, _) = plot_size(&area);
    let longest = names.iter().map(|s| s.chars().count()).max().unwrap_or(1);
    let rotate = longest as f64 * 8.5 > pw / n as f64 * 0.95;
    let mut builder = chart_builder(&area);
    if rotate {
        builder.x_label_area_size(XLAB + (longest as u32 * 8).min(90));
    }
    let xr = (-0.5, n as f64 - 0.5);
    let mut chart = builder
        .build_cartesian_2d(xr.0..xr.1, ylo..yhi)
        .ctx("bar axes")?;
    let label_style = if rotate {
        font(14.0)
            .transform(FontTransform::Rotate90)
            .pos(Pos::new(HPos::Left, VPos::Center))
    } else {
        font(14.0)
    };
    chart
        .configure_mesh()
        .disable_x_mesh()
        .bold_line_style(BLACK.mix(0.12))
        .light_line_style(TRANSPARENT)
        .x_labels(n + 1)
        .x_label_formatter(&|v| {
            let r = v.round();
            if rotate || (v - r).abs() > 1e-6 || r < 0.0 {
                String::new()
            } else {
                names.get(r as usize).cloned().unwrap_or_default()
            }
        })
        .x_label_style(label_style.clone())
        .y_label_style(font(15.0))
        .y_label_formatter(&|v| fmt_axis(*v))
        .x_desc("coil")
        .y_desc(ylabel)
        .axis_desc_style(font(17.0))
        .draw()
        .ctx("bar mesh")?;
    if rotate {
        // Plotters misplaces rotated tick labels; draw them below the axis.
        chart
            .draw_series(names.iter().enumerate().map(|(i, name)| {
                EmptyElement::at((i as f64, ylo))
                    + Text::new(name.clone(), (0, 8), label_style.clone())
            }))
            .ctx("coil labels")?;
    }
    if values.is_empty() {
        return no_data(&area);
    }
    chart
        .draw_series(
            bars.iter()
                .enumerate()
                .filter(|(_, b)| b.1.is_finite())
                .map(|(i, (name, v))| {
                    let c = if Some(name.as_str()) == highlight {
                        VERMILION_C
                    } else {
                        BLUE_C
                    };
                    let x = i as f64;
                    Rectangle::new([(x - 0.38, 0.0), (x + 0.38, *v)], c.filled())
                }),
        )
        .ctx("bars")?;
    if ylo < 0.0 {
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(xr.0, 0.0), (xr.1, 0.0)],
                BLACK.stroke_width(1),
            )))
            .ctx("zero line")?;
    }
    if let Some(h) = highlight.filter(|h| names.iter().any(|n| n == h)) {
        chart
            .draw_series(std::iter::once(
                EmptyElement::at((xr.0, yhi))
                    + Text::new(
                        format!("orange: coil {h}"),
                        (8, 6),
                        font(15.0)
                            .color(&VERMILION_C)
                            .pos(Pos::new(HPos::Left, VPos::Top)),
                    ),
            ))
            .ctx("highlight note")?;
    }
    if let (true, Some(m)) = (show_mean, mean(&values)) {
        chart
            .draw_series(DashedLineSeries::new(
                [(xr.0, m), (xr.1, m)],
                9,
                6,
                BLACK.mix(0.7).stroke_width(2),
            ))
            .ctx("mean line")?;
        chart
            .draw_series(std::iter::once(
                EmptyElement::at((xr.1, yhi))
                    + Text::new(
                        format!("mean {} (dashed)", with_unit(m, unit)),
                        (-8, 6),
                        font(15.0).pos(Pos::new(HPos::Right, VPos::Top)),
                    ),
            ))
            .ctx("mean label")?;
    }
    Ok(())
}

/// Axis ranges with equal scale (mm per pixel) on a plot of `pw` × `ph` pixels
/// that leave at least `room` pixels around the data.
fn equal_aspect(xs: &[f64], ys: &[f64], pw: f64, ph: f64, room: f64) -> ((f64, f64), (f64, f64)) {
    let (x0, x1) = min_max(xs).unwrap_or((-1.0, 1.0));
    let (y0, y1) = min_max(ys).unwrap_or((-1.0, 1.0));
    let (x0, x1) = widen(x0, x1, 1.0);
    let (y0, y1) = widen(y0, y1, 1.0);
    let iw = (pw - 2.0 * room).max(pw * 0.3);
    let ih = (ph - 2.0 * room).max(ph * 0.3);
    let s = ((x1 - x0) / iw).max((y1 - y0) / ih);
    let (cx, cy) = ((x0 + x1) / 2.0, (y0 + y1) / 2.0);
    (
        (cx - s * pw / 2.0, cx + s * pw / 2.0),
        (cy - s * ph / 2.0, cy + s * ph / 2.0),
    )
}

const AXIS_NAMES: [&str; 3] = ["x", "y", "z"];

/// A projection panel in mm with equal axis scales.
pub(super) fn projection_chart<'a, DB: DrawingBackend>(
    area: &'a Area<DB>,
    axes: (usize, usize),
    points: &[[f64; 3]],
) -> Result<Chart2<'a, DB>> {
    let xs: Vec<f64> = points.iter().map(|p| p[axes.0]).collect();
    let ys: Vec<f64> = points.iter().map(|p| p[axes.1]).collect();
    let (pw, ph) = plot_size(area);
    let (xr, yr) = equal_aspect(&xs, &ys, pw, ph, 40.0);
    let mut chart = chart_builder(area)
        .build_cartesian_2d(xr.0..xr.1, yr.0..yr.1)
        .ctx("projection axes")?;
    chart
        .configure_mesh()
        .bold_line_style(BLACK.mix(0.1))
        .light_line_style(TRANSPARENT)
        .x_labels(6)
        .y_labels(6)
        .x_label_formatter(&|v| fmt_axis(*v))
        .y_label_formatter(&|v| fmt_axis(*v))
        .x_desc(format!("{} (mm)", AXIS_NAMES[axes.0]))
        .y_desc(format!("{} (mm)", AXIS_NAMES[axes.1]))
        .label_style(font(15.0))
        .axis_desc_style(font(17.0))
        .draw()
        .ctx("projection mesh")?;
    Ok(chart)
}

/// Pixel paths (shaft and head) of an arrow along the projection (ux, uy) of
/// a unit vector; `len` pixels for a vector lying in the projection plane.
fn arrow_paths((ux, uy): (f64, f64), len: f64) -> Vec<Vec<(i32, i32)>> {
    // The y axis points down in pixels.
    let (dx, dy) = (ux * len, -uy * len);
    let l = (dx * dx + dy * dy).sqrt();
    if !(l.is_finite() && l >= 1.0) {
        return Vec::new();
    }
    let head = (l * 0.4).min(8.0);
    let (ex, ey) = (dx / l, dy / l);
    let (c, s) = (0.45f64.cos(), 0.45f64.sin());
    let h1 = (-(ex * c - ey * s) * head, -(ex * s + ey * c) * head);
    let h2 = (-(ex * c + ey * s) * head, -(-ex * s + ey * c) * head);
    let px = |x: f64, y: f64| (x.round() as i32, y.round() as i32);
    vec![
        vec![px(0.0, 0.0), px(dx, dy)],
        vec![
            px(dx + h1.0, dy + h1.1),
            px(dx, dy),
            px(dx + h2.0, dy + h2.1),
        ],
    ]
}

/// An arrow: base point (data) and projected direction.
pub(super) type Arrow2 = ((f64, f64), (f64, f64));

/// Draws arrows (pixel-sized) at data points.
pub(super) fn draw_arrows<DB: DrawingBackend>(
    chart: &mut Chart2<'_, DB>,
    items: &[Arrow2],
    len: f64,
    style: ShapeStyle,
) -> Result<()> {
    chart
        .draw_series(items.iter().flat_map(|&(base, dir)| {
            arrow_paths(dir, len)
                .into_iter()
                .map(move |p| EmptyElement::at(base) + PathElement::new(p, style))
        }))
        .ctx("arrows")?;
    Ok(())
}

pub(super) fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if n.is_finite() && n > 0.0 {
        [v[0] / n, v[1] / n, v[2] / n]
    } else {
        [0.0; 3]
    }
}

pub(super) fn mm(p: [f64; 3]) -> [f64; 3] {
    [p[0] * 1e3, p[1] * 1e3, p[2] * 1e3]
}

pub(super) fn is_finite3(p: &[f64; 3]) -> bool {
    p.iter().all(|v| v.is_finite())
}

pub(super) fn diamond(r: i32) -> Vec<(i32, i32)> {
    vec![(0, -r), (r, 0), (0, r), (-r, 0), (0, -r)]
}

/// Markers of the figure-level legends.
#[derive(Clone, Copy)]
pub(super) enum Mark {
    Dot(RGBColor),
    Cross(RGBColor),
    Diamond(RGBColor),
    Square(RGBColor),
    Arrow(RGBColor),
}

/// A centred row of legend entries.
pub(super) fn legend_row<DB: DrawingBackend>(
    area: &Area<DB>,
    items: &[(Mark, &str)],
) -> Result<()> {
    let style = font(16.0);
    let gap = 30;
    let sym = 26;
    let widths: Vec<i32> = items
        .iter()
        .map(|(_, t)| {
            area.estimate_text_size(t, &style)
                .map(|(w, _)| w as i32)
                .unwrap_or(8 * t.len() as i32)
        })
        .collect();
    let total: i32 = widths.iter().map(|w| w + sym).sum::<i32>() + gap * (items.len() as i32 - 1);
    let (w, h) = area.dim_in_pixel();
    let mut x = (w as i32 - total) / 2;
    let y = h as i32 / 2;
    for ((mark, text), tw) in items.iter().zip(widths) {
        let c = (x + 9, y);
        match *mark {
            Mark::Dot(col) => {
                area.draw(&Circle::new(c, 5, col.filled())).ctx("legend")?;
            }
            Mark::Cross(col) => {
                area.draw(&Cross::new(c, 5, col.stroke_width(2)))
                    .ctx("legend")?;
            }
            Mark::Diamond(col) => {
                area.draw(
                    &(EmptyElement::at(c) + PathElement::new(diamond(7), col.stroke_width(2))),
                )
                .ctx("legend")?;
            }
            Mark::Square(col) => {
                area.draw(&Rectangle::new(
                    [(c.0 - 5, c.1 - 5), (c.0 + 5, c.1 + 5)],
                    col.filled(),
                ))
                .ctx("legend")?;
                area.draw(&Rectangle::new(
                    [(c.0 - 5, c.1 - 5), (c.0 + 5, c.1 + 5)],
                    BLACK.stroke_width(1),
                ))
                .ctx("legend")?;
            }
            Mark::Arrow(col) => {
                let st = col.stroke_width(2);
                area.draw(&PathElement::new(vec![(c.0 - 9, c.1), (c.0 + 9, c.1)], st))
                    .ctx("legend")?;
                area.draw(&PathElement::new(
                    vec![(c.0 + 3, c.1 - 5), (c.0 + 9, c.1), (c.0 + 3, c.1 + 5)],
                    st,
                ))
                .ctx("legend")?;
            }
        }
        area.draw(&Text::new(
            text.to_string(),
            (x + sym, y),
            style.pos(Pos::new(HPos::Left, VPos::Center)),
        ))
        .ctx("legend")?;
        x += sym + tw + gap;
    }
    Ok(())
}
