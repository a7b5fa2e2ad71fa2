//! What the benchmarks that start processes share: the clock every process reads, CPU
//! time of processes, medians, a guard that stops a child, the real launcher and the
//! settings of a run.

#![allow(dead_code)] // each benchmark uses its own part

#[path = "../../tests/support/procs.rs"]
mod procs;
#[allow(unused_imports)] // each bench uses some
pub use procs::{children_of, cpu_ticks};
pub mod raw;
pub mod report;
pub mod stream;

use std::fs;
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context as _;

/// The real launcher, built by `cargo bench` beside this benchmark (release profile).
pub const CALFLOW: &str = env!("CARGO_BIN_EXE_calflow");
/// Default number of repeats (`CALFLOW_BENCH_REPEATS` overrides).
pub const REPEATS: usize = 3;

/// How a benchmark is asked to run, from the environment.
#[derive(Debug, Clone, Copy)]
pub struct Settings {
    /// `CALFLOW_BENCH_QUICK=1`: a smoke run, figures too short to quote.
    pub quick: bool,
    /// `CALFLOW_BENCH_REPEATS`, else [`REPEATS`] (1 when quick).
    pub repeats: usize,
}

impl Settings {
    pub fn from_env() -> Self {
        let quick = std::env::var("CALFLOW_BENCH_QUICK").is_ok_and(|v| v != "0" && !v.is_empty());
        let repeats = std::env::var("CALFLOW_BENCH_REPEATS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(if quick { 1 } else { REPEATS });
        Self { quick, repeats }
    }
}

/// `calflow run FILE ARGS… --status-every 0` in `dir`, its stderr into `dir/LOG.log`.
pub fn launch(dir: &Path, log: &str, file: &Path, args: &[&str]) -> anyhow::Result<Guard> {
    let log = fs::File::create(dir.join(format!("{log}.log")))?;
    let child = Command::new(CALFLOW)
        .arg("run")
        .arg(file)
        .args(args)
        .args(["--status-every", "0"])
        .current_dir(dir)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(log)
        .spawn()
        .with_context(|| format!("start {CALFLOW}"))?;
    Ok(Guard(child))
}

/// What [`launch`] wrote to `dir/LOG.log`.
pub fn log_of(dir: &Path, log: &str) -> String {
    fs::read_to_string(dir.join(format!("{log}.log"))).unwrap_or_default()
}

/// CLOCK_MONOTONIC in seconds: system-wide, so comparable between processes.
pub use calflow::stages::source::monotonic_seconds as mono;

pub fn arg_value(args: &[String], key: &str) -> Option<String> {
    args.iter()
        .position(|a| a == key)
        .and_then(|i| args.get(i + 1).cloned())
}

pub fn median(values: &mut [f64]) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// A process we started: SIGTERM, then SIGKILL, when dropped while still running.
pub struct Guard(pub Child);

impl Guard {
    pub fn pid(&self) -> i32 {
        self.0.id() as i32
    }

    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(Some(status)) = self.0.try_wait() {
                return Some(status);
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    /// Fails once the process has exited.
    pub fn running(&mut self) -> anyhow::Result<()> {
        match self.0.try_wait() {
            Ok(Some(status)) => anyhow::bail!("exited ({status})"),
            _ => Ok(()),
        }
    }

    pub fn terminate(&mut self) -> Option<ExitStatus> {
        if let Ok(Some(status)) = self.0.try_wait() {
            return Some(status);
        }
        // SAFETY: a child of ours that has not been reaped.
        unsafe { libc::kill(self.pid(), libc::SIGTERM) };
        self.wait_timeout(Duration::from_secs(8))
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        if self.terminate().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}
