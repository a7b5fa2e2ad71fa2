//! `calflow allan --input FILE.csv --output ALLAN.json [--kalibr imu.yaml] [--max-tau S]`:
//! the overlapping Allan deviation of a static recording per axis and the noise figures
//! fitted to it, read as the file streams by (docs/noise.md).

use std::path::PathBuf;

use anyhow::{anyhow, bail};

use crate::io::allan_file::AllanFile;
use crate::io::csv::{for_each_sample, Units};
use crate::io::{atomic, kalibr};
use crate::noise::Recording;

/// The longest averaging time allowed, s: beyond a day no recording has the clusters.
const MAX_TAU_LIMIT: f64 = 86_400.0;

/// Fewer samples give no deviation worth a figure.
const MIN_SAMPLES: u64 = 100;

#[derive(clap::Args, Debug)]
pub struct AllanArgs {
    /// A static recording: sample CSV (t,ax,ay,az in m/s^2), evenly spaced, without gaps.
    #[arg(long)]
    pub input: PathBuf,
    /// Where to write the deviation and the figures (ALLAN.json).
    #[arg(long)]
    pub output: PathBuf,
    /// Also write the accelerometer half of a Kalibr imu.yaml (the larger axis figures).
    #[arg(long)]
    pub kalibr: Option<PathBuf>,
    /// Longest averaging time, s; memory is 48 bytes per sample in it (48 MB at 1 kHz).
    #[arg(long, default_value_t = 1000.0)]
    pub max_tau: f64,
}

pub fn run(args: &AllanArgs) -> anyhow::Result<()> {
    crate::io::paths::check_distinct(
        &[("--input", Some(&args.input))],
        &[
            ("--output", Some(&args.output)),
            ("--kalibr", args.kalibr.as_deref()),
        ],
    )
    .map_err(|m| anyhow!("calflow allan: {m}"))?;
    if !(args.max_tau > 0.0 && args.max_tau <= MAX_TAU_LIMIT) {
        bail!(
            "calflow allan: --max-tau must be above 0 and at most {MAX_TAU_LIMIT} s, not {}",
            args.max_tau
        );
    }
    let mut recording = Recording::new(args.max_tau);
    for_each_sample(&args.input, Units::MetresPerSecond2, |sample| {
        recording
            .push(sample.t, sample.a())
            .map_err(|e| e.to_string())
    })?;
    if recording.samples() < MIN_SAMPLES {
        bail!(
            "{}: {} samples; an Allan deviation needs at least {MIN_SAMPLES}",
            args.input.display(),
            recording.samples()
        );
    }
    let allan = AllanFile::of(&recording);
    // refused before anything is written, so a refusal leaves every file as it was
    let yaml = match &args.kalibr {
        Some(path) => Some((
            path,
            kalibr::imu_yaml(&allan)
                .map_err(|m| anyhow!("calflow allan: {m}; {} not written", path.display()))?,
        )),
        None => None,
    };
    allan.save(&args.output)?;
    if let Some((path, text)) = yaml {
        atomic::write(path, text.as_bytes())
            .map_err(|e| anyhow!("{}: cannot write: {e}", path.display()))?;
    }
    for line in allan.summary() {
        eprintln!("{line}");
    }
    eprintln!("{}", allan.walk_progress());
    eprintln!(
        "wrote the deviation of {} samples ({:.0} s at {:.2} Hz, τ up to {:.4} s) to {}",
        recording.samples(),
        allan.duration,
        allan.rate,
        allan.curve.points.last().map_or(0.0, |p| p.tau),
        args.output.display()
    );
    Ok(())
}
