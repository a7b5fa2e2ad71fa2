//! A sensor plugged in after `calflow run` started: the serial source waits for it, says so,
//! and takes every sample the device sends once it is there; no restart, no error.

mod common;

use std::io::BufRead;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use common::pty::{axes, Device};
use common::*;

#[test]
fn a_device_plugged_in_after_the_start_is_waited_for_and_read_whole() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let link = dir.join("ttyACM0");
    let pipeline = dir.join("late.toml");
    std::fs::write(
        &pipeline,
        format!(
            r#"
name = "late"

[stages.source]
kind = "serial"
port = "{}"
rate = 200
timestamp = "seconds"

[stages.session]
kind = "record"
input = "source"
path = "session.csv"
"#,
            link.display()
        ),
    )
    .unwrap();
    let name = unique_name("late");
    let mut run = Running::start(dir, &pipeline, &name, &[]);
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
    let waiting = format!("waiting for {}", link.display());
    assert!(
        eventually(Duration::from_secs(10), || text
            .lock()
            .unwrap()
            .contains(&waiting)),
        "says it waits:\n{}",
        text.lock().unwrap()
    );
    // A few seconds without the device: still waiting, not crashing and restarting.
    std::thread::sleep(Duration::from_secs(3));
    let listing = wait_listing(dir, &name, "source running", |l| is_running(l, "source"));
    let row = stage_row(&listing, "source").unwrap();
    assert_eq!(row[4], "0", "no restart while waiting: {listing}");

    let mut device = Device::plug(&link);
    let n = 2000;
    let mut lines = String::from("t,ax,ay,az\n");
    for k in 0..n {
        let a = axes(k);
        lines += &format!("{:.3},{:?},{:?},{:?}\n", k as f64 * 0.005, a[0], a[1], a[2]);
    }
    device.write(lines.as_bytes());
    let rows = wait_rows(&dir.join("session.csv"), n as usize);
    assert_eq!(rows.len(), n as usize);
    for (k, row) in rows.iter().enumerate() {
        let a = axes(k as u64);
        assert!(
            (0..3).all(|i| (row[1 + i] - a[i]).abs() < 1e-9),
            "row {k}: {row:?}"
        );
    }
    run.signal(libc::SIGINT);
    let status = run.wait_timeout(Duration::from_secs(10)).expect("stops");
    reader.join().unwrap();
    let text = text.lock().unwrap().clone();
    assert!(status.success(), "{text}");
    assert!(!text.contains("No such file or directory"), "{text}");
    drop(device);
    assert_clean(&name);
}
