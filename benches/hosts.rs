// Hosts benchmark (`cargo bench --bench hosts`): a pipeline split across two hosts, over Zenoh
// on TCP loopback, against Zenoh's own publisher and subscriber carrying the same batches:
// samples per second at full rate and latency from publish to receive at 1 kHz. See
// `benches/README.md`.
//
// The binary re-executes itself in roles: with `--role source` it is the `command` stage that
// feeds the split pipeline on the host `sensor`, with `--role zenoh-pub` the raw Zenoh
// publisher. Without `--role` (as `cargo bench` runs it) it orchestrates: it enters a domain
// of its own for the desk, starts both hosts of the pipeline with the real `calflow run`, each
// in its domain, reads the desk's stream itself as a desk stage would, runs the raw Zenoh pair
// with itself as the subscriber, and prints a Markdown table of the medians over the repeats.

mod common;

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use calflow::pipeline::Host;
use calflow::runtime::bridge::{as_bytes, from_bytes, record_tag, session, END};
use calflow::runtime::domain;
use calflow::runtime::driver::pause;
use calflow::runtime::port::{lossless_name, Flavour};
use calflow::runtime::records::Sample;
use common::raw::iox;
use common::report::{at_most, machine, Getter, Goal, Table};
use common::stream::{
    await_prime, one_repeat, open_reader, publish, read_to_end, role_source, source_stage, Lengths,
    Mode, Stats, BURST_BATCH, CALIBRATION, PACED_HZ, WARMUP_SECONDS,
};
use common::{arg_value, launch, log_of, mono, Guard, Settings};
use iceoryx2::prelude::*;
use zenoh::qos::CongestionControl;
use zenoh::Wait;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    match arg_value(&args, "--role").as_deref() {
        Some("source") => role_source(),
        Some("zenoh-pub") => role_zenoh_pub(&args),
        Some(other) => bail!("unknown role `{other}`"),
        None => orchestrate(),
    }
}

fn zenoh_error(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

/// Waits up to `limit` for `done`.
fn wait_for(
    limit: Duration,
    mut done: impl FnMut() -> anyhow::Result<bool>,
) -> anyhow::Result<bool> {
    let deadline = Instant::now() + limit;
    while !done()? {
        if Instant::now() > deadline || pause(Duration::from_millis(1)).is_err() {
            return Ok(false);
        }
    }
    Ok(true)
}

/// `--role zenoh-pub --connect ENDPOINT --key KEY --mode burst|paced --seconds S`: Zenoh's own
/// publisher, with what the bridge's export does for each batch and nothing else: the
/// session configured as a host's (`bridge::session`), congestion control Block, Zenoh's
/// default reliability (reliable), one put of the records' bytes with the record tag as
/// attachment; it starts once the subscriber matches (what is put before is lost) and after
/// the end stays until the subscriber has let go (the session still queues the tail).
fn role_zenoh_pub(args: &[String]) -> anyhow::Result<()> {
    calflow::runtime::driver::handle_termination()?;
    let endpoint = arg_value(args, "--connect").context("--connect")?;
    let key = arg_value(args, "--key").context("--key")?;
    let mode = Mode::parse(&arg_value(args, "--mode").context("--mode")?)?;
    let seconds: f64 = arg_value(args, "--seconds").context("--seconds")?.parse()?;
    let session = session(&Host {
        connect: vec![endpoint],
        ..Host::default()
    })?;
    let publisher = session
        .declare_publisher(key.clone())
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zenoh_error)?;
    let matched = || {
        publisher
            .matching_status()
            .wait()
            .map(|m| m.matching())
            .map_err(zenoh_error)
    };
    if !wait_for(Duration::from_secs(15), matched)? {
        bail!("no subscriber on {key}");
    }
    let tag = record_tag::<Sample>();
    let mut seq = 0u64;
    publish(
        mode,
        seconds,
        |batch| {
            for s in batch.iter_mut() {
                s.seq = seq;
                seq += 1;
            }
            publisher
                .put(as_bytes(batch))
                .attachment(tag.as_bytes())
                .wait()
                .map_err(zenoh_error)
        },
        |d| pause(d).is_ok(),
    )?;
    publisher
        .put(Vec::<u8>::new())
        .attachment(END)
        .wait()
        .map_err(zenoh_error)?;
    wait_for(Duration::from_secs(10), || Ok(!matched()?))?;
    Ok(())
}

/// A loopback TCP port nothing listens on now.
fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

struct Bench {
    exe: PathBuf,
    dir: tempfile::TempDir,
    calibration: PathBuf,
    lengths: Lengths,
    /// The iceoryx2 domains of the two hosts; this process is in the desk's.
    sensor: String,
    desk: String,
    /// This process's node, in the desk's domain.
    node: Node<ipc::Service>,
    counter: AtomicU32,
}

impl Bench {
    fn unique(&self, tag: &str) -> String {
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        format!("hosts{tag}_{}_{n}", std::process::id())
    }

    /// The split pipeline: the bench's own source on `sensor`, listening on `port`, and one
    /// `correct` stage on `desk`, which connects to it.
    fn split_file(&self, name: &str, mode: Mode, go: &Path, port: u16) -> anyhow::Result<PathBuf> {
        let mut text = format!(
            r#"name = "{name}"

[supervisor]
max_restarts = 0

[hosts.sensor]
listen = ["tcp/127.0.0.1:{port}"]

[hosts.desk]
connect = ["tcp/127.0.0.1:{port}"]
"#
        );
        let extra = "host = \"sensor\"\nprime = true\n";
        text += &source_stage("src", &self.exe, mode, self.lengths.of(mode), go, extra);
        text += &format!(
            "\n[stages.c1]\nkind = \"correct\"\nhost = \"desk\"\ninput = \"src\"\ncalibration = \"{}\"\n",
            self.calibration.display()
        );
        let path = self.dir.path().join(format!("{name}.toml"));
        fs::write(&path, text)?;
        Ok(path)
    }

    /// calflow over Zenoh: `calflow run --host sensor` and `--host desk`, each in its domain;
    /// the bench reads c1's lossless edge in the desk's domain, as a desk stage would.
    fn split(&self, mode: Mode) -> anyhow::Result<Stats> {
        let name = self.unique(mode.label());
        let go = self.dir.path().join(format!("{name}.go"));
        let file = self.split_file(&name, mode, &go, free_port()?)?;
        let dir = self.dir.path();
        let (sensor_log, desk_log) = (format!("{name}-sensor"), format!("{name}-desk"));
        let logs = || {
            format!(
                "sensor:\n{}\ndesk:\n{}",
                log_of(dir, &sensor_log),
                log_of(dir, &desk_log)
            )
        };
        let sensor_args = ["--host", "sensor", "--domain", &self.sensor];
        let mut sensor = launch(dir, &sensor_log, &file, &sensor_args)?;
        let desk_args = ["--host", "desk", "--domain", &self.desk];
        let mut desk = launch(dir, &desk_log, &file, &desk_args)?;
        let mut running = || -> anyhow::Result<()> {
            sensor.running().context("sensor")?;
            desk.running().context("desk")
        };
        let service = lossless_name(&name, "c1", "samples");
        let failed = |e: anyhow::Error| anyhow::anyhow!("calflow run: {e:#}\n{}", logs());
        let reader =
            open_reader(&self.node, &service, Flavour::Lossless, &mut running).map_err(failed)?;
        await_prime(&reader, &mut running).map_err(failed)?;
        fs::write(&go, "")?;
        let mut stats = Stats::default();
        read_to_end(&reader, &mut stats, |_| {})
            .map_err(|e| anyhow::anyhow!("pipeline {name}: {e}\n{}", logs()))?;
        drop(reader);
        for (run, host) in [(&mut desk, "desk"), (&mut sensor, "sensor")] {
            match run.wait_timeout(Duration::from_secs(15)) {
                Some(status) if status.success() => {}
                other => bail!("{host}: calflow run ended {other:?}\n{}", logs()),
            }
        }
        Ok(stats)
    }

    /// Raw Zenoh: a `zenoh-pub` process → this process's subscriber, over loopback. This
    /// process listens and the publisher connects, so that the link is up as soon as the
    /// publisher has started.
    fn raw_zenoh(&self, mode: Mode) -> anyhow::Result<Stats> {
        let endpoint = format!("tcp/127.0.0.1:{}", free_port()?);
        let key = format!("calflow-bench/{}", self.unique(mode.label()));
        let session = session(&Host {
            listen: vec![endpoint.clone()],
            ..Host::default()
        })?;
        // Zenoh's default handler: a FIFO of 256 samples, which holds the network back when full.
        let subscriber = session
            .declare_subscriber(key.clone())
            .wait()
            .map_err(zenoh_error)?;
        let seconds = self.lengths.of(mode).to_string();
        let mut publisher = Guard(
            Command::new(&self.exe)
                .args(["--role", "zenoh-pub", "--connect", &endpoint, "--key", &key])
                .args(["--mode", mode.label(), "--seconds", &seconds])
                .stdin(Stdio::null())
                .spawn()?,
        );
        let mut stats = Stats::default();
        let mut records = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(30);
        loop {
            let Some(sample) = subscriber
                .recv_timeout(Duration::from_millis(100))
                .map_err(zenoh_error)?
            else {
                publisher.running().context("zenoh-pub")?;
                if Instant::now() > deadline {
                    bail!("raw Zenoh {key} never ended");
                }
                continue;
            };
            let now = mono();
            if sample.attachment().is_some_and(|a| a.to_bytes() == END) {
                break;
            }
            from_bytes(&sample.payload().to_bytes(), &mut records)
                .map_err(|n| anyhow::anyhow!("a batch of {n} bytes"))?;
            stats.batch(&records, now);
        }
        // Letting go tells the publisher that the end has arrived.
        drop(subscriber);
        match publisher.wait_timeout(Duration::from_secs(15)) {
            Some(status) if status.success() => Ok(stats),
            other => bail!("raw Zenoh {key}: the publisher ended {other:?}"),
        }
    }
}

/// What is measured, in the order of a repeat's first pass (later repeats rotate it).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Subject {
    /// Zenoh's own publisher and subscriber, two processes.
    Zenoh,
    /// calflow split across two hosts: source → sensor bridge → desk bridge → correct → bench.
    Calflow,
}

const SUBJECTS: [Subject; 2] = [Subject::Zenoh, Subject::Calflow];

/// The figures of one subject in one mode.
#[derive(Debug, Default, Clone, Copy)]
struct Measured {
    /// Median of 0.1 s windows, samples/s.
    rate: f64,
    p50: f64,
    p99: f64,
    /// Lost by the reader, %.
    lost: f64,
}

struct Run {
    /// Full rate, indexed like [`SUBJECTS`].
    burst: [Measured; 2],
    /// 1 kHz, indexed like [`SUBJECTS`].
    paced: [Measured; 2],
}

impl Bench {
    fn measure(&self, subject: Subject, mode: Mode) -> anyhow::Result<Measured> {
        let mut stats = match subject {
            Subject::Zenoh => self.raw_zenoh(mode)?,
            Subject::Calflow => self.split(mode)?,
        };
        Ok(Measured {
            rate: stats.throughput(),
            p50: stats.latency_us(0.5),
            p99: stats.latency_us(0.99),
            lost: stats.lost_percent(),
        })
    }
}

/// What a domain left in shared memory, less iceoryx2's one file of the domain
/// (`…_global_mgmt`, kept by its first node), removed here once every process has gone.
fn left_in(domain: &str) -> anyhow::Result<Vec<String>> {
    let prefix = format!("iox2_{domain}_");
    let mut left = Vec::new();
    for entry in fs::read_dir("/dev/shm")? {
        let entry = entry?;
        let name = entry.file_name().to_string_lossy().to_string();
        if !name.starts_with(&prefix) {
            continue;
        }
        if name.ends_with("global_mgmt") {
            fs::remove_file(entry.path())?;
        } else {
            left.push(name);
        }
    }
    Ok(left)
}

fn orchestrate() -> anyhow::Result<()> {
    calflow::runtime::init_logging();
    let Settings { quick, repeats } = Settings::from_env();
    let pid = std::process::id();
    let (sensor, desk) = (
        format!("benchhosts{pid}_sensor"),
        format!("benchhosts{pid}_desk"),
    );
    // Before the first node: this process reads the desk's streams as a desk stage would.
    domain::enter(&desk).map_err(|e| anyhow::anyhow!(e))?;
    let dir = tempfile::tempdir()?;
    let calibration = dir.path().join("cal.json");
    fs::write(&calibration, CALIBRATION)?;
    let bench = Bench {
        exe: std::env::current_exe()?,
        dir,
        calibration,
        lengths: if quick { Lengths::QUICK } else { Lengths::FULL },
        sensor: sensor.clone(),
        desk: desk.clone(),
        node: NodeBuilder::new()
            .config(domain::config())
            .create::<ipc::Service>()
            .map_err(iox)?,
        counter: AtomicU32::new(0),
    };
    let started = Instant::now();
    let runs = run_all(&bench, repeats);
    let lengths = bench.lengths;
    drop(bench);
    let mut left = Vec::new();
    for domain in [&sensor, &desk] {
        left.extend(left_in(domain)?);
    }
    let runs = runs?;
    report(&runs, lengths, quick, started.elapsed());
    if !left.is_empty() {
        bail!("left in /dev/shm: {left:?}");
    }
    Ok(())
}

fn run_all(bench: &Bench, repeats: usize) -> anyhow::Result<Vec<Run>> {
    let mut runs = Vec::new();
    for r in 0..repeats {
        let [burst, paced] = one_repeat(SUBJECTS, r, |s, m| bench.measure(s, m))?;
        let ([zenoh, calflow], [zenoh_1k, calflow_1k]) = (burst, paced);
        eprintln!(
            "repeat {}/{repeats}: M/s Zenoh {:.2}, calflow {:.2} ({:.2}×); 1 kHz p50 µs Zenoh {:.0}, calflow {:.0}",
            r + 1,
            zenoh.rate / 1e6,
            calflow.rate / 1e6,
            calflow.rate / zenoh.rate,
            zenoh_1k.p50,
            calflow_1k.p50,
        );
        runs.push(Run { burst, paced });
    }
    Ok(runs)
}

fn report(runs: &[Run], lengths: Lengths, quick: bool, elapsed: Duration) {
    println!();
    println!("## calflow across hosts, against Zenoh");
    println!();
    println!(
        "`cargo bench --bench hosts`{}: {} repeats, {}, {:.0} s; TCP loopback on this machine.",
        if quick { " (CALFLOW_BENCH_QUICK)" } else { "" },
        runs.len(),
        machine(),
        elapsed.as_secs_f64()
    );
    println!(
        "Raw Zenoh: a publisher process → the bench's subscriber, one put per batch, congestion control Block, reliable."
    );
    println!(
        "calflow: source (command) on host sensor → bridge ⇒ Zenoh ⇒ bridge → correct on host desk, each host a `calflow run --host` in its own iceoryx2 domain; the bench reads correct's lossless edge in the desk's domain."
    );
    println!(
        "Full rate: batches of {BURST_BATCH} for {} s; paced: {PACED_HZ} Hz, batch 1, for {} s; first {WARMUP_SECONDS} s of latency left out. Ratios per repeat, then the median.",
        lengths.burst, lengths.paced
    );
    println!();
    const ZENOH: usize = 0;
    const CALFLOW: usize = 1;
    const NAMES: [&str; 2] = ["raw Zenoh", "calflow over Zenoh"];
    let mut table = Table::<Run>::new();
    let mut row = |label: String, get: Getter<Run>, digits: usize, goal: Goal| {
        table.row(label, get, digits, goal)
    };
    for i in [ZENOH, CALFLOW] {
        row(
            format!(
                "full rate, {}, median of 0.1 s windows, M samples/s",
                NAMES[i]
            ),
            Box::new(move |r| r.burst[i].rate / 1e6),
            2,
            None,
        );
    }
    row(
        "full rate, calflow / raw Zenoh".into(),
        Box::new(|r| r.burst[CALFLOW].rate / r.burst[ZENOH].rate),
        2,
        None,
    );
    for (q, name) in [(0usize, "p50"), (1, "p99")] {
        let pick = move |m: &Measured| if q == 0 { m.p50 } else { m.p99 };
        for i in [ZENOH, CALFLOW] {
            row(
                format!("1 kHz latency {name}, {}, µs", NAMES[i]),
                Box::new(move |r| pick(&r.paced[i])),
                1,
                None,
            );
        }
        row(
            format!("1 kHz latency {name}, calflow / raw Zenoh"),
            Box::new(move |r| pick(&r.paced[CALFLOW]) / pick(&r.paced[ZENOH])),
            2,
            None,
        );
    }
    for i in [ZENOH, CALFLOW] {
        row(
            format!("full rate, lost by the reader, {}, %", NAMES[i]),
            Box::new(move |r| r.burst[i].lost),
            2,
            at_most(0.0),
        );
    }
    table.print(runs);
}
