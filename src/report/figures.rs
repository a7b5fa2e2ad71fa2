//! The report's figures, drawn with plotters on any backend: SVG text for the HTML page and
//! for `--figures DIR`, or PNG files. Text is laid out (and, in PNGs, rendered) with the
//! DejaVu font embedded in the binary, so no system font library is needed.

use std::ops::Range;
use std::path::Path;
use std::sync::OnceLock;

use anyhow::anyhow;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use nalgebra::Vector3;

use super::data::{Lie, Report};

pub(super) const AXIS_COLOURS: [RGBColor; 3] = [
    RGBColor(200, 40, 40),
    RGBColor(30, 150, 30),
    RGBColor(30, 70, 210),
];
const AXES: [&str; 3] = ["x", "y", "z"];
pub(super) const FONT: &str = "sans-serif";

/// How `--figures DIR` writes them.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Format {
    #[default]
    Svg,
    Png,
}

impl Format {
    pub fn extension(self) -> &'static str {
        match self {
            Format::Svg => "svg",
            Format::Png => "png",
        }
    }
}

/// One figure of the report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Figure {
    /// Every parameter's σ, as the error of a 1 g reading, against the number of equations.
    Uncertainty,
    /// Every parameter against the number of equations, with its ±1σ band.
    Convergence,
    /// Position residual of every slide, gravity residual of every rest.
    Residuals,
    /// What the calibration at T_ref misses at every rest against its temperature, per
    /// axis and face, with the thermal terms' curves (thermal calibrations only).
    Thermal,
    /// The motion segments over the raw stream.
    Segments,
    /// Raw and corrected error on the verify data, per axis.
    Verify,
}

type DrawResult<DB> = Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// The series' legend, boxed on a translucent white, as every figure draws it.
fn legend<'a, DB: DrawingBackend + 'a, X: Ranged, Y: Ranged>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
    font_size: u32,
) -> DrawResult<DB> {
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FONT, font_size))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
}

impl Figure {
    /// The figures the report's inputs allow, in page order.
    pub fn available(report: &Report) -> Vec<Figure> {
        let mut figures = Vec::new();
        if let Some(session) = &report.session {
            figures.extend([Figure::Uncertainty, Figure::Convergence, Figure::Residuals]);
            if session
                .thermal
                .as_ref()
                .is_some_and(|t| !t.points.is_empty())
            {
                figures.push(Figure::Thermal);
            }
            figures.push(Figure::Segments);
        }
        if report.verify.is_some() {
            figures.push(Figure::Verify);
        }
        figures
    }

    /// File stem and HTML id.
    pub fn name(self) -> &'static str {
        match self {
            Figure::Uncertainty => "uncertainty",
            Figure::Convergence => "convergence",
            Figure::Residuals => "residuals",
            Figure::Thermal => "thermal",
            Figure::Segments => "segments",
            Figure::Verify => "verify",
        }
    }

    /// The heading the page gives it.
    pub fn title(self) -> &'static str {
        match self {
            Figure::Uncertainty => "How the uncertainty shrank",
            Figure::Convergence => "Convergence of every parameter",
            Figure::Residuals => "Residuals of the slides and the rests",
            Figure::Thermal => "Bias and scale against temperature: data and fit",
            Figure::Segments => "The session as the detector saw it",
            Figure::Verify => "Error on the verify data",
        }
    }

    /// What to read in it, under it.
    pub fn caption(self, report: &Report) -> String {
        let against = if report.truth.is_some() {
            "the sensor's true value (from the truth file)"
        } else {
            "the final estimate (no truth file given)"
        };
        match self {
            Figure::Uncertainty => format!(
                "Each parameter's standard deviation, expressed as the error it causes in a 1 g \
                 reading (σ_T·g, σ_S·g², σ_b), on a log scale, after each equation in the order \
                 they arrived; the dashed line is the target precision of 1e-3 m/s². The shaded \
                 strips along the bottom say which kind of equation each was.{} {} parameters \
                 are estimated.",
                match max_delta_t(report) {
                    Some(dt) => format!(
                        " The thermal terms' σ are the error they cause in a 1 g reading at the \
                         edge of the temperature range, {dt:.1} °C from T_ref (σ_dT·g·ΔT, \
                         σ_db·ΔT, σ_d2b·ΔT²)."
                    ),
                    None => String::new(),
                },
                report.layout.len()
            ),
            Figure::Convergence => format!(
                "Each parameter minus {against}, with its ±1σ band, after each equation. The \
                 vertical scale is in units of the parameter's final σ (given above each panel, \
                 in the parameter's unit): linear within ±1σ, logarithmic beyond, so the \
                 prior's wide band and the final narrow one are both readable."
            ),
            Figure::Residuals => "Top: for every slide used (its axis and caliper distance \
                 below), the displacement its double integral misses through the final \
                 calibration, per axis, with ±2σ of its noise. Bottom: for every rest (the \
                 face up below), how far the calibrated magnitude is from g (a thermal \
                 calibration taken at the rest's temperature)."
                .into(),
            Figure::Thermal => thermal_caption(report),
            Figure::Segments => "The raw readings; shaded: the motions the detector found \
                 (slides and turns), numbered in order; unshaded: rests."
                .into(),
            Figure::Verify => "Raw and calibrated error against the known specific force, per \
                 axis; the legend gives each one's RMS over every sample."
                .into(),
        }
    }

    fn size(self, report: &Report) -> (u32, u32) {
        match self {
            Figure::Uncertainty => (1200, 520),
            Figure::Convergence => {
                let rows = report.layout.len().div_ceil(3) as u32;
                (1200, 60 + 260 * rows)
            }
            Figure::Residuals => (1200, 900),
            Figure::Thermal => (1200, 1200),
            Figure::Segments => (1200, 520),
            Figure::Verify => (1200, 900),
        }
    }

    pub fn svg(self, report: &Report) -> anyhow::Result<String> {
        register_font()?;
        let mut text = String::new();
        {
            let root = SVGBackend::with_string(&mut text, self.size(report)).into_drawing_area();
            self.draw(report, &root)
                .and_then(|()| root.present())
                .map_err(|e| anyhow!("cannot draw the {} figure: {e}", self.name()))?;
        }
        Ok(text)
    }

    pub fn png(self, report: &Report, path: &Path) -> anyhow::Result<()> {
        register_font()?;
        // plotters writes the PNG itself, by path: into a private directory of our own, then
        // to `path` as any other output is (atomically, never through a planted link).
        let private = tempfile::tempdir()
            .map_err(|e| anyhow!("{}: cannot make a temporary directory: {e}", path.display()))?;
        let drawn = private.path().join("figure.png");
        {
            let root = BitMapBackend::new(&drawn, self.size(report)).into_drawing_area();
            self.draw(report, &root)
                .and_then(|()| root.present())
                .map_err(|e| anyhow!("{}: cannot draw: {e}", path.display()))?;
        }
        let bytes =
            std::fs::read(&drawn).map_err(|e| anyhow!("{}: cannot draw: {e}", path.display()))?;
        crate::io::atomic::write(path, &bytes)
            .map_err(|e| anyhow!("{}: cannot write: {e}", path.display()))
    }

    fn draw<DB: DrawingBackend>(
        self,
        report: &Report,
        root: &DrawingArea<DB, Shift>,
    ) -> DrawResult<DB> {
        root.fill(&WHITE)?;
        match self {
            Figure::Uncertainty => uncertainty(report, root),
            Figure::Convergence => convergence(report, root),
            Figure::Residuals => residuals(report, root),
            Figure::Thermal => thermal(report, root),
            Figure::Segments => segments(report, root),
            Figure::Verify => verify(report, root),
        }
    }
}

/// Makes the embedded font the one plotters lays text out with (once per process).
pub(super) fn register_font() -> anyhow::Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let loaded = REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok()
    });
    match loaded {
        true => Ok(()),
        false => Err(anyhow!("the embedded DejaVu Sans font does not load")),
    }
}

/// Axis labels for `range`: as many decimals as the tick spacing needs, exponent form for
/// very small or large spans, and never a "-0".
fn ticks(range: &Range<f64>) -> impl Fn(&f64) -> String {
    let width = (range.end - range.start).abs().max(f64::MIN_POSITIVE);
    let magnitude = range.start.abs().max(range.end.abs());
    let step = width / 5.0;
    let scientific = magnitude < 1e-2 || magnitude >= 1e5;
    let decimals = (-(step.log10().floor()) as i32).clamp(0, 6) as usize;
    move |v: &f64| {
        if v.abs() < width * 1e-9 {
            return "0".into();
        }
        if scientific {
            format!("{v:.1e}")
        } else {
            format!("{v:.decimals$}")
        }
    }
}

/// Extends a range upward by `fraction` of its width: room for a legend above the data.
fn headroom(range: Range<f64>, fraction: f64) -> Range<f64> {
    let width = range.end - range.start;
    range.start..range.end + width * fraction
}

/// The unit of a parameter, from its name (`T_xy`, `S_xx`, `b_x`; the thermal terms
/// `dT_xx`, `db_x`, `d2b_x`).
pub(super) fn unit_of(name: &str) -> &'static str {
    match name.split('_').next().unwrap_or("") {
        "T" => "1",
        "S" => "1/(m/s²)",
        "dT" => "1/°C",
        "db" => "m/s²/°C",
        "d2b" => "m/s²/°C²",
        _ => "m/s²",
    }
}

const LABEL: u32 = 15;
const DESC: u32 = 16;

/// A range covering `values` with a little margin, never empty.
fn span(values: impl Iterator<Item = f64>) -> Range<f64> {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(v), hi.max(v))
        });
    if lo > hi {
        return -1.0..1.0;
    }
    let margin = ((hi - lo) * 0.05)
        .max(hi.abs().max(lo.abs()) * 1e-9)
        .max(1e-12);
    lo - margin..hi + margin
}

/// σ of every parameter as the error of a 1 g reading, log scale, with the kind of each
/// equation along the bottom.
fn uncertainty<DB: DrawingBackend>(
    report: &Report,
    root: &DrawingArea<DB, Shift>,
) -> DrawResult<DB> {
    use crate::calib::equations::RowKind;
    let Some(session) = &report.session else {
        return Ok(());
    };
    let g = report.calibration.g;
    let names = report.layout.names();
    let dt = max_delta_t(report).unwrap_or(1.0);
    let scale = |name: &str| match name.split('_').next().unwrap_or("") {
        "T" => g,
        "S" => g * g,
        "dT" => g * dt,
        "db" => dt,
        "d2b" => dt * dt,
        _ => 1.0,
    };
    let equations = session.history.len() - 1;
    let values = session.history.iter().flat_map(|s| {
        s.std
            .iter()
            .zip(&names)
            .map(|(v, n)| v * scale(n))
            .collect::<Vec<_>>()
    });
    let (lo, hi) = values.fold((f64::INFINITY, 0.0_f64), |(lo, hi), v| {
        (lo.min(v), hi.max(v))
    });
    let lo = lo.min(1e-3) / 2.0;
    let mut chart = ChartBuilder::on(root)
        .margin(12)
        .x_label_area_size(50)
        .y_label_area_size(90)
        .build_cartesian_2d(0.0..equations.max(1) as f64, (lo..hi * 30.0).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("equations used, in the order they arrived")
        .y_desc("σ as error of a 1 g reading, m/s²")
        .x_label_formatter(&|v| format!("{v:.0}"))
        .y_label_formatter(&|v| format!("{v:.0e}"))
        .label_style((FONT, LABEL))
        .axis_desc_style((FONT, DESC))
        .draw()?;
    // The kind of every equation, as strips along the bottom.
    let kinds = [
        (
            RowKind::Slide,
            "slide position rows",
            RGBColor(120, 120, 230),
        ),
        (
            RowKind::Velocity,
            "slide velocity rows",
            RGBColor(150, 210, 250),
        ),
        (RowKind::Pose, "declared-face rows", RGBColor(250, 190, 110)),
        (
            RowKind::Gravity,
            "gravity-magnitude rows",
            RGBColor(200, 200, 200),
        ),
    ];
    let strip = (lo, lo * 1.6);
    for (kind, label, colour) in kinds {
        if !session.row_kinds.contains(&kind) {
            continue;
        }
        chart
            .draw_series(
                session
                    .row_kinds
                    .iter()
                    .enumerate()
                    .filter(|(_, k)| **k == kind)
                    .map(|(i, _)| {
                        Rectangle::new(
                            [(i as f64, strip.0), ((i + 1) as f64, strip.1)],
                            colour.filled(),
                        )
                    }),
            )?
            .label(label)
            .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 16, y + 5)], colour.filled()));
    }
    let thermal_label = format!("thermal (× g·ΔT, ΔT, ΔT²; ΔT = {dt:.1} °C)");
    let groups = [
        ('T', "T (9 lines, × g)", AXIS_COLOURS[2]),
        ('S', "S (× g²)", AXIS_COLOURS[1]),
        ('b', "b", AXIS_COLOURS[0]),
        ('d', thermal_label.as_str(), THERMAL_COLOUR),
    ];
    for (group, label, colour) in groups {
        let mut first = true;
        for (i, name) in names.iter().enumerate() {
            if !name.starts_with(group) {
                continue;
            }
            let k = scale(name);
            let series = chart.draw_series(LineSeries::new(
                session
                    .history
                    .iter()
                    .enumerate()
                    .map(|(n, s)| (n as f64, s.std[i] * k)),
                ShapeStyle::from(&colour).stroke_width(2),
            ))?;
            if first {
                let label = if group == 'T' {
                    format!(
                        "T ({} lines, × g)",
                        names.iter().filter(|n| n.starts_with('T')).count()
                    )
                } else {
                    label.to_string()
                };
                series.label(label).legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2))
                });
                first = false;
            }
        }
    }
    chart
        .draw_series(DashedLineSeries::new(
            [(0.0, 1e-3), (equations.max(1) as f64, 1e-3)],
            8,
            5,
            BLACK.stroke_width(1),
        ))?
        .label("target 1e-3 m/s²")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK));
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperRight)
        .label_font((FONT, 14))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.9))
        .draw()
}

fn convergence<DB: DrawingBackend>(
    report: &Report,
    root: &DrawingArea<DB, Shift>,
) -> DrawResult<DB> {
    let Some(session) = &report.session else {
        return Ok(());
    };
    let names = report.layout.names();
    let panels = root.split_evenly((names.len().div_ceil(3), 3));
    let equations = session.history.len() - 1;
    let last = &session.history[equations];
    let truth = report.truth.as_ref().map(|m| report.layout.theta(m));
    for (i, (name, panel)) in names.iter().zip(&panels).enumerate() {
        // Against the truth where known, else the final estimate.
        let reference = truth.as_ref().map_or(last.theta[i], |t| t[i]);
        let band: Vec<(f64, f64, f64)> = session
            .history
            .iter()
            .enumerate()
            .map(|(n, s)| {
                let e = s.theta[i] - reference;
                (n as f64, e - s.std[i], e + s.std[i])
            })
            .collect();
        // A symmetric-log scale in units of the final σ: linear within ±1σ, logarithmic
        // beyond, so the prior's band and the final one are both readable.
        let unit_sigma = last.std[i].max(1e-300);
        let f = |v: f64| (v / unit_sigma).asinh();
        let extent = band
            .iter()
            .flat_map(|(_, lo, hi)| [f(*lo).abs(), f(*hi).abs()])
            .fold(2.0_f64, f64::max)
            * 1.05;
        let mut keys = vec![0.0];
        for k in [
            1.0, 3.0, 10.0, 30.0, 100.0, 300.0, 1e3, 3e3, 1e4, 3e4, 1e5, 1e6,
        ] {
            if f64::asinh(k) < extent {
                keys.extend([f64::asinh(k), -f64::asinh(k)]);
            }
        }
        // Every other key point when there are many, so the labels stay apart.
        if keys.len() > 11 {
            keys.retain(|v: &f64| {
                let k = v.abs().sinh().round();
                k == 0.0 || k.log10().fract().abs() < 1e-9
            });
        }
        let y = -extent..extent;
        let unit = unit_of(name);
        let against = if truth.is_some() { "truth" } else { "final" };
        let mut chart = ChartBuilder::on(panel)
            .caption(
                match unit {
                    "1" => format!("{name} − {against};  σ = {:.1e}", last.std[i]),
                    _ => format!("{name} − {against};  σ = {:.1e} {unit}", last.std[i]),
                },
                (FONT, 16),
            )
            .margin(8)
            .x_label_area_size(38)
            .y_label_area_size(30)
            .build_cartesian_2d(0.0..equations.max(1) as f64, y)?;
        chart
            .configure_mesh()
            .x_labels(5)
            .x_desc("equations")
            .y_desc("multiples of the final σ")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_labels(0)
            .disable_y_mesh()
            .label_style((FONT, 13))
            .axis_desc_style((FONT, 14))
            .draw()?;
        // The scale's own grid: 0, ±1σ, ±10σ, ... labelled inside the left edge.
        let x_end = equations.max(1) as f64;
        chart.draw_series(
            keys.iter()
                .map(|k| PathElement::new([(0.0, *k), (x_end, *k)], RGBColor(200, 200, 200))),
        )?;
        // Near zero the labels would touch on a tall scale: label 0 and the decades there.
        let crowded = extent > 5.0;
        let labelled = keys.iter().filter(|k| {
            let m = k.sinh().abs().round();
            !(crowded && (m == 1.0 || m == 3.0))
        });
        chart.draw_series(labelled.map(|k| {
            let sigmas = k.sinh();
            let label = if sigmas.abs() < 0.5 {
                "0".to_string()
            } else {
                format!("{sigmas:+.0}σ")
            };
            Text::new(
                label,
                (x_end * 0.01, *k),
                TextStyle::from((FONT, 12).into_font())
                    .color(&RGBColor(90, 90, 90))
                    .pos(Pos::new(HPos::Left, VPos::Bottom)),
            )
        }))?;
        let outline: Vec<(f64, f64)> = band
            .iter()
            .map(|(n, _, hi)| (*n, f(*hi)))
            .chain(band.iter().rev().map(|(n, lo, _)| (*n, f(*lo))))
            .collect();
        chart.draw_series([Polygon::new(outline, AXIS_COLOURS[2].mix(0.2))])?;
        chart.draw_series(LineSeries::new(
            [(0.0, 0.0), (equations.max(1) as f64, 0.0)],
            BLACK.stroke_width(1),
        ))?;
        chart.draw_series(LineSeries::new(
            band.iter().map(|(n, lo, hi)| (*n, f((lo + hi) / 2.0))),
            AXIS_COLOURS[2].stroke_width(2),
        ))?;
    }
    Ok(())
}

fn residuals<DB: DrawingBackend>(report: &Report, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
    let Some(session) = &report.session else {
        return Ok(());
    };
    let (top, bottom) = root.split_vertically(root.dim_in_pixel().1 * 11 / 20);
    let mm = |v: &Vector3<f64>| [v.x * 1e3, v.y * 1e3, v.z * 1e3];
    let slides_mm: Vec<[f64; 3]> = session.slides.iter().map(mm).collect();
    let sigma_mm: Vec<[f64; 3]> = session.slide_sigma.iter().map(mm).collect();
    let n = slides_mm.len().max(1);
    let y = span(
        slides_mm
            .iter()
            .zip(&sigma_mm)
            .flat_map(|(r, s)| (0..3).flat_map(move |a| [r[a] - 2.0 * s[a], r[a] + 2.0 * s[a]]))
            .chain([0.0]),
    );
    let y = headroom(y, 0.3);
    let labels = session.slide_labels.clone();
    let slide_label = move |v: &f64| {
        let i = v.round();
        if (v - i).abs() > 1e-6 || i < 1.0 {
            return String::new();
        }
        // `x +0.390` while they fit side by side, the axis alone beyond.
        match labels.get(i as usize - 1) {
            Some(label) if labels.len() <= 16 => label.trim_end_matches(" m").to_string(),
            Some(label) => label[..1].to_string(),
            None => format!("{}", i as usize),
        }
    };
    let mut chart = ChartBuilder::on(&top)
        .caption(
            "Slides: displacement residual d·u − (T·P + S·P2), with ±2σ",
            (FONT, 18),
        )
        .margin(10)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(0.5..n as f64 + 0.5, y.clone())?;
    chart
        .configure_mesh()
        .label_style((FONT, LABEL))
        .x_labels(n.min(40))
        .x_label_formatter(&slide_label)
        .disable_x_mesh()
        .x_desc(if session.slide_labels.is_empty() {
            "slide, in order (no references given)"
        } else {
            "slides in order: rail axis and caliper distance, m"
        })
        .y_desc("residual, mm")
        .y_label_formatter(&ticks(&y))
        .axis_desc_style((FONT, DESC))
        .draw()?;
    chart.draw_series(LineSeries::new(
        [(0.5, 0.0), (n as f64 + 0.5, 0.0)],
        BLACK.stroke_width(1),
    ))?;
    for axis in 0..3 {
        let colour = AXIS_COLOURS[axis];
        let dx = (axis as f64 - 1.0) * 0.18;
        chart.draw_series(
            slides_mm
                .iter()
                .zip(&sigma_mm)
                .enumerate()
                .map(|(i, (r, s))| {
                    ErrorBar::new_vertical(
                        (i + 1) as f64 + dx,
                        r[axis] - 2.0 * s[axis],
                        r[axis],
                        r[axis] + 2.0 * s[axis],
                        colour.stroke_width(1),
                        6,
                    )
                }),
        )?;
        chart
            .draw_series(
                slides_mm
                    .iter()
                    .enumerate()
                    .map(|(i, r)| Circle::new(((i + 1) as f64 + dx, r[axis]), 5, colour.filled())),
            )?
            .label(format!("{} axis", AXES[axis]))
            .legend(move |(x, y)| Circle::new((x + 8, y), 5, colour.filled()));
    }
    legend(&mut chart, 14)?;

    let rests: Vec<f64> = session.rests.iter().map(|r| r.residual * 1e3).collect();
    let faces: Vec<&str> = session.rests.iter().map(|r| r.face).collect();
    let count = rests.len().max(1);
    let y = span(rests.iter().copied().chain([0.0]));
    let face_label = move |v: &f64| {
        let i = v.round();
        if (v - i).abs() > 1e-6 || i < 1.0 {
            return String::new();
        }
        faces
            .get(i as usize - 1)
            .map_or(String::new(), |f| f.to_string())
    };
    let mut chart = ChartBuilder::on(&bottom)
        .caption("Rests: |T·Ē + S·(Ē∘Ē) + b| − g", (FONT, 18))
        .margin(10)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(0.5..count as f64 + 0.5, y.clone())?;
    chart
        .configure_mesh()
        .label_style((FONT, LABEL))
        .x_labels(count.min(60))
        .x_label_formatter(&face_label)
        .disable_x_mesh()
        .x_desc("rests in order: the face up")
        .y_desc("residual, mm/s²")
        .y_label_formatter(&ticks(&y))
        .axis_desc_style((FONT, DESC))
        .draw()?;
    chart.draw_series(LineSeries::new(
        [(0.5, 0.0), (count as f64 + 0.5, 0.0)],
        BLACK.stroke_width(1),
    ))?;
    chart.draw_series(
        rests
            .iter()
            .enumerate()
            .map(|(i, r)| Circle::new(((i + 1) as f64, *r), 5, BLACK.filled())),
    )?;
    Ok(())
}

fn segments<DB: DrawingBackend>(report: &Report, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
    let Some(session) = &report.session else {
        return Ok(());
    };
    let t = span(session.samples.iter().map(|r| r.t));
    // Room above the traces for the legend and the motions' numbers.
    let y = headroom(
        span(session.samples.iter().flat_map(|r| [r.a.x, r.a.y, r.a.z])),
        0.28,
    );
    let mut chart = ChartBuilder::on(root)
        .margin(10)
        .x_label_area_size(50)
        .y_label_area_size(80)
        .build_cartesian_2d(t.clone(), y.clone())?;
    chart
        .configure_mesh()
        .x_desc("time, s")
        .y_desc("reading, m/s²")
        .x_label_formatter(&ticks(&t))
        .y_label_formatter(&ticks(&y))
        .label_style((FONT, LABEL))
        .axis_desc_style((FONT, DESC))
        .draw()?;
    let shade = RGBColor(255, 170, 0);
    chart
        .draw_series(
            session
                .spans
                .iter()
                .filter(|s| s.motion)
                .map(|s| Rectangle::new([(s.t0, y.start), (s.t1, y.end)], shade.mix(0.3).filled())),
        )?
        .label("motion")
        .legend(move |(x, y)| {
            Rectangle::new([(x, y - 5), (x + 16, y + 5)], shade.mix(0.3).filled())
        });
    let top = y.end - (y.end - y.start) * 0.04;
    chart.draw_series(
        session
            .spans
            .iter()
            .filter(|s| s.motion)
            .enumerate()
            .map(|(i, s)| {
                Text::new(
                    format!("{}", i + 1),
                    ((s.t0 + s.t1) / 2.0, top),
                    TextStyle::from((FONT, 12).into_font()).pos(Pos::new(HPos::Center, VPos::Top)),
                )
            }),
    )?;
    for axis in 0..3 {
        let colour = AXIS_COLOURS[axis];
        chart
            .draw_series(LineSeries::new(
                session.samples.iter().map(|r| (r.t, r.a[axis])),
                colour.stroke_width(2),
            ))?
            .label(format!("E{}", AXES[axis]))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .position(SeriesLabelPosition::UpperLeft)
        .label_font((FONT, 14))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.9))
        .draw()?;
    Ok(())
}

type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// One sensor axis's panel of a figure with a panel per axis: captioned with the axis, its
/// mesh drawn, each range with its description.
fn axis_panel<'a, DB: DrawingBackend>(
    panel: &'a DrawingArea<DB, Shift>,
    axis: usize,
    (x, x_desc): (Range<f64>, &str),
    (y, y_desc): (Range<f64>, &str),
) -> Result<Chart<'a, DB>, DrawingAreaErrorKind<DB::ErrorType>> {
    let mut chart = ChartBuilder::on(panel)
        .caption(format!("axis {}", AXES[axis]), (FONT, 17))
        .margin(8)
        .x_label_area_size(45)
        .y_label_area_size(82)
        .build_cartesian_2d(x.clone(), y.clone())?;
    chart
        .configure_mesh()
        .x_desc(x_desc)
        .y_desc(y_desc)
        .x_label_formatter(&ticks(&x))
        .y_label_formatter(&ticks(&y))
        .label_style((FONT, 13))
        .axis_desc_style((FONT, 14))
        .draw()?;
    Ok(chart)
}

fn verify<DB: DrawingBackend>(report: &Report, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
    let Some(verify) = &report.verify else {
        return Ok(());
    };
    let t = span(verify.t.iter().copied());
    let metrics = [("raw", &verify.raw), ("calibrated", &verify.corrected)];
    for (axis, panel) in root.split_evenly((3, 1)).iter().enumerate() {
        let errors = verify.raw_error.iter().chain(&verify.corrected_error);
        let y = headroom(span(errors.map(|e| e[axis])), 0.45);
        let mut chart = axis_panel(panel, axis, (t.clone(), "time, s"), (y, "error, m/s²"))?;
        let series = [
            (&verify.raw_error, RGBColor(150, 150, 150)),
            (&verify.corrected_error, AXIS_COLOURS[axis]),
        ];
        for ((errors, colour), (label, m)) in series.into_iter().zip(metrics) {
            chart
                .draw_series(LineSeries::new(
                    verify.t.iter().zip(errors).map(|(t, e)| (*t, e[axis])),
                    colour.stroke_width(2),
                ))?
                .label(format!("{label}: RMS {:.2e} m/s²", m.mse[axis].sqrt()))
                .legend(move |(x, y)| {
                    PathElement::new([(x, y), (x + 20, y)], colour.stroke_width(2))
                });
        }
        legend(&mut chart, 14)?;
    }
    Ok(())
}

/// The colour of the thermal terms' lines in the uncertainty figure.
const THERMAL_COLOUR: RGBColor = RGBColor(150, 60, 170);

/// How far from `T_ref` the file's temperature range reaches, °C (1 °C when it names none),
/// for a thermal calibration.
fn max_delta_t(report: &Report) -> Option<f64> {
    let thermal = report.calibration.thermal.as_ref()?;
    Some(thermal.range.map_or(1.0, |[low, high]| {
        f64::max((low - thermal.t_ref).abs(), (high - thermal.t_ref).abs())
    }))
}

/// 1 mg, m/s² (of standard gravity, as datasheets count it).
const MG: f64 = crate::calib::model::STANDARD_GRAVITY / 1000.0;

/// A rest's face group in the thermal figure: its colour (the axis's own for level, where
/// the points are the axis's bias drift).
fn lie_colour(lie: Lie, axis: usize) -> RGBColor {
    match lie {
        Lie::Level => AXIS_COLOURS[axis],
        Lie::Up => RGBColor(40, 40, 40),
        Lie::Down => RGBColor(230, 140, 0),
    }
}

fn thermal_caption(report: &Report) -> String {
    let Some(drift) = report.session.as_ref().and_then(|s| s.thermal.as_ref()) else {
        return String::new();
    };
    let model = report.layout.thermal;
    let range = match drift.range {
        Some([low, high]) => format!(
            "shaded: the rest temperatures the estimate saw, {low:.1} to {high:.1} °C (beyond \
             them the terms extrapolate)"
        ),
        None => "the file names no temperature range".into(),
    };
    format!(
        "Every rest of the session with a temperature ({} of them), per sensor axis: what the \
         calibration at T_ref = {:.2} °C without its thermal terms misses there, g·up − \
         M_ref(Ē), in mg, against the rest's mean temperature. Where the rest leaves the axis \
         level (circles) that is the drift of its bias alone, b(ΔT) − b; where the axis points \
         up (triangles) or down (crosses) the drift of its scale adds ±g·dT·ΔT, so the three \
         fan out. The lines are what the fitted thermal terms ({model}) predict for the same \
         rests: points off their line are drift the model misses (level points that curve \
         away from a linear model's line ask for --thermal quadratic). Dashed: T_ref; {range}.",
        drift.points.len(),
        drift.t_ref,
    )
}

/// Per axis: each rest's miss of the calibration at `T_ref` against its temperature, by
/// face group, with the thermal terms' prediction as lines.
fn thermal<DB: DrawingBackend>(report: &Report, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
    let Some(drift) = report.session.as_ref().and_then(|s| s.thermal.as_ref()) else {
        return Ok(());
    };
    let x = span(drift.temps.iter().copied());
    for (axis, panel) in root.split_evenly((3, 1)).iter().enumerate() {
        let points = drift.points.iter().map(|p| p.miss[axis] / MG);
        let fit = drift.fit.iter().flat_map(|f| f[axis].map(|v| v / MG));
        let y = headroom(span(points.chain(fit).chain([0.0])), 0.55);
        let x_axis = (x.clone(), "rest temperature, °C");
        let mut chart = axis_panel(panel, axis, x_axis, (y.clone(), "g up − M_ref(Ē), mg"))?;
        if let Some([low, high]) = drift.range {
            let shade = RGBColor(160, 160, 160).mix(0.15);
            chart
                .draw_series([Rectangle::new(
                    [(low, y.start), (high, y.end)],
                    shade.filled(),
                )])?
                .label(format!("rest temperatures {low:.1}–{high:.1} °C"))
                .legend(move |(x, y)| {
                    Rectangle::new([(x, y - 5), (x + 20, y + 5)], shade.filled())
                });
        }
        chart
            .draw_series(DashedLineSeries::new(
                [(drift.t_ref, y.start), (drift.t_ref, y.end)],
                8,
                5,
                BLACK.stroke_width(1),
            ))?
            .label(format!("T_ref = {:.2} °C", drift.t_ref))
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK));
        chart.draw_series(LineSeries::new(
            [(x.start, 0.0), (x.end, 0.0)],
            RGBColor(150, 150, 150).stroke_width(1),
        ))?;
        let name = AXES[axis];
        for (k, lie) in Lie::ALL.into_iter().enumerate() {
            let colour = lie_colour(lie, axis);
            chart.draw_series(LineSeries::new(
                drift
                    .temps
                    .iter()
                    .zip(&drift.fit)
                    .map(|(t, f)| (*t, f[axis][k] / MG)),
                colour.stroke_width(2),
            ))?;
            let of_lie: Vec<(f64, f64)> = drift
                .points
                .iter()
                .filter(|p| Lie::of(&p.up, axis) == lie)
                .map(|p| (p.temp, p.miss[axis] / MG))
                .collect();
            let label = match lie {
                Lie::Level => format!("{name} level: bias drift"),
                Lie::Up => format!("{name} up: bias + g·scale drift"),
                Lie::Down => format!("{name} down: bias − g·scale drift"),
            };
            let label = format!("{label} ({} rests; line: fit)", of_lie.len());
            // Circles level, triangles up, crosses down; in the legend on the fit's line.
            let line = move |(x, y)| {
                EmptyElement::at((x, y))
                    + PathElement::new([(0, 0), (24, 0)], colour.stroke_width(2))
            };
            let at = of_lie.iter().copied();
            match lie {
                Lie::Level => chart
                    .draw_series(at.map(|p| Circle::new(p, 4, colour.filled())))?
                    .label(label)
                    .legend(move |c| line(c) + Circle::new((12, 0), 4, colour.filled())),
                Lie::Up => chart
                    .draw_series(at.map(|p| TriangleMarker::new(p, 6, colour.filled())))?
                    .label(label)
                    .legend(move |c| line(c) + TriangleMarker::new((12, 0), 6, colour.filled())),
                Lie::Down => chart
                    .draw_series(at.map(|p| Cross::new(p, 5, colour.stroke_width(2))))?
                    .label(label)
                    .legend(move |c| line(c) + Cross::new((12, 0), 5, colour.stroke_width(2))),
            };
        }
        legend(&mut chart, 14)?;
    }
    Ok(())
}
