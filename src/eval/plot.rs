//! PNG charts of the benchmark figures (plotters, bitmap backend, a TrueType font
//! read at run time): grouped bars per category and lines over a numeric axis.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

use super::EvalError;

/// Chart size, pixels.
pub const WIDTH: u32 = 1200;
pub const HEIGHT: u32 = 700;
/// Where the font is looked for when `UPOSE3D_FONT` is not set.
const FONT_CANDIDATES: [&str; 4] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
];
const FONT_FAMILY: &str = "sans-serif";
const TITLE_SIZE: u32 = 26;
const LABEL_SIZE: u32 = 18;
const PALETTE: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// One named series: a value (or none) per category / x.
pub struct Series {
    pub name: String,
    pub values: Vec<Option<f64>>,
}

/// Registers a TrueType font for the charts (once): `font`, else `UPOSE3D_FONT`,
/// else the first of the usual DejaVu / Liberation paths that exists.
pub fn init_font(font: Option<&Path>) -> Result<(), EvalError> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let candidates: Vec<PathBuf> = match (font, std::env::var_os("UPOSE3D_FONT")) {
                (Some(f), _) => vec![f.to_path_buf()],
                (None, Some(f)) => vec![PathBuf::from(f)],
                (None, None) => FONT_CANDIDATES.iter().map(PathBuf::from).collect(),
            };
            let path = candidates.iter().find(|p| p.is_file()).ok_or_else(|| {
                format!(
                    "no TrueType font for the charts (looked at {}); give --font or UPOSE3D_FONT",
                    candidates
                        .iter()
                        .map(|p| p.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                )
            })?;
            let bytes = std::fs::read(path).map_err(|e| format!("{}: {e}", path.display()))?;
            register_font(
                FONT_FAMILY,
                FontStyle::Normal,
                Box::leak(bytes.into_boxed_slice()),
            )
            .map_err(|_| format!("{}: not a usable TrueType font", path.display()))
        })
        .clone()
        .map_err(EvalError::Plot)
}

/// Draws a chart's series legend in its upper left corner.
macro_rules! legend {
    ($chart:expr) => {
        $chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperLeft)
            .label_font((FONT_FAMILY, LABEL_SIZE))
            .background_style(WHITE.mix(0.9))
            .border_style(BLACK)
            .draw()
            .map_err(plot_error)?
    };
}

fn plot_error(e: impl std::fmt::Display) -> EvalError {
    EvalError::Plot(e.to_string())
}

/// Draws into an RGB buffer and writes it as PNG.
fn render(
    path: &Path,
    draw: impl FnOnce(&DrawingArea<BitMapBackend, Shift>) -> Result<(), EvalError>,
) -> Result<(), EvalError> {
    let mut buffer = vec![0u8; (WIDTH * HEIGHT * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut buffer, (WIDTH, HEIGHT)).into_drawing_area();
        root.fill(&WHITE).map_err(plot_error)?;
        draw(&root)?;
        root.present().map_err(plot_error)?;
    }
    image::save_buffer(path, &buffer, WIDTH, HEIGHT, image::ExtendedColorType::Rgb8)
        .map_err(|e| EvalError::Plot(format!("{}: {e}", path.display())))
}

/// A chart with its title and the room of its axis labels.
fn chart_builder<'a, 'b>(
    root: &'a DrawingArea<BitMapBackend<'b>, Shift>,
    title: &str,
) -> ChartBuilder<'a, 'b, BitMapBackend<'b>> {
    let mut builder = ChartBuilder::on(root);
    builder
        .caption(title, (FONT_FAMILY, TITLE_SIZE))
        .margin(15)
        .x_label_area_size(55)
        .y_label_area_size(80);
    builder
}

fn value_range(series: &[Series], log: bool) -> (f64, f64) {
    let values: Vec<f64> = series
        .iter()
        .flat_map(|s| s.values.iter().flatten().copied())
        .filter(|v| v.is_finite() && (!log || *v > 0.0))
        .collect();
    let max = values
        .iter()
        .copied()
        .fold(f64::MIN, f64::max)
        .max(f64::MIN_POSITIVE);
    let min = values.iter().copied().fold(f64::MAX, f64::min);
    if log {
        (min.min(max) / 2.0, max * 2.0)
    } else {
        (0.0, max * 1.15)
    }
}

/// Grouped bars: one group per category, one bar per series.
pub fn bar_chart(
    path: &Path,
    title: &str,
    y_label: &str,
    categories: &[String],
    series: &[Series],
    log_y: bool,
) -> Result<(), EvalError> {
    let slots = series.len() as i32 + 1;
    let span = categories.len() as i32 * slots;
    let (low, high) = value_range(series, log_y);
    render(path, |root| {
        let mut builder = chart_builder(root, title);
        let label = |x: &i32| {
            let (c, s) = (x / slots, x % slots);
            if s == (slots - 1) / 2 {
                categories.get(c as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        macro_rules! draw_bars {
            ($chart:expr, $base:expr) => {{
                let mut chart = $chart;
                chart
                    .configure_mesh()
                    .disable_x_mesh()
                    .x_labels(span as usize + 1)
                    .x_label_formatter(&label)
                    .y_desc(y_label)
                    .label_style((FONT_FAMILY, LABEL_SIZE))
                    .draw()
                    .map_err(plot_error)?;
                for (s, one) in series.iter().enumerate() {
                    let color = PALETTE[s % PALETTE.len()];
                    let bars = one.values.iter().enumerate().filter_map(|(c, v)| {
                        let v = (*v)?;
                        let x = c as i32 * slots + s as i32;
                        Some(Rectangle::new(
                            [(x, $base), (x + 1, v.max($base))],
                            color.filled(),
                        ))
                    });
                    chart
                        .draw_series(bars)
                        .map_err(plot_error)?
                        .label(one.name.clone())
                        .legend(move |(x, y)| {
                            Rectangle::new([(x, y - 6), (x + 14, y + 6)], color.filled())
                        });
                }
                legend!(chart);
            }};
        }
        if log_y {
            let chart = builder
                .build_cartesian_2d(0..span, (low..high).log_scale())
                .map_err(plot_error)?;
            draw_bars!(chart, low);
        } else {
            let chart = builder
                .build_cartesian_2d(0..span, low..high)
                .map_err(plot_error)?;
            draw_bars!(chart, 0.0);
        }
        Ok(())
    })
}

/// Lines with markers over a numeric x axis.
pub fn line_chart(
    path: &Path,
    title: &str,
    x_label: &str,
    y_label: &str,
    xs: &[f64],
    series: &[Series],
    log_y: bool,
) -> Result<(), EvalError> {
    let (low, high) = value_range(series, log_y);
    let x_min = xs.iter().copied().fold(f64::MAX, f64::min);
    let x_max = xs.iter().copied().fold(f64::MIN, f64::max);
    let x_range = (x_min - 0.5)..(x_max + 0.5);
    render(path, |root| {
        let mut builder = chart_builder(root, title);
        macro_rules! draw_lines {
            ($chart:expr) => {{
                let mut chart = $chart;
                chart
                    .configure_mesh()
                    .x_label_formatter(&|x| format!("{x:.0}"))
                    .x_desc(x_label)
                    .y_desc(y_label)
                    .label_style((FONT_FAMILY, LABEL_SIZE))
                    .draw()
                    .map_err(plot_error)?;
                for (s, one) in series.iter().enumerate() {
                    let color = PALETTE[s % PALETTE.len()];
                    let points: Vec<(f64, f64)> = xs
                        .iter()
                        .zip(&one.values)
                        .filter_map(|(&x, v)| {
                            v.filter(|v| v.is_finite() && (!log_y || *v > 0.0))
                                .map(|v| (x, v))
                        })
                        .collect();
                    chart
                        .draw_series(LineSeries::new(points.clone(), color.stroke_width(3)))
                        .map_err(plot_error)?
                        .label(one.name.clone())
                        .legend(move |(x, y)| {
                            PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(3))
                        });
                    chart
                        .draw_series(
                            points
                                .into_iter()
                                .map(|p| Circle::new(p, 5, color.filled())),
                        )
                        .map_err(plot_error)?;
                }
                legend!(chart);
            }};
        }
        if log_y {
            draw_lines!(builder
                .build_cartesian_2d(x_range.clone(), (low..high).log_scale())
                .map_err(plot_error)?);
        } else {
            draw_lines!(builder
                .build_cartesian_2d(x_range.clone(), low..high)
                .map_err(plot_error)?);
        }
        Ok(())
    })
}
