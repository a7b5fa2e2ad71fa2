//! `calflow apply (--calibration CAL.json | --network NET.json) --input IN.csv --output OUT.csv`.

use std::path::PathBuf;

use crate::io::calibration_file::CalibrationFile;
use crate::io::csv::{read, write, Units};
use crate::runtime::records::flags;
use crate::stages::correct::Correction;

#[derive(clap::Args, Debug)]
#[command(group(clap::ArgGroup::new("correction").required(true).args(["calibration", "network"])))]
pub struct ApplyArgs {
    /// A calibration JSON (from `calflow calibrate` or the rls stage).
    #[arg(long)]
    pub calibration: Option<PathBuf>,
    /// A network JSON (from `calflow train`).
    #[arg(long)]
    pub network: Option<PathBuf>,
    /// Sample CSV to correct (t,ax,ay,az and any other columns).
    #[arg(long)]
    pub input: PathBuf,
    /// Where to write the corrected samples, in the input's columns; `-` for standard output.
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
    let mut file = read(&args.input, Units::MetresPerSecond2)?;
    let corrected: Vec<[f64; 3]> = match (&args.calibration, &args.network) {
        (Some(path), _) => {
            let correction = Correction::of_file(&CalibrationFile::load(path)?);
            let mut corrected = Vec::with_capacity(file.samples.len());
            for (index, sample) in file.samples.iter_mut().enumerate() {
                let out = correction.apply(sample, index as u64 + 1).map_err(|e| {
                    anyhow::anyhow!(
                        "{}: {e} ({} has `thermal`; the input needs a `temp` column)",
                        args.input.display(),
                        path.display()
                    )
                })?;
                sample.flags |= out.flags & flags::OUTSIDE_TEMPERATURE_RANGE;
                corrected.push(out.a());
            }
            corrected
        }
        (None, Some(path)) => crate::nn::file::load(path)?.correct_batch(&file.samples),
        (None, None) => unreachable!("clap requires one of them"),
    };
    // Only the readings change (and the flag that says so); every other column is kept.
    for (sample, a) in file.samples.iter_mut().zip(corrected) {
        sample.set_a(a);
        sample.flags |= flags::CORRECTED;
    }
    write(&args.output, &file)?;
    let to = match crate::io::atomic::is_stdout(&args.output) {
        true => "standard output".to_string(),
        false => args.output.display().to_string(),
    };
    eprintln!("wrote {} corrected samples to {to}", file.samples.len());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Only the readings change (and `flags` says so); every other column is kept as it was.
    #[test]
    fn keeps_the_columns_it_does_not_change() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("in.csv");
        std::fs::write(
            &input,
            "t,ax,ay,az,flags,ref_ax,ref_ay,ref_az,operator\n\
             0.5,1,2,3,1,0.1,0.2,9.8,anna\n\
             0.6,4,5,6,0,NaN,NaN,NaN,ben\n",
        )
        .unwrap();
        let calibration = dir.path().join("cal.json");
        let cal = serde_json::json!({
            "T": [[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            "S": [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]],
            "b": [0.0, 0.0, 0.5],
            "g": 9.80665,
        });
        std::fs::write(&calibration, cal.to_string()).unwrap();
        let output = dir.path().join("out.csv");
        run(&ApplyArgs {
            calibration: Some(calibration),
            network: None,
            input,
            output: output.clone(),
        })
        .unwrap();
        let text = std::fs::read_to_string(&output).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], "t,ax,ay,az,flags,ref_ax,ref_ay,ref_az,operator");
        assert_eq!(
            lines[1],
            "0.500000,2.000000000,2.000000000,3.500000000,5,0.100000000,0.200000000,9.800000000,anna"
        );
        assert!(lines[2].starts_with("0.600000,8.000000000,5.000000000,6.500000000,4,NaN,"));
        assert!(lines[2].ends_with(",ben"), "{}", lines[2]);
    }
}
