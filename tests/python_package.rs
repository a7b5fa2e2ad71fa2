//! The Python package (`python/`, docs/python.md) against the real binary: its records have
//! the Rust layouts, its tap reads every record type a Rust writer sends, a stage written in
//! Python passes every sample on exactly (and after a `kill -9` numbers on like a Rust one),
//! the median example runs, and its `apply` equals `calflow apply`.
//!
//! Needs a Python with iceoryx2 and numpy (`scripts/test.sh` makes `.venv`): `$CALFLOW_PYTHON`,
//! or else `<manifest>/.venv/bin/python`. The package is taken from the work tree.

mod common;

use std::mem::{align_of, offset_of, size_of};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use calflow::io::calibration_file::CalibrationFile;
use calflow::io::csv::{read_readings, Units};
use calflow::runtime::port::Output;
use calflow::runtime::records::{
    CalibrationRecord, MarkAck, NoiseRecord, Record, ReferenceRecord, RegressorRecord, RestFields,
    Sample, SegmentRecord,
};
use calflow::runtime::status::{LauncherStatus, StageStats, StageStatus};
use common::*;

const MANIFEST_DIR: &str = env!("CARGO_MANIFEST_DIR");

fn example_script(name: &str) -> PathBuf {
    Path::new(MANIFEST_DIR).join("examples/python").join(name)
}

/// `python -c SCRIPT ARGS` in `dir` with the work tree's package; its stdout, or a panic
/// with its stderr.
fn python_output(dir: &Path, script: &str, args: &[&str]) -> String {
    let mut command = Command::new(python());
    command.args(["-c", script]).args(args).current_dir(dir);
    with_python_package(&mut command);
    let out = command.output().expect("run python");
    assert!(
        out.status.success(),
        "python failed ({}): {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// `type_name size align field:offset ...`, the format of `calflow.records.layout()`.
macro_rules! layout {
    ($type_name:expr, $t:ty; $($field:ident),+) => {
        format!(
            "{} {} {} {}",
            $type_name,
            size_of::<$t>(),
            align_of::<$t>(),
            [$(format!("{}:{}", stringify!($field), offset_of!($t, $field))),+].join(" ")
        )
    };
}

/// Every record of the package has the size, alignment and field offsets of its Rust twin:
/// a field added on one side only fails here.
#[test]
fn records_have_the_rust_layouts() {
    let rust = [
        layout!(Sample::TYPE_NAME, Sample; seq, t, ax, ay, az, temp, flags, segment, ref_ax,
            ref_ay, ref_az),
        layout!(CalibrationRecord::TYPE_NAME, CalibrationRecord; seq, t, equations, rejected,
            t_matrix, s_matrix, b, std_t, std_s, std_b, g, unobservable, model, references,
            motions, suspects, suspect_reference, suspect_t0, suspect_t1, suspect_direction,
            suspect_distance, suspect_residual, suspect_score, thermal, thermal_unobservable,
            temp_levels, reserved, t_ref, temp_range, thermal_scale, thermal_bias, thermal_bias2,
            std_thermal_scale, std_thermal_bias, std_thermal_bias2),
        layout!("calflow::Rest", RestFields; t0, t1, n, mean, std, temp),
        layout!(SegmentRecord::TYPE_NAME, SegmentRecord; seq, after_seq, kind, index, t0, t1,
            rest),
        layout!(RegressorRecord::TYPE_NAME, RegressorRecord; seq, kind, index, t0, t1,
            samples, p, p2, v, v2, rest_reading, sigma_p, sigma_v, before, after),
        layout!(ReferenceRecord::TYPE_NAME, ReferenceRecord; seq, t, kind, reserved,
            direction, distance, id),
        layout!(MarkAck::TYPE_NAME, MarkAck; seq, id, reference, motions, t0, t1, repeated,
            reserved),
        layout!(NoiseRecord::TYPE_NAME, NoiseRecord; seq, t, samples, rate, n, std_n, b, tau_b,
            k, std_k, walk_needed, points, reserved, tau, adev, error),
        layout!(StageStats::TYPE_NAME, StageStats; seq, t, records_in, records_out, gaps,
            lost, bad_input, rate_in, rate_out, extrapolated),
        layout!("calflow::StageStatus", StageStatus; name, kind, pid, state, restarts,
            last_exit),
        layout!(LauncherStatus::TYPE_NAME, LauncherStatus; seq, t, launcher_pid, stage_count,
            stages),
    ];
    let python = python_output(
        Path::new(MANIFEST_DIR),
        "import calflow.records as r; print(r.layout())",
        &[],
    );
    let python: Vec<&str> = python.lines().collect();
    assert_eq!(
        python, rust,
        "the package's layouts (left) differ from Rust's"
    );
}

/// A record of `T` whose every byte is `(i * 31 + salt) mod 256`: a field read at the wrong
/// offset, or a record of the wrong size, reads other bytes.
fn patterned<T: Record>(salt: u8) -> T {
    let bytes: Vec<u8> = (0..size_of::<T>())
        .map(|i| (i as u8).wrapping_mul(31).wrapping_add(salt))
        .collect();
    // SAFETY: every record is plain old data (integers and floats), any bytes are a value.
    unsafe { std::ptr::read_unaligned(bytes.as_ptr().cast::<T>()) }
}

fn bytes_of<T: Record>(record: &T) -> String {
    // SAFETY: reading the bytes of a plain-old-data record.
    let bytes =
        unsafe { std::slice::from_raw_parts((record as *const T).cast::<u8>(), size_of::<T>()) };
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// One stream of each record type, written by this process with calflow's own `Output`.
struct Writers {
    node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
    pipeline: String,
    streams: Vec<(String, String, Box<dyn FnMut()>)>,
}

impl Writers {
    fn add<T: Record + 'static>(&mut self, port: &str, salt: u8) {
        let stage = format!("w{salt}");
        let mut output =
            Output::<T>::open(&self.node, &self.pipeline, &stage, port).expect("open output");
        let record = patterned::<T>(salt);
        let expected = format!("{} {}", T::TYPE_NAME, bytes_of(&record));
        self.streams.push((
            format!("{stage}/{port}"),
            expected,
            Box::new(move || output.send_numbered(&[record]).expect("send")),
        ));
    }
}

/// `calflow.tap` reads every record type from a Rust writer, finds the type by its name, and
/// hands over exactly the bytes that were sent.
#[test]
fn tap_reads_every_record_type() {
    use iceoryx2::prelude::*;
    let pipeline = unique_name("pytypes");
    let node = NodeBuilder::new().create::<ipc::Service>().expect("node");
    let mut writers = Writers {
        node,
        pipeline: pipeline.clone(),
        streams: Vec::new(),
    };
    writers.add::<Sample>("samples", 1);
    writers.add::<CalibrationRecord>("calibration", 2);
    writers.add::<SegmentRecord>("segments", 3);
    writers.add::<RegressorRecord>("regressors", 4);
    writers.add::<ReferenceRecord>("marks", 5);
    writers.add::<MarkAck>("acks", 6);
    writers.add::<StageStats>("_stats", 7);
    writers.add::<LauncherStatus>("status", 8);
    let script = "import sys, calflow\n\
                  for stream in sys.argv[2:]:\n\
                  \x20   with calflow.tap(stream, pipeline=sys.argv[1], timeout=20) as t:\n\
                  \x20       batch = next(t)\n\
                  \x20       print(t.record.type_name, batch[:1].tobytes().hex(), flush=True)\n";
    let mut command = Command::new(python());
    command
        .args(["-c", script, &pipeline])
        .args(writers.streams.iter().map(|(stream, _, _)| stream))
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    with_python_package(&mut command);
    let mut tap = Guard::spawn("calflow.tap", &mut command);
    // Sent again and again: a tap joins when Python has started, and a sample stream sends
    // its public copy only while someone taps.
    let deadline = Instant::now() + Duration::from_secs(60);
    while tap.running() && Instant::now() < deadline {
        for (_, _, send) in &mut writers.streams {
            send();
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let (status, stdout, stderr) = tap.finish(Duration::from_secs(5));
    assert!(
        status.success(),
        "the Python tap failed ({status}): {stderr}"
    );
    let expected: Vec<&str> = writers.streams.iter().map(|(_, e, _)| e.as_str()).collect();
    assert_eq!(stdout.lines().collect::<Vec<_>>(), expected);
    drop(writers);
    assert_clean(&pipeline);
}

/// A CSV of `n` readings at 200 Hz whose values are multiples of 1/16: doubled exactly, and
/// printed by the recorder (9 decimals) exactly.
fn write_dyadic_csv(path: &Path, n: usize) {
    let mut text = String::from("t,ax,ay,az\n");
    for i in 0..n {
        let [x, y, z] = dyadic(i);
        text.push_str(&format!("{},{x},{y},{z}\n", i as f64 / 200.0));
    }
    std::fs::write(path, text).unwrap();
}

fn dyadic(i: usize) -> [f64; 3] {
    [
        (i % 16) as f64 / 16.0 - 0.5,
        -((i % 8) as f64) / 4.0,
        9.75 + (i % 4) as f64 / 8.0,
    ]
}

/// source (a replay at `speed`) → double (examples/python/gain.py, gain 2) → sink (record).
fn gain_pipeline(dir: &Path, samples: usize, speed: f64) -> PathBuf {
    write_dyadic_csv(&dir.join("in.csv"), samples);
    let text = format!(
        r#"[stages.source]
kind = "replay"
path = "in.csv"
speed = {speed}
loop = false

[stages.double]
kind = "command"
executable = "{}"
input = "source"
gain = 2.0

[stages.sink]
kind = "record"
input = "double"
path = "doubled.csv"
"#,
        example_script("gain.py").display()
    );
    let path = dir.join("gain.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// Every row of the recording is twice the source's reading of its `seq`, every seq from 0
/// to `samples - 1` once, in order, none flagged.
fn assert_doubled(recording: &Path, samples: usize, log: &str) {
    let rows = read_recording(recording);
    assert_eq!(rows.len(), samples, "rows recorded\n{log}");
    for (i, row) in rows.iter().enumerate() {
        let want = dyadic(i).map(|v| 2.0 * v);
        assert_eq!(row[5], i as f64, "row {i}: seq {}\n{log}", row[5]);
        assert_eq!(&row[1..4], &want[..], "row {i} is not twice the source");
        assert_eq!(row[6], 0.0, "row {i}: flags {}", row[6]);
    }
}

fn pid_running(launcher: i32, script: &str) -> Option<i32> {
    children_of(launcher).into_iter().find(|pid| {
        std::fs::read_to_string(format!("/proc/{pid}/cmdline"))
            .is_ok_and(|c| c.split('\0').any(|arg| arg.ends_with(script)))
    })
}

/// A pipeline with a Python gain stage records exactly twice the source, every sample; the
/// Python stage shows in `calflow list` with its rates; the run exits 0 and cleans up.
#[test]
fn python_gain_stage_doubles_every_sample() {
    const SAMPLES: usize = 2400;
    let dir = tempfile::tempdir().unwrap();
    let pipeline = gain_pipeline(dir.path(), SAMPLES, 2.0);
    let name = unique_name("pygain");
    let mut run = Running::start_with(dir.path(), &pipeline, &name, &[], with_python_package);
    let listing = wait_listing(dir.path(), &name, "the Python stage's rates", |listing| {
        stage_row(listing, "double")
            .is_some_and(|row| row[5].parse::<f64>().is_ok_and(|rate| rate > 0.0))
    });
    let row = stage_row(&listing, "double").unwrap();
    assert_eq!(row[1..2], ["command"], "{listing}");
    let status = run
        .wait_timeout(Duration::from_secs(60))
        .expect("the run ends");
    let log = run.stderr();
    assert!(status.success(), "calflow run failed ({status}):\n{log}");
    assert_doubled(&dir.path().join("doubled.csv"), SAMPLES, &log);
    assert_clean(&name);
}

/// `kill -9` of the Python stage mid-run: the launcher restarts it, it resumes from its
/// checkpoint and asks the source for the rest, and the recording is still exactly twice the
/// source, every seq once, no gap.
#[test]
fn killed_python_stage_restarts_and_numbers_on() {
    const SAMPLES: usize = 3000;
    let dir = tempfile::tempdir().unwrap();
    let pipeline = gain_pipeline(dir.path(), SAMPLES, 1.0);
    let name = unique_name("pykill");
    let mut run = Running::start_with(dir.path(), &pipeline, &name, &[], with_python_package);
    wait_rows(&dir.path().join("doubled.csv"), 600);
    kill_child(&run, "the Python stage", |launcher| {
        pid_running(launcher, "gain.py")
    });
    let status = run
        .wait_timeout(Duration::from_secs(60))
        .expect("the run ends");
    let log = run.stderr();
    assert!(status.success(), "calflow run failed ({status}):\n{log}");
    assert!(
        log.contains("killed by signal 9") && log.contains("asked for a replay"),
        "the stage was not restarted from its checkpoint:\n{log}"
    );
    assert_doubled(&dir.path().join("doubled.csv"), SAMPLES, &log);
    assert_clean(&name);
}

/// The median example (examples/python/median.toml) records the running median of 5 of the
/// simulator's readings, computed here again, and `numpy_tap.py` reads its stream while it
/// runs.
#[test]
fn median_example_runs_and_is_tapped() {
    let dir = tempfile::tempdir().unwrap();
    let name = unique_name("pymedian");
    let pipeline = example_script("median.toml");
    let mut run = Running::start_with(dir.path(), &pipeline, &name, &[], with_python_package);
    // The tap needs the stream to exist: the Python stage takes a while to start (longer on
    // a loaded machine, where the tap came first).
    wait_listing(dir.path(), &name, "the median stage running", |l| {
        is_running(l, "median")
    });
    let mut tap = Command::new(python());
    tap.arg(example_script("numpy_tap.py"))
        .args([&name, "median", "--count", "500", "--timeout", "30"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    with_python_package(&mut tap);
    let tapped = Guard::spawn("numpy_tap.py", &mut tap);
    let (status, tapped, tap_log) = tapped.finish(Duration::from_secs(60));
    assert!(
        status.success(),
        "numpy_tap.py failed ({status}): {tap_log}"
    );
    let status = run
        .wait_timeout(Duration::from_secs(90))
        .expect("the run ends");
    let log = run.stderr();
    assert!(status.success(), "calflow run failed ({status}):\n{log}");
    assert_clean(&name);

    let raw = read_recording(&dir.path().join(format!("{name}-raw.csv")));
    let smooth = read_recording(&dir.path().join(format!("{name}-smooth.csv")));
    assert!(raw.len() > 10_000, "{} raw rows", raw.len());
    assert_eq!(smooth.len(), raw.len(), "one smoothed sample per raw one");
    // The median of rounded values is the rounded median, so the 9-decimal recordings
    // compare exactly.
    for (i, row) in smooth.iter().enumerate() {
        for axis in 1..4 {
            let mut window: Vec<f64> = raw[i.saturating_sub(4)..=i]
                .iter()
                .map(|r| r[axis])
                .collect();
            window.sort_by(f64::total_cmp);
            let median = if window.len() % 2 == 1 {
                window[window.len() / 2]
            } else {
                (window[window.len() / 2 - 1] + window[window.len() / 2]) / 2.0
            };
            assert!(
                (row[axis] - median).abs() < 1e-9,
                "sample {i}, axis {axis}: {} recorded, median {median}",
                row[axis]
            );
        }
    }
    let differs = smooth
        .iter()
        .zip(&raw)
        .filter(|(s, r)| s[1..4] != r[1..4])
        .count();
    assert!(
        differs > raw.len() / 10,
        "the median changed only {differs} samples"
    );

    // The tap's rows: the header, then 500 consecutive samples that are the recording's.
    let mut lines = tapped.lines();
    assert_eq!(
        lines.next(),
        Some("seq,t,ax,ay,az,temp,flags,segment,ref_ax,ref_ay,ref_az")
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), 500, "{tap_log}");
    for row in &rows {
        let seq = row[0] as usize;
        let recorded = &smooth[seq];
        assert_eq!(recorded[5] as usize, seq);
        for axis in 0..3 {
            assert!(
                (row[2 + axis] - recorded[1 + axis]).abs() <= 5e-10,
                "seq {seq}: tapped {row:?}, recorded {recorded:?}"
            );
        }
    }
}

/// `calflow.apply(calflow.load_calibration(F), raw)` equals what `calflow apply --calibration
/// F` computes to 1e-12 (and its CSV to the 9 decimals it prints) on a simulated session with
/// the simulator's true calibration; a file of a newer schema is refused in the Rust words.
#[test]
fn apply_equals_calflow_apply() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let ok = |out: std::process::Output| {
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        )
    };
    ok(calflow(
        d,
        &[
            "sim",
            "rail",
            "--seed",
            "11",
            "--out",
            "raw.csv",
            "--truth",
            "truth.json",
        ],
    ));
    ok(calflow(
        d,
        &[
            "apply",
            "--calibration",
            "truth.json",
            "--input",
            "raw.csv",
            "--output",
            "rust.csv",
        ],
    ));
    let script = "import sys, numpy as np, calflow\n\
                  cal = calflow.load_calibration(sys.argv[1])\n\
                  raw = np.genfromtxt(sys.argv[2], delimiter=',', names=True)\n\
                  e = np.stack([raw['ax'], raw['ay'], raw['az']], axis=1)\n\
                  np.savetxt(sys.argv[3], calflow.apply(cal, e), fmt='%.17g', delimiter=',')\n";
    python_output(d, script, &["truth.json", "raw.csv", "python.csv"]);
    let python: Vec<Vec<f64>> = std::fs::read_to_string(d.join("python.csv"))
        .unwrap()
        .lines()
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    // What `calflow apply` computes, at full precision (its CSV has 9 decimals).
    let model = CalibrationFile::load(&d.join("truth.json"))
        .unwrap()
        .model();
    let raw = read_readings(&d.join("raw.csv"), Units::MetresPerSecond2).unwrap();
    let printed = read_recording(&d.join("rust.csv"));
    assert!(raw.len() > 1000, "only {} samples", raw.len());
    assert_eq!(python.len(), raw.len());
    assert_eq!(printed.len(), raw.len());
    let mut changed: f64 = 0.0;
    for (i, ((reading, py), cli)) in raw.iter().zip(&python).zip(&printed).enumerate() {
        let want = model.apply(&reading.a);
        for axis in 0..3 {
            assert!(
                (py[axis] - want[axis]).abs() <= 1e-12,
                "sample {i}, axis {axis}: Python {}, calflow {}",
                py[axis],
                want[axis]
            );
            // `calflow apply`'s own output, to the 9 decimals it prints.
            assert!(
                (py[axis] - cli[1 + axis]).abs() <= 5.1e-10,
                "sample {i}: {cli:?}"
            );
            changed = changed.max((want[axis] - reading.a[axis]).abs());
        }
    }
    assert!(
        changed > 1e-3,
        "the calibration changed nothing ({changed})"
    );

    let truth = std::fs::read_to_string(d.join("truth.json")).unwrap();
    let newer = truth.replacen("\"schema\": 2", "\"schema\": 4", 1);
    assert_ne!(newer, truth, "the truth file has `\"schema\": 2`");
    std::fs::write(d.join("new.json"), newer).unwrap();
    let rust = calflow(
        d,
        &[
            "apply",
            "--calibration",
            "new.json",
            "--input",
            "raw.csv",
            "--output",
            "x.csv",
        ],
    );
    assert!(!rust.status.success());
    let script = "import sys, calflow\n\
                  try:\n\
                  \x20   calflow.load_calibration(sys.argv[1])\n\
                  except calflow.CalibrationError as e:\n\
                  \x20   print(e)\n";
    let python = python_output(d, script, &["new.json"]);
    assert!(
        !python.trim().is_empty() && String::from_utf8_lossy(&rust.stderr).contains(python.trim()),
        "Python says `{}`, calflow apply:\n{}",
        python.trim(),
        String::from_utf8_lossy(&rust.stderr)
    );
}
