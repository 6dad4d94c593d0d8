//! Figures: a grid of panels, each with one or more series drawn as the
//! across-seed median with a min–max band, written as SVG and as PNG.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

use super::data::Band;
use super::ReportError;

/// The font every label is drawn with (embedded: no system fonts needed).
const FONT: &str = "sans-serif";

/// Registers the embedded font (once) for every plotters drawing.
pub(crate) fn register_font() {
    static DONE: OnceLock<()> = OnceLock::new();
    DONE.get_or_init(|| {
        // DejaVu Sans is a valid TrueType font: registration cannot fail.
        let _ = plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular());
    });
}

/// One series of a panel.
#[derive(Clone, Debug)]
pub(crate) struct Series {
    /// Legend label (empty: no legend).
    pub label: String,
    /// Its points.
    pub band: Band,
}

/// One panel.
#[derive(Clone, Debug)]
pub(crate) struct Panel {
    /// Panel title.
    pub title: String,
    /// Its series.
    pub series: Vec<Series>,
}

/// A figure: panels on a grid with shared axis labels.
#[derive(Clone, Debug)]
pub(crate) struct Figure {
    /// File stem (`nmi_vs_generation`).
    pub stem: String,
    /// Title over the grid.
    pub title: String,
    /// x-axis label.
    pub x_label: String,
    /// y-axis label.
    pub y_label: String,
    /// Fixed y range (None: from the data).
    pub y_range: Option<(f64, f64)>,
    /// The panels.
    pub panels: Vec<Panel>,
}

/// Above this many points a curve is drawn 1 pixel wide: plotters' bitmap
/// backend strokes wider polylines as polygons whose corners at sharp
/// zigzags (noisy curves of several hundred generations) shoot far past
/// the data, above a panel's top.
const DENSE_POINTS: usize = 300;
const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(23, 190, 207),
];

/// A tick label: `1.5M`, `200k`, `40`, `0.25`. A tick that rounds to zero
/// has no sign (`0.00`, not `-0.00`): plotters places ticks at sums of
/// floats, so the one at zero can be a tiny negative number.
fn short_number(x: f64) -> String {
    let label = tick_label(x);
    match label.strip_prefix('-') {
        Some(rest) if rest.chars().all(|c| c == '0' || c == '.') => rest.to_string(),
        _ => label,
    }
}

fn tick_label(x: f64) -> String {
    let a = x.abs();
    if a >= 1e6 {
        format!("{:.1}M", x / 1e6)
    } else if a >= 1e4 {
        format!("{:.0}k", x / 1e3)
    } else if a >= 1e3 {
        format!("{:.1}k", x / 1e3)
    } else if a == a.round() {
        format!("{x:.0}")
    } else {
        format!("{x:.2}")
    }
}

fn ranges(fig: &Figure, panel: &Panel) -> ((f64, f64), (f64, f64)) {
    let xs = panel.series.iter().flat_map(|s| s.band.x.iter().copied());
    let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    let (x0, x1) = if x0.is_finite() && x1 > x0 {
        (x0, x1)
    } else {
        (0.0, 1.0)
    };
    let y = fig.y_range.unwrap_or_else(|| {
        let ys = panel
            .series
            .iter()
            .flat_map(|s| s.band.min.iter().chain(&s.band.max).copied());
        let (lo, hi) = ys.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), y| {
            (a.min(y), b.max(y))
        });
        if !lo.is_finite() {
            (0.0, 1.0)
        } else if hi - lo < 1e-9 {
            (lo - 0.5, hi + 0.5)
        } else {
            let pad = 0.05 * (hi - lo);
            (lo - pad, hi + pad)
        }
    });
    ((x0, x1), y)
}

fn draw<DB: DrawingBackend>(root: DrawingArea<DB, Shift>, fig: &Figure) -> Result<(), String> {
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| e.to_string();
    root.fill(&WHITE).map_err(e)?;
    // Long titles in a narrow figure get a smaller font rather than clipped.
    let width = root.dim_in_pixel().0 as f64;
    let size = (20.0f64).min(1.7 * width / fig.title.chars().count().max(1) as f64);
    let root = root.titled(&fig.title, (FONT, size)).map_err(e)?;
    let cols = grid_cols(fig.panels.len());
    let rows = fig.panels.len().div_ceil(cols).max(1);
    let areas = root.split_evenly((rows, cols));
    for (area, panel) in areas.iter().zip(&fig.panels) {
        let ((x0, x1), (y0, y1)) = ranges(fig, panel);
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.title, (FONT, 16))
            .margin(10)
            .x_label_area_size(44)
            .y_label_area_size(58)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc(&fig.x_label)
            .y_desc(&fig.y_label)
            .x_labels(5)
            .y_labels(6)
            .x_label_formatter(&|x| short_number(*x))
            .y_label_formatter(&|y| short_number(*y))
            .label_style((FONT, 12))
            .axis_desc_style((FONT, 13))
            .max_light_lines(1)
            .light_line_style(RGBColor(242, 242, 242))
            .bold_line_style(RGBColor(220, 220, 220))
            .draw()
            .map_err(e)?;
        for (k, s) in panel.series.iter().enumerate() {
            let color = COLORS[k % COLORS.len()];
            let b = &s.band;
            if b.x.is_empty() {
                continue;
            }
            let mut outline: Vec<(f64, f64)> =
                b.x.iter().copied().zip(b.max.iter().copied()).collect();
            outline.extend(b.x.iter().copied().zip(b.min.iter().copied()).rev());
            chart
                .draw_series(std::iter::once(Polygon::new(
                    outline,
                    color.mix(0.18).filled(),
                )))
                .map_err(e)?;
            let width = if b.x.len() > DENSE_POINTS { 1 } else { 2 };
            let line = chart
                .draw_series(LineSeries::new(
                    b.x.iter().copied().zip(b.median.iter().copied()),
                    color.stroke_width(width),
                ))
                .map_err(e)?;
            if !s.label.is_empty() {
                line.label(&s.label).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2))
                });
            }
        }
        if panel.series.iter().any(|s| !s.label.is_empty()) {
            chart
                .configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .label_font((FONT, 12))
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(200, 200, 200))
                .draw()
                .map_err(e)?;
        }
    }
    root.present().map_err(e)
}

fn grid_cols(panels: usize) -> usize {
    match panels {
        0..=1 => 1,
        2 | 4 => 2,
        3 | 5 | 6 | 9 => 3,
        _ => 4,
    }
}

/// Pixel size of a figure.
fn size(fig: &Figure) -> (u32, u32) {
    let cols = grid_cols(fig.panels.len()) as u32;
    let rows = fig.panels.len().div_ceil(cols as usize).max(1) as u32;
    ((cols * 440).max(880), rows * 320 + 40)
}

/// Writes `DIR/STEM.svg` and `DIR/STEM.png`; returns both paths.
pub(crate) fn write_figure(dir: &Path, fig: &Figure) -> Result<(PathBuf, PathBuf), ReportError> {
    register_font();
    let dims = size(fig);
    let svg = dir.join(format!("{}.svg", fig.stem));
    let png = dir.join(format!("{}.png", fig.stem));
    draw(SVGBackend::new(&svg, dims).into_drawing_area(), fig)
        .map_err(|m| ReportError::write(&svg, m))?;
    draw(BitMapBackend::new(&png, dims).into_drawing_area(), fig)
        .map_err(|m| ReportError::write(&png, m))?;
    Ok((svg, png))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The topmost pixel row holding the first series' blue, in a PNG-backend
    /// drawing of three panels (a report's narrow ones) over y in [0, 1],
    /// each with `median` as its curve.
    fn topmost_blue_row(median: Vec<f64>) -> usize {
        register_font();
        let n = median.len();
        let fig = Figure {
            stem: "t".into(),
            title: "t".into(),
            x_label: "x".into(),
            y_label: "y".into(),
            y_range: Some((0.0, 1.0)),
            panels: vec![
                Panel {
                    title: "p".into(),
                    series: vec![Series {
                        label: String::new(),
                        band: Band {
                            x: (0..n).map(|i| i as f64).collect(),
                            min: median.clone(),
                            max: median.clone(),
                            median,
                        },
                    }],
                };
                3
            ],
        };
        let (w, h) = size(&fig);
        let mut buf = vec![0u8; (w * h * 3) as usize];
        draw(
            BitMapBackend::with_buffer(&mut buf, (w, h)).into_drawing_area(),
            &fig,
        )
        .unwrap();
        buf.chunks_exact(3 * w as usize)
            .position(|row| {
                row.chunks_exact(3)
                    .any(|p| i32::from(p[2]) - i32::from(p[0]) > 60)
            })
            .expect("the curve is drawn")
    }

    #[test]
    fn a_dense_zigzag_stays_inside_its_range() {
        // A flat curve at the top of the range marks the panel's top.
        let top = topmost_blue_row(vec![1.0; 600]);
        // 600 generations of a noisy NMI curve: flat runs at 0.5 (points
        // that fall on the same pixel) broken by jumps to 1 and to 0.
        let zigzag = topmost_blue_row(
            (0..600u64)
                .map(|i| match (i * 7919 + 13) % 11 {
                    0 | 1 => 1.0,
                    2 => 0.0,
                    _ => 0.5,
                })
                .collect(),
        );
        assert!(
            zigzag + 2 >= top,
            "the zigzag reaches row {zigzag}, the range's top is row {top}"
        );
    }

    #[test]
    fn tick_labels_are_short_and_zero_has_no_sign() {
        assert_eq!(short_number(1.5e6), "1.5M");
        assert_eq!(short_number(2e5), "200k");
        assert_eq!(short_number(2500.0), "2.5k");
        assert_eq!(short_number(40.0), "40");
        assert_eq!(short_number(0.25), "0.25");
        assert_eq!(short_number(-0.1), "-0.10");
        assert_eq!(short_number(-1e-17), "0.00");
        assert_eq!(short_number(-0.0), "0");
    }
}
