//! A session's result is its own: two runs of one name cannot both run, an interrupted run
//! keeps the previous calibration, and a saved estimate is resumed only when asked, under the
//! keys it was made with. Through the real binary.

mod common;

use std::path::Path;
use std::time::Duration;

use common::demo::Demo;
use common::*;

/// The demo with `seed` and `speed`, its estimator keeping its state, and `more` of its keys.
fn pipeline(dir: &Path, seed: u32, speed: u32, more: &str) -> std::path::PathBuf {
    let source = format!(
        "scenario = \"rail\"\nseed = {seed}\nspeed = {speed}\nreferences = \"references.toml\""
    );
    let rls = format!(
        "references = \"references.toml\"\noutput = \"calibration.json\"\nstate = \"state.json\"\n{more}"
    );
    let path = dir.join("pipeline.toml");
    Demo::sim(&source).rls(&rls).write(&path);
    path
}

fn run_to_end(dir: &Path, pipeline: &Path, name: &str) -> std::process::Output {
    let out = calflow(
        dir,
        &[
            "run",
            &pipeline.display().to_string(),
            "--name",
            name,
            "--status-every",
            "0",
        ],
    );
    assert_clean(name);
    out
}

/// Two runs of one name started together: one runs, the other is refused at once.
#[test]
fn two_runs_of_one_name_started_together_do_not_both_run() {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = pipeline(dir.path(), 3, 20, "");
    let name = unique_name("twice");
    let first = Running::start(dir.path(), &pipeline, &name, &[]);
    let mut second = Running::start(dir.path(), &pipeline, &name, &[]);
    let mut first = first;
    let a = first.wait_timeout(Duration::from_secs(60)).expect("ends");
    let b = second.wait_timeout(Duration::from_secs(60)).expect("ends");
    let (log_a, log_b) = (first.stderr(), second.stderr());
    assert!(
        a.success() != b.success(),
        "exactly one of them runs:\n{log_a}\n---\n{log_b}"
    );
    let refused = if a.success() { &log_b } else { &log_a };
    assert!(refused.contains("is already running"), "{refused}");
    assert_clean(&name);
}

/// A run stopped before its first equation leaves the previous calibration as it was.
#[test]
fn an_interrupted_run_keeps_the_previous_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let previous = "{\"a calibration\": \"made earlier\"}\n";
    std::fs::write(dir.path().join("calibration.json"), previous).unwrap();
    // In real time the first motion comes seconds in: no equation within 2 s.
    let pipeline = pipeline(dir.path(), 3, 1, "");
    let name = unique_name("stopped");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    std::thread::sleep(Duration::from_secs(2));
    run.signal(libc::SIGINT);
    run.wait_timeout(Duration::from_secs(20)).expect("stops");
    assert_clean(&name);
    assert_eq!(
        std::fs::read_to_string(dir.path().join("calibration.json")).unwrap(),
        previous,
        "the previous calibration is untouched"
    );
    assert!(!dir.path().join("state.json").exists(), "no empty state");
}

/// A second session with another sensor starts afresh (its own calibration, the first
/// one's files kept as `.prev`); resuming is explicit, and refused under other keys.
#[test]
fn a_saved_estimate_is_resumed_only_when_asked_and_under_its_keys() {
    let dir = tempfile::tempdir().unwrap();
    let read = |name: &str| std::fs::read_to_string(dir.path().join(name)).unwrap();

    let first = pipeline(dir.path(), 3, 0, "");
    let out = run_to_end(dir.path(), &first, &unique_name("first"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let first_calibration = read("calibration.json");

    // Another sensor, the same state file: a fresh estimate, not the first one's.
    let second = pipeline(dir.path(), 7, 0, "");
    let out = run_to_end(dir.path(), &second, &unique_name("second"));
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let second_calibration = read("calibration.json");
    assert_ne!(second_calibration, first_calibration, "its own calibration");
    assert_eq!(
        read("calibration.json.prev"),
        first_calibration,
        "the first kept"
    );
    assert!(dir.path().join("state.json.prev").exists());

    // Resumed under another model: one line naming the key.
    let other = pipeline(dir.path(), 7, 0, "resume = true\nmodel = \"linear\"");
    let out = run_to_end(dir.path(), &other, &unique_name("other"));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(
        stderr.contains("`model`") && stderr.contains("state.json"),
        "{stderr}"
    );
    assert_eq!(
        read("calibration.json"),
        second_calibration,
        "nothing replaced"
    );
}
