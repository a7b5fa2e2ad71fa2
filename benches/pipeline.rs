// Runtime benchmark (`cargo bench --bench pipeline`): samples per second through a chain of
// five stage processes, latency from source publish to tap receive at 1 kHz and at full rate,
// a raw iceoryx2 two-process relay of the same batch size as the ceiling, and the CPU of an
// idle pipeline. See `benches/README.md`.
//
// The binary re-executes itself in roles: with `--role source` it is the `command` stage that
// feeds the pipeline, with `--role relay-pub` the publisher of the raw relay. Without
// `--role` (as `cargo bench` runs it) it orchestrates: it writes pipeline files, starts them
// with the real `calflow run`, reads the last stage's public stream itself, and prints a
// Markdown table of the medians over the repeats.

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use calflow::runtime::driver::pause;
use calflow::runtime::port::{event, public_name, Flavour, Input, Qos};
use calflow::runtime::records::Sample;
use calflow::runtime::stage::StageContext;
use iceoryx2::prelude::*;

/// The real launcher, built by `cargo bench` beside this benchmark (release profile).
const CALFLOW: &str = env!("CARGO_BIN_EXE_calflow");

/// Records per batch at full rate (the issue's batch size; also the relay's).
const BURST_BATCH: usize = 256;
/// How long a full-rate run publishes.
const BURST_SECONDS: f64 = 2.0;
/// Rate and length of a paced run (batch 1).
const PACED_HZ: f64 = 1000.0;
const PACED_SECONDS: f64 = 3.0;
/// Received data before this much time after the first record is warm-up, not measured.
const WARMUP_SECONDS: f64 = 0.2;
/// Throughput windows.
const WINDOW_SECONDS: f64 = 0.1;
/// How long the idle pipeline's CPU is sampled.
const IDLE_SECONDS: f64 = 5.0;
/// Default number of repeats (`CALFLOW_BENCH_REPEATS` overrides).
const REPEATS: usize = 3;
/// Correcting stages after the source: five stage processes in all.
const CORRECT_STAGES: usize = 4;

const CALIBRATION: &str = r#"{"T": [[1.01,0.002,-0.001],[0.0,0.99,0.003],[0.0,0.0,1.005]], "S": [[0,0,0],[0,0,0],[0,0,0]], "b": [0.01, -0.02, 0.03], "g": 9.80665}"#;

/// CLOCK_MONOTONIC in seconds: system-wide, so comparable between processes.
fn mono() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid timespec to write into.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn arg_value(args: &[String], key: &str) -> Option<String> {
    args.iter()
        .position(|a| a == key)
        .and_then(|i| args.get(i + 1).cloned())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    match arg_value(&args, "--role").as_deref() {
        Some("source") => role_source(),
        Some("relay-pub") => role_relay_pub(&args),
        Some(other) => bail!("unknown role `{other}`"),
        None => orchestrate(),
    }
}

// ---------------------------------------------------------------------------------------------
// Roles

/// What a source publishes.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    /// As fast as the pipeline takes it, batches of [`BURST_BATCH`], for [`BURST_SECONDS`].
    Burst,
    /// [`PACED_HZ`], batch 1, for [`PACED_SECONDS`].
    Paced,
    /// Nothing: ready, then sleep until SIGTERM.
    Idle,
}

impl Mode {
    fn label(self) -> &'static str {
        match self {
            Mode::Burst => "burst",
            Mode::Paced => "paced",
            Mode::Idle => "idle",
        }
    }

    fn parse(s: &str) -> anyhow::Result<Self> {
        Ok(match s {
            "burst" => Mode::Burst,
            "paced" => Mode::Paced,
            "idle" => Mode::Idle,
            _ => bail!("unknown mode `{s}`"),
        })
    }
}

/// Publishes `mode` through `send`, each batch stamped with the monotonic time just before it
/// is sent. `keep_going` is asked now and then (false on SIGTERM). Returns records sent.
fn publish(
    mode: Mode,
    mut send: impl FnMut(&mut [Sample]) -> anyhow::Result<()>,
    mut pause: impl FnMut(Duration) -> bool,
) -> anyhow::Result<u64> {
    let template = Sample::new(0.0, [0.12, -0.34, 9.81]);
    let mut sent = 0u64;
    match mode {
        Mode::Idle => while pause(Duration::from_secs(3600)) {},
        Mode::Burst => {
            let mut batch = vec![template; BURST_BATCH];
            let start = mono();
            let mut n = 0u64;
            loop {
                let now = mono();
                if now - start >= BURST_SECONDS {
                    break;
                }
                for s in batch.iter_mut() {
                    s.t = now;
                }
                send(&mut batch)?;
                sent += batch.len() as u64;
                n += 1;
                if n.is_multiple_of(1024) && !pause(Duration::ZERO) {
                    break;
                }
            }
        }
        Mode::Paced => {
            let mut batch = [template];
            let period = 1.0 / PACED_HZ;
            let start = mono();
            let mut due = start;
            while due - start < PACED_SECONDS {
                let wait = due - mono();
                if wait > 0.0 && !pause(Duration::from_secs_f64(wait)) {
                    break;
                }
                batch[0].t = mono();
                send(&mut batch)?;
                sent += 1;
                // Absolute deadlines: the rate does not drift with the time a send takes.
                due += period;
            }
        }
    }
    Ok(sent)
}

/// `--role source`: the pipeline's `command` stage. Keys: `mode`, `go` (a file whose
/// existence starts the run, so that the bench's tap is attached first).
fn role_source() -> anyhow::Result<()> {
    calflow::runtime::init_logging();
    calflow::runtime::driver::handle_termination()?;
    let mut ctx = StageContext::from_env()?;
    let config = ctx.spec().config.clone();
    let mode = Mode::parse(
        config
            .get("mode")
            .and_then(|v| v.as_str())
            .unwrap_or("idle"),
    )?;
    let go = config.get("go").and_then(|v| v.as_str()).map(PathBuf::from);
    let mut output = ctx.output::<Sample>("samples")?;
    ctx.ready();
    if let (Some(go), false) = (&go, mode == Mode::Idle) {
        let deadline = Instant::now() + Duration::from_secs(30);
        while !go.exists() {
            if pause(Duration::from_millis(1)).is_err() || Instant::now() > deadline {
                output.end();
                return Ok(());
            }
        }
    }
    let sent = publish(mode, |batch| Ok(output.send(batch)?), |d| pause(d).is_ok())?;
    output.end();
    tracing::info!(sent, "bench source ended");
    Ok(())
}

/// The raw relay's services, with the settings of calflow's lossless edge.
struct RelayServices {
    data:
        iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, [Sample], ()>,
    events: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
}

fn relay_services(node: &Node<ipc::Service>, name: &str) -> anyhow::Result<RelayServices> {
    let service_name = ServiceName::new(name).map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let data = node
        .service_builder(&service_name)
        .publish_subscribe::<[Sample]>()
        .max_publishers(Qos::MAX_PUBLISHERS)
        .max_nodes(Qos::MAX_NODES)
        .enable_safe_overflow(false)
        .history_size(0)
        .subscriber_max_buffer_size(Qos::LOSSLESS_BUFFER)
        .max_subscribers(Qos::MAX_PIPELINE_SUBSCRIBERS)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("relay data service: {e:?}"))?;
    let events = node
        .service_builder(&service_name)
        .event()
        .max_notifiers(Qos::MAX_PUBLISHERS)
        .max_listeners(Qos::MAX_TAPS)
        .max_nodes(Qos::MAX_NODES)
        .event_id_max_value(event::MAX)
        .open_or_create()
        .map_err(|e| anyhow::anyhow!("relay event service: {e:?}"))?;
    Ok(RelayServices { data, events })
}

/// `--role relay-pub --service NAME --mode burst|paced`: plain iceoryx2, one loan + copy +
/// send + notify per batch, exactly what a calflow port does on its lossless edge.
fn role_relay_pub(args: &[String]) -> anyhow::Result<()> {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    let name = arg_value(args, "--service").context("--service")?;
    let mode = Mode::parse(&arg_value(args, "--mode").context("--mode")?)?;
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let services = relay_services(&node, &name)?;
    let publisher = services
        .data
        .publisher_builder()
        .initial_max_slice_len(Qos::MAX_BATCH)
        .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
        .create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    let notifier = services
        .events
        .notifier_builder()
        .create()
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    // The bench subscribes (listener first), then we start.
    let deadline = Instant::now() + Duration::from_secs(10);
    while services.data.dynamic_config().number_of_subscribers() == 0 {
        if Instant::now() > deadline || node.wait(Duration::from_millis(1)).is_err() {
            bail!("no subscriber on {name}");
        }
    }
    let mut seq = 0u64;
    publish(
        mode,
        |batch| {
            for s in batch.iter_mut() {
                s.seq = seq;
                seq += 1;
            }
            let sample = publisher
                .loan_slice_uninit(batch.len())
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            sample
                .write_from_slice(batch)
                .send()
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            notifier
                .notify_with_custom_event_id(EventId::new(event::DATA))
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            Ok(())
        },
        |d| node.wait(d).is_ok(),
    )?;
    let _ = notifier.notify_with_custom_event_id(EventId::new(event::END_OF_STREAM));
    // Stay until the reader has taken everything and left.
    let deadline = Instant::now() + Duration::from_secs(10);
    while services.data.dynamic_config().number_of_subscribers() > 0 && Instant::now() < deadline {
        if node.wait(Duration::from_millis(1)).is_err() {
            break;
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Measuring

/// What a reader saw.
#[derive(Default)]
struct Stats {
    /// (latency seconds, records with it), from records after the warm-up.
    latency: Vec<(f64, u64)>,
    /// (receive time, sequence number after the batch), one per batch.
    marks: Vec<(f64, u64)>,
    records: u64,
    lost: u64,
    next_seq: Option<u64>,
    first_receive: Option<f64>,
}

impl Stats {
    fn batch(&mut self, records: &[Sample], now: f64) {
        let (Some(first), Some(last)) = (records.first(), records.last()) else {
            return;
        };
        if let Some(expected) = self.next_seq {
            self.lost += first.seq.saturating_sub(expected);
        }
        self.next_seq = Some(last.seq + 1);
        self.records += records.len() as u64;
        self.marks.push((now, last.seq + 1));
        let start = *self.first_receive.get_or_insert(now);
        if now - start < WARMUP_SECONDS {
            return;
        }
        // Records stamped together (one batch) share one latency.
        let mut i = 0;
        while i < records.len() {
            let t = records[i].t;
            let mut j = i;
            while j < records.len() && records[j].t == t {
                j += 1;
            }
            self.latency.push((now - t, (j - i) as u64));
            i = j;
        }
    }

    /// Latency quantile `q` (0..1) in µs, weighted by records.
    fn latency_us(&mut self, q: f64) -> f64 {
        self.latency.sort_by(|a, b| a.0.total_cmp(&b.0));
        let total: u64 = self.latency.iter().map(|l| l.1).sum();
        if total == 0 {
            return f64::NAN;
        }
        let target = (q * total as f64).ceil().max(1.0) as u64;
        let mut seen = 0;
        for &(lat, n) in &self.latency {
            seen += n;
            if seen >= target {
                return lat * 1e6;
            }
        }
        self.latency.last().map(|l| l.0 * 1e6).unwrap_or(f64::NAN)
    }

    /// Share of records (after the warm-up) later than `seconds`, %.
    fn late_percent(&self, seconds: f64) -> f64 {
        let total: u64 = self.latency.iter().map(|l| l.1).sum();
        let late: u64 = self
            .latency
            .iter()
            .filter(|l| l.0 > seconds)
            .map(|l| l.1)
            .sum();
        100.0 * late as f64 / total.max(1) as f64
    }

    /// Median over windows of Δseq/Δt, samples/s, the first and last window left out.
    fn throughput(&self) -> f64 {
        let mut rates = Vec::new();
        let mut start: Option<(f64, u64)> = None;
        for &(t, seq) in &self.marks {
            match start {
                None => start = Some((t, seq)),
                Some((t0, s0)) if t - t0 >= WINDOW_SECONDS => {
                    rates.push((seq - s0) as f64 / (t - t0));
                    start = Some((t, seq));
                }
                _ => {}
            }
        }
        if rates.len() >= 3 {
            rates.remove(0);
            rates.pop();
            median(&mut rates)
        } else {
            match (self.marks.first(), self.marks.last()) {
                (Some(a), Some(b)) if b.0 > a.0 => (b.1 - a.1) as f64 / (b.0 - a.0),
                _ => f64::NAN,
            }
        }
    }

    /// Mean rate from the end of the warm-up to the last batch, samples/s: unlike the
    /// median of windows it includes every stall.
    fn mean_throughput(&self) -> f64 {
        let Some(&(t0, _)) = self.marks.first() else {
            return f64::NAN;
        };
        let start = self.marks.iter().find(|m| m.0 - t0 >= WARMUP_SECONDS);
        match (start, self.marks.last()) {
            (Some(a), Some(b)) if b.0 > a.0 => (b.1 - a.1) as f64 / (b.0 - a.0),
            _ => f64::NAN,
        }
    }

    fn lost_percent(&self) -> f64 {
        100.0 * self.lost as f64 / (self.lost + self.records).max(1) as f64
    }
}

fn median(values: &mut [f64]) -> f64 {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

/// A process we started: SIGTERM, then SIGKILL, when dropped while still running.
struct Guard(Child);

impl Guard {
    fn pid(&self) -> i32 {
        self.0.id() as i32
    }

    fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Ok(Some(status)) = self.0.try_wait() {
                return Some(status);
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
    }

    fn terminate(&mut self) -> Option<ExitStatus> {
        if let Ok(Some(status)) = self.0.try_wait() {
            return Some(status);
        }
        // SAFETY: a child of ours that has not been reaped.
        unsafe { libc::kill(self.pid(), libc::SIGTERM) };
        self.wait_timeout(Duration::from_secs(8))
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        if self.terminate().is_none() {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

struct Bench {
    exe: PathBuf,
    dir: tempfile::TempDir,
    node: Node<ipc::Service>,
    counter: AtomicU32,
}

impl Bench {
    fn unique(&self, tag: &str) -> String {
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        format!("bench{tag}_{}_{n}", std::process::id())
    }

    /// A pipeline file: the bench's own source in `mode`, then four `correct` stages.
    fn pipeline_file(&self, name: &str, mode: Mode, go: &Path) -> anyhow::Result<PathBuf> {
        let calibration = self.dir.path().join("cal.json");
        fs::write(&calibration, CALIBRATION)?;
        let mut text = format!(
            r#"name = "{name}"

[supervisor]
max_restarts = 0

[stages.src]
kind = "command"
executable = "{exe}"
args = ["--role", "source"]
mode = "{mode}"
go = "{go}"
"#,
            exe = self.exe.display(),
            mode = mode.label(),
            go = go.display(),
        );
        let mut upstream = "src".to_string();
        for i in 1..=CORRECT_STAGES {
            text += &format!(
                "\n[stages.c{i}]\nkind = \"correct\"\ninput = \"{upstream}\"\ncalibration = \"{}\"\n",
                calibration.display()
            );
            upstream = format!("c{i}");
        }
        let path = self.dir.path().join(format!("{name}.toml"));
        fs::write(&path, text)?;
        Ok(path)
    }

    fn launch(&self, name: &str, file: &Path) -> anyhow::Result<Guard> {
        let log = fs::File::create(self.dir.path().join(format!("{name}.log")))?;
        let child = Command::new(CALFLOW)
            .arg("run")
            .arg(file)
            .args(["--status-every", "0"])
            .current_dir(self.dir.path())
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .with_context(|| format!("start {CALFLOW}"))?;
        Ok(Guard(child))
    }

    fn log_of(&self, name: &str) -> String {
        fs::read_to_string(self.dir.path().join(format!("{name}.log"))).unwrap_or_default()
    }

    /// source → c1 → c2 → c3 → c4; the bench taps c4's public stream.
    fn pipeline(&self, mode: Mode) -> anyhow::Result<Stats> {
        let name = self.unique(mode.label());
        let go = self.dir.path().join(format!("{name}.go"));
        let file = self.pipeline_file(&name, mode, &go)?;
        let mut launcher = self.launch(&name, &file)?;
        let service = public_name(&name, &format!("c{CORRECT_STAGES}"), "samples");
        let deadline = Instant::now() + Duration::from_secs(15);
        let tap = loop {
            match Input::<Sample>::open_existing(&self.node, &service, Flavour::Public) {
                Ok(tap) => break tap,
                Err(e) => {
                    if Instant::now() > deadline {
                        bail!("{e}\n{}", self.log_of(&name));
                    }
                    if let Ok(Some(status)) = launcher.0.try_wait() {
                        bail!("calflow run exited ({status}):\n{}", self.log_of(&name));
                    }
                    std::thread::sleep(Duration::from_millis(5));
                }
            }
        };
        fs::write(&go, "")?;
        let mut stats = Stats::default();
        let mut ended = false;
        let deadline = Instant::now() + Duration::from_secs(30);
        while !ended {
            tap.listener()
                .timed_wait(
                    |a| ended |= a.id.as_value() == event::END_OF_STREAM,
                    Duration::from_millis(100),
                )
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            tap.drain(|batch, _| stats.batch(batch, mono()))?;
            ended |= tap.ended();
            if Instant::now() > deadline {
                bail!("pipeline {name} never ended:\n{}", self.log_of(&name));
            }
        }
        drop(tap);
        match launcher.wait_timeout(Duration::from_secs(15)) {
            Some(status) if status.success() => Ok(stats),
            Some(status) => bail!("calflow run {status}:\n{}", self.log_of(&name)),
            None => bail!("pipeline {name} did not drain:\n{}", self.log_of(&name)),
        }
    }

    /// The raw relay: `relay-pub` process → this process, plain iceoryx2.
    fn relay(&self, mode: Mode) -> anyhow::Result<Stats> {
        let name = format!("calflow-bench/{}/relay", self.unique(mode.label()));
        let services = relay_services(&self.node, &name)?;
        let listener = services
            .events
            .listener_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let subscriber = services
            .data
            .subscriber_builder()
            .buffer_size(Qos::LOSSLESS_BUFFER)
            .create()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?;
        let mut publisher = Guard(
            Command::new(&self.exe)
                .args([
                    "--role",
                    "relay-pub",
                    "--service",
                    &name,
                    "--mode",
                    mode.label(),
                ])
                .stdin(Stdio::null())
                .spawn()?,
        );
        let mut stats = Stats::default();
        let mut ended = false;
        let deadline = Instant::now() + Duration::from_secs(30);
        while !ended {
            listener
                .timed_wait(
                    |a| ended |= a.id.as_value() == event::END_OF_STREAM,
                    Duration::from_millis(100),
                )
                .map_err(|e| anyhow::anyhow!("{e:?}"))?;
            while let Some(sample) = subscriber.receive().map_err(|e| anyhow::anyhow!("{e:?}"))? {
                stats.batch(sample.payload(), mono());
            }
            if Instant::now() > deadline {
                bail!("relay {name} never ended");
            }
            if let Ok(Some(status)) = publisher.0.try_wait() {
                if !ended && !status.success() {
                    bail!("relay publisher {status}");
                }
            }
        }
        drop(subscriber);
        drop(listener);
        drop(services);
        match publisher.wait_timeout(Duration::from_secs(10)) {
            Some(status) if status.success() => Ok(stats),
            other => bail!("relay publisher: {other:?}"),
        }
    }

    /// CPU of an idle pipeline, % of one core: (stages, launcher).
    fn idle(&self) -> anyhow::Result<(f64, f64)> {
        let name = self.unique("idle");
        let go = self.dir.path().join(format!("{name}.go"));
        let file = self.pipeline_file(&name, Mode::Idle, &go)?;
        let mut launcher = self.launch(&name, &file)?;
        let pid = launcher.pid();
        // Running once all five stages exist and the source (started last) has its port.
        let source = public_name(&name, "src", "samples");
        let deadline = Instant::now() + Duration::from_secs(15);
        loop {
            let exists = ipc::Service::does_exist(
                &ServiceName::new(&source).map_err(|e| anyhow::anyhow!("{e:?}"))?,
                iceoryx2::config::Config::global_config(),
                MessagingPattern::PublishSubscribe,
            )
            .unwrap_or(false);
            if exists && children_of(pid).len() == 1 + CORRECT_STAGES {
                break;
            }
            if Instant::now() > deadline {
                bail!("idle pipeline never ran:\n{}", self.log_of(&name));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        std::thread::sleep(Duration::from_millis(500));
        let children = children_of(pid);
        let before: u64 = children.iter().map(|&p| cpu_ticks(p)).sum();
        let launcher_before = cpu_ticks(pid);
        let start = Instant::now();
        std::thread::sleep(Duration::from_secs_f64(IDLE_SECONDS));
        let after: u64 = children.iter().map(|&p| cpu_ticks(p)).sum();
        let launcher_after = cpu_ticks(pid);
        let elapsed = start.elapsed().as_secs_f64();
        // SAFETY: sysconf has no preconditions.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        let percent = |ticks: u64| 100.0 * ticks as f64 / hz / elapsed;
        let stages = percent(after.saturating_sub(before));
        let own = percent(launcher_after.saturating_sub(launcher_before));
        match launcher.terminate() {
            Some(status) if status.success() => Ok((stages, own)),
            other => bail!("idle pipeline stop: {other:?}\n{}", self.log_of(&name)),
        }
    }
}

/// utime + stime of a process, clock ticks.
fn cpu_ticks(pid: i32) -> u64 {
    let Ok(stat) = fs::read_to_string(format!("/proc/{pid}/stat")) else {
        return 0;
    };
    let fields: Vec<&str> = stat
        .rsplit(')')
        .next()
        .unwrap_or("")
        .split_whitespace()
        .collect();
    // After "pid (comm)": state ppid ... utime is the 12th, stime the 13th.
    let field = |i: usize| {
        fields
            .get(i)
            .and_then(|v| v.parse::<u64>().ok())
            .unwrap_or(0)
    };
    field(11) + field(12)
}

/// Pids whose parent is `pid`.
fn children_of(pid: i32) -> Vec<i32> {
    let mut out = Vec::new();
    for entry in fs::read_dir("/proc").into_iter().flatten().flatten() {
        let Ok(child) = entry.file_name().to_string_lossy().parse::<i32>() else {
            continue;
        };
        if let Ok(stat) = fs::read_to_string(format!("/proc/{child}/stat")) {
            let ppid = stat
                .rsplit(')')
                .next()
                .and_then(|rest| rest.split_whitespace().nth(1))
                .and_then(|p| p.parse::<i32>().ok());
            if ppid == Some(pid) {
                out.push(child);
            }
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------
// Orchestration and report

#[derive(Default)]
struct Run {
    relay_rate: f64,
    pipe_rate: f64,
    relay_mean: f64,
    pipe_mean: f64,
    relay_burst_p50: f64,
    relay_burst_p99: f64,
    pipe_burst_p50: f64,
    pipe_burst_p99: f64,
    tap_lost: f64,
    relay_paced_p50: f64,
    relay_paced_p99: f64,
    pipe_paced_p50: f64,
    pipe_paced_p99: f64,
    pipe_paced_max: f64,
    relay_paced_late: f64,
    pipe_paced_late: f64,
    idle_stages: f64,
    idle_launcher: f64,
}

fn orchestrate() -> anyhow::Result<()> {
    calflow::runtime::init_logging();
    let repeats = std::env::var("CALFLOW_BENCH_REPEATS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(REPEATS);
    let bench = Bench {
        exe: std::env::current_exe()?,
        dir: tempfile::tempdir()?,
        node: NodeBuilder::new()
            .create::<ipc::Service>()
            .map_err(|e| anyhow::anyhow!("{e:?}"))?,
        counter: AtomicU32::new(0),
    };
    let started = Instant::now();
    let mut runs = Vec::new();
    for r in 0..repeats {
        // Interleaved, so that the baseline and the pipeline see the same machine.
        let mut run = Run::default();
        let mut relay = bench.relay(Mode::Burst)?;
        run.relay_rate = relay.throughput();
        run.relay_mean = relay.mean_throughput();
        run.relay_burst_p50 = relay.latency_us(0.5);
        run.relay_burst_p99 = relay.latency_us(0.99);
        let mut pipe = bench.pipeline(Mode::Burst)?;
        run.pipe_rate = pipe.throughput();
        run.pipe_mean = pipe.mean_throughput();
        run.pipe_burst_p50 = pipe.latency_us(0.5);
        run.pipe_burst_p99 = pipe.latency_us(0.99);
        run.tap_lost = pipe.lost_percent();
        let mut relay = bench.relay(Mode::Paced)?;
        run.relay_paced_p50 = relay.latency_us(0.5);
        run.relay_paced_p99 = relay.latency_us(0.99);
        run.relay_paced_late = relay.late_percent(500e-6);
        let mut pipe = bench.pipeline(Mode::Paced)?;
        run.pipe_paced_p50 = pipe.latency_us(0.5);
        run.pipe_paced_p99 = pipe.latency_us(0.99);
        run.pipe_paced_max = pipe.latency_us(1.0);
        run.pipe_paced_late = pipe.late_percent(500e-6);
        (run.idle_stages, run.idle_launcher) = bench.idle()?;
        eprintln!(
            "repeat {}/{repeats}: relay {:.2} M/s, pipeline {:.2} M/s, 1 kHz p99 {:.0} µs, idle {:.2} %",
            r + 1,
            run.relay_rate / 1e6,
            run.pipe_rate / 1e6,
            run.pipe_paced_p99,
            run.idle_stages
        );
        runs.push(run);
    }
    report(&runs, started.elapsed());
    Ok(())
}

fn report(runs: &[Run], elapsed: Duration) {
    let column = |f: &dyn Fn(&Run) -> f64| -> (Vec<f64>, f64) {
        let mut v: Vec<f64> = runs.iter().map(f).collect();
        let m = median(&mut v);
        (v, m)
    };
    let fmt = |v: f64, digits: usize| {
        if v.is_finite() {
            format!("{v:.digits$}")
        } else {
            "–".into()
        }
    };
    // SAFETY: sysconf has no preconditions.
    let cores = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    let load = fs::read_to_string("/proc/loadavg").unwrap_or_default();
    println!();
    println!("## calflow runtime benchmark");
    println!();
    println!(
        "`cargo bench --bench pipeline`: {} repeats, {cores} cores, load average {}, {:.0} s.",
        runs.len(),
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" "),
        elapsed.as_secs_f64()
    );
    println!(
        "Chain: source (command) → {CORRECT_STAGES} × correct, five stage processes; the bench taps the last stage's public stream."
    );
    println!(
        "Full rate: batches of {BURST_BATCH} for {BURST_SECONDS} s; paced: {PACED_HZ} Hz, batch 1, for {PACED_SECONDS} s; first {WARMUP_SECONDS} s of latency left out."
    );
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    println!(
        "Idle CPU: utime+stime from /proc/PID/stat over {IDLE_SECONDS} s; one clock tick is {:.2} % of a core, so 0.00 means under that.",
        100.0 / hz / IDLE_SECONDS
    );
    println!();
    let header: Vec<String> = (1..=runs.len()).map(|i| format!("run {i}")).collect();
    println!("| measure | {} | median | goal | met |", header.join(" | "));
    println!("|---|{}---|---|---|", "---|".repeat(runs.len()));
    type Getter = Box<dyn Fn(&Run) -> f64>;
    /// A goal's text and whether a median meets it.
    type Goal = Option<(&'static str, Box<dyn Fn(f64) -> bool>)>;
    /// Label, value of one run, digits shown, goal.
    type Row = (&'static str, Getter, usize, Goal);
    let rows: Vec<Row> = vec![
        (
            "raw relay, median of 0.1 s windows, M samples/s",
            Box::new(|r: &Run| r.relay_rate / 1e6),
            2,
            None,
        ),
        (
            "pipeline, median of 0.1 s windows, M samples/s",
            Box::new(|r: &Run| r.pipe_rate / 1e6),
            2,
            Some(("≥ 2", Box::new(|m| m >= 2.0))),
        ),
        (
            "pipeline / relay",
            Box::new(|r: &Run| r.pipe_rate / r.relay_rate),
            2,
            Some(("≥ 0.5", Box::new(|m| m >= 0.5))),
        ),
        (
            "raw relay, mean, M samples/s",
            Box::new(|r: &Run| r.relay_mean / 1e6),
            2,
            None,
        ),
        (
            "pipeline, mean, M samples/s",
            Box::new(|r: &Run| r.pipe_mean / 1e6),
            2,
            None,
        ),
        (
            "pipeline / relay, means",
            Box::new(|r: &Run| r.pipe_mean / r.relay_mean),
            2,
            None,
        ),
        (
            "1 kHz latency p50, relay, µs",
            Box::new(|r: &Run| r.relay_paced_p50),
            1,
            None,
        ),
        (
            "1 kHz latency p99, relay, µs",
            Box::new(|r: &Run| r.relay_paced_p99),
            1,
            None,
        ),
        (
            "1 kHz latency p50, pipeline, µs",
            Box::new(|r: &Run| r.pipe_paced_p50),
            1,
            None,
        ),
        (
            "1 kHz latency p99, pipeline, µs",
            Box::new(|r: &Run| r.pipe_paced_p99),
            1,
            Some(("≤ 50", Box::new(|m| m <= 50.0))),
        ),
        (
            "1 kHz latency max, pipeline, µs",
            Box::new(|r: &Run| r.pipe_paced_max),
            0,
            None,
        ),
        (
            "1 kHz, later than 500 µs, relay, %",
            Box::new(|r: &Run| r.relay_paced_late),
            2,
            None,
        ),
        (
            "1 kHz, later than 500 µs, pipeline, %",
            Box::new(|r: &Run| r.pipe_paced_late),
            2,
            None,
        ),
        (
            "1 kHz p99 pipeline / relay",
            Box::new(|r: &Run| r.pipe_paced_p99 / r.relay_paced_p99),
            1,
            None,
        ),
        (
            "full-rate latency p50, relay, µs",
            Box::new(|r: &Run| r.relay_burst_p50),
            0,
            None,
        ),
        (
            "full-rate latency p99, relay, µs",
            Box::new(|r: &Run| r.relay_burst_p99),
            0,
            None,
        ),
        (
            "full-rate latency p50, pipeline, µs",
            Box::new(|r: &Run| r.pipe_burst_p50),
            0,
            None,
        ),
        (
            "full-rate latency p99, pipeline, µs",
            Box::new(|r: &Run| r.pipe_burst_p99),
            0,
            None,
        ),
        (
            "full rate, lost by the tap, %",
            Box::new(|r: &Run| r.tap_lost),
            2,
            None,
        ),
        (
            "idle CPU, 5 stages, % of a core",
            Box::new(|r: &Run| r.idle_stages),
            2,
            Some(("≈ 0", Box::new(|m| m <= 1.0))),
        ),
        (
            "idle CPU, launcher, % of a core",
            Box::new(|r: &Run| r.idle_launcher),
            2,
            None,
        ),
    ];
    for (label, get, digits, goal) in rows {
        let (values, m) = column(&*get);
        let cells: Vec<String> = values.iter().map(|v| fmt(*v, digits)).collect();
        let (goal_text, met) = match goal {
            Some((text, ok)) => (text.to_string(), if ok(m) { "yes" } else { "**no**" }),
            None => (String::new(), ""),
        };
        println!(
            "| {label} | {} | {} | {goal_text} | {met} |",
            cells.join(" | "),
            fmt(m, digits)
        );
    }
    println!();
}
