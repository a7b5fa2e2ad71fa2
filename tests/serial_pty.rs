//! The serial source against a pseudo-terminal standing in for the device: lines and frames
//! with garbage among them at full speed, and a device that disappears and comes back.

mod common;

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use calflow::io::frame::{encode, Frame, Values};
use calflow::io::serial::{BadInputSnapshot, SerialConfig, SerialSource};
use calflow::runtime::records::Sample;
use common::pty::{axes, text_stream, Device};

struct Bench {
    _dir: tempfile::TempDir,
    link: PathBuf,
}

fn bench() -> Bench {
    let dir = tempfile::tempdir().expect("tempdir");
    let link = dir.path().join("ttyACM0");
    Bench { _dir: dir, link }
}

fn config(link: &Path, keys: &str) -> SerialConfig {
    let text = format!(
        "port = \"{}\"\nbaud = 921600\nrate = 1000.0\nreopen_initial = 0.02\nreopen_max = 0.1\n{keys}",
        link.display()
    );
    toml::from_str(&text).unwrap_or_else(|e| panic!("config: {e}"))
}

/// Receives `n` samples, failing after `timeout` in total.
fn receive(source: &SerialSource, n: usize, timeout: Duration) -> Vec<Sample> {
    let deadline = Instant::now() + timeout;
    let mut out = Vec::with_capacity(n);
    while out.len() < n {
        match source.samples().recv_deadline(deadline) {
            Ok(sample) => out.push(sample),
            Err(e) => panic!(
                "{e} after {} of {n} samples: {:?}",
                out.len(),
                source.stats().snapshot()
            ),
        }
    }
    out
}

/// Device time of good line `k`: 1 ms apart in microseconds, starting near the wrap of the
/// 32-bit counter so that the stream crosses it.
fn micros(k: u64) -> u64 {
    ((1u64 << 32) - 5_000_000 + 1000 * k) % (1u64 << 32)
}

fn check_text_samples(samples: &[Sample], first: u64) {
    let t0 = micros(0) as f64 * 1e-6;
    for (i, s) in samples.iter().enumerate() {
        let k = first + i as u64;
        // Exact values: the text carries round-trip decimal representations.
        assert_eq!(s.a(), axes(k), "sample {k}");
        // Unwrapped across the counter wrap at k = 5000: 1 ms steps from t0.
        assert!(
            (s.t - (t0 + k as f64 * 1e-3)).abs() < 1e-6,
            "t {} at {k}",
            s.t
        );
        assert!(!s.gap(), "no gap at {k}");
    }
}

#[test]
fn text_at_full_speed_arrives_complete_and_in_order() {
    let bench = bench();
    let mut device = Device::plug(&bench.link);
    let source = SerialSource::start(config(&bench.link, "timestamp = \"micros\"")).expect("open");
    let n = 30_000;
    let (stream, expected_bad) = text_stream(n, |k| micros(k).to_string());
    let start = Instant::now();
    let writer = std::thread::spawn(move || {
        device.write(&stream);
        device
    });
    let samples = receive(&source, n as usize, Duration::from_secs(20));
    let elapsed = start.elapsed().as_secs_f64();
    let _device = writer.join().expect("writer");
    check_text_samples(&samples, 0);
    let stats = source.stats().snapshot();
    assert_eq!(stats.bad, expected_bad);
    assert_eq!(stats.samples, n);
    assert_eq!(stats.reconnects, 0);
    // 921600 baud of ~40-byte lines is about 2300 lines/s; the issue asks for 10,000.
    let rate = n as f64 / elapsed;
    eprintln!("text through the pty: {rate:.0} lines/s");
    assert!(rate > 10_000.0, "only {rate:.0} lines/s");
    source.stop();
}

#[test]
fn a_device_that_goes_away_is_reopened_and_the_gap_marked() {
    let bench = bench();
    let mut device = Device::plug(&bench.link);
    let source = SerialSource::start(config(&bench.link, "timestamp = \"micros\"")).expect("open");
    let (stream, _) = text_stream(200, |k| micros(k).to_string());
    let half = stream.len() / 2;
    let cut = half
        + stream[half..]
            .iter()
            .position(|&b| b == b'\n')
            .expect("a line end")
        + 1;
    device.write(&stream[..cut]);
    let before = receive(&source, 1, Duration::from_secs(5));
    // Closing both ends makes the source's reads fail with a hangup.
    device.unplug(&bench.link);
    let deadline = Instant::now() + Duration::from_secs(5);
    while source
        .stats()
        .connected
        .load(std::sync::atomic::Ordering::Relaxed)
    {
        assert!(
            Instant::now() < deadline,
            "the source did not notice the hangup"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    let mut rest: Vec<Sample> = source.samples().try_iter().collect();
    rest.splice(0..0, before);
    check_text_samples(&rest, 0);
    let last = rest.last().expect("samples before the cut").t;

    // Plug in again: the device rebooted, so its counter starts over and it prints a header.
    let mut device = Device::plug(&bench.link);
    device.write(b"t,ax,ay,az\n100,1,2,3\n1100,4,5,6\n");
    let after = receive(&source, 2, Duration::from_secs(5));
    assert!(
        after[0].gap(),
        "the first sample after the reopen marks the gap"
    );
    assert!(!after[1].gap());
    assert!(
        after[0].t >= last,
        "time continues: {} after {last}",
        after[0].t
    );
    assert!((after[1].t - after[0].t - 1e-3).abs() < 1e-9);
    assert_eq!(after[1].a(), [4.0, 5.0, 6.0]);
    let stats = source.stats().snapshot();
    assert_eq!(stats.reconnects, 1);
    assert!(stats.connected);
    source.stop();
}

/// Frames of all layouts with garbage and damaged frames among them.
fn frame_stream(n: u32) -> (Vec<u8>, Vec<[f64; 3]>, BadInputSnapshot) {
    let mut bytes = Vec::new();
    let mut expected = Vec::new();
    let mut bad = BadInputSnapshot::default();
    for k in 0..n {
        let micros = k.wrapping_mul(500).wrapping_sub(1_000_000);
        let values = if k % 2 == 0 {
            let a = [k as f32 * 0.25, -1.5, 9.75];
            expected.push(a.map(f64::from));
            Values::Float {
                a,
                temp: (k % 4 == 0).then_some(21.5),
            }
        } else {
            let a = [(k % 30_000) as i16, -300, 16_384];
            expected.push(a.map(f64::from));
            Values::Int {
                a,
                temp_centi: None,
            }
        };
        encode(&Frame { micros, values }, &mut bytes);
        match k % 100 {
            33 => {
                // Garbage free of the sync's first byte.
                bytes.extend_from_slice(b"\x00\xff garbage \x5a\x5a");
                bad.garbage += 1;
            }
            66 => {
                let mut damaged = Vec::new();
                encode(&Frame { micros, values }, &mut damaged);
                damaged[7] ^= 0x01;
                bytes.extend_from_slice(&damaged);
                bad.crc += 1;
            }
            _ => {}
        }
    }
    (bytes, expected, bad)
}

#[test]
fn frames_at_full_speed_resynchronise_after_garbage() {
    let bench = bench();
    let mut device = Device::plug(&bench.link);
    let source = SerialSource::start(config(&bench.link, "format = \"binary\"")).expect("open");
    let n = 40_000;
    let (stream, expected, expected_bad) = frame_stream(n);
    let start = Instant::now();
    let writer = std::thread::spawn(move || {
        device.write(&stream);
        device
    });
    let samples = receive(&source, n as usize, Duration::from_secs(20));
    let elapsed = start.elapsed().as_secs_f64();
    let _device = writer.join().expect("writer");
    for (k, (s, a)) in samples.iter().zip(&expected).enumerate() {
        assert_eq!(s.a(), *a, "frame {k}");
        // 500 µs apart, across the wrap of the 32-bit counter at k = 2000.
        let t = (k as f64 * 500.0 - 1_000_000.0 + 4_294_967_296.0) * 1e-6;
        assert!((s.t - t).abs() < 1e-6, "t {} at {k}", s.t);
    }
    assert_eq!(source.stats().snapshot().bad, expected_bad);
    // 2 Mbaud at 10 bits per byte is 200 kB/s: about 10,000 of these ~20-byte frames a second.
    let rate = n as f64 / elapsed;
    eprintln!("frames through the pty: {rate:.0} frames/s");
    assert!(rate > 10_000.0, "only {rate:.0} frames/s");
    source.stop();
}

#[test]
fn a_missing_port_is_one_clear_error() {
    let bench = bench();
    let error = SerialSource::start(config(&bench.link, ""))
        .err()
        .expect("no device");
    let message = error.to_string();
    assert!(
        message.starts_with(&bench.link.display().to_string()),
        "{message}"
    );
    assert!(!message.contains('\n'));
}

#[test]
fn config_errors_name_the_key_or_value() {
    // Serde's own errors carry the line through the TOML span; the checks name the key.
    let cases = [
        ("parity = \"mark\"", "unknown variant `mark`"),
        ("bauds = 9600", "unknown field `bauds`"),
        ("stop_bits = 3", "`stop_bits`"),
        ("units = \"counts\"", "`scale`"),
        (
            "format = \"binary\"\ncolumns = [\"ax\", \"ay\", \"az\"]",
            "`columns`",
        ),
        (
            "timestamp = \"seconds\"\ncolumns = [\"ax\", \"ay\", \"az\"]",
            "`t`",
        ),
        ("rate = -1.0", "`rate`"),
    ];
    for (keys, named) in cases {
        let text = format!("port = \"/dev/null\"\n{keys}");
        let text = if keys.starts_with("rate") {
            text
        } else {
            text + "\nrate = 100.0"
        };
        let error = toml::from_str::<SerialConfig>(&text)
            .expect_err(keys)
            .to_string();
        assert!(error.contains(named), "{keys}: {error}");
    }
}
