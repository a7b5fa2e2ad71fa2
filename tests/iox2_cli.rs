//! A running pipeline's services as the iceoryx2 command-line tool sees them: `iox2 service
//! list`, `iox2 service details` and `iox2 service subscribe` (crate iceoryx2-cli 0.10).
//!
//! Needs `iox2` and its sub-command `iox2-service` on PATH or in `~/.cargo/bin`
//! (`cargo install iceoryx2-cli --version 0.10.0 --locked`); without them the test fails and
//! says so.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use calflow::runtime::records::{flags, Sample};
use serde_json::Value;

mod common;
use common::Guard;

const CALFLOW: &str = env!("CARGO_BIN_EXE_calflow");

const RATE_HZ: usize = 200;
const SAMPLES: usize = 400;

// ---------------------------------------------------------------------------------------------
// Processes

// ---------------------------------------------------------------------------------------------
// The iox2 tool

/// The directory holding `iox2` and `iox2-service`: the first on PATH, else `~/.cargo/bin`.
fn iox2_dir() -> PathBuf {
    let mut candidates: Vec<PathBuf> = std::env::var_os("PATH")
        .map(|p| std::env::split_paths(&p).collect())
        .unwrap_or_default();
    if let Some(home) = std::env::var_os("HOME") {
        candidates.push(Path::new(&home).join(".cargo/bin"));
    }
    candidates
        .into_iter()
        .find(|dir| dir.join("iox2").is_file() && dir.join("iox2-service").is_file())
        .unwrap_or_else(|| {
            panic!(
                "the iceoryx2 command-line tool is missing: no `iox2` with `iox2-service` on \
                 PATH or in ~/.cargo/bin; install it with \
                 `cargo install iceoryx2-cli --version 0.10.0 --locked`"
            )
        })
}

/// Runs `iox2 ARGS...` and returns its stdout; panics with its stderr on failure.
fn iox2(args: &[&str]) -> String {
    let dir = iox2_dir();
    // `iox2 service` runs the `iox2-service` executable it finds on PATH, so PATH must hold
    // it. It also asks `cargo metadata` about the working directory for development builds:
    // run it outside any crate.
    let path = std::env::join_paths(
        std::iter::once(dir.clone()).chain(
            std::env::var_os("PATH")
                .map(|p| std::env::split_paths(&p).collect::<Vec<_>>())
                .unwrap_or_default(),
        ),
    )
    .unwrap();
    let out = Command::new(dir.join("iox2"))
        .args(args)
        .env("PATH", path)
        .env("IOX2_LOG_LEVEL", "Error")
        .current_dir(std::env::temp_dir())
        .stdin(Stdio::null())
        .output()
        .expect("run iox2");
    assert!(
        out.status.success(),
        "`iox2 {}` failed ({}): {}",
        args.join(" "),
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).expect("iox2 prints UTF-8")
}

/// Every JSON document in `text` (`iox2 service details` prints one per messaging pattern).
fn json_documents(text: &str) -> Vec<Value> {
    serde_json::Deserializer::from_str(text)
        .into_iter::<Value>()
        .collect::<Result<_, _>>()
        .unwrap_or_else(|e| panic!("iox2 printed no JSON ({e}):\n{text}"))
}

/// `iox2 service list` as (pattern, name) pairs.
fn service_list() -> Vec<(String, String)> {
    let docs = json_documents(&iox2(&["service", "list", "--format", "JSON"]));
    let [Value::Array(entries)] = &docs[..] else {
        panic!("`iox2 service list` printed {docs:?}, not one list");
    };
    entries
        .iter()
        .map(|entry| {
            let (pattern, name) = entry
                .as_object()
                .and_then(|o| o.iter().next())
                .unwrap_or_else(|| panic!("unexpected entry {entry}"));
            (
                pattern.clone(),
                name.as_str().unwrap_or_default().to_string(),
            )
        })
        .collect()
}

fn services_of(pipeline: &str) -> Vec<(String, String)> {
    let prefix = format!("calflow/{pipeline}/");
    service_list()
        .into_iter()
        .filter(|(_, name)| name.starts_with(&prefix))
        .collect()
}

// ---------------------------------------------------------------------------------------------
// The pipeline

fn unique_name() -> String {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .subsec_nanos();
    format!("iox2_cli_{}_{nanos}", std::process::id())
}

const T: [[f64; 3]; 3] = [[2.0, 0.0, 0.0], [0.0, 0.5, 0.0], [0.0, 0.0, 4.0]];
const B: [f64; 3] = [0.125, -0.25, 0.5];

fn raw(i: usize) -> [f64; 3] {
    [(i % 16) as f64 / 16.0, -((i % 8) as f64) / 4.0, 9.75]
}

/// What `correct` outputs for reading `i` (exact: dyadic values, diagonal T, S = 0).
fn corrected(i: usize) -> [f64; 3] {
    let e = raw(i);
    [0, 1, 2].map(|r| T[r][r] * e[r] + B[r])
}

/// A looping replay through `correct`: it runs until the test stops it.
fn write_pipeline(dir: &Path, name: &str) -> PathBuf {
    let mut csv = String::new();
    for i in 0..SAMPLES {
        let [x, y, z] = raw(i);
        csv.push_str(&format!("{},{x},{y},{z}\n", i as f64 / RATE_HZ as f64));
    }
    std::fs::write(dir.join("in.csv"), csv).unwrap();
    let zero = [[0.0_f64; 3]; 3];
    let cal = serde_json::json!({ "T": T, "S": zero, "b": B, "g": 9.80665 });
    std::fs::write(dir.join("cal.json"), cal.to_string()).unwrap();
    let path = dir.join("p.toml");
    std::fs::write(
        &path,
        format!(
            r#"name = "{name}"

[stages.source]
kind = "replay"
path = "in.csv"
speed = 1
loop = true

[stages.correct]
kind = "correct"
input = "source"
calibration = "cal.json"
"#
        ),
    )
    .unwrap();
    path
}

fn field<'a>(value: &'a Value, path: &[&str]) -> &'a Value {
    path.iter().fold(value, |v, key| &v[*key])
}

fn decode_sample(bytes: &[u8]) -> Sample {
    let u64_at = |o: usize| u64::from_le_bytes(bytes[o..o + 8].try_into().unwrap());
    let f64_at = |o: usize| f64::from_bits(u64_at(o));
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap());
    Sample {
        seq: u64_at(0),
        t: f64_at(8),
        ax: f64_at(16),
        ay: f64_at(24),
        az: f64_at(32),
        temp: f64_at(40),
        flags: u32_at(48),
        segment: u32_at(52),
        ref_ax: f64_at(56),
        ref_ay: f64_at(64),
        ref_az: f64_at(72),
    }
}

// ---------------------------------------------------------------------------------------------

/// `iox2 service list` shows every stream of a running pipeline (public and lossless, each a
/// publish-subscribe service with its event service); `details` shows the record type, size
/// and QoS; `subscribe` reads a corrected sample whose bytes decode to the Rust record. After
/// a clean stop, nothing of the pipeline is left in the list.
#[test]
fn iox2_sees_the_services_of_a_running_pipeline() {
    iox2_dir(); // fail first, with the install hint, if the tool is missing
    let dir = tempfile::tempdir().unwrap();
    let name = unique_name();
    let pipeline_file = write_pipeline(dir.path(), &name);
    let mut run = Guard::spawn(
        "calflow run",
        Command::new(CALFLOW)
            .arg("run")
            .arg(&pipeline_file)
            .args(["--status-every", "0"])
            .current_dir(dir.path())
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::piped()),
    );

    let mut expected = Vec::new();
    for stage in ["source", "correct"] {
        for service in [
            format!("calflow/{name}/{stage}/samples"),
            format!("calflow/{name}/{stage}/samples/lossless"),
        ] {
            expected.push(("PublishSubscribe".to_string(), service.clone()));
            expected.push(("Event".to_string(), service));
        }
    }
    let deadline = Instant::now() + Duration::from_secs(10);
    let listed = loop {
        let listed = services_of(&name);
        if expected.iter().all(|e| listed.contains(e)) {
            break listed;
        }
        assert!(
            run.running(),
            "the pipeline exited before its services appeared"
        );
        assert!(
            Instant::now() < deadline,
            "after 10 s `iox2 service list` still lacks {:?}; it shows {listed:?}",
            expected
                .iter()
                .filter(|e| !listed.contains(e))
                .collect::<Vec<_>>()
        );
        std::thread::sleep(Duration::from_millis(100));
    };
    assert!(
        listed.contains(&(
            "PublishSubscribe".to_string(),
            format!("calflow/{name}/_launcher/status")
        )),
        "no launcher status stream in {listed:?}"
    );

    // details: the record type, the public stream's QoS and the lossless edge's.
    let details = |service: &str| {
        let docs = json_documents(&iox2(&["service", "details", "--format", "JSON", service]));
        let pubsub = docs
            .iter()
            .find(|d| !field(d, &["pattern", "PublishSubscribe"]).is_null())
            .unwrap_or_else(|| panic!("no publish-subscribe details for {service}: {docs:?}"))
            .clone();
        let event = docs
            .iter()
            .find(|d| !field(d, &["pattern", "Event"]).is_null())
            .unwrap_or_else(|| panic!("no event details for {service}: {docs:?}"))
            .clone();
        (pubsub, event)
    };
    let public = format!("calflow/{name}/correct/samples");
    let (pubsub, event) = details(&public);
    let ps = field(&pubsub, &["pattern", "PublishSubscribe"]);
    let payload = field(ps, &["message_type_details", "payload"]);
    assert_eq!(payload["type_name"], "calflow::Sample", "{pubsub}");
    assert_eq!(payload["size"], std::mem::size_of::<Sample>(), "{pubsub}");
    assert_eq!(
        payload["alignment"],
        std::mem::align_of::<Sample>(),
        "{pubsub}"
    );
    assert_eq!(
        payload["variant"], "Dynamic",
        "a slice of records: {pubsub}"
    );
    assert_eq!(ps["enable_safe_overflow"], true, "public stream: {pubsub}");
    assert_eq!(ps["history_size"], 1, "public stream: {pubsub}");
    let max_id = field(&event, &["pattern", "Event", "event_id_max_value"]);
    assert!(
        max_id.as_u64().is_some_and(|m| m >= 1),
        "event ids 0 (data) and 1 (end of stream) must fit: {event}"
    );
    let (pubsub, _) = details(&format!("{public}/lossless"));
    let ps = field(&pubsub, &["pattern", "PublishSubscribe"]);
    assert_eq!(ps["enable_safe_overflow"], false, "lossless edge: {pubsub}");
    assert_eq!(ps["history_size"], 0, "lossless edge: {pubsub}");
    assert_eq!(
        field(ps, &["message_type_details", "payload", "type_name"]),
        "calflow::Sample"
    );

    // subscribe: the bytes of a corrected sample are the Rust record.
    let text = iox2(&[
        "service",
        "subscribe",
        "--max-messages",
        "1",
        "--timeout",
        "5000",
        "--format",
        "JSON",
        &public,
    ]);
    let docs = json_documents(&text);
    let message = docs
        .first()
        .unwrap_or_else(|| panic!("no message in 5 s:\n{text}"));
    let bytes: Vec<u8> = message["payload"]
        .as_str()
        .expect("payload")
        .split_whitespace()
        .map(|b| u8::from_str_radix(b, 16).expect("hex byte"))
        .collect();
    let size = std::mem::size_of::<Sample>();
    assert_eq!(message["payload_len"], bytes.len());
    assert!(
        !bytes.is_empty() && bytes.len().is_multiple_of(size),
        "payload of {} bytes is not a batch of {size}-byte samples",
        bytes.len()
    );
    for (k, chunk) in bytes.chunks(size).enumerate() {
        let s = decode_sample(chunk);
        let i = s.seq as usize % SAMPLES; // the replay loops over the file
        assert_eq!(s.a(), corrected(i), "record {k} of the batch: {s:?}");
        assert_eq!(s.flags, flags::CORRECTED, "record {k}: {s:?}");
        assert!(
            s.temp.is_nan(),
            "record {k}: the replay has no temperature: {s:?}"
        );
    }

    // A clean stop removes every service of the pipeline.
    run.terminate();
    let (status, _, stderr) = run.finish(Duration::from_secs(10));
    assert!(
        status.success(),
        "calflow run after SIGTERM: {status}\n{stderr}"
    );
    let deadline = Instant::now() + Duration::from_secs(3);
    loop {
        let left = services_of(&name);
        if left.is_empty() {
            break;
        }
        assert!(
            Instant::now() < deadline,
            "`iox2 service list` still shows {left:?} after the pipeline stopped"
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}
