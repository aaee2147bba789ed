//! `expressd plot`: each emotion's trajectories in the eigen-space, as the paper's figures 5 and
//! 6 show them: the three 2-D projections (c1-c2, c1-c3, c2-c3) side by side, one colour per
//! emotion, one line per take (so takes are never joined across a seam), with a legend.

use crate::error::{Error, Result};
use crate::model::Model;
use plotters::prelude::*;
use std::path::Path;

const COLOURS: [RGBColor; 8] = [
    RGBColor(214, 39, 40),
    RGBColor(31, 119, 180),
    RGBColor(44, 160, 44),
    RGBColor(255, 127, 14),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// Draws the model's trajectories to an SVG file.
pub fn plot_model(model: &Model, out: &Path) -> Result<()> {
    let svg = plot_svg(model)?;
    std::fs::write(out, svg).map_err(|e| Error::write(out, e))
}

/// The SVG text of the plot.
pub fn plot_svg(model: &Model) -> Result<String> {
    let mut svg = String::new();
    let dims = model.dims.min(3);
    let pairs: Vec<(usize, usize)> = match dims {
        1 => vec![(0, 0)],
        2 => vec![(0, 1)],
        _ => vec![(0, 1), (0, 2), (1, 2)],
    };
    let err = |e: String| Error::Other(format!("drawing the plot: {e}"));
    {
        let w = 460 * pairs.len() as u32;
        let root = SVGBackend::with_string(&mut svg, (w, 500)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(e.to_string()))?;
        let title = format!(
            "PIEES trajectories ({} dims, {:.1}% of PIEMS variance)",
            model.dims,
            100.0 * model.variance_explained
        );
        let root = root
            .titled(&title, ("sans-serif", 20))
            .map_err(|e| err(e.to_string()))?;
        let panels = root.split_evenly((1, pairs.len()));
        for (panel, &(a, b)) in panels.iter().zip(&pairs) {
            let range = |k: usize| {
                let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                for t in model.emotions.values().flat_map(|e| &e.takes) {
                    for c in &t.coords {
                        lo = lo.min(c[k]);
                        hi = hi.max(c[k]);
                    }
                }
                if !lo.is_finite() {
                    (-1.0, 1.0)
                } else {
                    let pad = 0.05 * (hi - lo).max(1e-6);
                    (lo - pad, hi + pad)
                }
            };
            let (x0, x1) = range(a);
            let (y0, y1) = if a == b { (0.0, 1.0) } else { range(b) };
            let mut chart = ChartBuilder::on(panel)
                .margin(12)
                .x_label_area_size(36)
                .y_label_area_size(48)
                .build_cartesian_2d(x0..x1, y0..y1)
                .map_err(|e| err(e.to_string()))?;
            chart
                .configure_mesh()
                .x_desc(format!("c{}", a + 1))
                .y_desc(if a == b {
                    "time".to_string()
                } else {
                    format!("c{}", b + 1)
                })
                .light_line_style(WHITE.mix(0.0))
                .draw()
                .map_err(|e| err(e.to_string()))?;
            for (i, (name, em)) in model.emotions.iter().enumerate() {
                let colour = COLOURS[i % COLOURS.len()];
                for (k, t) in em.takes.iter().enumerate() {
                    let n = t.coords.len().max(1) as f64;
                    let pts = t
                        .coords
                        .iter()
                        .enumerate()
                        .map(|(f, c)| (c[a], if a == b { f as f64 / n } else { c[b] }));
                    let series = chart
                        .draw_series(LineSeries::new(pts, colour.mix(0.7).stroke_width(1)))
                        .map_err(|e| err(e.to_string()))?;
                    if k == 0 {
                        series
                            .label(format!("{name} ({} takes)", em.takes.len()))
                            .legend(move |(x, y)| {
                                PathElement::new(vec![(x, y), (x + 18, y)], colour.stroke_width(3))
                            });
                    }
                }
            }
            chart
                .configure_series_labels()
                .background_style(WHITE.mix(0.85))
                .border_style(BLACK)
                .position(SeriesLabelPosition::UpperRight)
                .draw()
                .map_err(|e| err(e.to_string()))?;
        }
        root.present().map_err(|e| err(e.to_string()))?;
    }
    Ok(svg)
}
