//! `calflow record`: a running stream to a replayable CSV, complete or honest about what it
//! lost, and valid however it is stopped.

mod common;

use std::path::Path;
use std::time::Duration;

use calflow::runtime::records::flags;
use common::*;

/// A replay looping for ever in real time at 1 kHz: one sample per batch, every millisecond.
fn start(dir: &Path, tag: &str) -> Running {
    write_csv(&dir.join("in.csv"), 2000, 1000.0, input_signal);
    let pipeline = dir.join("replay.toml");
    std::fs::write(
        &pipeline,
        "name = \"replay\"\n\n[stages.source]\nkind = \"replay\"\npath = \"in.csv\"\nloop = true\n",
    )
    .unwrap();
    let name = unique_name(tag);
    let run = Running::start(dir, &pipeline, &name, &[]);
    wait_listing(dir, &name, "the source running", |l| {
        is_running(l, "source")
    });
    run
}

fn record(dir: &Path, name: &str, output: &str, extra: &[&str]) -> Running {
    let mut args = vec!["record", "source", "--pipeline", name, "--output", output];
    args.extend(extra);
    Running::spawn(dir, &args, name)
}

/// A recorder writing `out.csv` from a pipeline of its own: the run and the recorder.
fn recording(dir: &Path, tag: &str) -> (Running, Running) {
    let run = start(dir, tag);
    let recorder = record(dir, &run.name, "out.csv", &[]);
    (run, recorder)
}

/// The seq and flags of each row, checking that the row is whole.
fn seqs_and_flags(path: &Path) -> Vec<(u64, u32)> {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(
        text.ends_with('\n'),
        "the last line is whole: {:?}",
        text.lines().last()
    );
    let rows = read_recording(path);
    for row in &rows {
        // temp and the reference are NaN (this replay has none), every other field a number.
        let numbers = row.iter().filter(|v| v.is_finite()).count();
        assert!(row.len() == 11 && numbers == 7, "row {row:?}");
    }
    rows.iter().map(|r| (r[5] as u64, r[6] as u32)).collect()
}

fn assert_contiguous(rows: &[(u64, u32)]) {
    for pair in rows.windows(2) {
        assert_eq!(pair[1], (pair[0].0 + 1, 0), "after {:?}", pair[0]);
    }
}

#[test]
fn counted_recordings_are_complete_and_start_at_the_present() {
    let dir = tempfile::tempdir().unwrap();
    let mut run = start(dir.path(), "rec_count");
    let name = run.name.clone();
    for output in ["first.csv", "second.csv"] {
        let mut recorder = record(dir.path(), &name, output, &["--count", "300"]);
        let status = recorder
            .wait_timeout(Duration::from_secs(10))
            .expect("ends");
        assert!(status.success(), "{}", recorder.stderr());
        let path = dir.path().join(output);
        let rows = seqs_and_flags(&path);
        assert_eq!(rows.len(), 300);
        // The second recorder is first handed the last batch the first one was sent, long
        // stale by then: it must not start the recording.
        assert_contiguous(&rows);
        for row in read_recording(&path) {
            // The file loops every 2 s; a row's values are those of the file at t mod 2.
            let t_in_file = (row[0] % 2.0 * 1000.0).round() / 1000.0;
            let a = input_signal(t_in_file);
            assert!((0..3).all(|i| (row[1 + i] - a[i]).abs() < 1e-9), "{row:?}");
        }
    }
    run.signal(libc::SIGINT);
    assert!(run
        .wait_timeout(Duration::from_secs(10))
        .is_some_and(|s| s.success()));
    assert_clean(&name);
}

#[test]
fn a_recorder_that_falls_behind_reports_every_hole_and_fails() {
    let dir = tempfile::tempdir().unwrap();
    let (run, mut recorder) = recording(dir.path(), "rec_slow");
    let path = dir.path().join("out.csv");
    wait_rows(&path, 50);
    // Stopped for 600 batches: its 256-batch buffer overflows, the pipeline goes on.
    recorder.signal(libc::SIGSTOP);
    std::thread::sleep(Duration::from_millis(600));
    recorder.signal(libc::SIGCONT);
    let before = read_recording(&recording_so_far(&path)).len();
    wait_rows(&path, before + 100);
    recorder.signal(libc::SIGINT);
    let status = recorder
        .wait_timeout(Duration::from_secs(10))
        .expect("stops");
    let log = recorder.stderr();
    assert!(!status.success(), "a lossy recording fails: {log}");
    assert!(!path.exists(), "an incomplete recording replaces nothing");

    let rows = seqs_and_flags(&dir.path().join("out.partial.csv"));
    let mut holes = Vec::new();
    for pair in rows.windows(2) {
        let ((before, _), (seq, flags)) = (pair[0], pair[1]);
        if seq == before + 1 {
            assert_eq!(flags, 0, "no gap flag at seq {seq}");
        } else {
            assert_eq!(flags & flags::GAP, flags::GAP, "gap flag at seq {seq}");
            holes.push(format!(
                "record: {} samples lost, seq {}..={} (record too slow)",
                seq - before - 1,
                before + 1,
                seq - 1
            ));
        }
    }
    assert!(!holes.is_empty(), "{log}");
    let reported: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("samples lost, seq"))
        .collect();
    assert_eq!(reported, holes, "every hole reported as it happened");
    let lost: u64 = rows.windows(2).map(|p| p[1].0 - p[0].0 - 1).sum();
    let summary = format!("{lost} samples lost in {} hole", holes.len());
    assert!(log.contains(&summary), "`{summary}` in {log}");
    let name = run.name.clone();
    drop(run);
    assert_clean(&name);
}

#[test]
fn a_killed_recording_is_valid_to_its_last_line() {
    let dir = tempfile::tempdir().unwrap();
    let (run, mut recorder) = recording(dir.path(), "rec_kill");
    let path = dir.path().join("out.csv");
    // Some kilobytes in, so that a buffered writer would have cut a line by now.
    wait_rows(&path, 400);
    recorder.signal(libc::SIGKILL);
    recorder
        .wait_timeout(Duration::from_secs(5))
        .expect("killed");
    // What a killed recorder wrote stays in its temporary, beside an output it never touched.
    assert!(!path.exists());
    let rows = seqs_and_flags(&recording_so_far(&path));
    assert!(rows.len() >= 400);
    assert_contiguous(&rows);
    let name = run.name.clone();
    drop(run);
    // The recorder's node died with it.
    calflow::runtime::launcher::clean_stale_resources();
    assert_clean(&name);
}

/// `calflow record --output` on a full disk exits non-zero in one line and leaves the
/// previous recording as it was, its rows so far in `out.partial.csv`.
#[test]
fn a_full_disk_fails_the_recording_and_keeps_the_previous_one() {
    let dir = tempfile::tempdir().unwrap();
    let disk = FullDisk::at(&dir.path().join("disk"));
    let path = disk.file("out.csv");
    let previous = "t,ax,ay,az\n0,0,0,9.81\n";
    if let FullDisk::Tmpfs(_) = disk {
        std::fs::write(&path, previous).unwrap();
    }
    let run = start(dir.path(), "rec_full");
    let mut recorder = record(dir.path(), &run.name, path.to_str().unwrap(), &[]);
    let status = recorder
        .wait_timeout(Duration::from_secs(20))
        .expect("ends");
    let log = recorder.stderr();
    assert!(!status.success(), "{log}");
    let lines: Vec<&str> = log.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line: {log}");
    assert!(lines[0].contains("No space left on device"), "{log}");
    if let FullDisk::Tmpfs(_) = disk {
        assert!(lines[0].contains("out.partial.csv"), "{log}");
    }
    assert_full_disk_kept_the_previous(&disk, &path, previous);
    let name = run.name.clone();
    drop(run);
    assert_clean(&name);
}

/// A stream's samples have one header whichever command writes them: `calflow tap`, `calflow
/// record` and a `record` stage.
#[test]
fn every_writer_of_a_stream_writes_the_same_header() {
    let dir = tempfile::tempdir().unwrap();
    write_csv(&dir.path().join("in.csv"), 2000, 1000.0, input_signal);
    let pipeline = dir.path().join("replay.toml");
    std::fs::write(
        &pipeline,
        "name = \"replay\"\n\n[stages.source]\nkind = \"replay\"\npath = \"in.csv\"\nloop = true\n\n\
         [stages.keep]\nkind = \"record\"\ninput = \"source\"\npath = \"stage.csv\"\n",
    )
    .unwrap();
    let name = unique_name("rec_header");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    wait_listing(dir.path(), &name, "the source running", |l| {
        is_running(l, "source")
    });
    let tapped = calflow(
        dir.path(),
        &[
            "tap",
            "source",
            "--pipeline",
            &name,
            "--count",
            "5",
            "--timeout",
            "5",
        ],
    );
    assert!(
        tapped.status.success(),
        "{}",
        String::from_utf8_lossy(&tapped.stderr)
    );
    let mut recorder = record(dir.path(), &name, "cli.csv", &["--count", "5"]);
    let status = recorder
        .wait_timeout(Duration::from_secs(10))
        .expect("ends");
    assert!(status.success(), "{}", recorder.stderr());
    wait_rows(&dir.path().join("stage.csv"), 5);
    run.signal(libc::SIGINT);
    assert!(run
        .wait_timeout(Duration::from_secs(10))
        .is_some_and(|s| s.success()));
    assert_clean(&name);

    let first_line = |text: &str| text.lines().next().unwrap_or_default().to_string();
    let tap_header = first_line(&String::from_utf8_lossy(&tapped.stdout));
    assert_eq!(tap_header, calflow::io::csv::Layout::stream().header());
    assert!(tap_header.starts_with("t,ax,ay,az,"), "{tap_header}");
    for file in ["cli.csv", "stage.csv"] {
        let text = std::fs::read_to_string(dir.path().join(file)).unwrap();
        assert_eq!(first_line(&text), tap_header, "{file}");
    }
    // The tap's rows are in those columns too: the same values as the file replayed.
    let row = String::from_utf8_lossy(&tapped.stdout)
        .lines()
        .nth(1)
        .unwrap()
        .to_string();
    let values: Vec<f64> = row.split(',').map(|v| v.parse().unwrap()).collect();
    let t_in_file = (values[0] % 2.0 * 1000.0).round() / 1000.0;
    let a = input_signal(t_in_file);
    assert!((0..3).all(|i| (values[1 + i] - a[i]).abs() < 1e-9), "{row}");
}
