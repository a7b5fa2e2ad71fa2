//! The Python tap (`examples/python/tap.py`) against a real pipeline run by the real binary.
//!
//! The pipeline replays a CSV this test writes through a `correct` stage with a calibration
//! file this test writes; the values are dyadic rationals with few bits, so the corrected
//! values are exact in f64 whatever the order of operations, and the Python side must print
//! exactly them, in order, with no gap, until the stream ends.
//!
//! Needs a Python with the iceoryx2 package: `$CALFLOW_PYTHON`, or else
//! `<manifest>/.venv/bin/python`. Without one the tests fail and say how to set it up.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use calflow::runtime::records::{flags, CalibrationRecord, Sample};

mod common;
use common::{python, Guard};

const CALFLOW: &str = env!("CARGO_BIN_EXE_calflow");
const MANIFEST_DIR: &str = env!("CARGO_MANIFEST_DIR");

/// Replay rate and length: long enough for the tap to join well before the end.
const RATE_HZ: usize = 200;
const SAMPLES: usize = 1200; // 6 s at speed 1
/// The tap must print at least this many consecutive samples, all exact.
const MIN_RUN: usize = 300;

// ---------------------------------------------------------------------------------------------
// Processes

// ---------------------------------------------------------------------------------------------
// Python

fn tap_script() -> PathBuf {
    Path::new(MANIFEST_DIR).join("examples/python/tap.py")
}

fn tap_command(pipeline: &str, args: &[&str]) -> Command {
    let mut command = Command::new(python());
    command
        .arg(tap_script())
        .arg(pipeline)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    command
}

// ---------------------------------------------------------------------------------------------
// The pipeline and its data

fn unique_name(test: &str) -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    format!("pytap_{test}_{}_{nanos}", std::process::id())
}

/// The calibration the test writes: dyadic entries, so `T·E + S·(E∘E) + b` is exact.
const T: [[f64; 3]; 3] = [[2.0, 0.25, 0.0], [0.0, 0.5, -0.125], [0.125, 0.0, 4.0]];
const S: [f64; 3] = [0.0625, 0.0, 0.03125];
const B: [f64; 3] = [0.125, -0.25, 0.5];

/// Raw reading number `i`: multiples of 1/16 around 1 g on z.
fn raw(i: usize) -> [f64; 3] {
    [
        (i % 16) as f64 / 16.0 - 0.5,
        -((i % 8) as f64) / 4.0,
        9.75 + (i % 4) as f64 / 8.0,
    ]
}

fn time_of(i: usize) -> f64 {
    i as f64 / RATE_HZ as f64
}

/// What the `correct` stage must output for reading `i`, computed here independently.
fn corrected(i: usize) -> [f64; 3] {
    let e = raw(i);
    [0, 1, 2].map(|r| T[r][0] * e[0] + T[r][1] * e[1] + T[r][2] * e[2] + S[r] * e[r] * e[r] + B[r])
}

/// Writes `in.csv`, `cal.json` and `p.toml` into `dir`; returns the pipeline file.
fn write_pipeline(dir: &Path, name: &str, samples: usize, speed: f64) -> PathBuf {
    let mut csv = String::from("t,ax,ay,az\n");
    for i in 0..samples {
        let [x, y, z] = raw(i);
        // `{}` prints the shortest text that parses back to the same f64.
        csv.push_str(&format!("{},{x},{y},{z}\n", time_of(i)));
    }
    std::fs::write(dir.join("in.csv"), csv).unwrap();
    let s_matrix = [[S[0], 0.0, 0.0], [0.0, S[1], 0.0], [0.0, 0.0, S[2]]];
    let cal = serde_json::json!({ "T": T, "S": s_matrix, "b": B, "g": 9.80665 });
    std::fs::write(dir.join("cal.json"), cal.to_string()).unwrap();
    let toml = format!(
        r#"name = "{name}"

[stages.source]
kind = "replay"
path = "in.csv"
speed = {speed}
loop = false

[stages.correct]
kind = "correct"
input = "source"
calibration = "cal.json"
"#
    );
    let path = dir.join("p.toml");
    std::fs::write(&path, toml).unwrap();
    path
}

fn start_pipeline(dir: &Path, pipeline_file: &Path) -> Guard {
    Guard::spawn(
        "calflow run",
        Command::new(CALFLOW)
            .arg("run")
            .arg(pipeline_file)
            .args(["--status-every", "0"])
            .current_dir(dir)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped()),
    )
}

/// Every iceoryx2 service (any messaging pattern) whose name starts with `prefix`.
fn services_with_prefix(prefix: &str) -> Vec<String> {
    use iceoryx2::prelude::*;
    set_log_level(LogLevel::Error); // not the "no config file" warning
    let mut names = Vec::new();
    ipc::Service::list(iceoryx2::config::Config::global_config(), |service| {
        let name = service.static_details.name().to_string();
        if name.starts_with(prefix) {
            names.push(name);
        }
        CallbackProgression::Continue
    })
    .expect("list iceoryx2 services");
    names.sort();
    names
}

/// Waits until the public stream `calflow/<pipeline>/<stage>/samples` exists.
fn wait_for_stream(pipeline: &str, stage: &str, run: &mut Guard) {
    let service = format!("calflow/{pipeline}/{stage}/samples");
    let deadline = Instant::now() + Duration::from_secs(10);
    while !services_with_prefix(&service).contains(&service) {
        if let Some(status) = run.wait_timeout(Duration::ZERO) {
            panic!("the pipeline exited ({status}) before `{service}` appeared");
        }
        assert!(
            Instant::now() < deadline,
            "`{service}` did not appear in 10 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// One line of the tap's CSV.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Row {
    seq: u64,
    t: f64,
    a: [f64; 3],
    flags: u32,
}

fn parse_rows(stdout: &str) -> Vec<Row> {
    let mut lines = stdout.lines();
    assert_eq!(
        lines.next(),
        Some(calflow::io::csv::Layout::stream().header().as_str()),
        "the tap's first line is the CSV header\n{stdout}"
    );
    lines
        .map(|line| {
            let f: Vec<&str> = line.split(',').collect();
            assert_eq!(f.len(), 11, "eleven columns in `{line}`");
            let num = |s: &str| -> f64 {
                s.parse()
                    .unwrap_or_else(|_| panic!("`{s}` in `{line}` is not a number"))
            };
            Row {
                t: num(f[0]),
                a: [num(f[1]), num(f[2]), num(f[3])],
                seq: f[5].parse().expect("seq"),
                flags: f[6].parse().expect("flags"),
            }
        })
        .collect()
}

/// Runs of consecutive `seq`, as (first index, length).
fn runs(rows: &[Row]) -> Vec<(usize, usize)> {
    let mut out = Vec::new();
    let mut start = 0;
    for i in 1..=rows.len() {
        if i == rows.len() || rows[i].seq != rows[i - 1].seq + 1 {
            if i > start {
                out.push((start, i - start));
            }
            start = i;
        }
    }
    out
}

/// Every row is exactly the corrected reading its `seq` names (the replay numbers the file's
/// rows from 0).
fn assert_exact(rows: &[Row]) {
    for row in rows {
        let i = row.seq as usize;
        assert!(
            i < SAMPLES,
            "seq {} beyond the file's {SAMPLES} rows",
            row.seq
        );
        let want = corrected(i);
        assert!(
            row.t.to_bits() == time_of(i).to_bits()
                && row.a.map(f64::to_bits) == want.map(f64::to_bits),
            "seq {}: the tap printed t={} a={:?}, the correction gives t={} a={want:?}",
            row.seq,
            row.t,
            row.a,
            time_of(i)
        );
        assert_eq!(
            row.flags,
            flags::CORRECTED,
            "seq {}: flags {:#x}, want CORRECTED only",
            row.seq,
            row.flags
        );
    }
}

// ---------------------------------------------------------------------------------------------
// Tests

/// The ctypes twins have the Rust layout (the Python side asserts the same numbers on import).
#[test]
fn ctypes_twins_have_the_rust_sizes() {
    let script = "import sys, ctypes; sys.path.insert(0, sys.argv[1]); import records as r; \
                  print(ctypes.sizeof(r.Sample), ctypes.alignment(r.Sample), r.Sample.type_name()); \
                  print(ctypes.sizeof(r.CalibrationRecord), ctypes.alignment(r.CalibrationRecord), \
                  r.CalibrationRecord.type_name()); \
                  print(*[f for f, _ in r.Sample._fields_]); \
                  print(*[f for f, _ in r.CalibrationRecord._fields_])";
    let out = Command::new(python())
        .args(["-c", script])
        .arg(Path::new(MANIFEST_DIR).join("examples/python"))
        .output()
        .expect("run python");
    assert!(
        out.status.success(),
        "records.py failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(
        lines[0],
        format!(
            "{} {} calflow::Sample",
            std::mem::size_of::<Sample>(),
            std::mem::align_of::<Sample>()
        )
    );
    assert_eq!(std::mem::size_of::<Sample>(), 80);
    assert_eq!(
        lines[1],
        format!(
            "{} {} calflow::Calibration",
            std::mem::size_of::<CalibrationRecord>(),
            std::mem::align_of::<CalibrationRecord>()
        )
    );
    assert_eq!(
        lines[2],
        "seq t ax ay az temp flags segment ref_ax ref_ay ref_az"
    );
    assert_eq!(
        lines[3],
        "seq t equations rejected t_matrix s_matrix b std_t std_s std_b g unobservable model references motions \
         suspects suspect_reference suspect_t0 suspect_t1 suspect_direction suspect_distance \
         suspect_residual suspect_score thermal thermal_unobservable temp_levels reserved t_ref \
         temp_range thermal_scale thermal_bias thermal_bias2 std_thermal_scale std_thermal_bias \
         std_thermal_bias2"
    );
    // Field offsets agree too (the order, not just the total, matters).
    let offsets = "import sys; sys.path.insert(0, sys.argv[1]); import records as r; \
                   print(*[getattr(r.Sample, f).offset for f, _ in r.Sample._fields_]); \
                   print(*[getattr(r.CalibrationRecord, f).offset for f, _ in r.CalibrationRecord._fields_])";
    let out = Command::new(python())
        .args(["-c", offsets])
        .arg(Path::new(MANIFEST_DIR).join("examples/python"))
        .output()
        .expect("run python");
    let text = String::from_utf8(out.stdout).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    let s = Sample::default();
    let base = &s as *const Sample as usize;
    let sample_offsets = [
        &s.seq as *const u64 as usize,
        &s.t as *const f64 as usize,
        &s.ax as *const f64 as usize,
        &s.ay as *const f64 as usize,
        &s.az as *const f64 as usize,
        &s.temp as *const f64 as usize,
        &s.flags as *const u32 as usize,
        &s.segment as *const u32 as usize,
        &s.ref_ax as *const f64 as usize,
        &s.ref_ay as *const f64 as usize,
        &s.ref_az as *const f64 as usize,
    ]
    .map(|p| (p - base).to_string());
    assert_eq!(lines[0], sample_offsets.join(" "));
    let c = CalibrationRecord::default();
    let base = &c as *const CalibrationRecord as usize;
    let cal_offsets = [
        &c.seq as *const u64 as usize,
        &c.t as *const f64 as usize,
        &c.equations as *const u64 as usize,
        &c.rejected as *const u64 as usize,
        c.t_matrix.as_ptr() as usize,
        c.s_matrix.as_ptr() as usize,
        c.b.as_ptr() as usize,
        c.std_t.as_ptr() as usize,
        c.std_s.as_ptr() as usize,
        c.std_b.as_ptr() as usize,
        &c.g as *const f64 as usize,
        &c.unobservable as *const u32 as usize,
        &c.model as *const u32 as usize,
        &c.references as *const u64 as usize,
        &c.motions as *const u64 as usize,
        &c.suspects as *const u64 as usize,
        &c.suspect_reference as *const u64 as usize,
        &c.suspect_t0 as *const f64 as usize,
        &c.suspect_t1 as *const f64 as usize,
        c.suspect_direction.as_ptr() as usize,
        &c.suspect_distance as *const f64 as usize,
        &c.suspect_residual as *const f64 as usize,
        &c.suspect_score as *const f64 as usize,
        &c.thermal as *const u32 as usize,
        &c.thermal_unobservable as *const u32 as usize,
        &c.temp_levels as *const u32 as usize,
        &c.reserved as *const u32 as usize,
        &c.t_ref as *const f64 as usize,
        c.temp_range.as_ptr() as usize,
        c.thermal_scale.as_ptr() as usize,
        c.thermal_bias.as_ptr() as usize,
        c.thermal_bias2.as_ptr() as usize,
        c.std_thermal_scale.as_ptr() as usize,
        c.std_thermal_bias.as_ptr() as usize,
        c.std_thermal_bias2.as_ptr() as usize,
    ]
    .map(|p| (p - base).to_string());
    assert_eq!(lines[1], cal_offsets.join(" "));
}

/// The Python tap prints exactly the corrected samples, in order, without a gap, through to
/// the end of the stream; a second tap with `--count` stops after that many. The pipeline
/// exits 0 and leaves no service behind.
#[test]
fn python_tap_prints_the_corrected_stream() {
    python(); // fail first, with the set-up message, if there is no usable Python
    let dir = tempfile::tempdir().unwrap();
    let name = unique_name("correct");
    let pipeline_file = write_pipeline(dir.path(), &name, SAMPLES, 1.0);
    let mut run = start_pipeline(dir.path(), &pipeline_file);
    wait_for_stream(&name, "correct", &mut run);

    let full = Guard::spawn(
        "tap.py",
        &mut tap_command(&name, &["correct", "--timeout", "5"]),
    );
    let counted = Guard::spawn(
        "tap.py --count",
        &mut tap_command(
            &name,
            &["correct/samples", "--count", "50", "--timeout", "5"],
        ),
    );

    // --count: exactly 50 rows, consecutive, exact; the pipeline runs on.
    let (status, stdout, stderr) = counted.finish(Duration::from_secs(10));
    assert!(
        status.success(),
        "tap.py --count 50 failed ({status}): {stderr}"
    );
    let rows = parse_rows(&stdout);
    assert_eq!(
        rows.len(),
        50,
        "--count 50 printed {} rows\n{stderr}",
        rows.len()
    );
    assert_exact(&rows);
    let r = runs(&rows);
    assert!(
        r.len() <= 2 && r.last().unwrap().1 >= 40,
        "the counted tap's rows are not consecutive: runs {r:?}\n{stderr}"
    );

    // The full tap ends by itself when the stream ends (event id 1).
    let (status, stdout, stderr) = full.finish(Duration::from_secs(15));
    assert!(status.success(), "tap.py failed ({status}): {stderr}");
    let rows = parse_rows(&stdout);
    assert_exact(&rows);
    let r = runs(&rows);
    // At most one jump: after the first batch, which may be the stream's history.
    assert!(
        r.len() <= 2,
        "gaps in the tap's seq: runs (index, length) {r:?}\n{stderr}"
    );
    let (start, len) = *r.last().expect("the tap printed no sample");
    assert!(
        len >= MIN_RUN,
        "only {len} consecutive samples (want >= {MIN_RUN}); runs {r:?}\n{stderr}"
    );
    assert_eq!(
        rows[start + len - 1].seq as usize,
        SAMPLES - 1,
        "the tap stopped before the end of the stream\n{stderr}"
    );
    assert!(
        !stderr.contains("gap"),
        "the tap reported a gap on a stream it could keep up with:\n{stderr}"
    );

    // The pipeline ends by itself (the file is replayed) and cleans up after itself.
    let (status, _, stderr) = run.finish(Duration::from_secs(15));
    assert!(status.success(), "calflow run failed ({status}):\n{stderr}");
    let prefix = format!("calflow/{name}/");
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        let left = services_with_prefix(&prefix);
        if left.is_empty() {
            break;
        }
        assert!(Instant::now() < deadline, "services left behind: {left:?}");
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// A stream that does not exist is one clear line and a non-zero exit, not a new service.
#[test]
fn python_tap_on_a_missing_stream_fails_in_one_line() {
    let name = unique_name("missing");
    let tap = Guard::spawn(
        "tap.py",
        &mut tap_command(&name, &["correct", "--count", "1", "--timeout", "2"]),
    );
    let (status, stdout, stderr) = tap.finish(Duration::from_secs(10));
    assert!(
        !status.success(),
        "tap.py succeeded on a missing stream: {stdout}"
    );
    assert_eq!(status.code(), Some(1));
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "want one line of error, got:\n{stderr}");
    assert!(
        lines[0].contains(&format!("calflow/{name}/correct/samples")),
        "the error does not name the stream: {}",
        lines[0]
    );
    assert!(
        services_with_prefix(&format!("calflow/{name}/")).is_empty(),
        "tap.py created the service it should only have opened"
    );
}
