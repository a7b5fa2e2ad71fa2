//! Benchmark of the paper's network (not a timed test): on several simulated table sessions
//! (sensor seed and pose set), `calflow train --mode paper`'s training against scikit-learn's
//! MLPRegressor with the same network (`benches/nn_reference.py`: two hidden layers of 50
//! tanh units, SGD with momentum 0.65, learning rate 0.01, up to 300 passes, standardised
//! inputs and outputs), in the same run: training CPU time, and per axis the MSE and the paper's
//! R (the correlation of output and reference) on the session's table-verify run, motion
//! neither network saw. Then inference samples per second on one core, and residual mode
//! on the first session beside the linear calibration and the noise floor.
//!
//!     cargo bench --bench nn        # CALFLOW_PYTHON=/path/to/python to choose the interpreter
//!
//! scikit-learn is optional: without it the benchmark says so and measures calflow alone.

use std::path::Path;
use std::process::Command;
use std::time::Instant;

use calflow::nn::{self, TrainConfig, TrainMode};
use calflow::runtime::records::Sample;
use calflow::sim::{self, SensorConfig, TableConfig, TableRun};

// Shared with tests/nn.rs: scikit-learn's run and the least-squares calibration fit.
#[allow(dead_code)]
#[path = "../tests/support/nn_table.rs"]
mod nn_table;
use nn_table::{scikit_learn, Trained};

/// (sensor seed, pose set): the designed grid and two jittered ones.
const SESSIONS: [(u64, u64); 3] = [(12, 0), (13, 3), (14, 4)];

fn table(seed: u64, pose_set: u64, run: TableRun) -> Vec<Sample> {
    let config = TableConfig {
        seed,
        pose_set,
        ..TableConfig::default()
    };
    sim::table(&config, run)
        .expect("the default table runs are valid")
        .rows
}

/// CPU seconds this process has used: on a machine shared with other work, training time
/// is compared in CPU time, which the others' load changes far less than wall time.
fn cpu_seconds() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `t` is a valid timespec for clock_gettime to fill.
    unsafe { libc::clock_gettime(libc::CLOCK_PROCESS_CPUTIME_ID, &mut t) };
    t.tv_sec as f64 + t.tv_nsec as f64 * 1e-9
}

fn main() {
    let python = std::env::var("CALFLOW_PYTHON").unwrap_or_else(|_| "python3".into());
    let sklearn = Command::new(&python)
        .args(["-c", "import sklearn"])
        .output()
        .is_ok_and(|o| o.status.success());
    if !sklearn {
        println!("scikit-learn not run: `{python}` cannot import sklearn (set CALFLOW_PYTHON)");
    }
    let dir = tempfile::tempdir().expect("a temporary directory");
    let config = TrainConfig::default();
    let mut time_ratios = Vec::new();
    println!(
        "{:<8} {:<14} {:>11} {:>9} {:>9} {:>9} {:>8} {:>8} {:>8}",
        "session", "", "train CPU s", "MSE X", "MSE Y", "MSE Z", "R X", "R Y", "R Z"
    );
    for (seed, pose_set) in SESSIONS {
        let (train, verify) = (
            table(seed, pose_set, TableRun::Train),
            table(seed, pose_set, TableRun::Verify),
        );
        let start = cpu_seconds();
        let report = nn::train(&train, &config, None).expect("training succeeds");
        let seconds = cpu_seconds() - start;
        let metrics = nn::evaluate(&report.network, &verify, None).network;
        let calflow = Trained {
            version: env!("CARGO_PKG_VERSION").into(),
            seconds,
            mse: metrics.mse,
            r: metrics.axis_correlation,
        };
        let session = format!("{seed}:{pose_set}");
        print_row(&session, "calflow", &calflow);
        if !sklearn {
            continue;
        }
        match scikit_learn(Path::new(&python), dir.path(), &train, &verify) {
            Ok(reference) => {
                print_row(
                    &session,
                    &format!("sklearn {}", reference.version),
                    &reference,
                );
                let ratio = [0, 1, 2].map(|c| calflow.mse[c] / reference.mse[c]);
                println!(
                    "{session:<8} {:<14} {:>10.1}x {:>9.2} {:>9.2} {:>9.2}",
                    "calflow/sklearn",
                    calflow.seconds / reference.seconds,
                    ratio[0],
                    ratio[1],
                    ratio[2]
                );
                time_ratios.push(calflow.seconds / reference.seconds);
            }
            Err(why) => println!("{session:<8} scikit-learn failed: {why}"),
        }
    }
    if !time_ratios.is_empty() {
        time_ratios.sort_by(f64::total_cmp);
        println!(
            "training CPU time, calflow / scikit-learn, median of sessions: {:.2}",
            time_ratios[time_ratios.len() / 2]
        );
    }

    let (seed, pose_set) = SESSIONS[0];
    let (train, verify) = (
        table(seed, pose_set, TableRun::Train),
        table(seed, pose_set, TableRun::Verify),
    );
    let report = nn::train(&train, &config, None).expect("training succeeds");
    let input: Vec<[f64; 3]> = (0..1 << 20).map(|i| train[i % train.len()].a()).collect();
    let mut output = vec![[0.0; 3]; input.len()];
    report.network.infer_batch(&input, &mut output); // warm up
    let mut rates: Vec<f64> = (0..5)
        .map(|_| {
            let start = Instant::now();
            report.network.infer_batch(&input, &mut output);
            input.len() as f64 / start.elapsed().as_secs_f64()
        })
        .collect();
    rates.sort_by(f64::total_cmp);
    println!("\ninference, median of 5: {:.3e} samples/s", rates[2]);

    let calibration = nn_table::fit_calibration(&train);
    let residual = TrainConfig {
        mode: TrainMode::Residual,
        ..TrainConfig::default()
    };
    match nn::train(&train, &residual, Some(&calibration)) {
        Ok(report) => {
            let evaluation = nn::evaluate(&report.network, &verify, Some(&calibration));
            print!(
                "\n{}",
                evaluation.table1(&format!("residual mode, session {seed}:{pose_set} verify"))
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

fn print_row(session: &str, who: &str, o: &Trained) {
    println!(
        "{session:<8} {who:<14} {:>11.2} {:>9.5} {:>9.5} {:>9.5} {:>8.5} {:>8.5} {:>8.5}",
        o.seconds, o.mse[0], o.mse[1], o.mse[2], o.r[0], o.r[1], o.r[2]
    );
}
