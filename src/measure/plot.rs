//! The accuracy plot: relative RMSE against time, log-log, one labelled point per rung, the
//! Pareto front as a line; drawn with plotters into PNG bytes and SVG text. Text uses the bundled
//! DejaVu Sans Mono (`assets/`, Bitstream Vera licence), never system fonts.

use super::accuracy::{Rung, pareto_front};
use plotters::coord::Shift;
use plotters::prelude::*;

static FONT: &[u8] = include_bytes!("../../assets/DejaVuSansMono.ttf");
const FAMILY: &str = "sans-serif";

/// Why a plot could not be drawn or encoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("plot: {0}")]
pub struct PlotError(String);

impl From<String> for PlotError {
    fn from(s: String) -> Self {
        PlotError(s)
    }
}

fn register_font() -> Result<(), String> {
    static REGISTERED: std::sync::OnceLock<Result<(), String>> = std::sync::OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font(FAMILY, plotters::style::FontStyle::Normal, FONT)
                .map_err(|_| "the bundled font is not a valid TrueType font".to_string())
        })
        .clone()
}

/// One series of points: the rungs compared with one reference.
pub struct Series<'a> {
    pub title: &'a str,
    pub rungs: &'a [Rung],
    pub against: usize,
}

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, caption: &str, series: &Series) -> Result<(), String> {
    let e = |x: DrawingAreaErrorKind<DB::ErrorType>| x.to_string();
    root.fill(&WHITE).map_err(e)?;
    let points: Vec<(usize, &Rung)> =
        series.rungs.iter().enumerate().filter(|(_, r)| r.against == series.against && r.seconds > 0.0 && r.error.rmse > 0.0).collect();
    if points.is_empty() {
        return Err("nothing to plot".into());
    }
    let (t0, t1) = points.iter().fold((f64::MAX, f64::MIN), |(a, b), (_, r)| (a.min(r.seconds), b.max(r.seconds)));
    let (e0, e1) = points.iter().fold((f64::MAX, f64::MIN), |(a, b), (_, r)| (a.min(r.error.rmse), b.max(r.error.rmse)));
    let mut chart = ChartBuilder::on(root)
        .caption(caption, (FAMILY, 24))
        .margin(20)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(((t0 / 2.0)..(t1 * 3.0)).log_scale(), ((e0 / 1.5)..(e1 * 1.5)).log_scale())
        .map_err(e)?;
    chart
        .configure_mesh()
        .x_desc("time to the image, s (log)")
        .y_desc("relative RMSE over hair pixels (log)")
        .axis_desc_style((FAMILY, 16))
        .label_style((FAMILY, 13))
        .x_label_formatter(&|v| format!("{v:.2}"))
        .y_label_formatter(&|v| format!("{:.1}%", 100.0 * v))
        .draw()
        .map_err(e)?;
    let front = pareto_front(series.rungs, series.against);
    chart
        .draw_series(LineSeries::new(front.iter().map(|&i| (series.rungs[i].seconds, series.rungs[i].error.rmse)), RED.stroke_width(2)))
        .map_err(e)?
        .label("Pareto front")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(2)));
    chart
        .draw_series(points.iter().map(|(i, r)| {
            let colour = if front.contains(i) { RED } else { BLUE };
            EmptyElement::at((r.seconds, r.error.rmse))
                + Circle::new((0, 0), 4, colour.filled())
                + Text::new(r.name.clone(), (6, -14), (FAMILY, 12).into_font())
        }))
        .map_err(e)?;
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .label_font((FAMILY, 13))
        .draw()
        .map_err(e)?;
    root.present().map_err(e)?;
    Ok(())
}

/// The plot as SVG text and as PNG bytes, `width` x `height` pixels.
pub fn error_vs_time(caption: &str, series: &Series, width: u32, height: u32) -> Result<(String, Vec<u8>), PlotError> {
    register_font()?;
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (width, height)).into_drawing_area();
        draw(&root, &format!("{caption}: {}", series.title), series)?;
    }
    let mut rgb = vec![0u8; width as usize * height as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut rgb, (width, height)).into_drawing_area();
        draw(&root, &format!("{caption}: {}", series.title), series)?;
    }
    let png = encode_rgb_png(&rgb, width, height)?;
    Ok((svg, png))
}

/// PNG bytes of an RGB8 image.
pub fn encode_rgb_png(rgb: &[u8], width: u32, height: u32) -> Result<Vec<u8>, PlotError> {
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png)
        .write_image(rgb, width, height, image::ExtendedColorType::Rgb8)
        .map_err(|e| PlotError(e.to_string()))?;
    Ok(png)
}

use image::ImageEncoder;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_plot_has_text_and_a_point_per_rung() {
        let rung = crate::measure::accuracy::test_rung;
        let rungs = vec![rung("first rung", 0.1, 0.2), rung("second rung", 1.0, 0.05), rung("third rung", 10.0, 0.1)];
        let (svg, png) = error_vs_time("test", &Series { title: "still", rungs: &rungs, against: 0 }, 640, 480).unwrap();
        // Each label as the whole content of a text element (plotters writes it on a line of
        // its own; names no other part of a plot has).
        for name in ["first rung", "second rung", "third rung", "Pareto front"] {
            assert!(svg.lines().any(|l| l.trim() == name), "{name} missing from the SVG:\n{svg}");
        }
        assert!(svg.contains("relative RMSE"), "axis label missing");
        assert_eq!(svg.matches("<circle").count(), 3, "one point per rung");
        let img = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!((img.width(), img.height()), (640, 480));
        // Not blank: dark text and axis pixels, and the red of the front.
        assert!(img.pixels().filter(|p| p[0] < 80 && p[1] < 80 && p[2] < 80).count() > 500);
        assert!(img.pixels().any(|p| p[0] > 200 && p[1] < 50 && p[2] < 50));
    }
}
