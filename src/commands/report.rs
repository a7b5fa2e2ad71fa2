//! `calflow report --calibration CAL.json [--recording REC.csv [--references REFS.toml]]
//! [--verify VERIFY.csv (--truth TRUTH.json | a table CSV with ref_ax,ref_ay,ref_az)
//! [--network NET.json]] [--allan ALLAN.json]
//! --output report.html [--figures DIR] [--format svg|png]`.

use std::path::PathBuf;

use anyhow::anyhow;

use crate::report::{self, Figure, Format, Inputs, VerifyData};

#[derive(clap::Args, Debug)]
pub struct ReportArgs {
    /// The calibration JSON to report on.
    #[arg(long)]
    pub calibration: PathBuf,
    /// The session it was estimated from (sample CSV): convergence, residuals, segments.
    #[arg(long)]
    pub recording: Option<PathBuf>,
    /// The session's references (as given to `calflow calibrate`).
    #[arg(long, requires = "recording")]
    pub references: Option<PathBuf>,
    /// Data with a known specific force: a sample CSV with `--truth`, or a table CSV.
    #[arg(long)]
    pub verify: Option<PathBuf>,
    /// The simulator's truth file for `--verify`.
    #[arg(long, requires = "verify")]
    pub truth: Option<PathBuf>,
    /// A trained network (`calflow train`) to put beside the calibration on the verify data:
    /// its per-axis MSE and correlation, the paper's Table 1.
    #[arg(long, requires = "verify", value_name = "NET.json")]
    pub network: Option<PathBuf>,
    /// The noise figures of a static recording (`calflow allan`): the log-log Allan plot.
    #[arg(long, value_name = "ALLAN.json")]
    pub allan: Option<PathBuf>,
    /// The HTML file to write.
    #[arg(long)]
    pub output: PathBuf,
    /// Also write every figure to this directory.
    #[arg(long)]
    pub figures: Option<PathBuf>,
    /// Format of the figures in `--figures`.
    #[arg(long, value_enum, default_value_t = Format::Svg, requires = "figures")]
    pub format: Format,
}

pub fn run(args: &ReportArgs) -> anyhow::Result<()> {
    crate::io::paths::check_distinct(
        &[
            ("--calibration", Some(&args.calibration)),
            ("--recording", args.recording.as_deref()),
            ("--references", args.references.as_deref()),
            ("--verify", args.verify.as_deref()),
            ("--truth", args.truth.as_deref()),
            ("--allan", args.allan.as_deref()),
        ],
        &[("--output", Some(&args.output))],
    )
    .map_err(|m| anyhow!("calflow report: {m}"))?;
    let verify = args.verify.clone().map(|samples| match &args.truth {
        Some(truth) => VerifyData::Truth {
            samples,
            truth: truth.clone(),
        },
        None => VerifyData::Table(samples),
    });
    let report = report::gather(&Inputs {
        calibration: args.calibration.clone(),
        recording: args.recording.clone(),
        references: args.references.clone(),
        verify,
        network: args.network.clone(),
    })?;
    let allan = match &args.allan {
        Some(path) => {
            let file = crate::io::allan_file::AllanFile::load(path)?;
            let svg = report::noise::svg(&file)?;
            Some((file, svg))
        }
        None => None,
    };
    let figures = Figure::available(&report);
    if figures.is_empty() && allan.is_none() {
        tracing::info!("no --recording, --verify or --allan: the report has the estimate only");
    }
    let svgs = figures
        .iter()
        .map(|f| Ok((*f, f.svg(&report)?)))
        .collect::<anyhow::Result<Vec<_>>>()?;
    if let Some(dir) = &args.figures {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow!("{}: cannot create: {e}", dir.display()))?;
        for (figure, svg) in &svgs {
            let path = dir.join(format!("{}.{}", figure.name(), args.format.extension()));
            match args.format {
                Format::Svg => crate::io::atomic::write(&path, svg.as_bytes())
                    .map_err(|e| anyhow!("{}: cannot write: {e}", path.display()))?,
                Format::Png => figure.png(&report, &path)?,
            }
        }
    }
    let mut page = report::html::page(&report, &svgs);
    if let Some((file, svg)) = &allan {
        report::noise::insert(&mut page, &report::noise::section(file, svg));
    }
    crate::io::atomic::write(&args.output, page.as_bytes())
        .map_err(|e| anyhow!("{}: cannot write: {e}", args.output.display()))?;
    let drawn = svgs.len() + usize::from(allan.is_some());
    let plural = if drawn == 1 { "figure" } else { "figures" };
    println!("wrote {} ({drawn} {plural})", args.output.display());
    Ok(())
}
