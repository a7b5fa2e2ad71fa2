//! The serial stage end to end: a pseudo-terminal stands in for the device, the real binary
//! runs `serial → record`, and `calflow record` reads the same stream from outside.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use calflow::runtime::records::flags;
use common::pty::{axes, text_stream, Device};
use common::*;

/// The device's sample period, seconds (`rate = 200`).
const PERIOD: f64 = 0.005;

fn pipeline(dir: &Path, link: &Path) -> PathBuf {
    let path = dir.join("serial.toml");
    let text = format!(
        r#"
name = "serial"

[stages.source]
kind = "serial"
port = "{}"
rate = 200
timestamp = "seconds"
reopen_initial = 0.02
reopen_max = 0.1

[stages.session]
kind = "record"
input = "source"
path = "session.csv"
"#,
        link.display()
    );
    std::fs::write(&path, text).unwrap();
    path
}

#[test]
fn serial_lines_are_recorded_whole_and_in_order_and_a_replug_is_flagged() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("ttyACM0");
    let mut device = Device::plug(&link);
    let name = unique_name("serial");
    let mut run = Running::start(dir.path(), &pipeline(dir.path(), &link), &name, &[]);
    wait_listing(dir.path(), &name, "both stages running", |l| {
        is_running(l, "source") && is_running(l, "session")
    });
    let mut recorder = Running::spawn(
        dir.path(),
        &[
            "record",
            "source",
            "--pipeline",
            &name,
            "--output",
            "tap.csv",
        ],
        &name,
    );
    // Subscribed before the first line, so the recorder is owed every sample.
    wait_listing(dir.path(), &name, "the recorder tapping source", |l| {
        l.lines()
            .any(|line| line.contains("/source/samples ") && line.ends_with("taps 1"))
    });

    // Good lines at full speed with bad ones of every kind among them.
    let n = 3000;
    let (lines, expected_bad) = text_stream(n as u64, |k| format!("{:.3}", k as f64 * PERIOD));
    device.write(&lines);
    let session = dir.path().join("session.csv");
    let rows = wait_rows(&session, n);
    for (k, row) in rows.iter().enumerate() {
        let a = axes(k as u64);
        // The rows carry 9 decimals of each axis and 6 of t.
        let same = (0..3).all(|i| (row[1 + i] - a[i]).abs() < 1e-9);
        assert!(same, "row {k}: {row:?}, sent {a:?}");
        assert!(
            (row[0] - k as f64 * PERIOD).abs() < 1e-6,
            "row {k}: {row:?}"
        );
        assert_eq!(
            (row[5], row[6]),
            (k as f64, 0.0),
            "seq and flags of row {k}"
        );
    }
    let total = expected_bad.total();
    wait_listing(
        dir.path(),
        &name,
        &format!("source with {total} bad"),
        |l| stage_row(l, "source").and_then(|row| row.get(9)?.parse().ok()) == Some(total),
    );

    // Pull the cable and plug in another device: it rebooted, so its clock starts over.
    device.unplug(&link);
    let mut device = Device::plug(&link);
    device.write(b"t,ax,ay,az\n0.000,1,2,3\n0.005,4,5,6\n");
    let rows = wait_rows(&session, n + 2);
    let (last, after, next) = (&rows[n - 1], &rows[n], &rows[n + 1]);
    assert_eq!(
        after[6] as u32 & flags::GAP,
        flags::GAP,
        "gap flagged: {after:?}"
    );
    assert_eq!(next[6], 0.0, "one gap only: {next:?}");
    assert_eq!(
        (&after[1..4], &next[1..4]),
        (&[1.0, 2.0, 3.0][..], &[4.0, 5.0, 6.0][..])
    );
    assert!(
        after[0] >= last[0],
        "time goes on: {after:?} after {last:?}"
    );
    assert!((next[0] - after[0] - PERIOD).abs() < 1e-6);
    assert_eq!(rows.len(), n + 2, "nothing else: {:?}", rows.last());

    // The recorder saw what the pipeline recorded, and stops with the stream.
    let tap = dir.path().join("tap.csv");
    wait_rows(&tap, n + 2);
    run.signal(libc::SIGINT);
    let status = run.wait_timeout(Duration::from_secs(10)).expect("stops");
    assert!(status.success(), "{}", run.stderr());
    let status = recorder
        .wait_timeout(Duration::from_secs(10))
        .expect("the recorder stops at the end of the stream");
    let log = recorder.stderr();
    assert!(status.success() && log.contains("none lost"), "{log}");
    assert_eq!(
        std::fs::read_to_string(&tap).unwrap(),
        std::fs::read_to_string(&session).unwrap(),
        "the public stream recorded as the pipeline's own record stage did"
    );
    drop(device);
    assert_clean(&name);
}

/// kill -9 of the serial stage while the device stays plugged: the restarted stage reopens
/// the port and numbers on past anything its predecessor may have sent, so the recorder
/// keeps every sample sent after the restart (none is taken for one it already had), and
/// the first of them is flagged GAP.
#[test]
fn a_killed_serial_stage_numbers_on_and_flags_the_hole() {
    let dir = tempfile::tempdir().unwrap();
    let link = dir.path().join("ttyUSB0");
    let mut device = Device::plug(&link);
    let name = unique_name("serialkill");
    let mut run = Running::start(dir.path(), &pipeline(dir.path(), &link), &name, &[]);
    wait_listing(dir.path(), &name, "both stages running", |l| {
        is_running(l, "source") && is_running(l, "session")
    });
    let line = |k: u64| {
        let a = axes(k);
        format!("{:.3},{},{},{}\n", k as f64 * PERIOD, a[0], a[1], a[2])
    };
    let before = 500;
    let text: String = (0..before).map(line).collect();
    device.write(format!("t,ax,ay,az\n{text}").as_bytes());
    let session = dir.path().join("session.csv");
    wait_rows(&session, before as usize);

    kill_stage(&run, "source");
    wait_listing(dir.path(), &name, "the serial stage running again", |l| {
        is_running(l, "source")
    });
    // Written until the restarted stage has the port open: lines sent while nobody reads
    // are the device's to lose.
    let mut k = before;
    let rows = loop {
        device.write(line(k).as_bytes());
        k += 1;
        std::thread::sleep(Duration::from_millis(5));
        let rows = read_recording(&recording_so_far(&session));
        if rows.len() > before as usize + 20 {
            break rows;
        }
        assert!(k < before + 4000, "nothing recorded after the restart");
    };
    let (seq, flags_column) = (5, 6);
    let first_new = &rows[before as usize];
    assert_eq!(
        first_new[flags_column] as u32 & flags::GAP,
        flags::GAP,
        "the hole is flagged: {first_new:?}"
    );
    assert!(
        first_new[seq] > rows[before as usize - 1][seq] + 1.0,
        "numbered on past the old stream: {first_new:?}"
    );
    for pair in rows[before as usize..].windows(2) {
        assert_eq!(
            pair[1][seq],
            pair[0][seq] + 1.0,
            "every sample after the restart"
        );
        assert!(
            (pair[1][0] - pair[0][0] - PERIOD).abs() < 1e-6,
            "in the order sent: {pair:?}"
        );
    }
    run.signal(libc::SIGINT);
    let status = run.wait_timeout(Duration::from_secs(10)).expect("stops");
    assert!(status.success(), "{}", run.stderr());
    drop(device);
    assert_clean(&name);
}
