//! SVG plots for the benchmark report (plotters; SVG text needs no font files).

use anyhow::{anyhow, Result};
use plotters::prelude::*;
use std::path::Path;

/// A named series of (x, y) points.
pub type Series<'a> = (&'a str, Vec<(f64, f64)>);

const COLOURS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
];

fn range(vals: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) =
        vals.filter(|v| v.is_finite()).fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if lo.is_finite() {
        (lo, hi)
    } else {
        (0.0, 1.0)
    }
}

/// Line plot with markers; y starts at zero; x optionally logarithmic.
pub fn line_plot(path: &Path, title: &str, x_label: &str, series: &[Series], log_x: bool) -> Result<()> {
    let err = |e: String| anyhow!("plotting {}: {e}", path.display());
    let root = SVGBackend::new(path, (720, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let (x0, x1) = range(series.iter().flat_map(|s| s.1.iter().map(|p| p.0)));
    let (_, y1) = range(series.iter().flat_map(|s| s.1.iter().map(|p| p.1)));
    let y1 = if y1 > 0.0 { y1 * 1.1 } else { 1.0 };
    let mut builder = ChartBuilder::on(&root);
    builder.caption(title, ("sans-serif", 18)).margin(12).x_label_area_size(40).y_label_area_size(64);
    macro_rules! draw {
        ($chart:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_desc(x_label)
                .y_desc(series.first().map_or("", |s| s.0))
                .draw()
                .map_err(|e| err(e.to_string()))?;
            for (i, (name, pts)) in series.iter().enumerate() {
                let c = COLOURS[i % COLOURS.len()];
                chart
                    .draw_series(LineSeries::new(pts.iter().copied(), c.stroke_width(2)))
                    .map_err(|e| err(e.to_string()))?
                    .label(*name)
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], c.stroke_width(2)));
                chart
                    .draw_series(pts.iter().map(|&p| Circle::new(p, 3, c.filled())))
                    .map_err(|e| err(e.to_string()))?;
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.8))
                .border_style(BLACK)
                .draw()
                .map_err(|e| err(e.to_string()))?;
        }};
    }
    if log_x {
        draw!(builder.build_cartesian_2d((x0..x1 * 1.2).log_scale(), 0f64..y1).map_err(|e| err(e.to_string()))?);
    } else {
        let pad = (x1 - x0).max(1e-9) * 0.05;
        draw!(builder.build_cartesian_2d(x0 - pad..x1 + pad, 0f64..y1).map_err(|e| err(e.to_string()))?);
    }
    root.present().map_err(|e| err(e.to_string()))
}

/// Grouped bars: one group per category, one bar per series.
pub fn bar_plot(path: &Path, title: &str, categories: &[String], series: &[Series]) -> Result<()> {
    let err = |e: String| anyhow!("plotting {}: {e}", path.display());
    let root = SVGBackend::new(path, (720, 420)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    let (_, y1) = range(series.iter().flat_map(|s| s.1.iter().map(|p| p.1)));
    let n = categories.len().max(1);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(64)
        .build_cartesian_2d(0f64..n as f64, 0f64..(y1 * 1.15).max(1e-6))
        .map_err(|e| err(e.to_string()))?;
    let cats = categories.to_vec();
    chart
        .configure_mesh()
        .disable_x_mesh()
        .x_labels(n * 2 + 1)
        .x_label_formatter(&move |x| {
            let i = x.floor() as usize;
            if (x - x.floor() - 0.5).abs() < 1e-6 && i < cats.len() {
                cats[i].clone()
            } else {
                String::new()
            }
        })
        .y_desc("ms")
        .draw()
        .map_err(|e| err(e.to_string()))?;
    let k = series.len().max(1) as f64;
    for (si, (name, pts)) in series.iter().enumerate() {
        let c = COLOURS[si % COLOURS.len()];
        let w = 0.8 / k;
        chart
            .draw_series(pts.iter().map(|&(i, y)| {
                let x0 = i + 0.1 + w * si as f64;
                Rectangle::new([(x0, 0.0), (x0 + w * 0.95, y)], c.filled())
            }))
            .map_err(|e| err(e.to_string()))?
            .label(*name)
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 14, y + 5)], c.filled()));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()
        .map_err(|e| err(e.to_string()))?;
    root.present().map_err(|e| err(e.to_string()))
}
