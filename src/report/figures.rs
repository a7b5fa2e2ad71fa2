//! The report's figures, drawn with plotters on any backend: SVG text for the HTML page and
//! for `--figures DIR`, or PNG files. Text is laid out (and, in PNGs, rendered) with the
//! DejaVu font embedded in the binary, so no system font library is needed.

use std::ops::Range;
use std::path::Path;
use std::sync::OnceLock;

use anyhow::anyhow;
use plotters::coord::Shift;
use plotters::prelude::*;

use super::data::Report;

const AXIS_COLOURS: [RGBColor; 3] = [
    RGBColor(200, 40, 40),
    RGBColor(30, 150, 30),
    RGBColor(30, 70, 210),
];
const AXES: [&str; 3] = ["x", "y", "z"];
const FONT: &str = "sans-serif";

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
    /// Every parameter against the number of equations, with its ±1σ band.
    Convergence,
    /// Position residual of every slide, gravity residual of every rest.
    Residuals,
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
        .label_font((FONT, font_size))
        .border_style(BLACK)
        .background_style(WHITE.mix(0.8))
        .draw()
}

impl Figure {
    /// The figures the report's inputs allow, in page order.
    pub fn available(report: &Report) -> Vec<Figure> {
        let mut figures = Vec::new();
        if report.session.is_some() {
            figures.extend([Figure::Convergence, Figure::Residuals, Figure::Segments]);
        }
        if report.verify.is_some() {
            figures.push(Figure::Verify);
        }
        figures
    }

    /// File stem and HTML id.
    pub fn name(self) -> &'static str {
        match self {
            Figure::Convergence => "convergence",
            Figure::Residuals => "residuals",
            Figure::Segments => "segments",
            Figure::Verify => "verify",
        }
    }

    fn size(self, report: &Report) -> (u32, u32) {
        match self {
            Figure::Convergence => {
                let rows = report.kind.len().div_ceil(3) as u32;
                (1200, 60 + 200 * rows)
            }
            Figure::Residuals => (1200, 700),
            Figure::Segments => (1200, 450),
            Figure::Verify => (1200, 800),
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
            Figure::Convergence => convergence(report, root),
            Figure::Residuals => residuals(report, root),
            Figure::Segments => segments(report, root),
            Figure::Verify => verify(report, root),
        }
    }
}

/// Makes the embedded font the one plotters lays text out with (once per process).
fn register_font() -> anyhow::Result<()> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let loaded = REGISTERED.get_or_init(|| {
        plotters::style::register_font(FONT, FontStyle::Normal, dejavu::sans::regular()).is_ok()
    });
    match loaded {
        true => Ok(()),
        false => Err(anyhow!("the embedded DejaVu Sans font does not load")),
    }
}

/// An axis label: fixed for values near 1, exponent form for small ones.
fn tick(v: &f64) -> String {
    match v.abs() {
        // Rounding residue of a value that is zero.
        a if a < 1e-12 => "0".into(),
        a if a < 1e-2 => format!("{v:.2e}"),
        _ => format!("{v:.4}"),
    }
}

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

fn convergence<DB: DrawingBackend>(
    report: &Report,
    root: &DrawingArea<DB, Shift>,
) -> DrawResult<DB> {
    let Some(session) = &report.session else {
        return Ok(());
    };
    let root = root.titled(
        "Convergence: estimate ± 1σ against the number of equations",
        (FONT, 22),
    )?;
    let names = report.kind.names();
    let panels = root.split_evenly((names.len().div_ceil(3), 3));
    let equations = session.history.len() - 1;
    for (i, (name, panel)) in names.iter().zip(&panels).enumerate() {
        let estimate = |s: &super::data::Step| s.theta[i];
        let band: Vec<(f64, f64, f64)> = session
            .history
            .iter()
            .enumerate()
            .map(|(n, s)| (n as f64, estimate(s) - s.std[i], estimate(s) + s.std[i]))
            .collect();
        // The prior's band is orders of magnitude wider than the converged one: scale the
        // axis to the path of the estimate and the final band, and let plotters clip the rest.
        let (_, lo, hi) = band[band.len() - 1];
        let y = span(
            band.iter()
                .map(|(_, lo, hi)| (lo + hi) / 2.0)
                .chain([lo, hi]),
        );
        let mut chart = ChartBuilder::on(panel)
            .caption(name, (FONT, 16))
            .margin(6)
            .x_label_area_size(24)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..equations.max(1) as f64, y)?;
        chart
            .configure_mesh()
            .x_labels(5)
            .y_labels(4)
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&tick)
            .label_style((FONT, 11))
            .draw()?;
        let outline: Vec<(f64, f64)> = band
            .iter()
            .map(|(n, _, hi)| (*n, *hi))
            .chain(band.iter().rev().map(|(n, lo, _)| (*n, *lo)))
            .collect();
        chart.draw_series([Polygon::new(outline, AXIS_COLOURS[2].mix(0.2))])?;
        chart.draw_series(LineSeries::new(
            band.iter().map(|(n, lo, hi)| (*n, (lo + hi) / 2.0)),
            &AXIS_COLOURS[2],
        ))?;
    }
    Ok(())
}

fn residuals<DB: DrawingBackend>(report: &Report, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
    let Some(session) = &report.session else {
        return Ok(());
    };
    let (top, bottom) = root.split_vertically(root.dim_in_pixel().1 / 2);
    let slides_mm: Vec<[f64; 3]> = session
        .slides
        .iter()
        .map(|r| [r.x * 1e3, r.y * 1e3, r.z * 1e3])
        .collect();
    let mut chart = ChartBuilder::on(&top)
        .caption(
            "Slides: displacement residual d·u − (T·P + S·P2), mm",
            (FONT, 18),
        )
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(70)
        .build_cartesian_2d(
            0.5..slides_mm.len().max(1) as f64 + 0.5,
            span(slides_mm.iter().flatten().copied().chain([0.0])),
        )?;
    chart
        .configure_mesh()
        .x_desc("slide")
        .y_desc("mm")
        .label_style((FONT, 12))
        .draw()?;
    for axis in 0..3 {
        let colour = AXIS_COLOURS[axis];
        chart
            .draw_series(
                slides_mm
                    .iter()
                    .enumerate()
                    .map(|(i, r)| Circle::new(((i + 1) as f64, r[axis]), 4, colour.filled())),
            )?
            .label(AXES[axis])
            .legend(move |(x, y)| Circle::new((x + 8, y), 4, colour.filled()));
    }
    legend(&mut chart, 13)?;

    let rests: Vec<f64> = session.rests.iter().map(|r| r.residual * 1e3).collect();
    let mut chart = ChartBuilder::on(&bottom)
        .caption("Rests: |T·Ē + S·(Ē∘Ē) + b| − g, mm/s²", (FONT, 18))
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(70)
        .build_cartesian_2d(
            0.5..rests.len().max(1) as f64 + 0.5,
            span(rests.iter().copied().chain([0.0])),
        )?;
    chart
        .configure_mesh()
        .x_desc("rest")
        .y_desc("mm/s²")
        .label_style((FONT, 12))
        .draw()?;
    chart.draw_series(
        rests
            .iter()
            .enumerate()
            .map(|(i, r)| Circle::new(((i + 1) as f64, *r), 4, BLACK.filled())),
    )?;
    Ok(())
}

fn segments<DB: DrawingBackend>(report: &Report, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
    let Some(session) = &report.session else {
        return Ok(());
    };
    let t = span(session.samples.iter().map(|r| r.t));
    let y = span(session.samples.iter().flat_map(|r| [r.a.x, r.a.y, r.a.z]));
    let mut chart = ChartBuilder::on(root)
        .caption(
            "Raw stream with the detected motions (shaded) and rests",
            (FONT, 18),
        )
        .margin(10)
        .x_label_area_size(36)
        .y_label_area_size(60)
        .build_cartesian_2d(t, y.clone())?;
    chart
        .configure_mesh()
        .x_desc("t, s")
        .y_desc("reading, m/s²")
        .label_style((FONT, 12))
        .draw()?;
    chart.draw_series(session.spans.iter().filter(|s| s.motion).map(|s| {
        Rectangle::new(
            [(s.t0, y.start), (s.t1, y.end)],
            RGBColor(255, 170, 0).mix(0.3).filled(),
        )
    }))?;
    for axis in 0..3 {
        let colour = AXIS_COLOURS[axis];
        chart
            .draw_series(LineSeries::new(
                session.samples.iter().map(|r| (r.t, r.a[axis])),
                &colour,
            ))?
            .label(format!("a{}", AXES[axis]))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour));
    }
    legend(&mut chart, 13)?;
    Ok(())
}

fn verify<DB: DrawingBackend>(report: &Report, root: &DrawingArea<DB, Shift>) -> DrawResult<DB> {
    let Some(verify) = &report.verify else {
        return Ok(());
    };
    let root = root.titled(
        "Verify data: error against the known specific force, m/s²",
        (FONT, 22),
    )?;
    let t = span(verify.t.iter().copied());
    for (axis, panel) in root.split_evenly((3, 1)).iter().enumerate() {
        let errors = verify.raw_error.iter().chain(&verify.corrected_error);
        let mut chart = ChartBuilder::on(panel)
            .caption(format!("axis {}", AXES[axis]), (FONT, 16))
            .margin(8)
            .x_label_area_size(28)
            .y_label_area_size(70)
            .build_cartesian_2d(t.clone(), span(errors.map(|e| e[axis])))?;
        chart
            .configure_mesh()
            .x_desc("t, s")
            .label_style((FONT, 11))
            .draw()?;
        let series = [
            ("raw", &verify.raw_error, RGBColor(150, 150, 150)),
            ("corrected", &verify.corrected_error, AXIS_COLOURS[axis]),
        ];
        for (label, errors, colour) in series {
            chart
                .draw_series(LineSeries::new(
                    verify.t.iter().zip(errors).map(|(t, e)| (*t, e[axis])),
                    &colour,
                ))?
                .label(label)
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour));
        }
        legend(&mut chart, 12)?;
    }
    Ok(())
}
