//! PNG line charts (Figure 2, training curves) with plotters' bitmap backend, encoded with
//! `png`. Text uses DejaVu Sans Mono embedded in the binary (Bitstream Vera licence, see
//! `assets/DejaVu.LICENSE`), so a machine without fonts still gets labelled plots; should the
//! font ever fail to load, the chart is drawn without text rather than not at all.

use std::path::Path;

use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::FontStyle;

const FONT: &[u8] = include_bytes!("../assets/DejaVuSansMono.ttf");
const FAMILY: &str = "sans-serif";

#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("drawing: {0}")]
    Draw(String),
    #[error("png: {0}")]
    Png(#[from] png::EncodingError),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}

/// One line of a chart.
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
}

/// A line chart: title, axis names, lines.
#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    /// Draw a marker at every point (for short curves such as Figure 2's five points).
    pub markers: bool,
}

/// The mean of `points` (in x order) over `bins` equal runs of consecutive points: a curve of
/// thousands of noisy updates becomes a readable trend. Curves with at most `bins` points
/// are returned as they are.
pub fn binned(points: &[(f64, f64)], bins: usize) -> Vec<(f64, f64)> {
    if points.len() <= bins.max(1) {
        return points.to_vec();
    }
    let per = points.len().div_ceil(bins.max(1));
    points
        .chunks(per)
        .map(|c| {
            let n = c.len() as f64;
            (c.iter().map(|p| p.0).sum::<f64>() / n, c.iter().map(|p| p.1).sum::<f64>() / n)
        })
        .collect()
}

/// Axis numbers without a wall of digits: 2500000 reads 2.5M.
fn short_number(v: &f64) -> String {
    let a = v.abs();
    if a >= 1e6 {
        format!("{:.1}M", v / 1e6)
    } else if a >= 1e4 {
        format!("{:.0}k", v / 1e3)
    } else if a >= 100.0 || *v == v.round() {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

fn draw_err<E: std::fmt::Debug>(e: E) -> PlotError {
    PlotError::Draw(format!("{e:?}"))
}

fn bounds(series: &[Series]) -> (f64, f64, f64, f64) {
    let pts = series.iter().flat_map(|s| s.points.iter()).filter(|(x, y)| x.is_finite() && y.is_finite());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for &(x, y) in pts {
        x0 = x0.min(x);
        x1 = x1.max(x);
        y0 = y0.min(y);
        y1 = y1.max(y);
    }
    if !x0.is_finite() {
        return (0.0, 1.0, 0.0, 1.0);
    }
    // A flat line or a single point still needs a non-empty range.
    let pad = |lo: f64, hi: f64| if hi > lo { (lo, hi) } else { (lo - 0.5, hi + 0.5) };
    let (x0, x1) = pad(x0, x1);
    let (y0, y1) = pad(y0, y1);
    let margin = 0.05 * (y1 - y0);
    (x0, x1, y0 - margin, y1 + margin)
}

/// Ticks for an x axis of whole numbers spanning at most 20 (Figure 2's gradient updates 0..4):
/// one label per integer, the range widened to whole numbers, where plotters would label 0.5
/// steps. None for any other axis.
fn integer_ticks(series: &[Series], x0: f64, x1: f64) -> Option<(f64, f64, usize)> {
    let whole = series.iter().flat_map(|s| &s.points).all(|p| !p.0.is_finite() || p.0 == p.0.round());
    let (lo, hi) = (x0.floor(), x1.ceil());
    (whole && hi - lo <= 20.0).then(|| (lo, hi, (hi - lo) as usize + 1))
}

/// An integer axis labels whole numbers only.
fn integer_label(v: &f64) -> String {
    if (v - v.round()).abs() < 1e-6 { format!("{v:.0}") } else { String::new() }
}

/// A corner of the plot area, for the legend.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Corner {
    UpperRight,
    UpperLeft,
    LowerRight,
    LowerLeft,
}

impl Corner {
    fn position(self) -> SeriesLabelPosition {
        match self {
            Corner::UpperRight => SeriesLabelPosition::UpperRight,
            Corner::UpperLeft => SeriesLabelPosition::UpperLeft,
            Corner::LowerRight => SeriesLabelPosition::LowerRight,
            Corner::LowerLeft => SeriesLabelPosition::LowerLeft,
        }
    }
}

/// The first corner whose legend box (`w` x `h`, fractions of the plot area) no curve passes
/// through, the lines between points sampled too; None if the curves cross every corner.
fn free_corner(series: &[Series], (x0, x1, y0, y1): (f64, f64, f64, f64), w: f64, h: f64) -> Option<Corner> {
    let mut samples = Vec::new();
    for s in series {
        let pts: Vec<(f64, f64)> = s.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
        let norm = |(x, y): (f64, f64)| ((x - x0) / (x1 - x0), (y - y0) / (y1 - y0));
        samples.extend(pts.iter().map(|&p| norm(p)));
        for pair in pts.windows(2) {
            let (a, b) = (norm(pair[0]), norm(pair[1]));
            samples.extend((1..20).map(|i| {
                let t = f64::from(i) / 20.0;
                (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1))
            }));
        }
    }
    let inside = |corner: Corner, (x, y): (f64, f64)| {
        let in_x = match corner {
            Corner::UpperRight | Corner::LowerRight => x >= 1.0 - w,
            Corner::UpperLeft | Corner::LowerLeft => x <= w,
        };
        let in_y = match corner {
            Corner::UpperRight | Corner::UpperLeft => y >= 1.0 - h,
            Corner::LowerRight | Corner::LowerLeft => y <= h,
        };
        in_x && in_y
    };
    [Corner::UpperRight, Corner::UpperLeft, Corner::LowerRight, Corner::LowerLeft]
        .into_iter()
        .find(|&c| !samples.iter().any(|&p| inside(c, p)))
}

/// Where the legend goes and the y range that leaves room for it: a corner no curve crosses,
/// else the upper right of a y range raised so that the top `h` of the plot is empty. Either
/// way the legend covers no curve.
fn legend_layout(series: &[Series], b: (f64, f64, f64, f64), w: f64, h: f64) -> (Corner, (f64, f64)) {
    match free_corner(series, b, w, h) {
        Some(c) => (c, (b.2, b.3)),
        None => {
            let h = h.min(0.6);
            (Corner::UpperRight, (b.2, b.2 + (b.3 - b.2) / (1.0 - h)))
        }
    }
}

/// Pixels around the plot area (margins, label areas, caption), for the legend's fractions.
const LEGEND_ROW_PX: f64 = 20.0;
const LEGEND_CHAR_PX: f64 = 8.5;

fn draw(buf: &mut [u8], size: (u32, u32), chart: &Chart, text: bool) -> Result<(), PlotError> {
    let root = BitMapBackend::with_buffer(buf, size).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (mut x0, mut x1, y0, y1) = bounds(&chart.series);
    let ticks = integer_ticks(&chart.series, x0, x1);
    if let Some((lo, hi, _)) = ticks {
        (x0, x1) = (lo, hi);
    }
    // The legend's size as fractions of the plot area (about size less 110 x 140 px of
    // margins, label areas and caption), with a little air.
    let area = ((f64::from(size.0) - 110.0).max(1.0), (f64::from(size.1) - 140.0).max(1.0));
    let longest = chart.series.iter().map(|s| s.label.chars().count()).max().unwrap_or(0) as f64;
    let legend_w = (longest * LEGEND_CHAR_PX + 50.0) / area.0 + 0.02;
    let legend_h = (chart.series.len() as f64 * LEGEND_ROW_PX + 15.0) / area.1 + 0.02;
    let (corner, (y0, y1)) = if text && !chart.series.is_empty() {
        legend_layout(&chart.series, (x0, x1, y0, y1), legend_w, legend_h)
    } else {
        (Corner::UpperRight, (y0, y1))
    };
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20).x_label_area_size(if text { 45 } else { 5 }).y_label_area_size(if text { 70 } else { 5 });
    if text {
        builder.caption(&chart.title, (FAMILY, 22));
    }
    let mut ctx = builder.build_cartesian_2d(x0..x1, y0..y1).map_err(draw_err)?;
    {
        let mut mesh = ctx.configure_mesh();
        if text {
            mesh.x_desc(chart.x_label.as_str())
                .y_desc(chart.y_label.as_str())
                .label_style((FAMILY, 14))
                .y_label_formatter(&short_number);
            match ticks {
                Some((_, _, n)) => mesh.x_labels(n).x_label_formatter(&integer_label),
                None => mesh.x_label_formatter(&short_number),
            };
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(draw_err)?;
    }
    for (i, s) in chart.series.iter().enumerate() {
        // One colour per line, and the line style cycling with it, so that lines stay apart
        // where colours are close (Palette99's later ones) or printed in grey.
        let color = Palette99::pick(i).to_rgba();
        let style = color.stroke_width(2);
        let points: Vec<(f64, f64)> =
            s.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
        let anno = match dash(i) {
            None => ctx.draw_series(LineSeries::new(points.clone(), style)).map_err(draw_err)?,
            Some((on, off)) => {
                ctx.draw_series(DashedLineSeries::new(points.clone(), on, off, style)).map_err(draw_err)?
            }
        };
        anno.label(s.label.as_str()).legend(move |(x, y)| match dash(i) {
            None => DashedPathElement::new(vec![(x, y), (x + 20, y)], 20, 0, style),
            Some((on, off)) => DashedPathElement::new(vec![(x, y), (x + 20, y)], on / 2, off / 2, style),
        });
        if chart.markers {
            ctx.draw_series(points.iter().map(|&p| Circle::new(p, 4, color.filled()))).map_err(draw_err)?;
        }
    }
    if text && !chart.series.is_empty() {
        ctx.configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FAMILY, 14))
            .position(corner.position())
            .draw()
            .map_err(draw_err)?;
    }
    root.present().map_err(draw_err)?;
    Ok(())
}

/// The dash (on, off pixels) of line `i`: solid, long dashes, short dashes, in turn.
fn dash(i: usize) -> Option<(i32, i32)> {
    [None, Some((12, 6)), Some((4, 4))][i % 3]
}

/// Renders `chart` to a PNG at `path` (written atomically). Returns whether text could be drawn.
pub fn write_png(path: &Path, chart: &Chart, size: (u32, u32)) -> Result<bool, PlotError> {
    let text = plotters::style::register_font(FAMILY, FontStyle::Normal, FONT).is_ok();
    let mut buf = vec![0u8; size.0 as usize * size.1 as usize * 3];
    draw(&mut buf, size, chart, text)?;
    let mut encoded = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut encoded, size.0, size.1);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut writer = enc.write_header()?;
        writer.write_image_data(&buf)?;
        writer.finish()?;
    }
    metahrl_core::fs::write_atomic(path, &encoded)?;
    Ok(text)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chart() -> Chart {
        Chart {
            title: "Figure 2".into(),
            x_label: "updates".into(),
            y_label: "reward".into(),
            series: vec![
                Series { label: "MAML".into(), points: (0..5).map(|i| (i as f64, 10.0 * i as f64)).collect() },
                Series { label: "flat".into(), points: vec![(0.0, 3.0)] },
            ],
            markers: true,
        }
    }

    #[test]
    fn binning_averages_runs_of_points_and_keeps_short_curves() {
        let short = vec![(0.0, 1.0), (1.0, 3.0)];
        assert_eq!(binned(&short, 5), short);
        let long: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, if i % 2 == 0 { 0.0 } else { 2.0 })).collect();
        assert_eq!(binned(&long, 5), vec![(0.5, 1.0), (2.5, 1.0), (4.5, 1.0), (6.5, 1.0), (8.5, 1.0)]);
        assert_eq!(binned(&long[..9], 3).len(), 3);
        assert_eq!(short_number(&2_500_000.0), "2.5M");
        assert_eq!(short_number(&40_000.0), "40k");
        assert_eq!(short_number(&-150.0), "-150");
        assert_eq!(short_number(&0.25), "0.25");
    }

    #[test]
    fn writes_a_decodable_png_with_and_without_text() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.png");
        assert!(write_png(&path, &chart(), (320, 240)).unwrap(), "the embedded font must load");
        let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&path).unwrap()));
        let mut reader = decoder.read_info().unwrap();
        let mut pixels = vec![0; reader.output_buffer_size().expect("a decoded header gives the frame size")];
        let info = reader.next_frame(&mut pixels).unwrap();
        assert_eq!((info.width, info.height), (320, 240));
        // Something other than the white background was drawn.
        assert!(pixels.iter().any(|&p| p < 200));
        // The no-text path draws too (a machine where the font cannot load).
        let mut buf = vec![0u8; 320 * 240 * 3];
        draw(&mut buf, (320, 240), &chart(), false).unwrap();
        assert!(buf.iter().any(|&p| p < 200));
    }

    fn line(points: &[(f64, f64)]) -> Series {
        Series { label: "l".into(), points: points.to_vec() }
    }

    /// Figure 2's x axis is gradient updates 0..4: one label per update, none between.
    #[test]
    fn update_counts_get_integer_ticks() {
        let c = chart();
        let (x0, x1, ..) = bounds(&c.series);
        assert_eq!(integer_ticks(&c.series, x0, x1), Some((0.0, 4.0, 5)));
        assert_eq!(integer_label(&2.0), "2");
        assert_eq!(integer_label(&2.5), "");
        // Env steps in the millions and fractional x values keep plotters' ticks.
        assert_eq!(integer_ticks(&[line(&[(0.0, 1.0), (2e6, 2.0)])], 0.0, 2e6), None);
        assert_eq!(integer_ticks(&[line(&[(0.0, 1.0), (0.5, 2.0)])], 0.0, 0.5), None);
    }

    /// The legend goes where no curve is; when every corner is crossed the y range grows so
    /// that the top band is empty, and the legend sits there.
    #[test]
    fn the_legend_covers_no_curve() {
        let b = (0.0, 10.0, 0.0, 10.0);
        // A rising line crosses the lower left and upper right corners.
        let rising = [line(&[(0.0, 0.0), (10.0, 10.0)])];
        assert_eq!(free_corner(&rising, b, 0.3, 0.2), Some(Corner::UpperLeft));
        // Only the segment between two far points enters the upper left: it is sampled.
        let falling = [line(&[(0.0, 10.0), (10.0, 0.0)]), line(&[(0.0, 0.0), (10.0, 10.0)])];
        assert_eq!(free_corner(&falling, b, 0.3, 0.2), None);
        let (corner, (lo, hi)) = legend_layout(&falling, b, 0.3, 0.2);
        assert_eq!(corner, Corner::UpperRight);
        assert_eq!(lo, 0.0);
        // The highest point (10) now sits at 80% of the plot height: below the legend's 20%.
        assert!(((10.0 - lo) / (hi - lo) - 0.8).abs() < 1e-9, "{hi}");
        // A free corner leaves the range alone.
        assert_eq!(legend_layout(&rising, b, 0.3, 0.2), (Corner::UpperLeft, (0.0, 10.0)));
    }

    #[test]
    fn lines_take_turns_in_style() {
        assert_eq!(dash(0), None);
        assert_ne!(dash(1), dash(2));
        assert!(dash(1).is_some() && dash(2).is_some());
        assert_eq!(dash(3), dash(0));
    }
}
