//! Report figures after Iivanainen et al. (Sensors 2022), Figures 2–6.
//!
//! Every function takes plain data, writes `NAME.png` and `NAME.svg` into
//! `dir` (created if missing) and returns the two paths. Empty data, a single
//! value and non-finite numbers are tolerated: such values are skipped and
//! degenerate ranges are widened.
//!
//! One file per figure (its data, its drawing function and its layout); this module holds the
//! rendering machinery and the numeric helpers, `panels` the panels several figures share.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use coilcal::io::Outputs;

use anyhow::{anyhow, Context, Result};
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

mod design;
mod excitations;
mod lag;
mod models;
mod panels;
mod phantom;
mod selfcal;
mod sensors;
mod stages;
mod track;
pub use design::{design_map, DesignMap};
pub use excitations::{fig3_currents, Excitation, Fig3};
pub use lag::{lag_figure, LagChannel, LagFig};
pub use models::{fig2_models, Fig2};
pub use phantom::{fig6_phantom, phantom_as, Dipole3d, Fig6};
pub use selfcal::{selfcal_figure, SelfCalFig};
pub use sensors::{fig5_sensors, Channel3d, Fig5};
pub use stages::{error_histograms, fig4_stages, StageErrors};
pub use track::{track_figure, TrackFig};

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

#[cfg(test)]
mod tests {
    use super::panels::fmt_axis;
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
