//! Line charts as PNG files (plotters on a bitmap, encoded by the `image` crate), with the font
//! SimWorld ships, so a fresh machine without fontconfig draws the same picture.

use std::path::Path;
use std::sync::Once;

use anyhow::Context;
use plotters::prelude::*;
use plotters::style::{register_font, FontStyle};

/// One line of a chart.
pub struct Series {
    pub label: String,
    pub points: Vec<(f64, f64)>,
    pub color: RGBColor,
}

/// What a chart shows.
pub struct Chart<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    pub series: Vec<Series>,
    /// An x axis of whole numbers (rounds): a tick and a marker at each, none between.
    pub integer_x: bool,
}

const SIZE: (u32, u32) = (960, 540);

fn fonts() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        // Registering a valid TTF cannot fail; a failure would only lose the labels.
        let _ = register_font(
            "sans-serif",
            FontStyle::Normal,
            sega_actors::emulator::sim::render::REGULAR_TTF,
        );
    });
}

fn bounds(series: &[Series]) -> ((f64, f64), (f64, f64)) {
    let pts = series.iter().flat_map(|s| s.points.iter().copied());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (x, y) in pts {
        (x0, x1, y0, y1) = (x0.min(x), x1.max(x), y0.min(y), y1.max(y));
    }
    if x0 > x1 {
        return ((0.0, 1.0), (0.0, 1.0));
    }
    let pad = ((y1 - y0) * 0.1).max(1e-6);
    ((x0, x1.max(x0 + 1e-6)), (0.0f64.min(y0 - pad), y1 + pad))
}

/// Draws `chart` into `path` (PNG).
pub fn line_chart(path: &Path, chart: &Chart) -> anyhow::Result<()> {
    fonts();
    let (w, h) = SIZE;
    let mut rgb = vec![0u8; (w * h * 3) as usize];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, SIZE).into_drawing_area();
        draw(&root, chart).map_err(|e| anyhow::anyhow!("drawing the chart: {e}"))?;
        root.present()
            .map_err(|e| anyhow::anyhow!("drawing the chart: {e}"))?;
    }
    let img = image::RgbImage::from_raw(w, h, rgb).context("a chart buffer of its size")?;
    img.save(path)
        .with_context(|| format!("writing {}", path.display()))
}

type Area<'a> = DrawingArea<BitMapBackend<'a>, plotters::coord::Shift>;

fn draw(root: &Area, chart: &Chart) -> Result<(), Box<dyn std::error::Error>> {
    root.fill(&WHITE)?;
    let ((x0, x1), (y0, y1)) = bounds(&chart.series);
    let mut ctx = ChartBuilder::on(root)
        .caption(chart.title, ("sans-serif", 24))
        .margin(16)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(x0..x1, y0..y1)?;
    let whole = |x: &f64| format!("{x:.0}");
    let mut mesh = ctx.configure_mesh();
    mesh.x_desc(chart.x_label)
        .y_desc(chart.y_label)
        .label_style(("sans-serif", 14));
    if chart.integer_x {
        mesh.x_labels((x1 - x0).round() as usize + 1)
            .x_label_formatter(&whole);
    }
    mesh.draw()?;
    for s in &chart.series {
        let color = s.color;
        ctx.draw_series(LineSeries::new(
            s.points.iter().copied(),
            color.stroke_width(2),
        ))?
        .label(s.label.as_str())
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color));
        if chart.integer_x {
            let dot = |p: (f64, f64)| Circle::new(p, 4, color.filled());
            ctx.draw_series(s.points.iter().copied().map(dot))?;
        }
    }
    ctx.configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font(("sans-serif", 14))
        .position(SeriesLabelPosition::LowerRight)
        .draw()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_chart_is_a_png_of_its_size_with_ink_on_it() {
        let path = std::env::temp_dir().join(format!("segactl-plot-{}.png", std::process::id()));
        let chart = Chart {
            title: "RSS over episodes",
            x_label: "episodes",
            y_label: "MB",
            series: vec![Series {
                label: "rss".into(),
                points: (0..50).map(|i| (i as f64, (i * i) as f64)).collect(),
                color: RED,
            }],
            integer_x: false,
        };
        line_chart(&path, &chart).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), SIZE);
        let red = img
            .pixels()
            .filter(|p| p[0] > 200 && p[1] < 60 && p[2] < 60)
            .count();
        let dark = img.pixels().filter(|p| p[0] < 80 && p[1] < 80).count();
        assert!(red > 500, "the line is drawn ({red} red pixels)");
        assert!(dark > 500, "axes and labels are drawn ({dark} dark pixels)");
        let _ = std::fs::remove_file(&path);
    }
}
