//! Report figures after Iivanainen et al. (Sensors 2022), Figures 2–6.
//!
//! Every function takes plain data, writes `NAME.png` and `NAME.svg` into
//! `dir` (created if missing) and returns the two paths. Empty data, a single
//! value and non-finite numbers are tolerated: such values are skipped and
//! degenerate ranges are widened.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use coilcal::io::Outputs;

use anyhow::{anyhow, Context, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};
use plotters::style::FontTransform;

mod design;
mod selfcal;
mod track;
pub use design::{design_map, DesignMap};
pub use selfcal::{selfcal_figure, SelfCalFig};
pub use track::{track_figure, TrackFig};

// ---------------------------------------------------------------------------
// Public data types
// ---------------------------------------------------------------------------

/// Data of Figure 2: the VSH models of the coil fields.
pub struct Fig2 {
    /// Name of the coil whose spectrum is shown.
    pub coil: String,
    /// β² per coefficient k = l²−1+(m+l), l = 1..lmax, of that coil.
    pub spectrum: Vec<f64>,
    /// β² per coefficient, averaged over the coils.
    pub mean_spectrum: Vec<f64>,
    /// Highest VSH degree of the models.
    pub lmax: usize,
    /// Normalized RMS error of the VSH fit per coil, as a fraction.
    pub nrmse: Vec<(String, f64)>,
}

/// One computed excitation: coil currents meant to produce one VSH component.
pub struct Excitation {
    /// Name of the excitation, e.g. "homogeneous B_x".
    pub name: String,
    /// Current per coil (A).
    pub currents: Vec<f64>,
    /// β² per coefficient k of the produced field.
    pub spectrum: Vec<f64>,
    /// Index k of the wanted component.
    pub wanted: usize,
}

/// Data of Figure 3: currents that produce homogeneous and gradient fields.
pub struct Fig3 {
    /// Coil names, in the order of the currents.
    pub coils: Vec<String>,
    /// Excitation of a homogeneous (l = 1) component.
    pub homogeneous: Excitation,
    /// Excitation of a first-order gradient (l = 2) component.
    pub gradient: Excitation,
    /// Highest VSH degree of the spectra.
    pub lmax: usize,
}

/// Errors of the fluxgate parameters after one estimation stage (Figure 4).
pub struct StageErrors {
    /// Name of the stage, e.g. "initial", "first iteration", "final".
    pub stage: String,
    /// Gain error per channel (%).
    pub gain_pct: Vec<f64>,
    /// Orientation error per channel (degrees).
    pub angle_deg: Vec<f64>,
    /// Position error per channel (mm).
    pub position_mm: Vec<f64>,
}

/// One magnetometer channel: position (m) and sensitive axis (unit vector).
pub struct Channel3d {
    pub position: [f64; 3],
    pub axis: [f64; 3],
}

/// Data of Figure 5: the calibrated OPM geometry.
pub struct Fig5 {
    /// Channels from the joint fit (B_x and B_y channels of a sensor share the position).
    pub joint: Vec<Channel3d>,
    /// Channels fitted separately (independent positions).
    pub separate: Vec<Channel3d>,
    /// Channels of the CAD model.
    pub cad: Vec<Channel3d>,
    /// Distance per sensor between the joint fit and the CAD model after alignment (mm).
    pub cad_distance_mm: Vec<f64>,
}

/// A magnetic dipole: position (m) and moment (any unit; only the direction is drawn).
pub struct Dipole3d {
    pub position: [f64; 3],
    pub moment: [f64; 3],
}

/// Data of Figure 6: dipole localization in the phantom.
pub struct Fig6 {
    /// True (phantom CAD) dipoles.
    pub truth: Vec<Dipole3d>,
    /// Dipoles localized with the calibrated sensor geometry.
    pub calibrated: Vec<Dipole3d>,
    /// Dipoles localized with the CAD sensor geometry.
    pub cad: Vec<Dipole3d>,
}

// ---------------------------------------------------------------------------
// Public drawing functions
// ---------------------------------------------------------------------------

/// "fig2_vsh_models": VSH spectrum of one coil, the mean spectrum over the
/// coils, and the normalized RMS error of the fit per coil.
pub fn fig2_models(tx: &mut Outputs, dir: &Path, f: &Fig2) -> Result<Vec<Drawn>> {
    render(tx, dir, "fig2_vsh_models", (W, H), f)
}

/// "fig3_excitations": coil currents (mA) and the resulting VSH spectrum, with
/// the wanted component marked, for the homogeneous and the gradient field.
pub fn fig3_currents(tx: &mut Outputs, dir: &Path, f: &Fig3) -> Result<Vec<Drawn>> {
    render(tx, dir, "fig3_excitations", (W, H), f)
}

/// "fig4_fluxgate_stages": histograms of gain (%), orientation (°) and
/// position (mm) errors, one column per estimation stage, dashed line at the mean.
pub fn fig4_stages(tx: &mut Outputs, dir: &Path, stages: &[StageErrors]) -> Result<Vec<Drawn>> {
    let width = W.max(320 * stages.len() as u32 + 80);
    render(
        tx,
        dir,
        "fig4_fluxgate_stages",
        (width, H),
        &Fig4(stages, "Fluxgate calibration errors per estimation stage"),
    )
}

/// The histograms of [`fig4_stages`] for any set of calibrations (one column each), as `NAME.png` and
/// `NAME.svg` under `title`.
pub fn error_histograms(
    tx: &mut Outputs,
    dir: &Path,
    name: &str,
    title: &str,
    stages: &[StageErrors],
) -> Result<Vec<Drawn>> {
    let width = W.max(320 * stages.len() as u32 + 80);
    render(tx, dir, name, (width, H), &Fig4(stages, title))
}

/// [`fig6_phantom`] as `NAME.png` and `NAME.svg`.
pub fn phantom_as(tx: &mut Outputs, dir: &Path, name: &str, f: &Fig6) -> Result<Vec<Drawn>> {
    render(tx, dir, name, (W, H), f)
}

/// "fig5_opm_geometry": channel positions and orientations in the x–y, x–z
/// and y–z projections (joint fit, separate fit, CAD), and the histogram of
/// the joint-fit-to-CAD distances.
pub fn fig5_sensors(tx: &mut Outputs, dir: &Path, f: &Fig5) -> Result<Vec<Drawn>> {
    render(tx, dir, "fig5_opm_geometry", (W, H), f)
}

/// "fig6_phantom": top (x–y) and side (x–z) views of the true and estimated
/// dipoles (calibrated and CAD sensor geometry) coloured by position error,
/// moment directions as arrows, and the histogram of the position errors.
pub fn fig6_phantom(tx: &mut Outputs, dir: &Path, f: &Fig6) -> Result<Vec<Drawn>> {
    render(tx, dir, "fig6_phantom", (W, H), f)
}

// ---------------------------------------------------------------------------
// Rendering machinery
// ---------------------------------------------------------------------------

const W: u32 = 1000;
const H: u32 = 700;
const FONT: &str = "sans-serif";

const BLUE_C: RGBColor = RGBColor(0, 114, 178);
const SKY_C: RGBColor = RGBColor(86, 180, 233);
const ORANGE_C: RGBColor = RGBColor(230, 159, 0);
const VERMILION_C: RGBColor = RGBColor(213, 94, 0);
const GREEN_C: RGBColor = RGBColor(0, 158, 115);
const GREY_C: RGBColor = RGBColor(110, 110, 110);
const RED_C: RGBColor = RGBColor(200, 30, 30);

/// Per-stage / per-set colours of histograms.
const SET_COLOURS: [RGBColor; 4] = [BLUE_C, VERMILION_C, GREEN_C, ORANGE_C];

type Area<DB> = DrawingArea<DB, Shift>;
type Chart2<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()>;
}

/// Converts plotters' errors (which are not always `Send + Sync + 'static`
/// in generic code) into `anyhow` errors with a context.
trait Ctx<T> {
    fn ctx(self, what: &str) -> Result<T>;
}

impl<T, E: std::fmt::Debug> Ctx<T> for std::result::Result<T, E> {
    fn ctx(self, what: &str) -> Result<T> {
        self.map_err(|e| anyhow!("drawing {what}: {e:?}"))
    }
}

/// Registers the DejaVu fonts with plotters, once.
fn ensure_fonts() -> Result<()> {
    static FONTS: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    FONTS
        .get_or_init(|| {
            let fonts = [
                (FontStyle::Normal, dejavu::sans::regular()),
                (FontStyle::Bold, dejavu::sans::bold()),
                (FontStyle::Oblique, dejavu::sans::oblique()),
                (FontStyle::Italic, dejavu::sans::oblique()),
            ];
            for (style, bytes) in fonts {
                plotters::style::register_font(FONT, style, bytes)
                    .map_err(|_| "cannot load the DejaVu Sans font".to_string())?;
            }
            Ok(())
        })
        .clone()
        .map_err(|e| anyhow!(e))
}

/// A figure drawn in memory and staged in the outputs: the file it becomes and its bytes.
#[derive(Debug, Clone)]
pub struct Drawn {
    /// Where the figure is written (`.png` or `.svg`).
    pub path: PathBuf,
    /// The encoded image.
    pub bytes: Vec<u8>,
}

/// Draws `fig` as `dir/NAME.png` and `dir/NAME.svg` in memory and stages both in `tx`.
fn render<F: Figure>(
    tx: &mut Outputs,
    dir: &Path,
    name: &str,
    size: (u32, u32),
    fig: &F,
) -> Result<Vec<Drawn>> {
    ensure_fonts()?;
    tx.create_folder(dir)?;
    let png = dir.join(format!("{name}.png"));
    let svg = dir.join(format!("{name}.svg"));
    let mut rgb = vec![0u8; 3 * size.0 as usize * size.1 as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, size).into_drawing_area();
        root.fill(&WHITE).ctx("background")?;
        fig.draw(&root)
            .with_context(|| format!("drawing {}", png.display()))?;
        root.present()
            .ctx("PNG")
            .with_context(|| format!("drawing {}", png.display()))?;
    }
    let png_bytes =
        encode_png(&rgb, size).with_context(|| format!("encoding {}", png.display()))?;
    let mut svg_text = String::new();
    {
        let root = SVGBackend::with_string(&mut svg_text, size).into_drawing_area();
        root.fill(&WHITE).ctx("background")?;
        fig.draw(&root)
            .with_context(|| format!("drawing {}", svg.display()))?;
        root.present()
            .ctx("SVG")
            .with_context(|| format!("drawing {}", svg.display()))?;
    }
    let drawn = vec![
        Drawn {
            path: png,
            bytes: png_bytes,
        },
        Drawn {
            path: svg,
            bytes: svg_text.into_bytes(),
        },
    ];
    for d in &drawn {
        tx.stage(&d.path, |w| w.write_all(&d.bytes))?;
    }
    Ok(drawn)
}

/// 8-bit RGB pixels, row by row, as a PNG file.
fn encode_png(rgb: &[u8], (w, h): (u32, u32)) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut out, w, h);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header()?;
        writer.write_image_data(rgb)?;
        writer.finish()?;
    }
    Ok(out)
}

fn font(size: f64) -> TextStyle<'static> {
    (FONT, size).into_font().into()
}

fn bold(size: f64) -> TextStyle<'static> {
    (FONT, size, FontStyle::Bold).into_font().into()
}

/// Sizes of the label areas and the margin of every chart (pixels).
const MARGIN: u32 = 10;
const XLAB: u32 = 50;
const YLAB: u32 = 64;

fn chart_builder<'a, 'b, DB: DrawingBackend>(area: &'a Area<DB>) -> ChartBuilder<'a, 'b, DB> {
    let mut b = ChartBuilder::on(area);
    b.margin(MARGIN)
        .margin_right(MARGIN + 12)
        .x_label_area_size(XLAB)
        .y_label_area_size(YLAB);
    b
}

/// Pixel size of the plotting region that `chart_builder` leaves on `area`.
fn plot_size<DB: DrawingBackend>(area: &Area<DB>) -> (f64, f64) {
    let (w, h) = area.dim_in_pixel();
    let pw = w.saturating_sub(2 * MARGIN + 12 + YLAB).max(10);
    let ph = h.saturating_sub(2 * MARGIN + XLAB).max(10);
    (f64::from(pw), f64::from(ph))
}

/// Splits off a bold title line and returns the area below it.
fn titled<DB: DrawingBackend>(area: &Area<DB>, title: &str, size: f64) -> Result<Area<DB>> {
    area.titled(title, bold(size)).ctx("title")
}

/// Writes "no data" in the middle of an area.
fn no_data<DB: DrawingBackend>(area: &Area<DB>) -> Result<()> {
    let (w, h) = area.dim_in_pixel();
    area.draw(&Text::new(
        "no data",
        (w as i32 / 2, h as i32 / 2),
        font(20.0)
            .color(&GREY_C)
            .pos(Pos::new(HPos::Center, VPos::Center)),
    ))
    .ctx("no-data note")?;
    Ok(())
}

// ---------------------------------------------------------------------------
// Numeric helpers
// ---------------------------------------------------------------------------

fn finite(values: impl IntoIterator<Item = f64>) -> Vec<f64> {
    values.into_iter().filter(|v| v.is_finite()).collect()
}

fn min_max(values: &[f64]) -> Option<(f64, f64)> {
    let mut it = values.iter().copied().filter(|v| v.is_finite());
    let first = it.next()?;
    Some(it.fold((first, first), |(lo, hi), v| (lo.min(v), hi.max(v))))
}

fn mean(values: &[f64]) -> Option<f64> {
    let v = finite(values.iter().copied());
    if v.is_empty() {
        None
    } else {
        Some(v.iter().sum::<f64>() / v.len() as f64)
    }
}

/// Widens a degenerate range to ±`min_half` around its centre.
fn widen(lo: f64, hi: f64, min_half: f64) -> (f64, f64) {
    if hi - lo > 1e-12 * lo.abs().max(hi.abs()).max(1e-300) && hi > lo {
        (lo, hi)
    } else {
        let c = (lo + hi) / 2.0;
        (c - min_half, c + min_half)
    }
}

/// Range of `values`, optionally including zero, padded by `pad` of its width.
fn value_range(values: &[f64], include_zero: bool, pad: f64) -> (f64, f64) {
    let (lo, hi) = match min_max(values) {
        None => return (0.0, 1.0),
        Some((lo, hi)) if include_zero => (lo.min(0.0), hi.max(0.0)),
        Some(r) => r,
    };
    let (lo, hi) = widen(lo, hi, 1.0);
    let p = (hi - lo) * pad;
    let lo = if include_zero && lo >= 0.0 {
        lo
    } else {
        lo - p
    };
    let hi = if include_zero && hi <= 0.0 {
        hi
    } else {
        hi + p
    };
    (lo, hi)
}

/// A "nice" step (1, 2, 2.5 or 5 × 10ⁿ) not smaller than `x`.
fn nice_step(x: f64) -> f64 {
    if !(x.is_finite() && x > 0.0) {
        return 1.0;
    }
    let e = 10f64.powf(x.log10().floor());
    let f = x / e;
    let m = if f <= 1.0 {
        1.0
    } else if f <= 2.0 {
        2.0
    } else if f <= 2.5 {
        2.5
    } else if f <= 5.0 {
        5.0
    } else {
        10.0
    };
    m * e
}

/// Formats a value with about three significant digits.
fn fmt_num(v: f64) -> String {
    let a = v.abs();
    if !v.is_finite() {
        format!("{v}")
    } else if a >= 100.0 {
        format!("{v:.0}")
    } else if a >= 10.0 {
        format!("{v:.1}")
    } else if a >= 1.0 {
        format!("{v:.2}")
    } else if a >= 0.01 || a == 0.0 {
        format!("{v:.3}")
    } else {
        format!("{v:.2e}")
    }
}

/// Labels powers of ten as 10ⁿ and leaves other ticks unlabelled.
fn pow10_label(v: &f64) -> String {
    if !(v.is_finite() && *v > 0.0) {
        return String::new();
    }
    let e = v.log10();
    let r = e.round();
    if (e - r).abs() > 1e-6 {
        return String::new();
    }
    match r as i32 {
        0 => "1".to_string(),
        1 => "10".to_string(),
        n => {
            let sup: String = n
                .to_string()
                .chars()
                .map(|c| match c {
                    '-' => '⁻',
                    '0' => '⁰',
                    '1' => '¹',
                    '2' => '²',
                    '3' => '³',
                    '4' => '⁴',
                    '5' => '⁵',
                    '6' => '⁶',
                    '7' => '⁷',
                    '8' => '⁸',
                    _ => '⁹',
                })
                .collect();
            format!("10{sup}")
        }
    }
}

/// Degree and order of coefficient k = l²−1+(m+l).
fn degree_order(k: usize) -> (usize, i64) {
    let mut l = ((k + 1) as f64).sqrt().floor() as usize;
    while l * l > k + 1 {
        l -= 1;
    }
    while (l + 1) * (l + 1) <= k + 1 {
        l += 1;
    }
    let l = l.max(1);
    let m = k as i64 + 1 - (l * l) as i64 - l as i64;
    (l, m)
}

/// Histogram bins shared by several data sets.
#[derive(Clone, Copy)]
struct Bins {
    lo: f64,
    width: f64,
    n: usize,
}

impl Bins {
    fn for_values(values: &[f64]) -> Bins {
        let v = finite(values.iter().copied());
        let (lo, hi) = match min_max(&v) {
            None => (0.0, 1.0),
            Some((lo, hi)) => (lo.min(0.0), hi.max(0.0)),
        };
        if widen(lo, hi, 1.0) != (lo, hi) {
            // All values equal (and zero): nine bins over ±1, the value centred.
            let c = (lo + hi) / 2.0;
            return Bins {
                lo: c - 1.125,
                width: 0.25,
                n: 9,
            };
        }
        let target = (2.0 * (v.len() as f64).sqrt().ceil()).clamp(6.0, 24.0);
        let width = nice_step((hi - lo) / target);
        let start = (lo / width).floor() * width;
        // Bins are [a, b); the maximum gets a bin even when it sits on an edge.
        let n = (((hi - start) / width).floor() as usize + 1).clamp(1, 400);
        Bins {
            lo: start,
            width,
            n,
        }
    }

    fn hi(&self) -> f64 {
        self.lo + self.width * self.n as f64
    }

    fn counts(&self, values: &[f64]) -> Vec<u32> {
        let mut c = vec![0u32; self.n];
        for v in values.iter().filter(|v| v.is_finite()) {
            let i = ((v - self.lo) / self.width).floor();
            let i = if i < 0.0 {
                0
            } else {
                (i as usize).min(self.n - 1)
            };
            c[i] += 1;
        }
        c
    }
}

fn normalise(spectrum: &[f64]) -> Vec<f64> {
    let clean: Vec<f64> = spectrum
        .iter()
        .map(|&v| if v.is_finite() && v > 0.0 { v } else { 0.0 })
        .collect();
    let total: f64 = clean.iter().sum();
    if total > 0.0 {
        clean.iter().map(|v| v / total).collect()
    } else {
        clean
    }
}

// ---------------------------------------------------------------------------
// Shared panels
// ---------------------------------------------------------------------------

/// One data set of a histogram panel.
struct HistSet<'a> {
    label: &'a str,
    values: Vec<f64>,
    colour: RGBColor,
}

/// Histogram panel: side-by-side bars per bin, a dashed line at each mean.
/// With one set the mean is written next to its line, otherwise in a legend.
fn hist_panel<DB: DrawingBackend>(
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
fn fmt_axis(v: f64) -> String {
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
fn spectrum_panel<DB: DrawingBackend>(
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
fn coil_bar_panel<DB: DrawingBackend>(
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
fn projection_chart<'a, DB: DrawingBackend>(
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
type Arrow2 = ((f64, f64), (f64, f64));

/// Draws arrows (pixel-sized) at data points.
fn draw_arrows<DB: DrawingBackend>(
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

fn unit(v: [f64; 3]) -> [f64; 3] {
    let n = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt();
    if n.is_finite() && n > 0.0 {
        [v[0] / n, v[1] / n, v[2] / n]
    } else {
        [0.0; 3]
    }
}

fn mm(p: [f64; 3]) -> [f64; 3] {
    [p[0] * 1e3, p[1] * 1e3, p[2] * 1e3]
}

fn is_finite3(p: &[f64; 3]) -> bool {
    p.iter().all(|v| v.is_finite())
}

fn diamond(r: i32) -> Vec<(i32, i32)> {
    vec![(0, -r), (r, 0), (0, r), (-r, 0), (0, -r)]
}

/// Markers of the figure-level legends.
#[derive(Clone, Copy)]
enum Mark {
    Dot(RGBColor),
    Cross(RGBColor),
    Diamond(RGBColor),
    Square(RGBColor),
    Arrow(RGBColor),
}

/// A centred row of legend entries.
fn legend_row<DB: DrawingBackend>(area: &Area<DB>, items: &[(Mark, &str)]) -> Result<()> {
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

// ---------------------------------------------------------------------------
// Figure 2
// ---------------------------------------------------------------------------

impl Figure for Fig2 {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(
            root,
            "Vector-spherical-harmonic models of the coil fields",
            22.0,
        )?;
        let (top, bottom) = root.split_vertically(root.dim_in_pixel().1 / 2);
        let (left, right) = bottom.split_horizontally(bottom.dim_in_pixel().0 * 11 / 20);
        spectrum_panel(
            &top,
            &format!("VSH spectrum of coil {}", self.coil),
            &self.spectrum,
            self.lmax,
            None,
        )?;
        let ncoils = self.nrmse.len();
        let mean_title = if ncoils == 1 {
            "Mean VSH spectrum (1 coil)".to_string()
        } else if ncoils > 0 {
            format!("Mean VSH spectrum over {ncoils} coils")
        } else {
            "Mean VSH spectrum over the coils".to_string()
        };
        spectrum_panel(&left, &mean_title, &self.mean_spectrum, self.lmax, None)?;
        let bars: Vec<(String, f64)> = self
            .nrmse
            .iter()
            .map(|(n, v)| (n.clone(), 100.0 * v))
            .collect();
        coil_bar_panel(
            &right,
            "Normalized RMS error of the fits",
            "nRMSE (%)",
            "%",
            &bars,
            Some(&self.coil),
            true,
        )
    }
}

// ---------------------------------------------------------------------------
// Figure 3
// ---------------------------------------------------------------------------

impl Figure for Fig3 {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(
            root,
            "Coil currents producing selected VSH components",
            22.0,
        )?;
        let rows = root.split_evenly((2, 1));
        for (row, ex) in rows.iter().zip([&self.homogeneous, &self.gradient]) {
            let (left, right) = row.split_horizontally(row.dim_in_pixel().0 * 9 / 20);
            let bars: Vec<(String, f64)> = ex
                .currents
                .iter()
                .enumerate()
                .map(|(i, a)| {
                    let name = self
                        .coils
                        .get(i)
                        .cloned()
                        .unwrap_or_else(|| format!("{}", i + 1));
                    (name, a * 1e3)
                })
                .collect();
            coil_bar_panel(
                &left,
                &format!("{}: coil currents", ex.name),
                "current (mA)",
                "mA",
                &bars,
                None,
                false,
            )?;
            spectrum_panel(
                &right,
                &format!("{}: spectrum of the field", ex.name),
                &ex.spectrum,
                self.lmax,
                Some(ex.wanted),
            )?;
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------
// Figure 4
// ---------------------------------------------------------------------------

struct Fig4<'a>(&'a [StageErrors], &'a str);

impl Figure for Fig4<'_> {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(root, self.1, 22.0)?;
        let stages = self.0;
        if stages.is_empty() {
            root.draw(&Text::new(
                "no stages",
                (
                    root.dim_in_pixel().0 as i32 / 2,
                    root.dim_in_pixel().1 as i32 / 2,
                ),
                font(20.0).pos(Pos::new(HPos::Center, VPos::Center)),
            ))
            .ctx("no-data note")?;
            return Ok(());
        }
        type Pick = fn(&StageErrors) -> &Vec<f64>;
        let rows: [(&str, &str, Pick); 3] = [
            ("gain error (%)", "%", |s| &s.gain_pct),
            ("orientation error (°)", "°", |s| &s.angle_deg),
            ("position error (mm)", "mm", |s| &s.position_mm),
        ];
        let (header, grid) = root.split_vertically(30);
        let columns = header.split_evenly((1, stages.len()));
        for (col, stage) in columns.iter().zip(stages) {
            let (w, h) = col.dim_in_pixel();
            col.draw(&Text::new(
                stage.stage.clone(),
                (w as i32 / 2, h as i32 / 2),
                bold(18.0).pos(Pos::new(HPos::Center, VPos::Center)),
            ))
            .ctx("stage title")?;
        }
        let cells = grid.split_evenly((3, stages.len()));
        for (r, (xlabel, unit, pick)) in rows.iter().enumerate() {
            let all: Vec<f64> = stages
                .iter()
                .flat_map(|s| pick(s).iter().copied())
                .collect();
            let bins = Bins::for_values(&all);
            for (c, stage) in stages.iter().enumerate() {
                hist_panel(
                    &cells[r * stages.len() + c],
                    None,
                    xlabel,
                    unit,
                    bins,
                    &[HistSet {
                        label: &stage.stage,
                        values: pick(stage).clone(),
                        colour: SET_COLOURS[r % SET_COLOURS.len()],
                    }],
                )?;
            }
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------
// Figure 5
// ---------------------------------------------------------------------------

impl Figure for Fig5 {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(root, "Calibrated OPM sensor geometry", 22.0)?;
        let (legend, root) = root.split_vertically(30);
        legend_row(
            &legend,
            &[
                (Mark::Dot(BLUE_C), "joint fit"),
                (Mark::Cross(GREEN_C), "channels fitted separately"),
                (Mark::Diamond(RED_C), "CAD model"),
                (Mark::Arrow(GREY_C), "sensitive axis"),
            ],
        )?;
        let clean = |chs: &[Channel3d]| -> Vec<([f64; 3], [f64; 3])> {
            chs.iter()
                .filter(|c| is_finite3(&c.position))
                .map(|c| (mm(c.position), unit(c.axis)))
                .collect()
        };
        let joint = clean(&self.joint);
        let separate = clean(&self.separate);
        let cad = clean(&self.cad);
        let all: Vec<[f64; 3]> = joint
            .iter()
            .chain(&separate)
            .chain(&cad)
            .map(|c| c.0)
            .collect();
        let cells = root.split_evenly((2, 2));
        let projections = [(0usize, 1usize), (0, 2), (1, 2)];
        let names = ["top view (x–y)", "x–z", "y–z"];
        for (cell, (axes, name)) in cells.iter().zip(projections.iter().zip(names)) {
            let area = titled(cell, &format!("Positions and orientations, {name}"), 18.0)?;
            let mut chart = projection_chart(&area, *axes, &all)?;
            if all.is_empty() {
                no_data(&area)?;
                continue;
            }
            let p2 = |p: &[f64; 3]| (p[axes.0], p[axes.1]);
            let arrows = |set: &[([f64; 3], [f64; 3])]| -> Vec<Arrow2> {
                set.iter().map(|(p, a)| (p2(p), p2(a))).collect()
            };
            draw_arrows(
                &mut chart,
                &arrows(&cad),
                26.0,
                RED_C.mix(0.6).stroke_width(1),
            )?;
            draw_arrows(
                &mut chart,
                &arrows(&separate),
                26.0,
                GREEN_C.stroke_width(1),
            )?;
            draw_arrows(&mut chart, &arrows(&joint), 26.0, BLUE_C.stroke_width(2))?;
            chart
                .draw_series(
                    joint
                        .iter()
                        .map(|(p, _)| Circle::new(p2(p), 4, BLUE_C.filled())),
                )
                .ctx("joint positions")?;
            chart
                .draw_series(
                    separate
                        .iter()
                        .map(|(p, _)| Cross::new(p2(p), 4, GREEN_C.stroke_width(2))),
                )
                .ctx("separate positions")?;
            chart
                .draw_series(cad.iter().map(|(p, _)| {
                    EmptyElement::at(p2(p)) + PathElement::new(diamond(7), RED_C.stroke_width(2))
                }))
                .ctx("CAD positions")?;
        }
        let bins = Bins::for_values(&self.cad_distance_mm);
        hist_panel(
            &cells[3],
            Some("Joint fit vs CAD: sensor position distance"),
            "distance (mm)",
            "mm",
            bins,
            &[HistSet {
                label: "joint vs CAD",
                values: self.cad_distance_mm.clone(),
                colour: BLUE_C,
            }],
        )
    }
}

// ---------------------------------------------------------------------------
// Figure 6
// ---------------------------------------------------------------------------

/// Viridis colour map, `t` in [0, 1].
fn viridis(t: f64) -> RGBColor {
    const STOPS: [(f64, f64, f64); 5] = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let x = t * (STOPS.len() - 1) as f64;
    let i = (x.floor() as usize).min(STOPS.len() - 2);
    let f = x - i as f64;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    let mix = |p: f64, q: f64| (p + (q - p) * f).round().clamp(0.0, 255.0) as u8;
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

fn distance_mm(a: [f64; 3], b: [f64; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    1e3 * (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

impl Figure for Fig6 {
    fn draw<DB: DrawingBackend>(&self, root: &Area<DB>) -> Result<()> {
        let root = titled(root, "Localization of the phantom dipoles", 22.0)?;
        let (legend, root) = root.split_vertically(30);
        legend_row(
            &legend,
            &[
                (Mark::Diamond(RED_C), "true position"),
                (Mark::Dot(GREY_C), "calibrated geometry"),
                (Mark::Square(GREY_C), "CAD geometry"),
                (Mark::Arrow(BLACK), "moment (calibrated)"),
                (Mark::Arrow(RED_C), "true moment"),
            ],
        )?;
        let errors = |est: &[Dipole3d]| -> Vec<f64> {
            est.iter()
                .zip(&self.truth)
                .map(|(e, t)| distance_mm(e.position, t.position))
                .collect()
        };
        let err_cal = errors(&self.calibrated);
        let err_cad = errors(&self.cad);
        let emax = min_max(&finite(err_cal.iter().chain(&err_cad).copied()))
            .map(|(_, hi)| hi)
            .filter(|hi| *hi > 0.0)
            .unwrap_or(1.0);
        let emax = nice_step(emax / 5.0) * (emax / nice_step(emax / 5.0)).ceil();
        let colour = |e: Option<&f64>| match e {
            Some(e) if e.is_finite() => viridis(e / emax),
            _ => GREY_C,
        };
        let all: Vec<[f64; 3]> = self
            .truth
            .iter()
            .chain(&self.calibrated)
            .chain(&self.cad)
            .map(|d| mm(d.position))
            .filter(is_finite3)
            .collect();

        let (h, _) = (root.dim_in_pixel().1, ());
        let (views, bottom) = root.split_vertically(h * 3 / 5);
        let w = views.dim_in_pixel().0;
        let (views, cbar) = views.split_horizontally(w.saturating_sub(120));
        let (top_view, side_view) = views.split_horizontally(w.saturating_sub(120) / 2);
        for (area, axes, name) in [
            (&top_view, (0usize, 1usize), "Top view (x–y)"),
            (&side_view, (0, 2), "Side view (x–z)"),
        ] {
            let area = titled(area, name, 18.0)?;
            let mut chart = projection_chart(&area, axes, &all)?;
            if all.is_empty() {
                no_data(&area)?;
                continue;
            }
            let p2 = |p: [f64; 3]| {
                let p = mm(p);
                (p[axes.0], p[axes.1])
            };
            let arrows = |set: &[Dipole3d]| -> Vec<Arrow2> {
                set.iter()
                    .filter(|d| is_finite3(&d.position))
                    .map(|d| {
                        let u = unit(d.moment);
                        (p2(d.position), (u[axes.0], u[axes.1]))
                    })
                    .collect()
            };
            draw_arrows(
                &mut chart,
                &arrows(&self.truth),
                30.0,
                RED_C.stroke_width(2),
            )?;
            draw_arrows(
                &mut chart,
                &arrows(&self.calibrated),
                30.0,
                BLACK.stroke_width(2),
            )?;
            chart
                .draw_series(
                    self.truth
                        .iter()
                        .filter(|d| is_finite3(&d.position))
                        .map(|d| {
                            EmptyElement::at(p2(d.position))
                                + PathElement::new(diamond(9), RED_C.stroke_width(2))
                        }),
                )
                .ctx("true positions")?;
            chart
                .draw_series(
                    self.cad
                        .iter()
                        .enumerate()
                        .filter(|(_, d)| is_finite3(&d.position))
                        .map(|(i, d)| {
                            let c = colour(err_cad.get(i));
                            EmptyElement::at(p2(d.position))
                                + Rectangle::new([(-5, -5), (5, 5)], c.filled())
                                + Rectangle::new([(-5, -5), (5, 5)], BLACK.stroke_width(1))
                        }),
                )
                .ctx("CAD-geometry estimates")?;
            chart
                .draw_series(
                    self.calibrated
                        .iter()
                        .enumerate()
                        .filter(|(_, d)| is_finite3(&d.position))
                        .map(|(i, d)| {
                            let c = colour(err_cal.get(i));
                            EmptyElement::at(p2(d.position))
                                + Circle::new((0, 0), 6, c.filled())
                                + Circle::new((0, 0), 6, BLACK.stroke_width(1))
                        }),
                )
                .ctx("calibrated estimates")?;
        }

        // Colour bar of the position error.
        let cbar = titled(&cbar, " ", 18.0)?;
        let mut chart = ChartBuilder::on(&cbar)
            .margin(MARGIN)
            .margin_left(14)
            .margin_right(10)
            .x_label_area_size(XLAB)
            .set_label_area_size(LabelAreaPosition::Right, 62)
            .build_cartesian_2d(0.0..1.0, 0.0..emax)
            .ctx("colour bar axes")?;
        chart
            .configure_mesh()
            .disable_mesh()
            .disable_x_axis()
            .y_labels(6)
            .y_label_formatter(&|v| fmt_axis(*v))
            .y_desc("position error (mm)")
            .label_style(font(15.0))
            .axis_desc_style(font(16.0))
            .draw()
            .ctx("colour bar mesh")?;
        let steps = 100;
        chart
            .draw_series((0..steps).map(|i| {
                let a = emax * i as f64 / steps as f64;
                let b = emax * (i + 1) as f64 / steps as f64;
                Rectangle::new([(0.0, a), (1.0, b)], viridis((a + b) / 2.0 / emax).filled())
            }))
            .ctx("colour bar")?;

        let bins = Bins::for_values(&finite(err_cal.iter().chain(&err_cad).copied()));
        hist_panel(
            &bottom,
            Some("Dipole position errors"),
            "position error (mm)",
            "mm",
            bins,
            &[
                HistSet {
                    label: "calibrated geometry",
                    values: err_cal,
                    colour: BLUE_C,
                },
                HistSet {
                    label: "CAD geometry",
                    values: err_cad,
                    colour: VERMILION_C,
                },
            ],
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degree_order_roundtrip() {
        let mut k = 0;
        for l in 1..=6usize {
            for m in -(l as i64)..=(l as i64) {
                assert_eq!(degree_order(k), (l, m));
                k += 1;
            }
        }
    }

    #[test]
    fn bins_handle_degenerate_data() {
        let b = Bins::for_values(&[]);
        assert!(b.n >= 1 && b.width > 0.0);
        let b = Bins::for_values(&[2.0, 2.0, 2.0]);
        assert_eq!(b.counts(&[2.0, 2.0, 2.0]).iter().sum::<u32>(), 3);
        let b = Bins::for_values(&[0.0]);
        assert!(b.lo < 0.0 && b.hi() > 0.0);
    }

    #[test]
    fn draws_every_figure_from_empty_and_degenerate_data() {
        let dir = std::env::temp_dir().join(format!("coilcal-figures-{}", std::process::id()));
        let empty = || Excitation {
            name: "none".into(),
            currents: vec![],
            spectrum: vec![],
            wanted: 3,
        };
        let f2 = Fig2 {
            coil: "c".into(),
            spectrum: vec![],
            mean_spectrum: vec![0.0, f64::NAN],
            lmax: 0,
            nrmse: vec![("c".into(), 0.01)],
        };
        let f3 = Fig3 {
            coils: vec![],
            homogeneous: empty(),
            gradient: Excitation {
                currents: vec![f64::INFINITY, 1.0],
                spectrum: vec![1.0],
                ..empty()
            },
            lmax: 2,
        };
        let stage = StageErrors {
            stage: "s".into(),
            gain_pct: vec![1.0; 4],
            angle_deg: vec![],
            position_mm: vec![0.0, f64::NAN],
        };
        let ch = || Channel3d {
            position: [0.01, 0.0, 0.0],
            axis: [0.0, 0.0, 0.0],
        };
        let f5 = Fig5 {
            joint: vec![ch()],
            separate: vec![],
            cad: vec![ch()],
            cad_distance_mm: vec![],
        };
        let d = || Dipole3d {
            position: [0.0; 3],
            moment: [0.0, 0.0, 1.0],
        };
        let f6 = Fig6 {
            truth: vec![d(), d()],
            calibrated: vec![d()],
            cad: vec![],
        };
        let tx = &mut Outputs::new();
        let mut files = fig2_models(tx, &dir, &f2).unwrap();
        files.extend(fig3_currents(tx, &dir, &f3).unwrap());
        let empty_stages = fig4_stages(tx, &dir.join("empty"), &[]).unwrap();
        assert!(empty_stages.iter().all(|f| !f.bytes.is_empty()));
        files.extend(fig4_stages(tx, &dir, &[stage]).unwrap());
        files.extend(fig5_sensors(tx, &dir, &f5).unwrap());
        files.extend(fig6_phantom(tx, &dir, &f6).unwrap());
        for f in &files {
            assert!(f.bytes.len() > 1000, "{}", f.path.display());
            assert!(!f.path.exists(), "staged, not yet written");
        }
        assert!(files[0].bytes.starts_with(b"\x89PNG"));
        std::mem::take(tx).commit().unwrap();
        for f in &files {
            assert_eq!(std::fs::read(&f.path).unwrap(), f.bytes);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn labels() {
        assert_eq!(pow10_label(&1e-3), "10⁻³");
        assert_eq!(pow10_label(&2e-3), "");
        assert_eq!(fmt_axis(0.30000000004), "0.3");
        assert_eq!(fmt_axis(-0.0), "0");
    }
}
