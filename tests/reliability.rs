//! Faults injected into real pipelines: stages killed with SIGKILL mid-run, taps that stall
//! or die, and the confinement of what a pipeline creates. See docs/reliability.md for what
//! each guarantees.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::demo::Demo;
use common::*;

/// The demo (sim → segment → integrate → rls → correct), with its estimator's state kept and
/// the corrected stream recorded. Paths are relative to the run's directory.
fn demo() -> Demo {
    with_source(Demo::sim(
        r#"scenario = "rail"
        seed = 3
        speed = 20
        references = "references.toml""#,
    ))
}

/// The demo's stages after `source`.
fn with_source(source: Demo) -> Demo {
    source
        .rls(
            r#"references = "references.toml"
        output = "calibration.json"
        state = "state.json""#,
        )
        .corrected()
        .record("sink", "correct", "corrected.csv")
}

fn write_demo(dir: &Path) -> std::path::PathBuf {
    let pipeline = dir.join("demo.toml");
    demo().write(&pipeline);
    pipeline
}

/// SIGKILL to `stage`, a stage that checkpoints, of pipeline `name`; returns once its
/// successor has resumed and saved a checkpoint of its own (a restart can take longer than
/// a fixed pause on a loaded machine, and a second kill before it would test less).
fn kill_and_await_resume(run: &Running, name: &str, stage: &str) {
    let checkpoint = std::env::temp_dir()
        .join(format!("calflow-{name}-{}", run.pid()))
        .join(format!("{stage}.checkpoint"));
    let modified = || {
        std::fs::metadata(&checkpoint)
            .and_then(|m| m.modified())
            .ok()
    };
    assert!(
        modified().is_some(),
        "{stage} has no checkpoint to resume from yet"
    );
    kill_stage(run, stage);
    let killed_at = std::time::SystemTime::now();
    assert!(
        eventually(Duration::from_secs(20), || modified()
            .is_some_and(|t| t > killed_at)),
        "{stage} never checkpointed after its restart"
    );
}

fn run_to_end(run: &mut Running) -> String {
    let status = run
        .wait_timeout(Duration::from_secs(40))
        .expect("the run ends by itself");
    let log = run.stderr();
    assert!(status.success(), "calflow run failed: {log}");
    log
}

/// The calibration in `dir` is the fault-free one of `clean_dir` (`expected`, its
/// parameters): every parameter within 1e-9, the same equation counts.
fn assert_same_calibration(dir: &Path, clean_dir: &Path, expected: &[f64]) {
    let got = parameters(&dir.join("calibration.json"));
    for (i, (g, e)) in got.iter().zip(expected).enumerate() {
        assert!((g - e).abs() < 1e-9, "parameter {i}: {g} vs fault-free {e}");
    }
    assert_eq!(
        equations(&dir.join("calibration.json")),
        equations(&clean_dir.join("calibration.json")),
        "the same equations, none lost or counted twice"
    );
}

/// The demo run once without faults, in its own directory.
fn fault_free_calibration() -> (tempfile::TempDir, Vec<f64>) {
    fault_free_run(demo().text(), |_| {})
}

/// `text` run once without faults, in its own directory made ready by `prepare`.
fn fault_free_run(text: String, prepare: fn(&Path)) -> (tempfile::TempDir, Vec<f64>) {
    let dir = tempfile::tempdir().unwrap();
    prepare(dir.path());
    let pipeline = dir.path().join("pipeline.toml");
    std::fs::write(&pipeline, text).unwrap();
    let name = unique_name("clean");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    run_to_end(&mut run);
    assert_clean(&name);
    let values = parameters(&dir.path().join("calibration.json"));
    (dir, values)
}

/// kill -9 of the recorder, of the estimator (twice) and of the corrector mid-run: the
/// estimator resumes from its state and the regressors' history, so the final calibration is
/// the fault-free one to within 1e-9, no equation lost or counted twice; the corrected stream
/// goes on in the source's numbering with the corrector's hole flagged GAP, and is corrected
/// again at once; the recorder's own crash leaves no hole and no row twice in its file.
#[test]
fn killing_rls_and_correct_loses_no_equation() {
    let clean = std::thread::spawn(fault_free_calibration);
    let dir = tempfile::tempdir().unwrap();
    let pipeline = write_demo(dir.path());
    let name = unique_name("killrls");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    let state = dir.path().join("state.json");
    assert!(
        eventually(Duration::from_secs(10), || state.exists()),
        "the estimator never saved its state"
    );
    kill_and_await_resume(&run, &name, "sink");
    kill_stage(&run, "rls");
    std::thread::sleep(Duration::from_millis(700));
    kill_stage(&run, "rls");
    kill_stage(&run, "correct");
    let log = run_to_end(&mut run);
    assert_eq!(log.matches("killed by signal 9").count(), 4, "{log}");
    assert!(
        log.contains("stage{name=sink}: resuming from the checkpoint"),
        "{log}"
    );
    assert_clean(&name);

    let (clean_dir, expected) = clean.join().unwrap();
    assert_same_calibration(dir.path(), clean_dir.path(), &expected);

    let rows = read_recording(&dir.path().join("corrected.csv"));
    let (seq, flags) = (5, 6);
    assert_eq!(
        rows[0][seq], 0.0,
        "the recording still starts at the first sample"
    );
    let mut holes = 0;
    for (i, pair) in rows.windows(2).enumerate() {
        let (before, after) = (&pair[0], &pair[1]);
        assert!(
            after[seq] > before[seq],
            "seq only grows: {before:?} {after:?}"
        );
        if after[seq] > before[seq] + 1.0 {
            holes += 1;
            assert_eq!(after[flags] as u32 & 1, 1, "the first after a hole is GAP");
            // rls connects new readers every 0.1 s: 2 s of samples at speed 20.
            let late = &rows[(i + 1 + 400).min(rows.len() - 1)];
            assert_eq!(late[flags] as u32 & 4, 4, "corrected again within a tick");
        }
    }
    assert_eq!(
        holes, 0,
        "correct resumed from its writer's replay: no hole"
    );
    // Without a hole the check above never runs: the restarted corrector passes on what its
    // writer replays uncorrected until the estimate reaches it, then corrects again, to the
    // end. So once corrected, the stream has one uncorrected stretch at most, and ends
    // corrected.
    let corrected: Vec<bool> = rows.iter().map(|r| r[flags] as u32 & 4 != 0).collect();
    let first = corrected.iter().position(|&c| c).expect("corrected at all");
    let lapses = corrected[first..]
        .windows(2)
        .filter(|pair| pair[0] && !pair[1])
        .count();
    assert!(
        lapses <= 1,
        "{lapses} uncorrected stretches after the first correction"
    );
    assert!(
        corrected.last() == Some(&true),
        "the stream ends uncorrected"
    );
}

/// kill -9 of the simulator, then of the detector, of the integrator and of the detector
/// again, mid-run: the simulator skips what it had sent and goes on from its checkpoint; the
/// others resume from theirs and have their writers replay what they had not yet
/// checkpointed. So the detector's stream has no hole and the final calibration is the
/// fault-free one, with the same equations: no motion lost, none counted twice.
#[test]
fn killing_the_source_segment_and_integrate_loses_nothing() {
    let clean = std::thread::spawn(fault_free_calibration);
    let dir = tempfile::tempdir().unwrap();
    // At half the demo's speed, so that the session outlasts the kills.
    let text = demo()
        .text()
        .replace(r#"input = "correct""#, r#"input = "segment/samples""#)
        .replace("speed = 20", "speed = 10");
    let pipeline = dir.path().join("demo.toml");
    std::fs::write(&pipeline, text).unwrap();
    let name = unique_name("killseg");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    // Samples flowing through every stage, so each has a checkpoint.
    wait_rows(&dir.path().join("corrected.csv"), 2000);
    // Each stage's reader must have checkpointed past the stage's restart before the next
    // kill: a writer that restarted can replay only what it has sent since (see
    // docs/reliability.md).
    let settle = Duration::from_millis(1000);
    kill_and_await_resume(&run, &name, "source");
    std::thread::sleep(settle);
    kill_and_await_resume(&run, &name, "segment");
    std::thread::sleep(settle);
    kill_and_await_resume(&run, &name, "integrate");
    std::thread::sleep(settle);
    kill_and_await_resume(&run, &name, "segment");
    let log = run_to_end(&mut run);
    assert_eq!(log.matches("killed by signal 9").count(), 4, "{log}");
    assert_eq!(
        log.matches("resuming from the checkpoint").count(),
        4,
        "{log}"
    );
    assert_clean(&name);

    let rows = read_recording(&dir.path().join("corrected.csv"));
    let (seq, flags) = (5, 6);
    assert_eq!(
        rows[0][seq], 0.0,
        "the stream starts at the source's first sample"
    );
    for pair in rows.windows(2) {
        assert_eq!(pair[1][seq], pair[0][seq] + 1.0, "no hole, nothing twice");
        assert_eq!(pair[1][flags] as u32 & 1, 0, "no GAP");
    }

    let (clean_dir, expected) = clean.join().unwrap();
    assert_same_calibration(dir.path(), clean_dir.path(), &expected);
}

/// The demo with a recorded session replayed as its source.
fn replay_demo() -> String {
    with_source(Demo::source("replay", "path = \"session.csv\"\nspeed = 10")).text()
}

/// The session the replay demo replays, and its references, from `calflow sim`.
fn record_session(dir: &Path) {
    let status = std::process::Command::new(CALFLOW)
        .args(["sim", "rail", "--seed", "3", "--out", "session.csv"])
        .args(["--refs", "references.toml"])
        .current_dir(dir)
        .status()
        .unwrap();
    assert!(status.success());
}

/// kill -9 of a `replay` source, twice, mid-run: it skips what it had sent and goes on from
/// its checkpoint, so the final calibration is the fault-free replay's and the corrected
/// stream has every sample once.
#[test]
fn killing_a_replay_source_loses_nothing() {
    let clean = std::thread::spawn(|| fault_free_run(replay_demo(), record_session));
    let dir = tempfile::tempdir().unwrap();
    record_session(dir.path());
    let pipeline = dir.path().join("pipeline.toml");
    std::fs::write(&pipeline, replay_demo()).unwrap();
    let name = unique_name("killreplay");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    // Samples flowing, so the source has a checkpoint.
    wait_rows(&dir.path().join("corrected.csv"), 2000);
    kill_and_await_resume(&run, &name, "source");
    kill_and_await_resume(&run, &name, "source");
    let log = run_to_end(&mut run);
    assert_eq!(
        log.matches("stage{name=source}: resuming from the checkpoint")
            .count(),
        2,
        "{log}"
    );
    assert_clean(&name);

    let rows = read_recording(&dir.path().join("corrected.csv"));
    assert_eq!(rows[0][5], 0.0);
    for pair in rows.windows(2) {
        assert_eq!(pair[1][5], pair[0][5] + 1.0, "no hole, nothing twice");
    }
    let (clean_dir, expected) = clean.join().unwrap();
    assert_eq!(
        rows.len(),
        read_recording(&clean_dir.path().join("corrected.csv")).len()
    );
    assert_same_calibration(dir.path(), clean_dir.path(), &expected);
}

/// A fast pipeline (`speed = 0`) with a recorder on the lossless edge of the source.
const FAST: &str = r#"
[stages.source]
kind = "sim"
scenario = "rail"
rate = 1000
speed = 0

[stages.sink]
kind = "record"
input = "source"
path = "out.csv"
"#;

fn timed_fast_run(dir: &Path, name: &str) -> Duration {
    let pipeline = dir.join("fast.toml");
    std::fs::write(&pipeline, FAST).unwrap();
    let start = Instant::now();
    let mut run = Running::start(dir, &pipeline, name, &[]);
    run_to_end(&mut run);
    start.elapsed()
}

fn assert_every_seq(path: &Path) -> usize {
    let rows = read_recording(path);
    assert!(rows.len() > 10_000, "a long run: {} rows", rows.len());
    for (i, row) in rows.iter().enumerate() {
        assert_eq!(
            row[5] as usize,
            i,
            "seq {i} is there: {:?}",
            &rows[i - 1..i + 1]
        );
        assert_eq!(row[6] as u32 & 1, 0, "no GAP at {i}");
    }
    rows.len()
}

/// A tap that never reads and one that is killed mid-run do not slow the pipeline nor make it
/// lose a sample on the lossless edge.
#[test]

fn a_stalled_and_a_dead_tap_cost_the_pipeline_nothing() {
    use calflow::runtime::port::{public_name, Flavour, Input};
    use calflow::runtime::records::Sample;
    use iceoryx2::prelude::*;

    let dir = tempfile::tempdir().unwrap();
    let baseline = timed_fast_run(dir.path(), &unique_name("base"));
    let n = assert_every_seq(&dir.path().join("out.csv"));

    let name = unique_name("stall");
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    // Subscribed before the pipeline starts, and never drained.
    let stalled = Input::<Sample>::open(
        &node,
        &public_name(&name, "source", "samples"),
        Flavour::Public,
    )
    .unwrap();
    let pipeline = dir.path().join("fast.toml");
    std::fs::write(
        &pipeline,
        FAST.replace("speed = 0", "speed = 0\nloop = false"),
    )
    .unwrap();
    let start = Instant::now();
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    // A second tap, killed while the stream flows: it leaves a dead subscriber behind.
    let mut tap = std::process::Command::new(CALFLOW)
        .args(["tap", "source", "--pipeline", &name, "--timeout", "20"])
        .current_dir(dir.path())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    std::thread::sleep(Duration::from_millis(300));
    tap.kill().unwrap();
    tap.wait().unwrap();
    run_to_end(&mut run);
    let stalled_time = start.elapsed();
    assert_eq!(assert_every_seq(&dir.path().join("out.csv")), n);
    assert!(
        stalled_time.as_secs_f64() < 2.0 * baseline.as_secs_f64() + 1.0,
        "with a stalled tap {stalled_time:?}, without {baseline:?}"
    );
    drop(stalled);
    drop(node);
    calflow::runtime::launcher::clean_stale_resources();
    assert_clean(&name);
}

/// Median time of three fast runs under `name`, and the samples each recorded (all of them).
fn median_fast_run(dir: &Path, name: &str) -> (Duration, usize) {
    let mut times = Vec::new();
    let mut counts = Vec::new();
    for _ in 0..3 {
        times.push(timed_fast_run(dir, name));
        counts.push(assert_every_seq(&dir.join("out.csv")));
    }
    assert!(counts.windows(2).all(|c| c[0] == c[1]), "{counts:?}");
    times.sort();
    (times[1], counts[0])
}

/// A Python subscriber (`tap.py --stall-after 1`) that reads one batch and then sleeps,
/// subscribed, through three fast runs: the recorder on the lossless edge gets every sample
/// and the runs take about as long as without it.
#[test]
fn a_sleeping_python_subscriber_costs_the_pipeline_nothing() {
    use calflow::runtime::port::{public_name, Flavour, Input};
    use calflow::runtime::records::Sample;
    use iceoryx2::prelude::*;
    use std::io::{BufRead, Read};

    let python = python();
    let dir = tempfile::tempdir().unwrap();
    let base_name = unique_name("pybase");
    let (baseline, n) = median_fast_run(dir.path(), &base_name);

    let name = unique_name("pysleep");
    // A fast run is over before Python has started, and the tap opens only a stream that
    // exists: create the stream here and let go of it once the tap has subscribed.
    let node = NodeBuilder::new().create::<ipc::Service>().unwrap();
    let creator = Input::<Sample>::open(
        &node,
        &public_name(&name, "source", "samples"),
        Flavour::Public,
    )
    .unwrap();
    let mut tap = Sleeper(
        std::process::Command::new(python)
            .arg(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/examples/python/tap.py"
            ))
            .args([&name, "source", "--stall-after", "1"])
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .unwrap(),
    );
    let mut stdout = std::io::BufReader::new(tap.0.stdout.take().unwrap());
    let mut header = String::new();
    stdout.read_line(&mut header).unwrap();
    assert_eq!(
        header.trim_end(),
        calflow::io::csv::Layout::stream().header(),
        "the tap has subscribed"
    );
    drop(creator);
    drop(node);

    let (stalled, m) = median_fast_run(dir.path(), &name);
    assert_eq!(m, n, "the same samples with and without the sleeper");
    unsafe { libc::kill(tap.0.id() as i32, libc::SIGTERM) };
    let status = tap.0.wait().unwrap();
    let mut rows = String::new();
    stdout.read_to_string(&mut rows).unwrap();
    let mut stderr = String::new();
    tap.0
        .stderr
        .take()
        .unwrap()
        .read_to_string(&mut stderr)
        .unwrap();
    assert_eq!(status.code(), Some(130), "stopped by SIGTERM: {stderr}");
    let header = calflow::io::csv::Layout::stream().header();
    let seq_column = header.split(',').position(|c| c == "seq").unwrap();
    let first_seq = rows.lines().next().map(|r| r.split(',').nth(seq_column));
    assert!(
        first_seq == Some(Some("0")) && rows.lines().count() == 1,
        "the tap read the first batch's first sample and no more: {rows}"
    );
    assert!(stderr.contains("stalled after 1 samples"), "{stderr}");
    // The sleeper costs the source a copy of each batch into the public stream.
    assert!(
        stalled.as_secs_f64() < 2.0 * baseline.as_secs_f64(),
        "median run with a sleeping Python subscriber {stalled:?}, without {baseline:?}"
    );
    eprintln!(
        "RATIO {:.2}",
        stalled.as_secs_f64() / baseline.as_secs_f64()
    );
    assert_clean(&base_name);
    assert_clean(&name);
}

/// The sleeping tap, stopped if a failed assertion leaves it running.
struct Sleeper(std::process::Child);

impl Drop for Sleeper {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            unsafe { libc::kill(self.0.id() as i32, libc::SIGTERM) };
            let _ = self.0.wait();
        }
    }
}

/// Sockets (by inode) in the kernel's TCP and UDP tables.
fn network_sockets() -> Vec<String> {
    let mut inodes = Vec::new();
    for table in ["tcp", "tcp6", "udp", "udp6"] {
        let Ok(text) = std::fs::read_to_string(format!("/proc/net/{table}")) else {
            continue;
        };
        inodes.extend(
            text.lines()
                .skip(1)
                .filter_map(|l| l.split_whitespace().nth(9).map(str::to_string)),
        );
    }
    inodes
}

fn mode(path: &Path) -> u32 {
    use std::os::unix::fs::PermissionsExt;
    std::fs::metadata(path).unwrap().permissions().mode() & 0o777
}

/// What a pipeline creates is its user's alone: iceoryx2's shared memory and sockets are
/// owner-only, the files it writes follow the umask (077 here, so 0600); it runs only the
/// executables the pipeline names (here calflow itself) and no stage holds a network socket.
#[test]
fn a_pipeline_is_confined_to_its_user() {
    use std::os::unix::fs::MetadataExt;
    use std::os::unix::process::CommandExt;

    let dir = tempfile::tempdir().unwrap();
    let pipeline = write_demo(dir.path());
    let name = unique_name("confine");
    let mut command = std::process::Command::new(CALFLOW);
    command
        .args(["run", pipeline.to_str().unwrap(), "--name", &name])
        .args(["--status-every", "0", "--set", "source.speed=5"])
        .current_dir(dir.path())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped());
    // SAFETY: umask is async-signal-safe.
    unsafe {
        command.pre_exec(|| {
            libc::umask(0o077);
            Ok(())
        });
    }
    let mut run = Running {
        child: command.spawn().unwrap(),
        name: name.clone(),
    };
    assert!(eventually(Duration::from_secs(10), || {
        dir.path().join("state.json").exists() && children_of(run.pid()).len() == 6
    }));

    let net = network_sockets();
    for pid in children_of(run.pid()) {
        let cmdline = std::fs::read_to_string(format!("/proc/{pid}/cmdline")).unwrap();
        assert!(
            cmdline.starts_with(&format!("{CALFLOW}\0stage\0")),
            "only calflow itself runs: {cmdline:?}"
        );
        assert!(children_of(pid).is_empty(), "a stage runs nothing else");
        for fd in std::fs::read_dir(format!("/proc/{pid}/fd"))
            .unwrap()
            .flatten()
        {
            let Ok(target) = std::fs::read_link(fd.path()) else {
                continue;
            };
            let target = target.to_string_lossy().to_string();
            if let Some(inode) = target
                .strip_prefix("socket:[")
                .and_then(|s| s.strip_suffix(']'))
            {
                assert!(
                    !net.iter().any(|n| n == inode),
                    "stage {pid} holds a network socket"
                );
            }
        }
    }
    let uid = unsafe { libc::getuid() };
    for shared in ["/dev/shm", "/tmp/iceoryx2", "/tmp/iceoryx2/services"] {
        let Ok(entries) = std::fs::read_dir(shared) else {
            continue;
        };
        for entry in entries.flatten() {
            let path = entry.path();
            let Ok(meta) = std::fs::symlink_metadata(&path) else {
                continue;
            };
            let file = entry.file_name().to_string_lossy().to_string();
            // global_mgmt is iceoryx2's one machine-wide file, shared by all its users.
            if meta.is_dir()
                || meta.uid() != uid
                || !file.starts_with("iox2_")
                || file.ends_with("global_mgmt")
            {
                continue;
            }
            assert_eq!(meta.mode() & 0o077, 0, "{path:?} is open to others");
        }
    }
    run.signal(libc::SIGTERM);
    run_to_end(&mut run);
    for file in [
        "calibration.json",
        "state.json",
        "corrected.csv",
        "references.toml",
    ] {
        assert_eq!(mode(&dir.path().join(file)), 0o600, "{file}");
    }
    assert_clean(&name);
}

/// kill -9 of a process that is opening or closing its ports (`calflow list` here, a stage
/// in a run) can leave a dead node whose details are lost, which iceoryx2's own clean-up
/// fails on for ever: every later run warned `cannot remove stale resources: InternalError
/// node=`. The clean-up every run starts with removes such a node.
#[test]
fn a_dead_node_whose_details_were_lost_is_removed() {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = dir.path().join("demo.toml");
    Demo::sim("seed = 2\nspeed = 1\nreferences = \"refs.toml\"")
        .rls(r#"references = "refs.toml""#)
        .write(&pipeline);
    let name = unique_name("nodeless");
    let run = Running::start(dir.path(), &pipeline, &name, &[]);
    wait_listing(dir.path(), &name, "the demo running", |l| {
        is_running(l, "source")
    });
    let mut killed = Vec::new();
    let mut unremovable = 0;
    // The race is met by about one kill in forty; the kills stop once it has been.
    for i in 0..300u64 {
        let mut list = std::process::Command::new(CALFLOW)
            .args(["list", "--pipeline", &name])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .unwrap();
        std::thread::sleep(Duration::from_millis(5 + (i * 37) % 400));
        let _ = list.kill();
        let _ = list.wait();
        killed.push(list.id());
        if i % 10 == 9 {
            unremovable = try_removing_dead_nodes_of(&killed);
            if unremovable > 0 {
                break;
            }
        }
    }
    assert!(
        unremovable > 0,
        "none of {} kills left a dead node that iceoryx2 cannot remove",
        killed.len()
    );
    let removed = eventually(Duration::from_secs(5), || {
        calflow::runtime::launcher::clean_stale_resources();
        try_removing_dead_nodes_of(&killed) == 0
    });
    assert!(removed, "dead nodes without details left");
    drop(run);
    assert_clean(&name);
}

/// A process killed between creating a shared-memory segment and sizing it leaves it empty (or
/// unreadable, before it is initialised),
/// and iceoryx2 0.10's clean-up of that process's node then waits for ever: a run's start
/// (and this suite) hung on it. The clean-up every run starts with removes such a segment
/// once it has been empty for a second, and leaves one that a live process is sizing.
#[test]
fn an_empty_segment_a_killed_process_left_is_removed() {
    let dir = std::path::Path::new("/dev/shm");
    let tag = unique_name("unsized");
    let old = dir.join(format!("iox2_{tag}_old.connection"));
    let new = dir.join(format!("iox2_{tag}_new.connection"));
    let file = std::fs::File::create(&old).unwrap();
    file.set_modified(std::time::SystemTime::now() - Duration::from_secs(5))
        .unwrap();
    std::fs::File::create(&new).unwrap();
    // Sized but never made readable: its creator died before initialising it.
    use std::os::unix::fs::PermissionsExt;
    let uninitialised = dir.join(format!("iox2_{tag}_uninitialised.event_mgmt"));
    std::fs::write(&uninitialised, [0u8; 87]).unwrap();
    std::fs::set_permissions(&uninitialised, std::fs::Permissions::from_mode(0o200)).unwrap();
    std::fs::File::options()
        .write(true)
        .open(&uninitialised)
        .unwrap()
        .set_modified(std::time::SystemTime::now() - Duration::from_secs(5))
        .unwrap();
    calflow::runtime::launcher::clean_stale_resources();
    let left = [&old, &new, &uninitialised].map(|p| p.exists());
    for path in [&new, &old, &uninitialised] {
        let _ = std::fs::remove_file(path);
    }
    let [old_left, new_left, uninitialised_left] = left;
    assert!(
        !uninitialised_left,
        "an unreadable segment 5 s old was kept"
    );
    assert!(!old_left, "an empty segment 5 s old was kept");
    assert!(new_left, "a segment being made was removed");
}

/// Has iceoryx2 remove each dead node made by one of `pids`; how many it could not remove.
fn try_removing_dead_nodes_of(pids: &[u32]) -> usize {
    use iceoryx2::node::NodeView;
    use iceoryx2::prelude::*;
    // A kill between creating a segment and sizing it leaves an empty one, on which iceoryx2's
    // clean-up below would wait for ever (calflow's own clean-up removes such segments first).
    calflow::runtime::launcher::remove_unfinished_shared_memory(
        Config::global_config(),
        Duration::from_millis(100),
    );
    let mut unremovable = 0;
    let _ = Node::<ipc::Service>::list(Config::global_config(), |state| {
        if let NodeState::Dead(dead) = state {
            let pid = dead.id().pid::<ipc::Service>();
            if pid.is_ok_and(|p| pids.contains(&(p.value() as u32)))
                && dead.try_remove_stale_resources().is_err()
            {
                unremovable += 1;
            }
        }
        CallbackProgression::Continue
    });
    unremovable
}

/// Fills the tmpfs at `dir` until `room` bytes are left, with a file `filler`.
fn fill_leaving(dir: &Path, room: u64) {
    use std::io::Write;
    let path = dir.join("filler");
    let mut filler = std::fs::File::create(&path).unwrap();
    let block = [0u8; 1024];
    while filler.write_all(&block).is_ok() {}
    let len = filler.metadata().unwrap().len();
    filler.set_len(len.saturating_sub(room)).unwrap();
}

/// A checkpoint on a disk that has filled up: a save in place goes on (it needs no room), a
/// save that outgrows its copy fails with the disk's error and leaves the last save whole
/// and nothing beside it, and the next save that fits goes on in place.
#[test]
fn a_full_disk_keeps_the_last_checkpoint_whole() {
    use calflow::io::slot_file::{read_newest, SlotFile};
    let dir = tempfile::tempdir().unwrap();
    let disk = FullDisk::at(&dir.path().join("disk"));
    let FullDisk::Tmpfs(root) = &disk else {
        eprintln!("skipped: a checkpoint cannot live on /dev/full, and no tmpfs could be mounted");
        return;
    };
    let path = root.join("stage.checkpoint");
    let mut file = SlotFile::create(&path, b"first").unwrap();
    fill_leaving(root, 0);
    file.write(b"second").unwrap();
    assert_eq!(read_newest(&path).unwrap(), b"second");
    let err = file
        .write(&[7; 5000])
        .expect_err("a larger file on a full disk");
    assert_eq!(err.raw_os_error(), Some(libc::ENOSPC), "{err}");
    assert_eq!(read_newest(&path).unwrap(), b"second");
    assert_eq!(files_in(root), ["filler", "stage.checkpoint"]);
    file.write(b"third").unwrap();
    assert_eq!(read_newest(&path).unwrap(), b"third");
}

/// A disk that fills under the run directory, where every stage saves its checkpoint: the
/// run ends at once with one line naming the checkpoint file and the disk's error (no
/// restarts: a full disk is no crash), leaves nothing there, and the previous calibration
/// stays as it was.
#[test]
fn a_full_disk_under_the_checkpoints_fails_the_run_and_keeps_the_previous_calibration() {
    let dir = tempfile::tempdir().unwrap();
    let disk = FullDisk::at(&dir.path().join("disk"));
    let FullDisk::Tmpfs(root) = &disk else {
        eprintln!(
            "skipped: a run directory cannot live on /dev/full, and no tmpfs could be mounted"
        );
        return;
    };
    // Room for one stage's checkpoint (two copies of 4 KiB), not for the others'.
    fill_leaving(root, 12 * 1024);
    let previous = "{\"a calibration\": \"made earlier\"}\n";
    std::fs::write(dir.path().join("calibration.json"), previous).unwrap();
    let pipeline = dir.path().join("pipeline.toml");
    Demo::sim("scenario = \"rail\"\nseed = 3\nspeed = 0\nreferences = \"references.toml\"")
        .rls("references = \"references.toml\"\noutput = \"calibration.json\"")
        .write(&pipeline);
    let name = unique_name("fullrundir");
    let mut run = Running::start_with(dir.path(), &pipeline, &name, &[], |command| {
        command.env("TMPDIR", root);
    });
    let (log, error) = run.fails_with_one_error(Duration::from_secs(60));
    assert!(
        error.contains(".checkpoint: cannot write the checkpoint: No space left on device"),
        "{log}"
    );
    assert!(
        !log.contains("restarting"),
        "a full disk is no crash: {log}"
    );
    assert_eq!(
        std::fs::read_to_string(dir.path().join("calibration.json")).unwrap(),
        previous
    );
    assert_eq!(files_in(root), ["filler"], "the run directory is removed");
    assert_clean(&name);
}
