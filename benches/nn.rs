//! Benchmark of the paper's network (not a timed test): training time in paper mode on the
//! simulator's 24-experiment table set (table-train, 19,200 samples, 300 epochs) and inference samples per second on
//! one core, beside scikit-learn's MLPRegressor running the same network on the same data
//! (`benches/nn_reference.py`) when Python with scikit-learn is available. Then the accuracy
//! of both modes on the simulator's table-verify run of the same sensor, in the layout of the
//! paper's Table 1.
//!
//!     cargo bench --bench nn        # CALFLOW_PYTHON=/path/to/python to choose the interpreter

use std::process::Command;
use std::time::Instant;

use calflow::io::csv::write_table;
use calflow::nn::{self, TrainConfig, TrainMode};
use calflow::sim::{self, SensorConfig, TableConfig, TableRun};

// Shared with tests/nn.rs; the benchmark needs only its least-squares calibration fit.
#[allow(dead_code)]
#[path = "../tests/support/nn_table.rs"]
mod nn_table;

const EPOCHS: usize = 300;
/// A seed no test uses: the sensor of both table runs.
const SEED: u64 = 11;

fn table(run: TableRun) -> Vec<calflow::runtime::records::Sample> {
    let config = TableConfig {
        seed: SEED,
        ..TableConfig::default()
    };
    sim::table(&config, run)
        .expect("the default table runs are valid")
        .rows
}

fn main() {
    let rows = table(TableRun::Train);
    let config = TrainConfig {
        mode: TrainMode::Paper,
        epochs: EPOCHS,
        // Every epoch runs, as in the reference.
        patience: EPOCHS,
        ..TrainConfig::default()
    };
    let start = Instant::now();
    let report = match nn::train(&rows, &config, None) {
        Ok(report) => report,
        Err(e) => {
            eprintln!("training failed: {e}");
            std::process::exit(1);
        }
    };
    let train_seconds = start.elapsed().as_secs_f64();

    let input: Vec<[f64; 3]> = (0..1 << 20).map(|i| rows[i % rows.len()].a).collect();
    let mut output = vec![[0.0; 3]; input.len()];
    report.network.infer_batch(&input, &mut output); // warm up
    let repeats = 5;
    let start = Instant::now();
    for _ in 0..repeats {
        report.network.infer_batch(&input, &mut output);
    }
    let infer_rate = (repeats * input.len()) as f64 / start.elapsed().as_secs_f64();

    println!(
        "{} samples, {EPOCHS} epochs, batch {}, learning rate {}",
        rows.len(),
        config.batch_size,
        config.learning_rate
    );
    println!("{:<24} {:>12} {:>18}", "", "train (s)", "infer (samples/s)");
    println!(
        "{:<24} {train_seconds:>12.2} {infer_rate:>18.3e}",
        "calflow (Rust)"
    );
    match reference(&rows, &config) {
        Ok((seconds, rate)) => {
            println!("{:<24} {seconds:>12.2} {rate:>18.3e}", "scikit-learn");
            println!(
                "{:<24} {:>11.1}x {:>17.1}x",
                "speed-up",
                seconds / train_seconds,
                infer_rate / rate
            );
        }
        Err(why) => println!("reference not run: {why}"),
    }

    let verify = table(TableRun::Verify);
    let calibration = nn_table::fit_calibration(&rows);
    let paper = nn::evaluate(&report.network, &verify, Some(&calibration));
    print!("\n{}", paper.table1("paper mode, verification sweep"));
    let residual = TrainConfig {
        mode: TrainMode::Residual,
        ..TrainConfig::default()
    };
    match nn::train(&rows, &residual, Some(&calibration)) {
        Ok(report) => {
            let evaluation = nn::evaluate(&report.network, &verify, Some(&calibration));
            print!(
                "\n{}",
                evaluation.table1("residual mode, verification sweep")
            );
            println!(
                "sensor noise variance {:.5}; residual fell back to the calibration: {}",
                SensorConfig::default().noise_std.powi(2),
                report.fell_back
            );
        }
        Err(e) => println!("residual training failed: {e}"),
    }
}

/// Runs `nn_reference.py` on the same rows; returns its training seconds and inference rate.
fn reference(
    rows: &[calflow::runtime::records::Sample],
    config: &TrainConfig,
) -> Result<(f64, f64), String> {
    let python = std::env::var("CALFLOW_PYTHON").unwrap_or_else(|_| "python3".into());
    let probe = Command::new(&python)
        .args(["-c", "import sklearn"])
        .output();
    if !probe.is_ok_and(|o| o.status.success()) {
        return Err(format!(
            "`{python}` cannot import sklearn (set CALFLOW_PYTHON)"
        ));
    }
    let dir = tempfile::tempdir().map_err(|e| e.to_string())?;
    let table = dir.path().join("train.csv");
    write_table(&table, rows).map_err(|e| e.to_string())?;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/benches/nn_reference.py");
    let output = Command::new(&python)
        .arg(script)
        .arg(&table)
        .args(["--epochs", &config.epochs.to_string()])
        .args(["--learning-rate", &config.learning_rate.to_string()])
        .args(["--batch-size", &config.batch_size.to_string()])
        // One core, as the Rust side uses.
        .env("OMP_NUM_THREADS", "1")
        .env("OPENBLAS_NUM_THREADS", "1")
        .env("MKL_NUM_THREADS", "1")
        .output()
        .map_err(|e| format!("cannot run {python}: {e}"))?;
    if !output.status.success() {
        return Err(String::from_utf8_lossy(&output.stderr).trim().to_string());
    }
    let line = String::from_utf8_lossy(&output.stdout);
    let json: serde_json::Value = serde_json::from_str(line.trim()).map_err(|e| e.to_string())?;
    let number = |key: &str| {
        json[key]
            .as_f64()
            .ok_or(format!("reference printed no `{key}`"))
    };
    Ok((
        number("train_seconds")?,
        number("infer_samples_per_second")?,
    ))
}
