//! Benchmark of the streaming Allan deviation (not a timed test), beside allantools (PyPI)
//! on the same simulated static recordings at 1 kHz, in the same run:
//!
//! - compute rate: samples per second of three axes through calflow's streaming estimator
//!   in-process, and through `allantools.oadev` on the same taus (benches/allan_reference.py),
//!   medians over repeats, and the largest relative difference between their deviations;
//! - memory: peak RSS of `calflow allan` on the file and of the reference script on it, for a
//!   recording and one four times longer.
//!
//!     cargo bench --bench allan     # CALFLOW_PYTHON=.venv-bench/bin/python (with allantools,
//!                                   # numpy); CALFLOW_BENCH_REPEATS=5

use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Instant;

use calflow::io::csv::{write_samples, Layout};
use calflow::noise::Recording;
use calflow::runtime::records::Sample;
use calflow::sim::{rest, RestConfig, SensorConfig};

const RATE: f64 = 1000.0;
/// The longest τ, s: its ring is the estimator's memory (48 bytes × rate × this).
const MAX_TAU: f64 = 60.0;

fn recording(seconds: f64) -> Vec<calflow::calib::model::Reading> {
    rest(&RestConfig {
        seed: 99,
        rate: RATE,
        duration: seconds,
        sensor: SensorConfig {
            noise_std: 0.0,
            noise_density: 1e-3,
            bias_walk: 1e-4,
            ..SensorConfig::default()
        },
        ..RestConfig::default()
    })
    .expect("a valid static run")
    .readings
}

fn median(mut values: Vec<f64>) -> f64 {
    values.sort_by(f64::total_cmp);
    values[values.len() / 2]
}

/// Runs `command` to its end: its peak RSS in KiB (from wait4), whether it succeeded, and
/// its standard output (a line; the pipe holds it until read).
fn peak_rss_kib(command: &mut Command) -> (i64, bool, String) {
    let mut child = command
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("start");
    let mut status = 0;
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: waits for our own child, filling the status and rusage we own.
    let reaped = unsafe { libc::wait4(child.id() as i32, &mut status, 0, &mut usage) };
    assert_eq!(reaped, child.id() as i32, "wait4");
    let mut text = String::new();
    std::io::Read::read_to_string(child.stdout.as_mut().expect("piped"), &mut text).expect("read");
    let ok = libc::WIFEXITED(status) && libc::WEXITSTATUS(status) == 0;
    (usage.ru_maxrss, ok, text)
}

fn main() {
    let repeats: usize = std::env::var("CALFLOW_BENCH_REPEATS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(5);
    let python = std::env::var("CALFLOW_PYTHON").unwrap_or_else(|_| "python3".into());
    let has_allantools = Command::new(&python)
        .args(["-c", "import allantools, numpy"])
        .output()
        .is_ok_and(|o| o.status.success());
    let dir = tempfile::tempdir().expect("a temporary directory");
    let calflow = env!("CARGO_BIN_EXE_calflow");
    let short = 600.0;
    for seconds in [short, 4.0 * short] {
        let readings = recording(seconds);
        let n = readings.len();
        let csv = dir.path().join(format!("rest-{seconds}.csv"));
        let samples: Vec<Sample> = readings.iter().map(Sample::from).collect();
        write_samples(&csv, &Layout::readings(), &samples).expect("write the recording");

        let mut rates = Vec::new();
        let mut last = None;
        for _ in 0..repeats {
            let start = Instant::now();
            let mut recording = Recording::new(MAX_TAU);
            for r in &readings {
                recording
                    .push(r.t, [r.a.x, r.a.y, r.a.z])
                    .expect("evenly spaced");
            }
            let curve = recording.curve();
            rates.push(n as f64 / start.elapsed().as_secs_f64());
            last = Some((curve, recording.memory_bytes()));
        }
        let (curve, memory) = last.expect("at least one repeat");
        let calflow_rate = median(rates);
        println!(
            "{seconds:.0} s at {RATE} Hz ({n} samples, {} taus to {MAX_TAU} s): calflow {:.2} M samples/s \
             (three axes, in-process), estimator memory {:.1} MB",
            curve.points.len(),
            calflow_rate / 1e6,
            memory as f64 / 1e6
        );
        // peak RSS of the whole command on the file (parsing included)
        let (calflow_rss, ok, _) = peak_rss_kib(
            Command::new(calflow)
                .args(["allan", "--input"])
                .arg(&csv)
                .args(["--output"])
                .arg(dir.path().join("allan.json"))
                .args(["--max-tau", &MAX_TAU.to_string()]),
        );
        assert!(ok, "calflow allan failed");
        println!(
            "  calflow allan on the file: peak RSS {:.1} MB",
            calflow_rss as f64 / 1024.0
        );
        if !has_allantools {
            println!("  `{python}` cannot import allantools and numpy: no reference (set CALFLOW_PYTHON)");
            continue;
        }
        let taus: Vec<String> = curve.points.iter().map(|p| format!("{}", p.tau)).collect();
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/allan_reference.py");
        let (python_rss, ok, stdout) = peak_rss_kib(
            Command::new(&python)
                .arg(&script)
                .arg(&csv)
                .arg(RATE.to_string())
                .arg(taus.join(","))
                .arg(repeats.to_string())
                .env("OMP_NUM_THREADS", "1")
                .env("OPENBLAS_NUM_THREADS", "1"),
        );
        assert!(ok, "the reference failed: {stdout}");
        let json: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON line");
        let seconds_each: Vec<f64> = json["seconds"]
            .as_array()
            .expect("seconds")
            .iter()
            .filter_map(|v| v.as_f64())
            .collect();
        let reference_rate = n as f64 / median(seconds_each);
        let mut largest_difference: f64 = 0.0;
        for axis in 0..3 {
            for (point, theirs) in curve
                .points
                .iter()
                .zip(json["adev"][axis].as_array().expect("adev"))
            {
                let theirs = theirs.as_f64().expect("a number");
                largest_difference =
                    largest_difference.max((point.adev[axis] / theirs - 1.0).abs());
            }
        }
        println!(
            "  allantools {:.3} M samples/s: calflow {:.1}× faster; peak RSS {:.1} MB (script, \
             numpy loaded), {:.1}× calflow's; largest relative difference of the deviations {:.1e}",
            reference_rate / 1e6,
            calflow_rate / reference_rate,
            python_rss as f64 / 1024.0,
            python_rss as f64 / calflow_rss as f64,
            largest_difference
        );
    }
}
