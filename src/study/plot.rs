//! A study's figure as SVG (pure; `plotters`): error against point count,
//! log-log, one line per estimator, the Cramér-Rao bound dashed.

use super::{Figure, Line};
use plotters::prelude::*;

const COLORS: [RGBColor; 6] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
];

fn finite_positive(l: &Line) -> impl Iterator<Item = (f64, f64)> + '_ {
    l.points.iter().copied().filter(|(x, y)| x.is_finite() && y.is_finite() && *x > 0.0 && *y > 0.0)
}

/// The SVG text of `fig`.
#[must_use]
pub fn svg(fig: &Figure) -> String {
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (760, 460)).into_drawing_area();
        let _ = root.fill(&WHITE);
        let all: Vec<(f64, f64)> = fig.lines.iter().flat_map(finite_positive).collect();
        if all.is_empty() {
            return format!(
                "<svg xmlns=\"http://www.w3.org/2000/svg\"><text x=\"10\" y=\"20\">{}: no data</text></svg>",
                fig.title
            );
        }
        let (x0, x1) = all.iter().fold((f64::MAX, f64::MIN), |(a, b), (x, _)| (a.min(*x), b.max(*x)));
        let (y0, y1) = all.iter().fold((f64::MAX, f64::MIN), |(a, b), (_, y)| (a.min(*y), b.max(*y)));
        let Ok(mut chart) = ChartBuilder::on(&root)
            .caption(&fig.title, ("sans-serif", 16))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(64)
            .build_cartesian_2d((x0 * 0.9..x1 * 1.1).log_scale(), (y0 * 0.8..y1 * 1.25).log_scale())
        else {
            return String::new();
        };
        let _ = chart
            .configure_mesh()
            .x_desc(&fig.x_label)
            .y_desc(&fig.y_label)
            .y_label_formatter(&|y| format!("{y:.3}"))
            .x_label_formatter(&|x| format!("{x:.0}"))
            .draw();
        for (k, line) in fig.lines.iter().enumerate() {
            let color = COLORS[k % COLORS.len()];
            let pts: Vec<(f64, f64)> = finite_positive(line).collect();
            let style = color.stroke_width(2);
            let legend = move |(x, y): (i32, i32)| PathElement::new(vec![(x, y), (x + 18, y)], color);
            if line.dashed {
                if let Ok(s) = chart.draw_series(DashedLineSeries::new(pts.clone(), 6, 4, style)) {
                    s.label(&line.name).legend(legend);
                }
            } else {
                if let Ok(s) = chart.draw_series(LineSeries::new(pts.clone(), style)) {
                    s.label(&line.name).legend(legend);
                }
                let _ = chart.draw_series(pts.iter().map(|p| Circle::new(*p, 2, color.filled())));
            }
        }
        let _ = chart.configure_series_labels().background_style(WHITE.mix(0.85)).border_style(BLACK).draw();
        let _ = root.present();
    }
    out
}
