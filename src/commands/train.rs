//! `calflow train`: fits the paper's network to a table recording, prints Table 1 for the
//! held-back rows (and a verification file) and saves the network JSON.

use std::path::PathBuf;

use anyhow::Context as _;

use crate::io::calibration_file::CalibrationFile;
use crate::io::csv::read_table;
use crate::nn::{self, file, TrainConfig, TrainMode};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModeArg {
    /// The paper's network: reading → specific force.
    Paper,
    /// Learn only what the linear calibration leaves over.
    Residual,
}

#[derive(clap::Args, Debug)]
pub struct TrainArgs {
    /// Table CSV to train on: t,ax,ay,az,ref_ax,ref_ay,ref_az.
    #[arg(long, value_name = "TABLE.csv")]
    pub input: PathBuf,
    /// Where to write the network.
    #[arg(long, value_name = "NET.json")]
    pub output: PathBuf,
    #[arg(long, value_enum, default_value_t = ModeArg::Paper)]
    pub mode: ModeArg,
    /// Linear calibration: what residual mode corrects; a comparison row in paper mode.
    #[arg(long, value_name = "CAL.json")]
    pub calibration: Option<PathBuf>,
    /// Another table CSV to report Table 1 on.
    #[arg(long, value_name = "FILE.csv")]
    pub verify: Option<PathBuf>,
    #[arg(long, default_value_t = TrainConfig::default().epochs)]
    pub epochs: usize,
    #[arg(long, default_value_t = TrainConfig::default().learning_rate)]
    pub learning_rate: f64,
    #[arg(long, default_value_t = TrainConfig::default().batch_size)]
    pub batch_size: usize,
    #[arg(long, default_value_t = TrainConfig::default().seed)]
    pub seed: u64,
}

pub fn run(args: &TrainArgs) -> anyhow::Result<()> {
    let mode = match args.mode {
        ModeArg::Paper => TrainMode::Paper,
        ModeArg::Residual => TrainMode::Residual,
    };
    if mode == TrainMode::Residual && args.calibration.is_none() {
        anyhow::bail!("--mode residual needs --calibration CAL.json (the calibration it corrects)");
    }
    crate::io::paths::check_distinct(
        &[
            ("--input", Some(&args.input)),
            ("--calibration", args.calibration.as_deref()),
            ("--verify", args.verify.as_deref()),
        ],
        &[("--output", Some(&args.output))],
    )
    .map_err(|m| anyhow::anyhow!("calflow train: {m}"))?;
    let calibration = match &args.calibration {
        Some(path) => Some(CalibrationFile::load(path)?.model()),
        None => None,
    };
    let rows = read_table(&args.input)?;
    let verify = match &args.verify {
        Some(path) => Some((path, read_table(path)?)),
        None => None,
    };
    let config = TrainConfig {
        mode,
        epochs: args.epochs,
        learning_rate: args.learning_rate,
        batch_size: args.batch_size,
        seed: args.seed,
        ..TrainConfig::default()
    };
    let report = nn::train(&rows, &config, calibration.as_ref())
        .with_context(|| format!("{}: cannot train", args.input.display()))?;

    println!(
        "trained on {} samples: best held-back MSE at epoch {} of {}",
        report.train_samples, report.best_epoch, report.epochs_run
    );
    if report.refit {
        println!(
            "trained again on all {} samples for {} epochs",
            rows.len(),
            report.best_epoch
        );
    }
    if report.fell_back {
        println!(
            "the residual network was worse than the linear calibration on the held-back rows: \
             its output is set to zero, so it applies the calibration alone"
        );
    }
    print!("{}", report.holdout.table1("held-back split"));
    if let Some((path, rows)) = &verify {
        let evaluation = nn::evaluate(&report.network, rows, calibration.as_ref());
        print!("{}", evaluation.table1(&path.display().to_string()));
    }
    file::save(&report.network, &args.output)?;
    println!("wrote {}", args.output.display());
    Ok(())
}
