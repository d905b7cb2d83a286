//! PNG line charts (Figure 2, training curves) with plotters' bitmap backend, encoded with
//! `png`. Text uses DejaVu Sans Mono embedded in the binary (Bitstream Vera licence, see
//! `assets/DejaVu.LICENSE`), so a machine without fonts still gets labelled plots; should the
//! font ever fail to load, the chart is drawn without text rather than not at all.

use std::path::Path;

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

fn draw(buf: &mut [u8], size: (u32, u32), chart: &Chart, text: bool) -> Result<(), PlotError> {
    let root = BitMapBackend::with_buffer(buf, size).into_drawing_area();
    root.fill(&WHITE).map_err(draw_err)?;
    let (x0, x1, y0, y1) = bounds(&chart.series);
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
                .x_label_formatter(&short_number)
                .y_label_formatter(&short_number);
        } else {
            mesh.x_labels(0).y_labels(0);
        }
        mesh.draw().map_err(draw_err)?;
    }
    for (i, s) in chart.series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        let points: Vec<(f64, f64)> =
            s.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
        ctx.draw_series(LineSeries::new(points.clone(), color.stroke_width(2)))
            .map_err(draw_err)?
            .label(s.label.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
        if chart.markers {
            ctx.draw_series(points.iter().map(|&p| Circle::new(p, 4, color.filled()))).map_err(draw_err)?;
        }
    }
    if text && !chart.series.is_empty() {
        ctx.configure_series_labels()
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK)
            .label_font((FAMILY, 14))
            .position(SeriesLabelPosition::LowerRight)
            .draw()
            .map_err(draw_err)?;
    }
    root.present().map_err(draw_err)?;
    Ok(())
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
        let mut pixels = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut pixels).unwrap();
        assert_eq!((info.width, info.height), (320, 240));
        // Something other than the white background was drawn.
        assert!(pixels.iter().any(|&p| p < 200));
        // The no-text path draws too (a machine where the font cannot load).
        let mut buf = vec![0u8; 320 * 240 * 3];
        draw(&mut buf, (320, 240), &chart(), false).unwrap();
        assert!(buf.iter().any(|&p| p < 200));
    }
}
