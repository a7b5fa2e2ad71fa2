//! Benchmark of the streaming Allan deviation (not a timed test), beside allantools (PyPI)
//! on the same simulated static recordings at 1 kHz, in the same run:
//!
//! - memory: peak RSS of `calflow allan` on the file and of the reference script
//!   (benches/allan_reference.py, `allantools.oadev`) on it, for a recording and one four
//!   times longer. A child's peak RSS counts its parent's peak before the fork, so the
//!   recordings are simulated by `calflow sim static` and both are measured before the bench
//!   holds any recording itself;
//! - compute rate: samples per second of three axes through calflow's streaming estimator
//!   in-process, and through `allantools.oadev` on the same taus, medians over repeats, and
//!   the largest relative difference between their deviations.
//!
//!     cargo bench --bench allan     # CALFLOW_PYTHON=.venv-bench/bin/python (with allantools,
//!                                   # numpy); CALFLOW_BENCH_REPEATS=5

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Instant;

use calflow::io::allan_file::AllanFile;
use calflow::io::csv::{read_readings, Units};
use calflow::noise::Recording;

const RATE: f64 = 1000.0;
/// The longest τ, s: its ring is the estimator's memory (48 bytes × rate × this).
const MAX_TAU: f64 = 60.0;
const SHORT: f64 = 600.0;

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

/// One recording and what was measured of it by spawned processes.
struct Run {
    seconds: f64,
    csv: PathBuf,
    allan: AllanFile,
    calflow_rss: i64,
    /// Median seconds of allantools over all three axes, its peak RSS and its deviations.
    reference: Option<(f64, i64, Vec<Vec<f64>>)>,
}

fn calflow(args: &[&str]) -> Command {
    let mut command = Command::new(env!("CARGO_BIN_EXE_calflow"));
    command.args(args);
    command
}

/// Simulates `seconds` of rest at 1 kHz (N 1e-3, K 1e-4) and measures `calflow allan` and,
/// given a `python` with allantools, the reference on it.
fn spawned(dir: &Path, seconds: f64, python: Option<&str>, repeats: usize) -> Run {
    let csv = dir.join(format!("rest-{seconds}.csv"));
    let json = dir.join(format!("allan-{seconds}.json"));
    let (text, rate, max_tau) = (seconds.to_string(), RATE.to_string(), MAX_TAU.to_string());
    let out = calflow(&[
        "sim",
        "static",
        "--seed",
        "99",
        "--rate",
        &rate,
        "--duration",
        &text,
    ])
    .args([
        "--noise",
        "0",
        "--noise-density",
        "0.001",
        "--bias-walk",
        "0.0001",
        "--out",
    ])
    .arg(&csv)
    .output()
    .expect("calflow sim");
    assert!(out.status.success(), "calflow sim static failed");
    let (calflow_rss, ok, _) = peak_rss_kib(
        calflow(&["allan", "--max-tau", &max_tau, "--input"])
            .arg(&csv)
            .arg("--output")
            .arg(&json),
    );
    assert!(ok, "calflow allan failed");
    let allan = AllanFile::load(&json).expect("ALLAN.json");
    let reference = python.map(|python| {
        let taus: Vec<String> = allan
            .curve
            .points
            .iter()
            .map(|p| p.tau.to_string())
            .collect();
        let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/allan_reference.py");
        let (rss, ok, stdout) = peak_rss_kib(
            Command::new(python)
                .arg(&script)
                .arg(&csv)
                .arg(&rate)
                .arg(taus.join(","))
                .arg(repeats.to_string())
                .env("OMP_NUM_THREADS", "1")
                .env("OPENBLAS_NUM_THREADS", "1"),
        );
        assert!(ok, "the reference failed: {stdout}");
        let json: serde_json::Value = serde_json::from_str(stdout.trim()).expect("one JSON line");
        let numbers = |v: &serde_json::Value| -> Vec<f64> {
            v.as_array()
                .expect("an array")
                .iter()
                .map(|x| x.as_f64().expect("a number"))
                .collect()
        };
        let adev = json["adev"]
            .as_array()
            .expect("adev")
            .iter()
            .map(numbers)
            .collect();
        (median(numbers(&json["seconds"])), rss, adev)
    });
    Run {
        seconds,
        csv,
        allan,
        calflow_rss,
        reference,
    }
}

/// calflow's streaming estimator in-process on the recording: median samples/s over
/// `repeats` and the estimator's memory, bytes.
fn in_process(csv: &Path, repeats: usize) -> (usize, f64, usize) {
    let readings = read_readings(csv, Units::MetresPerSecond2).expect("the recording");
    let mut rates = Vec::new();
    let mut memory = 0;
    for _ in 0..repeats {
        let start = Instant::now();
        let mut recording = Recording::new(MAX_TAU);
        for r in &readings {
            recording
                .push(r.t, [r.a.x, r.a.y, r.a.z])
                .expect("evenly spaced");
        }
        std::hint::black_box(recording.curve());
        rates.push(readings.len() as f64 / start.elapsed().as_secs_f64());
        memory = recording.memory_bytes();
    }
    (readings.len(), median(rates), memory)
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
    if !has_allantools {
        println!(
            "`{python}` cannot import allantools and numpy: no reference (set CALFLOW_PYTHON)"
        );
    }
    let dir = tempfile::tempdir().expect("a temporary directory");
    // every process first, while the bench holds no recording
    let runs: Vec<Run> = [SHORT, 4.0 * SHORT]
        .into_iter()
        .map(|seconds| {
            spawned(
                dir.path(),
                seconds,
                has_allantools.then_some(&*python),
                repeats,
            )
        })
        .collect();
    for run in &runs {
        let (n, calflow_rate, memory) = in_process(&run.csv, repeats);
        let curve = &run.allan.curve;
        println!(
            "{:.0} s at {RATE} Hz ({n} samples, {} taus to {MAX_TAU} s): calflow {:.2} M samples/s \
             (three axes, in-process), estimator memory {:.1} MB; `calflow allan` on the file: \
             peak RSS {:.1} MB",
            run.seconds,
            curve.points.len(),
            calflow_rate / 1e6,
            memory as f64 / 1e6,
            run.calflow_rss as f64 / 1024.0
        );
        let Some((seconds, python_rss, adev)) = &run.reference else {
            continue;
        };
        let reference_rate = n as f64 / seconds;
        let mut largest_difference: f64 = 0.0;
        for (axis, theirs) in adev.iter().enumerate() {
            for (point, theirs) in curve.points.iter().zip(theirs) {
                largest_difference =
                    largest_difference.max((point.adev[axis] / theirs - 1.0).abs());
            }
        }
        println!(
            "  allantools {:.3} M samples/s: calflow {:.1}× faster; peak RSS {:.1} MB (script, \
             numpy loaded), {:.1}× calflow's; largest relative difference of the deviations {:.1e}",
            reference_rate / 1e6,
            calflow_rate / reference_rate,
            *python_rss as f64 / 1024.0,
            *python_rss as f64 / run.calflow_rss as f64,
            largest_difference
        );
    }
}
