//! The report's noise section, from an ALLAN.json (`calflow report --allan`): the log-log
//! Allan deviation of every axis with its ±1σ bars and the fitted white-noise and
//! random-walk lines, and the figures in a table.

use std::fmt::Write as _;

use anyhow::anyhow;
use plotters::prelude::*;

use super::figures::{register_font, AXIS_COLOURS, FONT};
use crate::io::allan_file::AllanFile;

const SIZE: (u32, u32) = (1200, 620);

/// The figure as SVG text.
pub fn svg(allan: &AllanFile) -> anyhow::Result<String> {
    register_font()?;
    let mut text = String::new();
    {
        let root = SVGBackend::with_string(&mut text, SIZE).into_drawing_area();
        draw(allan, &root)
            .and_then(|()| root.present())
            .map_err(|e| anyhow!("cannot draw the Allan deviation figure: {e}"))?;
    }
    Ok(text)
}

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

fn draw<DB: DrawingBackend>(
    allan: &AllanFile,
    root: &DrawingArea<DB, plotters::coord::Shift>,
) -> DrawResult<DB> {
    root.fill(&WHITE)?;
    let points = &allan.curve.points;
    let (Some(first), Some(last)) = (points.first(), points.last()) else {
        return Ok(());
    };
    let taus = first.tau..last.tau * 1.2;
    let values = points.iter().flat_map(|p| p.adev).filter(|v| *v > 0.0);
    let (lo, hi) = values.fold((f64::INFINITY, 0.0f64), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    if !(lo > 0.0 && hi.is_finite()) {
        return Ok(());
    }
    let mut chart = ChartBuilder::on(root)
        .margin(10)
        .x_label_area_size(45)
        .y_label_area_size(90)
        .build_cartesian_2d(taus.clone().log_scale(), (lo / 2.0..hi * 2.0).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("averaging time τ, s")
        .y_desc("Allan deviation, m/s²")
        .y_labels(12)
        .x_label_formatter(&|v| format!("{v:.0e}"))
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 14))
        .draw()?;
    let line_taus: Vec<f64> = (0..=60)
        .map(|i| taus.start * (taus.end / taus.start).powf(i as f64 / 60.0))
        .collect();
    for (axis, (name, figures)) in allan.axes.iter().enumerate() {
        let colour = AXIS_COLOURS[axis];
        chart
            .draw_series(LineSeries::new(
                points.iter().map(|p| (p.tau, p.adev[axis])),
                colour.stroke_width(2),
            ))?
            .label(format!("{name}: measured, ±1σ"))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
        chart.draw_series(points.iter().map(|p| {
            let v = p.adev[axis];
            ErrorBar::new_vertical(
                p.tau,
                v * (1.0 - p.error).max(0.05),
                v,
                v * (1.0 + p.error),
                colour,
                4,
            )
        }))?;
        let lines = [
            figures.noise_density.map(|n| (n.value, -0.5, 1.0)),
            figures.random_walk.map(|k| (k.value, 0.5, 3.0)),
        ];
        for (value, slope, at) in lines.into_iter().flatten() {
            chart.draw_series(DashedLineSeries::new(
                line_taus
                    .iter()
                    .map(|&tau| (tau, value * (tau / at).powf(slope))),
                6,
                4,
                colour.mix(0.6).stroke_width(1),
            ))?;
        }
    }
    // one legend entry for the dashed lines of every axis
    chart
        .draw_series(std::iter::empty::<PathElement<(f64, f64)>>())?
        .label("dashed: fitted N/√τ and K·√(τ/3)")
        .legend(|(x, y)| {
            let dash = |from: i32| PathElement::new([(from, 0), (from + 6, 0)], BLACK.mix(0.6));
            EmptyElement::at((x, y)) + dash(0) + dash(12)
        });
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FONT, 14))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
}

/// The page's section: the figure, the figures' table and what to read in them.
pub fn section(allan: &AllanFile, svg: &str) -> String {
    let mut out = String::new();
    let _ = write!(
        out,
        "<section id=\"allan\" class=\"figure\">\n<h2>Noise: Allan deviation</h2>\n{svg}\n\
         <p>The overlapping Allan deviation of the static recording ({:.0} s at {:.2} Hz) per \
         axis, with ±1σ bars; dashed: the fitted white-noise line N/√τ (slope −1/2, read at \
         τ = 1 s) and random-walk line K·√(τ/3) (slope +1/2, read at τ = 3 s). The bias \
         instability is the curve's minimum over 0.664. For the random walk: {}.</p>\n\
         <table id=\"noise\"><tr><th class=\"name\">axis</th><th>N, m/s²/√Hz</th>\
         <th>B, m/s²</th><th>at τ, s</th><th>K, m/s³/√Hz</th></tr>\n",
        allan.duration,
        allan.rate,
        allan.walk_progress()
    );
    let figure = |f: Option<crate::noise::Figure>| match f {
        Some(f) => format!("{:.3e} ± {:.1e}", f.value, f.std),
        None => "not seen".into(),
    };
    for (name, axis) in allan.axes.iter() {
        let (b, tau) = match axis.bias_instability {
            Some(b) => (
                format!("{:.3e} ± {:.1e}", b.value, b.std),
                format!("{:.3}", b.tau),
            ),
            None => ("not seen".into(), "–".into()),
        };
        let _ = writeln!(
            out,
            "<tr><td class=\"name\">{name}</td><td>{}</td><td>{b}</td><td>{tau}</td><td>{}</td></tr>",
            figure(axis.noise_density),
            figure(axis.random_walk)
        );
    }
    out.push_str("</table>\n</section>\n");
    out
}

/// `page` with `section` placed last, before the page's footer.
pub fn insert(page: &mut String, section: &str) {
    let at = page
        .rfind("<p><small>made by calflow")
        .or_else(|| page.rfind("</body>"))
        .unwrap_or(page.len());
    page.insert_str(at, section);
}
