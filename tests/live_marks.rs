//! A live session at the bench: the samples come from a (pseudo) serial device at the pace
//! the test sets, and the operator's references from separate `calflow mark` processes. Every
//! mark is taken once and in order, whether it comes before its motion or after, and the
//! calibration is the one the same samples give with the references read from a file.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use calflow::io::calibration_file::CalibrationFile;
use calflow::io::references::{self, Reference};
use common::demo::Demo;
use common::pty::Device;
use common::*;

/// The simulated session: its samples as device lines, each with its time, and the motions.
struct Session {
    lines: Vec<(f64, String)>,
    references: Vec<Reference>,
    /// `(t0, t1)` of each motion.
    motions: Vec<(f64, f64)>,
}

fn session(dir: &Path) -> Session {
    let out = calflow(
        dir,
        &[
            "sim",
            "rail",
            "--seed",
            "3",
            "--out",
            "session.csv",
            "--truth",
            "truth.json",
            "--refs",
            "refs.toml",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(dir.join("session.csv")).unwrap();
    let mut lines: Vec<(f64, String)> = text
        .lines()
        .skip(1)
        .map(|l| {
            (
                l.split(',').next().unwrap().parse().unwrap(),
                format!("{l}\n"),
            )
        })
        .collect();
    // The last motion reaches the estimator once the rest after it has ended: a step to
    // another reading (a motion without a reference, the same in every run) ends it.
    let (end, _) = *lines.last().unwrap();
    for i in 1..=400 {
        let t = end + i as f64 * 0.005;
        lines.push((t, format!("{t:.6},1.000000000,2.000000000,8.000000000\n")));
    }
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("truth.json")).unwrap()).unwrap();
    let motions = truth["motions"]
        .as_array()
        .unwrap()
        .iter()
        .map(|m| (m["t0"].as_f64().unwrap(), m["t1"].as_f64().unwrap()))
        .collect();
    Session {
        lines,
        references: references::load(&dir.join("refs.toml")).unwrap(),
        motions,
    }
}

fn pipeline(dir: &Path, link: &Path, references: &str, output: &str) -> PathBuf {
    let path = dir.join(format!("{output}.toml"));
    Demo::source(
        "serial",
        &format!(
            "port = \"{}\"\nrate = 200\ntimestamp = \"seconds\"",
            link.display()
        ),
    )
    .name("bench")
    .rls(&format!(
        "references = \"{references}\"\noutput = \"{output}.json\""
    ))
    .write(&path);
    path
}

/// The estimator's counts as its calibration file says: motions seen and references.
fn counts(path: &Path) -> Option<(u64, u64)> {
    let file = CalibrationFile::load(path).ok()?;
    Some((
        file.equations["motions"].as_u64()?,
        file.equations["references"].as_u64()?,
    ))
}

fn wait_counts(path: &Path, motions: u64, references: u64) {
    let ok = eventually(Duration::from_secs(30), || {
        counts(path).is_some_and(|(m, r)| m >= motions && r >= references)
    });
    assert!(
        ok,
        "{}: expected {motions} motions and {references} references, have {:?}",
        path.display(),
        counts(path)
    );
}

/// Waits until the estimator's published estimate counts `motions` and `references`: read
/// from its stream, since its file is written only once an estimate rests on an equation.
fn wait_live_counts(name: &str, motions: u64, references: u64) {
    use calflow::runtime::port::{public_name, Flavour, Input};
    use calflow::runtime::records::CalibrationRecord;
    use iceoryx2::prelude::*;
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let service = public_name(name, "rls", "calibration");
    let mut input = None;
    let mut latest: Option<(u64, u64)> = None;
    let ok = eventually(Duration::from_secs(30), || {
        if input.is_none() {
            input =
                Input::<CalibrationRecord>::open_existing(&node, &service, Flavour::Public).ok();
        }
        if let Some(input) = &input {
            let _ = input.drain(|batch, _| {
                if let Some(last) = batch.last() {
                    latest = Some((last.motions, last.references));
                }
            });
        }
        latest.is_some_and(|(m, r)| m >= motions && r >= references)
    });
    assert!(
        ok,
        "{service}: expected {motions} motions and {references} references, have {latest:?}"
    );
}

/// `calflow mark` for `reference`, as the operator types it; returns what it printed.
fn mark(dir: &Path, name: &str, reference: &Reference, id: Option<&str>) -> String {
    let command = references::mark_command(reference);
    let mut args: Vec<&str> = command.split_whitespace().skip(1).collect();
    args.extend(["--pipeline", name]);
    if let Some(id) = id {
        args.extend(["--id", id]);
    }
    let out = calflow(dir, &args);
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{command}: {}{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(stdout.lines().count(), 1, "one line: {stdout}");
    stdout
}

/// Runs the pipeline on the session, sending its lines as fast as the pipeline reads them
/// but stopping before the first line at or after each of `pauses` (sorted) to call
/// `pause(pipeline, i)`; returns the calibration once every motion is in and the run has
/// been stopped.
fn run_session(
    dir: &Path,
    session: &Session,
    references: &str,
    output: &str,
    pauses: &[f64],
    mut pause: impl FnMut(&str, usize),
) -> CalibrationFile {
    let link = dir.join(format!("tty-{output}"));
    let mut device = Device::plug(&link);
    let name = unique_name(output);
    let mut run = Running::start(dir, &pipeline(dir, &link, references, output), &name, &[]);
    wait_listing(dir, &name, "every stage running", |l| {
        ["source", "segment", "integrate", "rls"]
            .iter()
            .all(|s| is_running(l, s))
    });
    let mut chunk = String::new();
    let mut next_pause = 0;
    for (t, line) in &session.lines {
        while pauses.get(next_pause).is_some_and(|p| t >= p) {
            device.write(chunk.as_bytes());
            chunk.clear();
            pause(&name, next_pause);
            next_pause += 1;
        }
        chunk.push_str(line);
        if chunk.len() > 4096 {
            device.write(chunk.as_bytes());
            chunk.clear();
        }
    }
    device.write(chunk.as_bytes());
    let json = dir.join(format!("{output}.json"));
    let n = session.motions.len() as u64;
    wait_counts(&json, n, n);
    // The estimate with every motion in (the closing step's own rest never ends before the
    // stop, which then flushes it as a motion without a reference).
    let file = CalibrationFile::load(&json).unwrap();
    run.signal(libc::SIGINT);
    let status = run.wait_timeout(Duration::from_secs(20)).expect("stops");
    let log = run.stderr();
    assert!(status.success(), "{log}");
    drop(device);
    assert_clean(&name);
    assert_eq!(file.equations["references"].as_u64(), Some(n), "{log}");
    assert_eq!(
        file.equations["motions_without_reference"].as_u64(),
        Some(0),
        "{log}"
    );
    assert!(
        file.equations["rejected"]
            .as_array()
            .is_some_and(|r| r.is_empty()),
        "{log}"
    );
    file
}

fn largest_difference(a: &CalibrationFile, b: &CalibrationFile) -> f64 {
    let mut worst: f64 = 0.0;
    for r in 0..3 {
        for c in 0..3 {
            worst = worst.max((a.t[r][c] - b.t[r][c]).abs());
            worst = worst.max((a.s[r][c] - b.s[r][c]).abs());
        }
        worst = worst.max((a.b[r] - b.b[r]).abs());
    }
    worst
}

#[test]
fn marks_before_or_after_their_motions_give_the_calibration_of_the_references_file() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let session = session(dir);
    let n = session.references.len();
    assert_eq!(n, session.motions.len());
    let from_file = run_session(dir, &session, "refs.toml", "file", &[], |_, _| {});

    // Every mark before the first motion, one of them retried with its id.
    let retried = "00000000c0ffee03";
    let before = run_session(dir, &session, "live", "before", &[f64::MIN], |name, _| {
        for (k, reference) in session.references.iter().enumerate() {
            let id = (k == 2).then_some(retried);
            let said = mark(dir, name, reference, id);
            let what = references::describe(reference);
            assert!(
                said.starts_with(&format!("reference {} ({what}) → ", k + 1)),
                "{said}"
            );
            assert!(said.contains(&format!("motion {}", k + 1)), "{said}");
        }
        let said = mark(dir, name, &session.references[2], Some(retried));
        assert!(
            said.starts_with("reference 3 (") && said.contains("taken already"),
            "{said}"
        );
    });
    let d = largest_difference(&before, &from_file);
    assert!(
        d <= 1e-6,
        "marks before the motions: {d:e} from the file's calibration: {:?} {} vs {:?} {}",
        before.t,
        before.equations,
        from_file.t,
        from_file.equations
    );
    assert_eq!(before.equations["references"].as_u64(), Some(n as u64));

    // Each mark once the estimator has its motion: right after the next motion began.
    // Motion k has reached the estimator once motion k+1 (or the closing step) has begun;
    // 0.8 s in, the detector has seen it begin.
    let step = session.lines[session.lines.len() - 400].0;
    let pauses: Vec<f64> = (0..n)
        .map(|k| session.motions.get(k + 1).map_or(step, |m| m.0) + 0.8)
        .collect();
    let mut next = 0;
    let after = run_session(dir, &session, "live", "after", &pauses, |name, k| {
        wait_live_counts(name, k as u64 + 1, k as u64);
        let said = mark(dir, name, &session.references[k], None);
        let (t0, t1) = session.motions[k];
        assert!(
            said.starts_with(&format!("reference {} (", k + 1))
                && said.contains(&format!("→ motion {} (", k + 1)),
            "{said}"
        );
        // The detector's motion is the true one, to within its window.
        let times: Vec<f64> = said
            .rsplit_once('(')
            .unwrap()
            .1
            .trim_end_matches([')', '\n'])
            .split(['–', ' '])
            .filter_map(|v| v.parse().ok())
            .collect();
        assert!(
            times.len() == 2 && (times[0] - t0).abs() < 0.5 && (times[1] - t1).abs() < 0.5,
            "{said}: true motion {t0:.1}–{t1:.1} s"
        );
        next = k + 1;
    });
    assert_eq!(next, n);
    let d = largest_difference(&after, &from_file);
    assert!(
        d <= 1e-6,
        "marks after the motions: {d:e} from the file's calibration: {} vs {}",
        after.equations,
        from_file.equations
    );
}

/// The mark records have the layout docs/records.md gives and the ctypes twins declare.
#[test]
fn mark_records_have_the_documented_layout() {
    use calflow::runtime::records::{CalibrationRecord, MarkAck, ReferenceRecord};
    let r = ReferenceRecord::default();
    let base = &r as *const ReferenceRecord as usize;
    let offsets = [
        &r.seq as *const u64 as usize,
        &r.t as *const f64 as usize,
        &r.kind as *const u32 as usize,
        &r.reserved as *const u32 as usize,
        r.direction.as_ptr() as usize,
        &r.distance as *const f64 as usize,
        &r.id as *const u64 as usize,
    ]
    .map(|p| p - base);
    assert_eq!(offsets, [0, 8, 16, 20, 24, 48, 56]);
    assert_eq!(std::mem::size_of::<ReferenceRecord>(), 64);
    let a = MarkAck::default();
    let base = &a as *const MarkAck as usize;
    let offsets = [
        &a.seq as *const u64 as usize,
        &a.id as *const u64 as usize,
        &a.reference as *const u64 as usize,
        &a.motions as *const u64 as usize,
        &a.t0 as *const f64 as usize,
        &a.t1 as *const f64 as usize,
        &a.repeated as *const u32 as usize,
        &a.reserved as *const u32 as usize,
    ]
    .map(|p| p - base);
    assert_eq!(offsets, [0, 8, 16, 24, 32, 40, 48, 52]);
    assert_eq!(std::mem::size_of::<MarkAck>(), 56);
    assert_eq!(std::mem::size_of::<CalibrationRecord>(), 664);
    // The ctypes twins name the same fields in the same order.
    let py = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/examples/python/records.py"
    ))
    .unwrap();
    let fields = |class: &str| -> Vec<String> {
        let start = py.find(&format!("class {class}(")).expect(class);
        let body = &py[start..];
        let body = &body[body.find("_fields_").unwrap()..body.find("]\n").unwrap()];
        body.lines()
            .filter_map(|l| {
                l.trim()
                    .strip_prefix("(\"")?
                    .split('"')
                    .next()
                    .map(String::from)
            })
            .collect()
    };
    assert_eq!(
        fields("ReferenceRecord"),
        [
            "seq",
            "t",
            "kind",
            "reserved",
            "direction",
            "distance",
            "id"
        ]
    );
    assert_eq!(
        fields("MarkAck"),
        [
            "seq",
            "id",
            "reference",
            "motions",
            "t0",
            "t1",
            "repeated",
            "reserved"
        ]
    );
    assert_eq!(
        fields("CalibrationRecord").last().map(String::as_str),
        Some("std_thermal_bias2")
    );
}

/// The status view counts the motions as the detector reports them, marked or not: after
/// one mark and a whole session it says 18 seen, 17 without a reference, while running.
#[test]
fn the_status_view_follows_the_detector_live() {
    use std::io::BufRead;
    use std::sync::{Arc, Mutex};
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let session = session(dir);
    let n = session.motions.len();
    let link = dir.join("tty-status");
    let mut device = Device::plug(&link);
    let name = unique_name("status");
    let pipeline = pipeline(dir, &link, "live", "status");
    let mut run = Running::spawn(
        dir,
        &[
            "run",
            pipeline.to_str().unwrap(),
            "--name",
            &name,
            "--status-every",
            "0.3",
        ],
        &name,
    );
    let text = Arc::new(Mutex::new(String::new()));
    let stderr = run.child.stderr.take().unwrap();
    let sink = text.clone();
    let reader = std::thread::spawn(move || {
        for line in std::io::BufReader::new(stderr)
            .lines()
            .map_while(Result::ok)
        {
            let mut text = sink.lock().unwrap();
            text.push_str(&line);
            text.push('\n');
        }
    });
    wait_listing(dir, &name, "rls running", |l| is_running(l, "rls"));
    mark(dir, &name, &session.references[0], None);
    let lines: String = session.lines.iter().map(|(_, l)| l.as_str()).collect();
    device.write(lines.as_bytes());
    let expected = format!("motions {n} seen, {} without a reference", n - 1);
    let seen = eventually(Duration::from_secs(30), || {
        text.lock().unwrap().contains(&expected)
    });
    run.signal(libc::SIGINT);
    let status = run.wait_timeout(Duration::from_secs(20)).expect("stops");
    reader.join().unwrap();
    let text = text.lock().unwrap().clone();
    assert!(seen, "`{expected}` while running:\n{text}");
    assert!(status.success(), "{text}");
    drop(device);
    assert_clean(&name);
}
