//! `calflow apply (--calibration CAL.json | --network NET.json) --input IN.csv --output OUT.csv`.

use std::path::PathBuf;

use crate::calib::model::Reading;
use crate::io::calibration_file::CalibrationFile;
use crate::io::csv::{read_samples, write_samples, Units};

#[derive(clap::Args, Debug)]
#[command(group(clap::ArgGroup::new("correction").required(true).args(["calibration", "network"])))]
pub struct ApplyArgs {
    /// A calibration JSON (from `calflow calibrate` or the rls stage).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// A network JSON (from `calflow train`).
    #[arg(long)]
    pub network: Option<PathBuf>,
    /// Sample CSV to correct (t,ax,ay,az; extra columns are ignored).
    #[arg(long)]
    pub input: PathBuf,
    /// Where to write the corrected samples (t,ax,ay,az); `-` for standard output.
    #[arg(long)]
    pub output: PathBuf,
}

pub fn run(args: &ApplyArgs) -> anyhow::Result<()> {
    crate::io::paths::check_distinct(
        &[
            ("--input", Some(&args.input)),
            ("--calibration", args.calibration.as_deref()),
            ("--network", args.network.as_deref()),
        ],
        &[("--output", Some(&args.output))],
    )
    .map_err(|m| anyhow::anyhow!("calflow apply: {m}"))?;
    let readings = read_samples(&args.input, Units::MetresPerSecond2)?;
    let corrected: Vec<Reading> = match (&args.calibration, &args.network) {
        (Some(path), _) => {
            let model = CalibrationFile::load(path)?.model();
            readings
                .iter()
                .map(|r| Reading {
                    t: r.t,
                    a: model.apply(&r.a),
                })
                .collect()
        }
        (None, Some(path)) => crate::nn::file::load(path)?.correct_readings(&readings),
        (None, None) => unreachable!("clap requires one of them"),
    };
    write_samples(&args.output, &corrected)?;
    let to = match crate::io::atomic::is_stdout(&args.output) {
        true => "standard output".to_string(),
        false => args.output.display().to_string(),
    };
    eprintln!("wrote {} corrected samples to {to}", corrected.len());
    Ok(())
}
