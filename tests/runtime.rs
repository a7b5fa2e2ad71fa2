//! The runtime end to end: real stage processes over real iceoryx2 shared memory, started by
//! the real binary.

mod common;

use std::path::Path;
use std::time::Duration;

use common::*;

/// T = 2·I, b = (1, 0, -1): easy to check by hand.
const CALIBRATION: &str = r#"{"T": [[2,0,0],[0,2,0],[0,0,2]], "S": [[0,0,0],[0,0,0],[0,0,0]], "b": [1, 0, -1], "g": 9.80665}"#;

fn corrected(a: [f64; 3]) -> [f64; 3] {
    [2.0 * a[0] + 1.0, 2.0 * a[1], 2.0 * a[2] - 1.0]
}

/// replay → correct → lowpass (a user's command stage) → record, run as fast as possible:
/// the run drains and exits 0, every sample arrives in order, corrected and filtered exactly.
#[test]
fn a_finite_run_drains_through_a_custom_stage_and_exits_zero() {
    let dir = tempfile::tempdir().unwrap();
    let n = 5000;
    write_csv(&dir.path().join("in.csv"), n, 200.0, input_signal);
    std::fs::write(dir.path().join("cal.json"), CALIBRATION).unwrap();
    let lowpass = example("lowpass");
    assert!(
        lowpass.exists(),
        "cargo test builds the examples: {lowpass:?}"
    );
    let pipeline = dir.path().join("p.toml");
    std::fs::write(
        &pipeline,
        format!(
            r#"
[stages.source]
kind = "replay"
path = "in.csv"
speed = 0
batch = 100

[stages.correct]
kind = "correct"
input = "source"
calibration = "cal.json"

[stages.smooth]
kind = "command"
executable = "{}"
input = "correct"
alpha = 0.25

[stages.sink]
kind = "record"
input = "smooth"
path = "out.csv"
"#,
            lowpass.display()
        ),
    )
    .unwrap();
    let name = unique_name("drain");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    let status = run
        .wait_timeout(Duration::from_secs(60))
        .expect("run ends by itself");
    let log = run.stderr();
    assert!(status.success(), "calflow run failed: {log}");

    let rows = read_recording(&dir.path().join("out.csv"));
    assert_eq!(rows.len(), n, "every sample arrives");
    let mut y: Option<[f64; 3]> = None;
    for (i, row) in rows.iter().enumerate() {
        let t = i as f64 / 200.0;
        assert!(
            (row[0] - t).abs() < 1e-6,
            "in order: row {i} has t={}",
            row[0]
        );
        assert_eq!(
            row[5] as usize, i,
            "sequence numbers count up without a gap"
        );
        let x = corrected(input_signal(t));
        let next = match y {
            Some(y) => [0, 1, 2].map(|k| y[k] + 0.25 * (x[k] - y[k])),
            None => x,
        };
        for k in 0..3 {
            assert!(
                (row[1 + k] - next[k]).abs() < 1e-6,
                "row {i} axis {k}: {} vs {}",
                row[1 + k],
                next[k]
            );
        }
        y = Some(next);
    }
    assert_clean(&name);
}

fn slow_pipeline(dir: &std::path::Path) -> std::path::PathBuf {
    write_csv(&dir.join("in.csv"), 400, 200.0, input_signal);
    std::fs::write(dir.join("cal.json"), CALIBRATION).unwrap();
    let pipeline = dir.join("p.toml");
    std::fs::write(
        &pipeline,
        r#"
[stages.source]
kind = "replay"
path = "in.csv"
speed = 1
loop = true
batch = 1

[stages.correct]
kind = "correct"
input = "source"
calibration = "cal.json"
"#,
    )
    .unwrap();
    pipeline
}

fn wait_running(dir: &std::path::Path, name: &str) -> String {
    let mut listing = String::new();
    let ok = eventually(Duration::from_secs(10), || {
        let out = calflow(dir, &["list", "--pipeline", name]);
        listing = String::from_utf8_lossy(&out.stdout).into_owned();
        listing.contains("correct") && listing.matches("running").count() >= 2
    });
    assert!(ok, "pipeline {name} never ran: {listing}");
    listing
}

/// `calflow tap` prints the corrected stream; `calflow list` shows stages and streams;
/// Ctrl-C (SIGINT) stops everything cleanly, exit 0, nothing left behind.
#[test]
fn tap_list_and_a_clean_ctrl_c() {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = slow_pipeline(dir.path());
    let name = unique_name("tap");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    let listing = wait_running(dir.path(), &name);
    for expected in [
        format!("pipeline {name}"),
        format!("calflow/{name}/correct/samples"),
        format!("calflow/{name}/source/samples"),
        "replay".to_string(),
    ] {
        assert!(
            listing.contains(&expected),
            "`{expected}` missing from:\n{listing}"
        );
    }

    let out = calflow(
        dir.path(),
        &[
            "tap",
            "correct",
            "--count",
            "20",
            "--pipeline",
            &name,
            "--timeout",
            "10",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    let mut lines = text.lines();
    let header = calflow::io::csv::Layout::stream().header();
    assert_eq!(lines.next(), Some(header.as_str()));
    let rows: Vec<Vec<f64>> = lines
        .map(|l| {
            l.split(',')
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .collect();
    assert_eq!(rows.len(), 20);
    for row in &rows {
        // The replay loops every 2 s; the file's time is t mod 2.
        let t_in_file = row[0] % 2.0;
        let expected = corrected(input_signal(t_in_file));
        for k in 0..3 {
            assert!(
                (row[1 + k] - expected[k]).abs() < 1e-6,
                "tap row {row:?} axis {k}"
            );
        }
        assert_eq!(row[6] as u32 & 4, 4, "flagged CORRECTED");
    }

    let stages: Vec<i32> = children_of(run.pid());
    assert_eq!(stages.len(), 2, "one process per stage");
    run.signal(libc::SIGINT);
    let status = run
        .wait_timeout(Duration::from_secs(10))
        .expect("stops on SIGINT");
    assert!(status.success(), "clean stop exits 0: {}", run.stderr());
    for pid in stages {
        assert!(
            eventually(Duration::from_secs(2), || !alive(pid)),
            "stage {pid} outlived the launcher"
        );
    }
    assert_clean(&name);
}

/// `calflow list` counts the taps of a stream, not the launcher's own status view of it (which
/// follows the shown stream, here `correct`).
#[test]
fn list_counts_taps_not_the_launchers_view() {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = slow_pipeline(dir.path());
    let name = unique_name("taps");
    let args = [
        "run",
        &pipeline.display().to_string(),
        "--name",
        &name,
        "--status-every",
        "0.2",
    ]
    .map(str::to_string);
    let mut run = Running::spawn(dir.path(), &args, &name);
    let taps_of_correct = |listing: &str| {
        listing
            .lines()
            .find(|l| l.contains("/correct/samples "))
            .and_then(|l| l.rsplit(' ').next()?.parse::<usize>().ok())
    };
    wait_listing(dir.path(), &name, "correct listed with no tap", |l| {
        is_running(l, "correct") && taps_of_correct(l) == Some(0)
    });
    let tap = Running::spawn(
        dir.path(),
        &["tap", "correct", "--pipeline", &name, "--count", "100000"],
        &name,
    );
    wait_listing(dir.path(), &name, "correct listed with one tap", |l| {
        taps_of_correct(l) == Some(1)
    });
    drop(tap);
    run.signal(libc::SIGINT);
    let status = run.wait_timeout(Duration::from_secs(10)).expect("stops");
    assert!(status.success(), "{}", run.stderr());
    assert_clean(&name);
}

/// A stage killed with SIGKILL is restarted by the supervisor and the stream carries on.
#[test]
fn a_crashed_stage_is_restarted() {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = slow_pipeline(dir.path());
    let name = unique_name("crash");
    let mut run = Running::start(dir.path(), &pipeline, &name, &["--set", "source.speed=5"]);
    wait_running(dir.path(), &name);
    let correct_pid = children_of(run.pid())
        .into_iter()
        .find(|pid| {
            std::fs::read_to_string(format!("/proc/{pid}/cmdline"))
                .is_ok_and(|c| c.contains("correct"))
        })
        .expect("the correct stage runs");
    unsafe { libc::kill(correct_pid, libc::SIGKILL) };
    let mut listing = String::new();
    let restarted = eventually(Duration::from_secs(10), || {
        let out = calflow(dir.path(), &["list", "--pipeline", &name]);
        listing = String::from_utf8_lossy(&out.stdout).into_owned();
        listing.lines().any(|l| {
            l.trim_start().starts_with("correct")
                && l.contains("running")
                && l.split_whitespace().nth(4) == Some("1")
        })
    });
    assert!(restarted, "correct was not restarted:\n{listing}");
    let out = calflow(
        dir.path(),
        &[
            "tap",
            "correct",
            "--count",
            "5",
            "--pipeline",
            &name,
            "--timeout",
            "10",
        ],
    );
    assert!(
        out.status.success(),
        "the restarted stage publishes: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    run.signal(libc::SIGTERM);
    let status = run
        .wait_timeout(Duration::from_secs(10))
        .expect("stops on SIGTERM");
    let log = run.stderr();
    assert!(status.success(), "{log}");
    assert!(
        log.contains("killed by signal 9"),
        "the crash is logged with its exit status:\n{log}"
    );
    assert_clean(&name);
}

/// SIGKILL to the launcher: its stages die with it, and the next run of the same pipeline
/// starts cleanly over whatever the dead processes left in shared memory.
#[test]
fn killing_the_launcher_leaves_no_orphans() {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = slow_pipeline(dir.path());
    let name = unique_name("orphan");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    wait_running(dir.path(), &name);
    let stages = children_of(run.pid());
    assert_eq!(stages.len(), 2);
    run.signal(libc::SIGKILL);
    run.wait_timeout(Duration::from_secs(5)).expect("killed");
    for pid in &stages {
        assert!(
            eventually(Duration::from_secs(5), || !alive(*pid)),
            "stage {pid} was orphaned"
        );
    }
    drop(run);

    let mut again = Running::start(dir.path(), &pipeline, &name, &[]);
    wait_running(dir.path(), &name);
    again.signal(libc::SIGINT);
    let status = again.wait_timeout(Duration::from_secs(10)).expect("stops");
    assert!(status.success(), "{}", again.stderr());
    assert_clean(&name);
}

/// A mistake in a pipeline file is one line naming the file, the line and the key.
#[test]
fn a_bad_pipeline_is_one_clear_line() {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = dir.path().join("bad.toml");
    std::fs::write(
        &pipeline,
        "[stages.source]\nkind = \"replay\"\npath = \"in.csv\"\nsped = 3\n",
    )
    .unwrap();
    let out = calflow(dir.path(), &["run", pipeline.to_str().unwrap()]);
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "one line: {err}");
    assert!(
        lines[0].contains("bad.toml:4:") && lines[0].contains("`sped`"),
        "{err}"
    );

    let out = calflow(
        dir.path(),
        &["run", pipeline.to_str().unwrap(), "--set", "nosuch.speed=2"],
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("--set nosuch.speed=2") && err.contains("no stage `nosuch`"),
        "{err}"
    );
}

/// replay → the stage `fix` (`stage`, its TOML table, reading `source`) → record, with `fix`
/// killed once mid-run by `kill`: the run drains, and the recording shows one hole, flagged
/// GAP, no sample missing anywhere else, seq only growing and the end of the file reached.
/// Renumbered from 0 after its restart, the stage's stream would be dropped by the recorder
/// as already seen until the numbers caught up: a jump in time with no GAP.
fn a_restarted_stage_numbers_on(stage: &str, prepare: fn(&Path), kill: impl Fn(&Running)) {
    let dir = tempfile::tempdir().unwrap();
    let n = 6000;
    let rate = 200.0;
    write_csv(&dir.path().join("in.csv"), n, rate, input_signal);
    prepare(dir.path());
    let pipeline = dir.path().join("p.toml");
    let text = format!(
        r#"
[stages.source]
kind = "replay"
path = "in.csv"
speed = 10
batch = 10

{stage}
[stages.sink]
kind = "record"
input = "fix"
path = "out.csv"
"#
    );
    std::fs::write(&pipeline, text).unwrap();
    let name = unique_name("killfix");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    wait_rows(&dir.path().join("out.csv"), 1000);
    kill(&run);
    let status = run
        .wait_timeout(Duration::from_secs(60))
        .expect("run ends by itself");
    let log = run.stderr();
    assert!(status.success(), "{log}");
    assert!(log.contains("killed by signal 9"), "{log}");
    assert_clean(&name);

    let rows = read_recording(&dir.path().join("out.csv"));
    let (t, seq, flags) = (0, 5, 6);
    let mut gaps = 0;
    for pair in rows.windows(2) {
        assert!(pair[1][seq] > pair[0][seq], "seq only grows: {pair:?}");
        if pair[1][flags] as u32 & calflow::runtime::records::flags::GAP != 0 {
            gaps += 1;
        } else {
            assert!(
                (pair[1][t] - pair[0][t] - 1.0 / rate).abs() < 1e-6,
                "no sample missing without a GAP: {pair:?}"
            );
        }
    }
    // The restarted stage resumed from its checkpoint and its writer's replay: no hole.
    assert_eq!(gaps, 0, "no hole where the stage died");
    assert_eq!(rows.len(), n, "every sample once");
    let last_t = (n - 1) as f64 / rate;
    assert!(
        (rows.last().unwrap()[t] - last_t).abs() < 1e-6,
        "the stream reaches the end of the file"
    );
}

/// A user's filter stage (the lowpass example, which runs through `run_filter`): it may
/// change the sample count, so it numbers on past its old stream after a restart.
#[test]
fn a_killed_custom_stage_resumes_without_a_hole() {
    let lowpass = example("lowpass");
    let stage = format!(
        "[stages.fix]\nkind = \"command\"\nexecutable = \"{}\"\ninput = \"source\"\nalpha = 0.25\n",
        lowpass.display()
    );
    a_restarted_stage_numbers_on(
        &stage,
        |_| {},
        |run| {
            let is_lowpass = |pid: &i32| {
                std::fs::read_to_string(format!("/proc/{pid}/cmdline"))
                    .is_ok_and(|c| c.starts_with(&*lowpass.to_string_lossy()))
            };
            let pid = children_of(run.pid())
                .into_iter()
                .find(is_lowpass)
                .expect("the filter runs");
            unsafe { libc::kill(pid, libc::SIGKILL) };
        },
    );
}

/// The network stage keeps its input's numbering, so its stream goes on after a restart.
#[test]
fn a_killed_infer_stage_resumes_without_a_hole() {
    let stage = "[stages.fix]\nkind = \"infer\"\ninput = \"source\"\nnetwork = \"net.json\"\n";
    a_restarted_stage_numbers_on(stage, train_a_network, |run| kill_stage(run, "fix"));
}

/// A small network in `dir/net.json`, trained briefly on a simulated table run.
fn train_a_network(dir: &Path) {
    for args in [
        &["sim", "table-train", "--seed", "1", "--out", "table.csv"][..],
        &[
            "train",
            "--input",
            "table.csv",
            "--output",
            "net.json",
            "--epochs",
            "2",
        ],
    ] {
        let out = calflow(dir, args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
}
