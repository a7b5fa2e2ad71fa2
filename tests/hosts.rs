//! A pipeline split across hosts: each host a launcher in its own iceoryx2 domain on this
//! machine, so that nothing passes between them but Zenoh on loopback.

mod common;

use std::path::{Path, PathBuf};
use std::time::Duration;

use calflow::io::calibration_file::CalibrationFile;
use common::*;

const MANIFEST: &str = env!("CARGO_MANIFEST_DIR");

/// A loopback port nothing listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `pipelines/split.toml` with its hosts meeting on `port`, written into `dir`; with
/// `desk_listens`, the desk listens too, for taps on other machines.
fn split_pipeline(dir: &Path, port: u16, desk_listens: Option<u16>) -> PathBuf {
    let text = std::fs::read_to_string(Path::new(MANIFEST).join("pipelines/split.toml")).unwrap();
    assert!(text.contains("connect = [\"tcp/127.0.0.1:7447\"]"));
    let mut text = text.replace("127.0.0.1:7447", &format!("127.0.0.1:{port}"));
    if let Some(tap_port) = desk_listens {
        let desk = format!("connect = [\"tcp/127.0.0.1:{port}\"]");
        let listen = format!("{desk}\nlisten = [\"tcp/127.0.0.1:{tap_port}\"]");
        text = text.replace(&desk, &listen);
    }
    let path = dir.join("split.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// What a domain left in shared memory, less iceoryx2's one machine-wide file of the domain
/// (`..._global_mgmt`, made by its first node and kept, as the default domain's is), which
/// is removed here once every process of the domain has gone.
fn left_in(domain: &str) -> Vec<String> {
    let prefix = format!("iox2_{domain}_");
    let mut left = Vec::new();
    for entry in std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok())
    {
        let name = entry.file_name().to_string_lossy().to_string();
        if !name.starts_with(&prefix) {
            continue;
        }
        if name.ends_with("global_mgmt") {
            let _ = std::fs::remove_file(entry.path());
        } else {
            left.push(name);
        }
    }
    left
}

/// The references of the simulated session of `seed`, as the operator at the desk would have
/// written them (files do not cross between hosts).
fn desk_references(dir: &Path, seed: u32) {
    let seed = seed.to_string();
    let out = calflow(
        dir,
        &[
            "sim",
            "rail",
            "--seed",
            &seed,
            "--out",
            "session.csv",
            "--refs",
            "split-references.toml",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn largest_difference(a: &CalibrationFile, b: &CalibrationFile) -> f64 {
    let mut d: f64 = 0.0;
    for i in 0..3 {
        d = d.max((a.b[i] - b.b[i]).abs());
        for j in 0..3 {
            d = d.max((a.t[i][j] - b.t[i][j]).abs());
            d = d.max((a.s[i][j] - b.s[i][j]).abs());
        }
    }
    d
}

#[test]
fn the_demo_split_over_zenoh_calibrates_as_on_one_host() {
    let dir = tempfile::tempdir().unwrap();
    let session = ["--set", "source.speed=0", "--set", "source.seed=7"];

    let single = unique_name("single");
    let mut run = Running::start(
        dir.path(),
        &Path::new(MANIFEST).join("pipelines/demo.toml"),
        &single,
        &session,
    );
    let status = run
        .wait_timeout(Duration::from_secs(60))
        .expect("the demo ends");
    assert!(status.success(), "{}", run.stderr());
    let one_host =
        CalibrationFile::load(&dir.path().join(format!("{single}-calibration.json"))).unwrap();

    let name = unique_name("split");
    let pipeline = split_pipeline(dir.path(), free_port(), None);
    let (sensor_domain, desk_domain) = (format!("{name}_s"), format!("{name}_d"));
    let host = |host: &str, domain: &str| {
        let mut extra = vec!["--host", host, "--domain", domain];
        extra.extend(session);
        Running::start(dir.path(), &pipeline, &name, &extra)
    };
    desk_references(dir.path(), 7);
    let mut sensor = host("sensor", &sensor_domain);
    let mut desk = host("desk", &desk_domain);
    let desk_status = desk
        .wait_timeout(Duration::from_secs(90))
        .expect("the desk ends");
    let desk_log = desk.stderr();
    let sensor_status = sensor
        .wait_timeout(Duration::from_secs(20))
        .expect("the sensor ends once the desk has its stream");
    let sensor_log = sensor.stderr();
    assert!(
        desk_status.success(),
        "desk: {desk_log}\nsensor: {sensor_log}"
    );
    assert!(sensor_status.success(), "sensor: {sensor_log}");

    let split = CalibrationFile::load(&dir.path().join(format!("{name}-calibration.json")))
        .unwrap_or_else(|e| panic!("{e}\ndesk: {desk_log}"));
    let difference = largest_difference(&split, &one_host);
    assert!(
        difference <= 1e-6,
        "split vs one host: {difference:e}\ndesk: {desk_log}\nsensor: {sensor_log}"
    );

    for domain in [&sensor_domain, &desk_domain] {
        assert_eq!(left_in(domain), Vec::<String>::new(), "{domain}");
    }
    // Nothing of either host in the default domain.
    assert_clean(&name);
}

/// A third process, outside both hosts' domains, taps the desk's corrected stream over Zenoh.
#[test]
fn a_tap_on_another_machine_prints_the_corrected_stream() {
    let dir = tempfile::tempdir().unwrap();
    let name = unique_name("remote");
    let tap_port = free_port();
    let pipeline = split_pipeline(dir.path(), free_port(), Some(tap_port));
    let (sensor_domain, desk_domain) = (format!("{name}_s"), format!("{name}_d"));
    // In real time (the session takes ~5 s): the tap joins while it flows.
    let session = ["--set", "source.speed=20", "--set", "source.seed=3"];
    let host = |host: &str, domain: &str| {
        let mut extra = vec!["--host", host, "--domain", domain];
        extra.extend(session);
        Running::start(dir.path(), &pipeline, &name, &extra)
    };
    desk_references(dir.path(), 3);
    let mut sensor = host("sensor", &sensor_domain);
    let mut desk = host("desk", &desk_domain);
    let out = calflow(
        dir.path(),
        &[
            "tap",
            "--zenoh",
            &format!("tcp/127.0.0.1:{tap_port}"),
            "--pipeline",
            &name,
            "correct",
            "--count",
            "50",
            "--timeout",
            "20",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "tap: {stderr}");
    let text = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 51, "a header and 50 records: {text}");
    assert!(lines[0].starts_with("t,ax,ay,az,"), "{}", lines[0]);
    let seq_column = lines[0].split(',').position(|c| c == "seq").unwrap();
    let seqs: Vec<u64> = lines[1..]
        .iter()
        .map(|l| l.split(',').nth(seq_column).unwrap().parse().unwrap())
        .collect();
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "in order: {seqs:?}");
    // Quiet: no Zenoh chatter on the tap's stderr.
    assert!(stderr.trim().is_empty(), "{stderr}");

    let desk_status = desk
        .wait_timeout(Duration::from_secs(60))
        .expect("the desk ends");
    let desk_log = desk.stderr();
    assert!(desk_status.success(), "desk: {desk_log}");
    let sensor_status = sensor
        .wait_timeout(Duration::from_secs(20))
        .expect("the sensor ends");
    assert!(sensor_status.success(), "sensor: {}", sensor.stderr());
    for domain in [&sensor_domain, &desk_domain] {
        assert_eq!(left_in(domain), Vec::<String>::new(), "{domain}");
    }
    assert_clean(&name);
}

/// kill -9 of the sensor's launcher mid-run, then the sensor started again: the desk keeps
/// running, says that the sensor's stream started again, and ends with the calibration of
/// the whole session (the simulator, given the same seed, sends the same records again, and
/// the desk takes them from where it had stopped).
#[test]
fn a_sensor_killed_and_started_again_leaves_the_desk_running_to_the_end() {
    let dir = tempfile::tempdir().unwrap();
    let single = unique_name("whole");
    let mut run = Running::start(
        dir.path(),
        &Path::new(MANIFEST).join("pipelines/demo.toml"),
        &single,
        &["--set", "source.speed=0", "--set", "source.seed=4"],
    );
    let status = run
        .wait_timeout(Duration::from_secs(60))
        .expect("the demo ends");
    assert!(status.success(), "{}", run.stderr());
    let one_host =
        CalibrationFile::load(&dir.path().join(format!("{single}-calibration.json"))).unwrap();

    let name = unique_name("restart");
    let pipeline = split_pipeline(dir.path(), free_port(), None);
    let (sensor_domain, desk_domain) = (format!("{name}_s"), format!("{name}_d"));
    let host = |host: &str, domain: &str| {
        let extra = [
            "--host",
            host,
            "--domain",
            domain,
            "--set",
            "source.speed=20",
            "--set",
            "source.seed=4",
        ];
        Running::start(dir.path(), &pipeline, &name, &extra)
    };
    desk_references(dir.path(), 4);
    let mut sensor = host("sensor", &sensor_domain);
    let mut desk = host("desk", &desk_domain);
    // Mid-run: the session takes ~5 s at this speed.
    std::thread::sleep(Duration::from_secs(2));
    let launcher = sensor.pid();
    let stages = children_of(launcher);
    assert!(!stages.is_empty(), "the sensor's stages run");
    sensor.signal(libc::SIGKILL);
    assert!(sensor.wait_timeout(Duration::from_secs(5)).is_some());
    assert!(
        eventually(Duration::from_secs(10), || stages
            .iter()
            .all(|&p| !alive(p))),
        "the sensor's stages die with their launcher"
    );
    assert!(
        desk.child.try_wait().unwrap().is_none(),
        "the desk keeps running"
    );

    let mut sensor = host("sensor", &sensor_domain);
    let desk_status = desk
        .wait_timeout(Duration::from_secs(60))
        .expect("the desk ends");
    let desk_log = desk.stderr();
    let sensor_status = sensor
        .wait_timeout(Duration::from_secs(20))
        .expect("the sensor ends");
    assert!(desk_status.success(), "desk: {desk_log}");
    assert!(sensor_status.success(), "sensor: {}", sensor.stderr());
    assert!(
        desk_log.contains("the other host's stream started again at seq 0"),
        "the desk says the sensor started again: {desk_log}"
    );
    let split = CalibrationFile::load(&dir.path().join(format!("{name}-calibration.json")))
        .unwrap_or_else(|e| panic!("{e}\ndesk: {desk_log}"));
    let difference = largest_difference(&split, &one_host);
    assert!(
        difference <= 1e-6,
        "split vs one host: {difference:e}\ndesk: {desk_log}"
    );
    for domain in [&sensor_domain, &desk_domain] {
        assert_eq!(left_in(domain), Vec::<String>::new(), "{domain}");
    }
    assert_clean(&name);
}
