//! Fault injection into real pipelines: every built-in stage of the demo and a `command`
//! stage (the lowpass example) stopped and continued (SIGSTOP, SIGCONT), terminated (SIGTERM)
//! and killed (SIGKILL) at each phase of its life: as soon as it exists, right after it says
//! it is ready, mid-run, and while the stream drains; and a writer killed while its reader is
//! stopped far behind it. Whatever happens, a run ends by itself
//! and either exits 0 with the fault-free calibration (every parameter within 1e-6, the same
//! equations) or exits non-zero with an error line naming the stage. Never exit 0 with
//! another calibration; never a hang.

mod common;

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use common::demo::Demo;
use common::*;

/// The demo with a pass-through lowpass (alpha 1) between the source and the detector, so
/// that the user's stage is on the calibration path, and the corrected stream recorded.
fn pipeline_text() -> String {
    let smooth = format!(
        "kind = \"command\"\nexecutable = \"{}\"\ninput = \"source\"\nalpha = 1.0",
        example("lowpass").display()
    );
    Demo::sim(
        r#"scenario = "rail"
        seed = 3
        speed = 20
        references = "references.toml""#,
    )
    .stage("smooth", &smooth)
    .segment_input("smooth")
    .rls(
        r#"references = "references.toml"
        output = "calibration.json""#,
    )
    .corrected()
    .record("sink", "correct", "corrected.csv")
    .text()
}

#[derive(Debug, Clone, Copy)]
enum Fault {
    /// SIGSTOP, a second, SIGCONT: Ctrl-Z then `fg`, a debugger attaching.
    StopContinue,
    /// A plain `kill`.
    Terminate,
    /// `kill -9`.
    Kill,
}

#[derive(Debug, Clone, Copy)]
enum Phase {
    /// As soon as the process exists, before it is ready.
    Start,
    /// Right after it said it is ready (its first checkpoint is there).
    Ready,
    /// With the session under way.
    MidRun,
    /// With nearly all of the stream through: the stages finish, drain and linger.
    Drain,
}

/// What a fault-free run gives: the calibration's parameters and equations, and the rows the
/// recorder wrote.
struct Clean {
    parameters: Vec<f64>,
    equations: serde_json::Value,
    rows: usize,
}

fn clean() -> &'static Clean {
    static CLEAN: OnceLock<Clean> = OnceLock::new();
    CLEAN.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let (status, log) = run_with(dir.path(), "clean", |_| {});
        assert!(status.success(), "the fault-free run failed: {log}");
        let calibration = dir.path().join("calibration.json");
        Clean {
            parameters: parameters(&calibration),
            equations: equations(&calibration),
            rows: read_recording(&dir.path().join("corrected.csv")).len(),
        }
    })
}

/// Runs the pipeline in `dir`, calling `inject` with the launcher's pid once it started;
/// returns its exit status and its log. A run that does not end within 90 s is a hang.
fn run_with(
    dir: &Path,
    tag: &str,
    inject: impl FnOnce(&Running),
) -> (std::process::ExitStatus, String) {
    let pipeline = dir.join("pipeline.toml");
    std::fs::write(&pipeline, pipeline_text()).unwrap();
    let name = unique_name(tag.split(' ').next().unwrap_or(tag));
    let mut run = Running::start(dir, &pipeline, &name, &[]);
    // The log is read while the run goes on, so that a chatty run never blocks on its pipe.
    let stderr = run.child.stderr.take().expect("piped");
    let reader = std::thread::spawn(move || {
        let mut text = String::new();
        let _ = std::io::Read::read_to_string(&mut std::io::BufReader::new(stderr), &mut text);
        text
    });
    inject(&run);
    let status = run.wait_timeout(Duration::from_secs(90));
    let Some(status) = status else {
        let listing = calflow(dir, &["list", "--pipeline", &name]);
        panic!(
            "{tag}: the run hangs:\n{}",
            String::from_utf8_lossy(&listing.stdout)
        );
    };
    let log = reader.join().unwrap();
    assert_clean(&name);
    (status, log)
}

/// The pid of `stage` among the launcher's children (built-in stages run `calflow stage
/// NAME`, the command stage the lowpass example).
fn pid_of(launcher: i32, stage: &str) -> Option<i32> {
    children_of(launcher).into_iter().find(|pid| {
        let cmdline = std::fs::read_to_string(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let args: Vec<&str> = cmdline.split('\0').collect();
        match stage {
            "smooth" => args.first().is_some_and(|a| a.ends_with("lowpass")),
            _ => args.get(1..3) == Some(&["stage", stage][..]),
        }
    })
}

/// Waits for `phase` of `stage`, then injects `fault`.
fn inject(run: &Running, dir: &Path, stage: &str, fault: Fault, phase: Phase) {
    let launcher = run.pid();
    let checkpoint: PathBuf = std::env::temp_dir()
        .join(format!("calflow-{}-{launcher}", run.name))
        .join(format!("{stage}.checkpoint"));
    let rows = || {
        std::fs::read_to_string(recording_so_far(&dir.join("corrected.csv")))
            .map(|t| t.lines().count().saturating_sub(1))
            .unwrap_or(0)
    };
    let total = clean().rows;
    let deadline = Duration::from_secs(30);
    let due = match phase {
        Phase::Start => eventually_fast(deadline, || pid_of(launcher, stage).is_some()),
        Phase::Ready => eventually_fast(deadline, || checkpoint.exists()),
        Phase::MidRun => eventually(deadline, || rows() >= total / 3),
        Phase::Drain => eventually(deadline, || rows() >= total * 9 / 10),
    };
    assert!(due, "{stage}: {phase:?} never came");
    let Some(pid) = pid_of(launcher, stage) else {
        // Gone already (finished, during the drain): nothing to inject.
        return;
    };
    let signal = |s| unsafe { libc::kill(pid, s) };
    match fault {
        Fault::StopContinue => {
            signal(libc::SIGSTOP);
            std::thread::sleep(Duration::from_secs(1));
            signal(libc::SIGCONT);
        }
        Fault::Terminate => {
            signal(libc::SIGTERM);
        }
        Fault::Kill => {
            signal(libc::SIGKILL);
        }
    }
}

/// Polls `condition` every 200 µs: a stage is ready within milliseconds of its start.
fn eventually_fast(timeout: Duration, mut condition: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if condition() {
            return true;
        }
        std::thread::sleep(Duration::from_micros(200));
    }
    false
}

/// Every fault at every phase of `stage`: each run ends, and either exits 0 with the
/// fault-free calibration or fails naming the stage.
fn every_fault_of(stage: &str) {
    // The fault-free run first: made on demand inside a faulty run's injection, it would let
    // that run end before its phase is looked for.
    clean();
    let mut outcomes = Vec::new();
    for fault in [Fault::StopContinue, Fault::Terminate, Fault::Kill] {
        for phase in [Phase::Start, Phase::Ready, Phase::MidRun, Phase::Drain] {
            let what = format!("{stage} {fault:?} {phase:?}");
            let dir = tempfile::tempdir().unwrap();
            let (status, log) = run_with(dir.path(), &what, |run| {
                inject(run, dir.path(), stage, fault, phase)
            });
            outcomes.push(verdict(&what, dir.path(), status, &log, &[stage]));
        }
    }
    eprintln!("{}", outcomes.join("\n"));
}

/// The rule every faulty run is held to: exit 0 with the fault-free calibration (every
/// parameter within 1e-6, the same equations), or non-zero with an error line naming one of
/// `stages`. Returns what the run did, for the test's log.
fn verdict(
    what: &str,
    dir: &Path,
    status: std::process::ExitStatus,
    log: &str,
    stages: &[&str],
) -> String {
    let clean = clean();
    if status.success() {
        let calibration = dir.join("calibration.json");
        assert!(
            calibration.exists(),
            "{what}: exit 0 without a calibration:\n{log}"
        );
        let got = parameters(&calibration);
        let worst = got
            .iter()
            .zip(&clean.parameters)
            .map(|(g, e)| (g - e).abs())
            .fold(0.0, f64::max);
        assert!(
            worst <= 1e-6,
            "{what}: exit 0 with another calibration (largest difference {worst:e}):\n{log}"
        );
        assert_eq!(
            equations(&calibration),
            clean.equations,
            "{what}: exit 0 with other equations:\n{log}"
        );
        format!("{what}: exit 0, the fault-free calibration")
    } else {
        let error = log
            .lines()
            .rev()
            .find(|l| l.starts_with("error:"))
            .unwrap_or_else(|| panic!("{what}: failed without an error line:\n{log}"));
        assert!(
            stages
                .iter()
                .any(|stage| error.contains(&format!("`{stage}`"))),
            "{what}: the error names none of {stages:?}: {error}"
        );
        format!("{what}: {error}")
    }
}

/// A writer killed while its reader is stopped and far behind: the reader holds a full
/// buffer it has not read, the restarted writer must give it the rest from where it stands
/// (its replay ring), and nothing may be lost, repeated or passed off as whole. For each
/// lossless edge into a stage that checkpoints: the source into the user's stage, the
/// user's stage into the detector, the detector into the integrator.
#[test]
fn a_writer_killed_while_its_reader_lags() {
    let mut outcomes = Vec::new();
    for (writer, reader) in [
        ("source", "smooth"),
        ("smooth", "segment"),
        ("segment", "integrate"),
    ] {
        let what = format!("{writer} killed while {reader} lags");
        let dir = tempfile::tempdir().unwrap();
        let total = clean().rows;
        let (status, log) = run_with(dir.path(), &what, |run| {
            let rows = || {
                std::fs::read_to_string(recording_so_far(&dir.path().join("corrected.csv")))
                    .map(|t| t.lines().count().saturating_sub(1))
                    .unwrap_or(0)
            };
            // Early in the session, so that the writer still has most of its stream to send.
            assert!(
                eventually(Duration::from_secs(30), || rows() >= total / 20),
                "{what}: the run never got under way"
            );
            let launcher = run.pid();
            let pid = |stage| {
                pid_of(launcher, stage)
                    .unwrap_or_else(|| panic!("{what}: `{stage}` is gone already"))
            };
            let (writer_pid, reader_pid) = (pid(writer), pid(reader));
            // SAFETY: plain signals to the launcher's own children.
            unsafe { libc::kill(reader_pid, libc::SIGSTOP) };
            // Long enough for the writer to fill the edge's buffer and block on it: 64 batches
            // of at most 10 ms of samples each, at this speed about 0.6 s of the stream.
            std::thread::sleep(Duration::from_millis(1500));
            unsafe { libc::kill(writer_pid, libc::SIGKILL) };
            // The launcher restarts the writer while the reader is still stopped.
            assert!(
                eventually(Duration::from_secs(10), || {
                    pid_of(launcher, writer).is_some_and(|pid| pid != writer_pid)
                }),
                "{what}: the writer was not restarted"
            );
            std::thread::sleep(Duration::from_millis(500));
            unsafe { libc::kill(reader_pid, libc::SIGCONT) };
        });
        outcomes.push(verdict(&what, dir.path(), status, &log, &[writer, reader]));
    }
    eprintln!("{}", outcomes.join("\n"));
}

#[test]
fn faults_of_the_source() {
    every_fault_of("source");
}

#[test]
fn faults_of_a_command_stage() {
    every_fault_of("smooth");
}

#[test]
fn faults_of_segment() {
    every_fault_of("segment");
}

#[test]
fn faults_of_integrate() {
    every_fault_of("integrate");
}

#[test]
fn faults_of_rls() {
    every_fault_of("rls");
}

#[test]
fn faults_of_correct() {
    every_fault_of("correct");
}

#[test]
fn faults_of_the_recorder() {
    every_fault_of("sink");
}
