//! SVG plots for the benchmark report (plotters; SVG text needs no font files). Axes are
//! labelled with quantities and units, log axes tick at powers of ten, and every plot is
//! footed with the run's date and machine so a picture copied elsewhere still says where
//! it came from.

use anyhow::{anyhow, Result};
use plotters::prelude::*;
use std::path::Path;

/// A named series of (x, y) points.
pub type Series<'a> = (&'a str, Vec<(f64, f64)>);

/// What a plot shows and where it came from.
pub struct Frame<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    /// Date, machine and commit of the run, drawn under the plot.
    pub footer: &'a str,
}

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

fn superscript(n: i32) -> String {
    const DIGITS: [char; 10] = ['⁰', '¹', '²', '³', '⁴', '⁵', '⁶', '⁷', '⁸', '⁹'];
    let mut s = if n < 0 { "⁻".to_string() } else { String::new() };
    for c in n.unsigned_abs().to_string().chars() {
        s.push(DIGITS[c as usize - '0' as usize]);
    }
    s
}

/// A tick value as people write it: powers of ten as 10ⁿ on log axes, otherwise short
/// numbers with k / M suffixes and no trailing ".0".
pub fn tick(v: f64, log: bool) -> String {
    if log && v > 0.0 {
        let e = v.log10();
        if (e - e.round()).abs() < 1e-6 {
            return format!("10{}", superscript(e.round() as i32));
        }
    }
    let a = v.abs();
    let (x, suffix) = if a >= 1e6 {
        (v / 1e6, "M")
    } else if a >= 1e4 {
        (v / 1e3, "k")
    } else {
        (v, "")
    };
    let s = if x == x.round() {
        format!("{x:.0}")
    } else if x.abs() >= 10.0 {
        format!("{x:.1}")
    } else {
        format!("{x:.2}")
    };
    let s = if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_string() } else { s };
    format!("{s}{suffix}")
}

fn footer(root: &DrawingArea<SVGBackend, plotters::coord::Shift>, text: &str) -> Result<(), String> {
    let (_, h) = root.dim_in_pixel();
    root.draw(&Text::new(
        text.to_string(),
        (12, h as i32 - 16),
        ("sans-serif", 11).into_font().color(&RGBColor(90, 90, 90)),
    ))
    .map_err(|e| e.to_string())
}

/// Line plot with markers; y starts at zero; x optionally logarithmic (ticks at 10ⁿ).
pub fn line_plot(path: &Path, frame: &Frame, series: &[Series], log_x: bool) -> Result<()> {
    let err = |e: String| anyhow!("plotting {}: {e}", path.display());
    let root = SVGBackend::new(path, (720, 440)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    footer(&root, frame.footer).map_err(err)?;
    let area = root.margin(0, 22, 0, 0);
    let (x0, x1) = range(series.iter().flat_map(|s| s.1.iter().map(|p| p.0)));
    let (_, y1) = range(series.iter().flat_map(|s| s.1.iter().map(|p| p.1)));
    let y1 = if y1 > 0.0 { y1 * 1.1 } else { 1.0 };
    let mut builder = ChartBuilder::on(&area);
    builder.caption(frame.title, ("sans-serif", 18)).margin(12).x_label_area_size(44).y_label_area_size(72);
    macro_rules! draw {
        ($chart:expr) => {{
            let mut chart = $chart;
            chart
                .configure_mesh()
                .x_desc(frame.x_label)
                .y_desc(frame.y_label)
                .x_label_formatter(&|x| tick(*x, log_x))
                .y_label_formatter(&|y| tick(*y, false))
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
        // Whole decades, so the ticks land on powers of ten.
        let lo = 10f64.powf(x0.max(f64::MIN_POSITIVE).log10().floor());
        let hi = 10f64.powf(x1.max(lo * 10.0).log10().ceil());
        draw!(builder.build_cartesian_2d((lo..hi).log_scale(), 0f64..y1).map_err(|e| err(e.to_string()))?);
    } else {
        let pad = (x1 - x0).max(1e-9) * 0.05;
        draw!(builder.build_cartesian_2d(x0 - pad..x1 + pad, 0f64..y1).map_err(|e| err(e.to_string()))?);
    }
    root.present().map_err(|e| err(e.to_string()))
}

/// Grouped bars: one group per category, one bar per series, each bar labelled with its
/// value.
pub fn bar_plot(path: &Path, frame: &Frame, categories: &[String], series: &[Series]) -> Result<()> {
    let err = |e: String| anyhow!("plotting {}: {e}", path.display());
    let root = SVGBackend::new(path, (720, 440)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
    footer(&root, frame.footer).map_err(err)?;
    let area = root.margin(0, 22, 0, 0);
    let (_, y1) = range(series.iter().flat_map(|s| s.1.iter().map(|p| p.1)));
    let n = categories.len().max(1);
    let mut chart = ChartBuilder::on(&area)
        .caption(frame.title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(44)
        .y_label_area_size(72)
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
        .y_label_formatter(&|y| tick(*y, false))
        .x_desc(frame.x_label)
        .y_desc(frame.y_label)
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
        chart
            .draw_series(pts.iter().map(|&(i, y)| {
                let x0 = i + 0.1 + w * si as f64;
                Text::new(tick(y, false), (x0, y), ("sans-serif", 11).into_font())
            }))
            .map_err(|e| err(e.to_string()))?;
    }
    if series.len() > 1 {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(e.to_string()))?;
    }
    root.present().map_err(|e| err(e.to_string()))
}

#[cfg(test)]
mod tests {
    use super::tick;

    #[test]
    fn ticks_read_like_numbers() {
        assert_eq!(tick(10_000_000.0, true), "10⁷");
        assert_eq!(tick(1e4, true), "10⁴");
        assert_eq!(tick(0.01, true), "10⁻²");
        assert_eq!(tick(3e4, true), "30k");
        assert_eq!(tick(10_000_000.0, false), "10M");
        assert_eq!(tick(1_250_000.0, false), "1.25M");
        assert_eq!(tick(2.0, false), "2");
        assert_eq!(tick(2.5, false), "2.5");
        assert_eq!(tick(0.126, false), "0.13");
        assert_eq!(tick(12.26, false), "12.3");
    }
}
