// Runtime benchmark (`cargo bench --bench pipeline`): samples per second through a chain of
// five stage processes, latency from source publish to reader receive at 1 kHz and at full
// rate, against the same chain in raw iceoryx2 (the fair baseline) and a raw two-process relay
// (the ceiling of one hop), and the CPU of an idle pipeline. See `benches/README.md`.
//
// The binary re-executes itself in roles: with `--role source` it is the `command` stage that
// feeds the pipeline, with `--role relay-pub` the source of the raw chain (and of the relay),
// with `--role relay-stage` one of the raw chain's four correcting relays. Without `--role`
// (as `cargo bench` runs it) it orchestrates: it writes pipeline files, starts them with the
// real `calflow run`, reads the last stage's public or lossless stream itself, starts the raw
// chain, and prints a Markdown table of the medians over the repeats.

mod common;

use std::fs;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use calflow::calib::model::Model;
use calflow::io::calibration_file::CalibrationFile;
use calflow::runtime::driver::pause;
use calflow::runtime::port::{event, lossless_name, public_name, Flavour, Input};
use calflow::runtime::records::{flags, Sample};
use calflow::runtime::stage::StageContext;
use common::raw::{iox, raw_node, RawReader, RawWriter};
use common::{arg_value, children_of, cpu_ticks, median, mono, Guard};
use iceoryx2::prelude::*;

/// The real launcher, built by `cargo bench` beside this benchmark (release profile).
const CALFLOW: &str = env!("CARGO_BIN_EXE_calflow");

/// Records per batch at full rate (the issue's batch size; also the relay's).
const BURST_BATCH: usize = 256;
/// Rate of a paced run (batch 1).
const PACED_HZ: f64 = 1000.0;
/// Received data before this much time after the first record is warm-up, not measured.
const WARMUP_SECONDS: f64 = 0.2;
/// Throughput windows.
const WINDOW_SECONDS: f64 = 0.1;
/// Default number of repeats (`CALFLOW_BENCH_REPEATS` overrides).
const REPEATS: usize = 3;
/// Correcting stages after the source: five stage processes in all.
const CORRECT_STAGES: usize = 4;

const CALIBRATION: &str = r#"{"T": [[1.01,0.002,-0.001],[0.0,0.99,0.003],[0.0,0.0,1.005]], "S": [[0,0,0],[0,0,0],[0,0,0]], "b": [0.01, -0.02, 0.03], "g": 9.80665}"#;

/// How long each kind of run lasts, seconds.
#[derive(Debug, Clone, Copy)]
struct Lengths {
    /// A full-rate run publishes this long.
    burst: f64,
    /// A paced run publishes this long.
    paced: f64,
    /// The idle pipeline's CPU is sampled this long.
    idle: f64,
}

impl Lengths {
    const FULL: Lengths = Lengths {
        burst: 2.0,
        paced: 3.0,
        idle: 5.0,
    };
    /// `CALFLOW_BENCH_QUICK=1`: a smoke run, figures too short to quote.
    const QUICK: Lengths = Lengths {
        burst: 1.0,
        paced: 1.0,
        idle: 1.0,
    };

    fn of(&self, mode: Mode) -> f64 {
        match mode {
            Mode::Burst => self.burst,
            Mode::Paced => self.paced,
            Mode::Idle => 0.0,
        }
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    match arg_value(&args, "--role").as_deref() {
        Some("source") => role_source(),
        Some("relay-pub") => role_relay_pub(&args),
        Some("relay-stage") => role_relay_stage(&args),
        Some(other) => bail!("unknown role `{other}`"),
        None => orchestrate(),
    }
}

// ---------------------------------------------------------------------------------------------
// Roles

/// What a source publishes.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Mode {
    /// As fast as the pipeline takes it, batches of [`BURST_BATCH`], for [`Lengths::burst`].
    Burst,
    /// [`PACED_HZ`], batch 1, for [`Lengths::paced`].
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

/// Publishes `mode` for `seconds` through `send`, each batch stamped with the monotonic time
/// just before it is sent. `pause` sleeps, and says false on SIGTERM. Returns records sent.
fn publish(
    mode: Mode,
    seconds: f64,
    mut send: impl FnMut(&mut [Sample]) -> anyhow::Result<()>,
    mut pause: impl FnMut(Duration) -> bool,
) -> anyhow::Result<u64> {
    let template = Sample::new(0.0, [0.12, -0.34, 9.81]);
    let mut sent = 0u64;
    match mode {
        // In slices: `driver::pause` sleeps with `std::thread::sleep`, which a signal does not
        // cut short, so one long pause would outlast the launcher's SIGTERM grace period.
        Mode::Idle => while pause(Duration::from_millis(100)) {},
        Mode::Burst => {
            let mut batch = vec![template; BURST_BATCH];
            let start = mono();
            let mut n = 0u64;
            loop {
                let now = mono();
                if now - start >= seconds {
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
            while due - start < seconds {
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

/// `--role source`: the pipeline's `command` stage. Keys: `mode`, `seconds`, `go` (a file
/// whose existence starts the run, so that the bench's reader is attached first).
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
    let seconds = config
        .get("seconds")
        .and_then(|v| v.as_float())
        .unwrap_or(0.0);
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
    let sent = publish(
        mode,
        seconds,
        |batch| Ok(output.send(batch)?),
        |d| pause(d).is_ok(),
    )?;
    output.end();
    tracing::info!(sent, "bench source ended");
    Ok(())
}

/// `--role relay-pub --service NAME --mode burst|paced --seconds S`: the raw chain's source
/// (and the relay's publisher): plain iceoryx2, one loan + copy + send + notify per batch,
/// exactly what a calflow port does on its lossless edge.
fn role_relay_pub(args: &[String]) -> anyhow::Result<()> {
    let name = arg_value(args, "--service").context("--service")?;
    let mode = Mode::parse(&arg_value(args, "--mode").context("--mode")?)?;
    let seconds: f64 = arg_value(args, "--seconds").context("--seconds")?.parse()?;
    let node = raw_node()?;
    let writer = RawWriter::open(&node, &name)?;
    writer.wait_for_reader(&node)?;
    let mut seq = 0u64;
    publish(
        mode,
        seconds,
        |batch| {
            for s in batch.iter_mut() {
                s.seq = seq;
                seq += 1;
            }
            writer.send_with(batch.len(), |i| batch[i])
        },
        |d| node.wait(d).is_ok(),
    )?;
    writer.finish(&node);
    Ok(())
}

/// `sample` corrected by `model`: the arithmetic of `stages::correct::corrected`
/// (`T·e + S·(e∘e) + b`, flag CORRECTED), written here so that it is compiled into the relay's
/// loop as `correct`'s is into its own; calling the library's across the crate boundary costs
/// a call per sample that `correct` does not pay.
#[inline(always)]
fn corrected(model: &Model, sample: &Sample) -> Sample {
    let e = nalgebra::Vector3::new(sample.ax, sample.ay, sample.az);
    let a = model.t * e + model.s * e.component_mul(&e) + model.b;
    let mut out = *sample;
    (out.ax, out.ay, out.az) = (a.x, a.y, a.z);
    out.flags |= flags::CORRECTED;
    out
}

/// `--role relay-stage --input NAME --output NAME --calibration FILE`: one relay of the raw
/// chain, what a `correct` stage is without calflow's runtime: it blocks on a WaitSet with
/// its input's listener attached, and sends each batch it receives corrected as `correct`
/// does (a 3×3 matrix and a bias, and the quadratic term, zero here) straight into a loan on
/// its output. It subscribes only once its own reader has, so that a source that waits for its
/// reader starts when the whole chain is connected; at the end of stream it passes the end
/// on and stays until its reader has left.
fn role_relay_stage(args: &[String]) -> anyhow::Result<()> {
    let input = arg_value(args, "--input").context("--input")?;
    let output = arg_value(args, "--output").context("--output")?;
    let calibration = arg_value(args, "--calibration").context("--calibration")?;
    let model: Model = CalibrationFile::load(Path::new(&calibration))?.model();
    let node = raw_node()?;
    let writer = RawWriter::open(&node, &output)?;
    writer.wait_for_reader(&node)?;
    let reader = RawReader::open(&node, &input)?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(iox)?;
    let guard = waitset.attach_notification(&reader.listener).map_err(iox)?;
    let mut outcome: anyhow::Result<bool> = Ok(false);
    waitset
        .wait_and_process(|id| {
            if !id.has_event_from(&guard) {
                return CallbackProgression::Continue;
            }
            outcome = reader
                .drain(|batch| writer.send_with(batch.len(), |i| corrected(&model, &batch[i])));
            match outcome {
                Ok(false) => CallbackProgression::Continue,
                _ => CallbackProgression::Stop,
            }
        })
        .map_err(iox)?;
    drop(guard);
    match outcome {
        Ok(true) => {
            writer.finish(&node);
            Ok(())
        }
        Ok(false) => Ok(()), // SIGTERM
        Err(e) => Err(e),
    }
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

/// CPU the chain's processes spend per sample, from the end of the warm-up to the end of the
/// stream: unlike throughput it does not depend much on how much of the machine others take.
/// Includes what a blocked writer spends retrying (iceoryx2's adaptive wait).
struct CpuMeter {
    /// (CPU ticks of the processes, samples sent) at the end of the warm-up.
    start: Option<(u64, u64)>,
    pids: Vec<i32>,
}

impl CpuMeter {
    fn new() -> Self {
        Self {
            start: None,
            pids: Vec::new(),
        }
    }

    fn ticks(&self) -> u64 {
        self.pids.iter().map(|&p| cpu_ticks(p)).sum()
    }

    /// Called after each drain; `pids` is asked once, when the warm-up is over.
    fn poll(&mut self, stats: &Stats, pids: impl FnOnce() -> Vec<i32>) {
        let (None, Some(first), Some(seq)) = (self.start, stats.first_receive, stats.next_seq)
        else {
            return;
        };
        if mono() - first >= WARMUP_SECONDS {
            self.pids = pids();
            self.start = Some((self.ticks(), seq));
        }
    }

    /// Microseconds of CPU per sample since the warm-up; call before the processes exit.
    fn finish(&self, stats: &Stats) -> f64 {
        let (Some((ticks, seq)), Some(end)) = (self.start, stats.next_seq) else {
            return f64::NAN;
        };
        // SAFETY: sysconf has no preconditions.
        let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
        let cpu = self.ticks().saturating_sub(ticks) as f64 / hz;
        match end.saturating_sub(seq) {
            0 => f64::NAN,
            n => cpu * 1e6 / n as f64,
        }
    }
}

struct Bench {
    exe: PathBuf,
    dir: tempfile::TempDir,
    /// The calibration every correcting stage (calflow's and the raw relays) applies.
    calibration: PathBuf,
    lengths: Lengths,
    node: Node<ipc::Service>,
    counter: AtomicU32,
}

/// What the bench reads of calflow's last stage.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Read {
    /// Its public stream, as a tap does: safe overflow, and c4 sends a public copy of each
    /// batch (a loan + copy + send + notify more than nobody tapping).
    Tap,
    /// Its lossless edge, as a pipeline stage would: the same work per hop as the raw chain.
    Lossless,
}

impl Bench {
    fn unique(&self, tag: &str) -> String {
        let n = self.counter.fetch_add(1, Ordering::Relaxed);
        format!("bench{tag}_{}_{n}", std::process::id())
    }

    /// A pipeline file: the bench's own source in `mode`, then four `correct` stages.
    fn pipeline_file(&self, name: &str, mode: Mode, go: &Path) -> anyhow::Result<PathBuf> {
        let mut text = format!(
            r#"name = "{name}"

[supervisor]
max_restarts = 0

[stages.src]
kind = "command"
executable = "{exe}"
args = ["--role", "source"]
mode = "{mode}"
seconds = {seconds:?}
go = "{go}"
"#,
            exe = self.exe.display(),
            mode = mode.label(),
            seconds = self.lengths.of(mode),
            go = go.display(),
        );
        let mut upstream = "src".to_string();
        for i in 1..=CORRECT_STAGES {
            text += &format!(
                "\n[stages.c{i}]\nkind = \"correct\"\ninput = \"{upstream}\"\ncalibration = \"{}\"\n",
                self.calibration.display()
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

    /// source → c1 → c2 → c3 → c4; the bench reads c4's public stream or lossless edge.
    fn pipeline(&self, mode: Mode, read: Read) -> anyhow::Result<(Stats, f64)> {
        let name = self.unique(mode.label());
        let go = self.dir.path().join(format!("{name}.go"));
        let file = self.pipeline_file(&name, mode, &go)?;
        let mut launcher = self.launch(&name, &file)?;
        let last = format!("c{CORRECT_STAGES}");
        let (service, flavour) = match read {
            Read::Tap => (public_name(&name, &last, "samples"), Flavour::Public),
            Read::Lossless => (lossless_name(&name, &last, "samples"), Flavour::Lossless),
        };
        let deadline = Instant::now() + Duration::from_secs(15);
        let reader = loop {
            match Input::<Sample>::open_existing(&self.node, &service, flavour) {
                Ok(reader) => break reader,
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
        let mut cpu = CpuMeter::new();
        let launcher_pid = launcher.pid();
        let mut ended = false;
        let deadline = Instant::now() + Duration::from_secs(30);
        while !ended {
            reader
                .listener()
                .timed_wait(
                    |a| ended |= a.id.as_value() == event::END_OF_STREAM,
                    Duration::from_millis(100),
                )
                .map_err(iox)?;
            reader.drain(|batch, _| stats.batch(batch, mono()))?;
            ended |= reader.ended();
            cpu.poll(&stats, || children_of(launcher_pid));
            if Instant::now() > deadline {
                bail!("pipeline {name} never ended:\n{}", self.log_of(&name));
            }
        }
        let cpu = cpu.finish(&stats);
        drop(reader);
        match launcher.wait_timeout(Duration::from_secs(15)) {
            Some(status) if status.success() => Ok((stats, cpu)),
            Some(status) => bail!("calflow run {status}:\n{}", self.log_of(&name)),
            None => bail!("pipeline {name} did not drain:\n{}", self.log_of(&name)),
        }
    }

    /// Raw iceoryx2: a `relay-pub` source → `relays` × `relay-stage` → this process. With 0
    /// relays it is the two-process relay (the ceiling of one hop); with [`CORRECT_STAGES`]
    /// it is calflow's chain without calflow (the fair baseline).
    fn raw_chain(&self, mode: Mode, relays: usize) -> anyhow::Result<(Stats, f64)> {
        let base = format!("calflow-bench/{}/raw", self.unique(mode.label()));
        let edge = |i: usize| format!("{base}/{i}");
        let reader = RawReader::open(&self.node, &edge(relays))?;
        let spawn = |args: &[&str]| -> anyhow::Result<Guard> {
            Ok(Guard(
                Command::new(&self.exe)
                    .args(args)
                    .stdin(Stdio::null())
                    .spawn()?,
            ))
        };
        let mut processes = Vec::new();
        let calibration = self.calibration.to_string_lossy();
        for i in 1..=relays {
            let (input, output) = (edge(i - 1), edge(i));
            processes.push(spawn(&[
                "--role",
                "relay-stage",
                "--input",
                &input,
                "--output",
                &output,
                "--calibration",
                &calibration,
            ])?);
        }
        let seconds = self.lengths.of(mode).to_string();
        processes.push(spawn(&[
            "--role",
            "relay-pub",
            "--service",
            &edge(0),
            "--mode",
            mode.label(),
            "--seconds",
            &seconds,
        ])?);
        let mut stats = Stats::default();
        let mut cpu = CpuMeter::new();
        let mut ended = false;
        let deadline = Instant::now() + Duration::from_secs(30);
        while !ended {
            reader
                .listener
                .timed_wait(
                    |a| ended |= a.id.as_value() == event::END_OF_STREAM,
                    Duration::from_millis(100),
                )
                .map_err(iox)?;
            ended |= reader.drain(|batch| {
                stats.batch(batch, mono());
                Ok(())
            })?;
            cpu.poll(&stats, || processes.iter().map(Guard::pid).collect());
            if Instant::now() > deadline {
                bail!("raw chain {base} never ended");
            }
            for p in processes.iter_mut() {
                if let Ok(Some(status)) = p.0.try_wait() {
                    if !status.success() {
                        bail!("raw chain {base}: a process {status}");
                    }
                }
            }
        }
        let cpu = cpu.finish(&stats);
        drop(reader);
        for p in processes.iter_mut() {
            match p.wait_timeout(Duration::from_secs(10)) {
                Some(status) if status.success() => {}
                other => bail!("raw chain {base}: a process ended {other:?}"),
            }
        }
        Ok((stats, cpu))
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
        std::thread::sleep(Duration::from_secs_f64(self.lengths.idle));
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

// ---------------------------------------------------------------------------------------------
// Orchestration and report

/// What is measured, in the order of a repeat's first pass (later repeats rotate it).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Subject {
    /// Raw two-process relay: the ceiling of one hop.
    Relay,
    /// Raw chain: source → 4 correcting relays → reader, five processes and the bench.
    Chain,
    /// calflow's chain, c4's public stream read as a tap.
    Tap,
    /// calflow's chain, c4's lossless edge read as a pipeline stage would.
    Lossless,
}

const SUBJECTS: [Subject; 4] = [
    Subject::Relay,
    Subject::Chain,
    Subject::Tap,
    Subject::Lossless,
];

/// The figures of one subject in one mode.
#[derive(Debug, Default, Clone, Copy)]
struct Measured {
    /// Median of 0.1 s windows, samples/s.
    rate: f64,
    /// Mean from the end of the warm-up on, samples/s.
    mean: f64,
    p50: f64,
    p99: f64,
    max: f64,
    /// Later than 500 µs, %.
    late: f64,
    /// Lost by the reader, %.
    lost: f64,
    /// CPU of the chain's processes per sample, µs.
    cpu: f64,
}

impl Measured {
    fn of(stats: &mut Stats, cpu: f64) -> Self {
        Self {
            rate: stats.throughput(),
            mean: stats.mean_throughput(),
            p50: stats.latency_us(0.5),
            p99: stats.latency_us(0.99),
            max: stats.latency_us(1.0),
            late: stats.late_percent(500e-6),
            lost: stats.lost_percent(),
            cpu,
        }
    }
}

#[derive(Default)]
struct Run {
    /// Full rate, indexed like [`SUBJECTS`].
    burst: [Measured; 4],
    /// 1 kHz, indexed like [`SUBJECTS`].
    paced: [Measured; 4],
    idle_stages: f64,
    idle_launcher: f64,
}

impl Bench {
    fn measure(&self, subject: Subject, mode: Mode) -> anyhow::Result<Measured> {
        let (mut stats, cpu) = match subject {
            Subject::Relay => self.raw_chain(mode, 0)?,
            Subject::Chain => self.raw_chain(mode, CORRECT_STAGES)?,
            Subject::Tap => self.pipeline(mode, Read::Tap)?,
            Subject::Lossless => self.pipeline(mode, Read::Lossless)?,
        };
        Ok(Measured::of(&mut stats, cpu))
    }
}

fn orchestrate() -> anyhow::Result<()> {
    calflow::runtime::init_logging();
    let quick = std::env::var("CALFLOW_BENCH_QUICK").is_ok_and(|v| v != "0" && !v.is_empty());
    let repeats = std::env::var("CALFLOW_BENCH_REPEATS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if quick { 1 } else { REPEATS });
    let dir = tempfile::tempdir()?;
    let calibration = dir.path().join("cal.json");
    fs::write(&calibration, CALIBRATION)?;
    let bench = Bench {
        exe: std::env::current_exe()?,
        dir,
        calibration,
        lengths: if quick { Lengths::QUICK } else { Lengths::FULL },
        node: NodeBuilder::new().create::<ipc::Service>().map_err(iox)?,
        counter: AtomicU32::new(0),
    };
    let started = Instant::now();
    let mut runs = Vec::new();
    for r in 0..repeats {
        // Interleaved, so that the baselines and the pipeline see the same machine, and in an
        // order rotated each repeat, so that none always runs first or after the same one.
        let mut run = Run::default();
        let mut order = SUBJECTS;
        order.rotate_left(r % SUBJECTS.len());
        for mode in [Mode::Burst, Mode::Paced] {
            for subject in order {
                let i = SUBJECTS.iter().position(|s| *s == subject).unwrap_or(0);
                let measured = bench
                    .measure(subject, mode)
                    .with_context(|| format!("{subject:?}, {}", mode.label()))?;
                match mode {
                    Mode::Burst => run.burst[i] = measured,
                    _ => run.paced[i] = measured,
                }
            }
        }
        (run.idle_stages, run.idle_launcher) = bench.idle()?;
        let [relay, chain, tap, lossless] = run.burst;
        let [_, chain_1k, tap_1k, lossless_1k] = run.paced;
        eprintln!(
            "repeat {}/{repeats}: M/s relay {:.2}, raw chain {:.2}, calflow tap {:.2} ({:.2}×), lossless {:.2} ({:.2}×); \
             1 kHz p50 µs chain {:.0}, tap {:.0}, lossless {:.0}; idle {:.2} %",
            r + 1,
            relay.rate / 1e6,
            chain.rate / 1e6,
            tap.rate / 1e6,
            tap.rate / chain.rate,
            lossless.rate / 1e6,
            lossless.rate / chain.rate,
            chain_1k.p50,
            tap_1k.p50,
            lossless_1k.p50,
            run.idle_stages
        );
        runs.push(run);
    }
    report(&runs, bench.lengths, quick, started.elapsed());
    Ok(())
}

fn report(runs: &[Run], lengths: Lengths, quick: bool, elapsed: Duration) {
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
        "`cargo bench --bench pipeline`{}: {} repeats, {cores} cores, load average {}, {:.0} s.",
        if quick { " (CALFLOW_BENCH_QUICK)" } else { "" },
        runs.len(),
        load.split_whitespace()
            .take(3)
            .collect::<Vec<_>>()
            .join(" "),
        elapsed.as_secs_f64()
    );
    println!(
        "calflow: source (command) → {CORRECT_STAGES} × correct, five stage processes; the bench reads c{CORRECT_STAGES}'s public stream (tap) or its lossless edge."
    );
    println!(
        "Raw chain: the same five processes in plain iceoryx2 with the lossless edge's settings, each relay applying the same correction; relay: one raw hop."
    );
    println!(
        "Full rate: batches of {BURST_BATCH} for {} s; paced: {PACED_HZ} Hz, batch 1, for {} s; first {WARMUP_SECONDS} s of latency left out. Ratios per repeat, then the median.",
        lengths.burst, lengths.paced
    );
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    println!(
        "Idle CPU: utime+stime from /proc/PID/stat over {} s; one clock tick is {:.2} % of a core, so 0.00 means under that.",
        lengths.idle,
        100.0 / hz / lengths.idle
    );
    println!();
    let header: Vec<String> = (1..=runs.len()).map(|i| format!("run {i}")).collect();
    println!("| measure | {} | median | goal | met |", header.join(" | "));
    println!("|---|{}---|---|---|", "---|".repeat(runs.len()));
    type Getter = Box<dyn Fn(&Run) -> f64>;
    /// A goal's text and whether a median meets it.
    type Goal = Option<(String, Box<dyn Fn(f64) -> bool>)>;
    /// Label, value of one run, digits shown, goal.
    type Row = (String, Getter, usize, Goal);
    const RELAY: usize = 0;
    const CHAIN: usize = 1;
    const TAP: usize = 2;
    const LOSSLESS: usize = 3;
    const NAMES: [&str; 4] = [
        "raw relay (1 hop)",
        "raw chain",
        "calflow, tap",
        "calflow, lossless reader",
    ];
    let at_least = |x: f64| -> Goal { Some((format!("≥ {x}"), Box::new(move |m| m >= x))) };
    let at_most = |x: f64| -> Goal { Some((format!("≤ {x}"), Box::new(move |m| m <= x))) };
    let mut rows: Vec<Row> = Vec::new();
    let mut row = |label: String, get: Getter, digits: usize, goal: Goal| {
        rows.push((label, get, digits, goal))
    };
    // Full rate.
    for i in [RELAY, CHAIN, TAP, LOSSLESS] {
        let goal = if i == TAP { at_least(2.0) } else { None };
        row(
            format!(
                "full rate, {}, median of 0.1 s windows, M samples/s",
                NAMES[i]
            ),
            Box::new(move |r| r.burst[i].rate / 1e6),
            2,
            goal,
        );
    }
    for (i, goal) in [(TAP, at_least(0.8)), (LOSSLESS, None)] {
        row(
            format!("full rate, {} / raw chain", NAMES[i]),
            Box::new(move |r| r.burst[i].rate / r.burst[CHAIN].rate),
            2,
            goal,
        );
    }
    row(
        "full rate, calflow, tap / raw relay".into(),
        Box::new(|r| r.burst[TAP].rate / r.burst[RELAY].rate),
        2,
        at_least(0.5),
    );
    for i in [CHAIN, TAP, LOSSLESS] {
        row(
            format!("full rate, {}, mean, M samples/s", NAMES[i]),
            Box::new(move |r| r.burst[i].mean / 1e6),
            2,
            None,
        );
    }
    for i in [TAP, LOSSLESS] {
        row(
            format!("full rate, {} / raw chain, means", NAMES[i]),
            Box::new(move |r| r.burst[i].mean / r.burst[CHAIN].mean),
            2,
            None,
        );
    }
    for i in [CHAIN, TAP, LOSSLESS] {
        row(
            format!(
                "full rate, {}, CPU of its 5 processes per sample, ns",
                NAMES[i]
            ),
            Box::new(move |r| r.burst[i].cpu * 1e3),
            0,
            None,
        );
    }
    for i in [TAP, LOSSLESS] {
        row(
            format!("full rate, raw chain / {}, CPU per sample", NAMES[i]),
            Box::new(move |r| r.burst[CHAIN].cpu / r.burst[i].cpu),
            2,
            None,
        );
    }
    // 1 kHz.
    for (q, name) in [(0usize, "p50"), (1, "p99")] {
        let pick = move |m: &Measured| if q == 0 { m.p50 } else { m.p99 };
        for i in [RELAY, CHAIN, TAP, LOSSLESS] {
            let goal = if i == TAP && q == 1 {
                at_most(50.0)
            } else {
                None
            };
            row(
                format!("1 kHz latency {name}, {}, µs", NAMES[i]),
                Box::new(move |r| pick(&r.paced[i])),
                1,
                goal,
            );
        }
        for (i, goal) in [(TAP, at_most(1.1)), (LOSSLESS, None)] {
            row(
                format!("1 kHz latency {name}, {} / raw chain", NAMES[i]),
                Box::new(move |r| pick(&r.paced[i]) / pick(&r.paced[CHAIN])),
                2,
                goal,
            );
        }
    }
    for i in [CHAIN, TAP] {
        row(
            format!("1 kHz latency max, {}, µs", NAMES[i]),
            Box::new(move |r| r.paced[i].max),
            0,
            None,
        );
    }
    for i in [CHAIN, TAP, LOSSLESS] {
        row(
            format!("1 kHz, {}, CPU of its 5 processes per sample, µs", NAMES[i]),
            Box::new(move |r| r.paced[i].cpu),
            1,
            None,
        );
    }
    for i in [CHAIN, TAP] {
        row(
            format!("1 kHz, later than 500 µs, {}, %", NAMES[i]),
            Box::new(move |r| r.paced[i].late),
            2,
            None,
        );
    }
    // Latency under full load, losses.
    for i in [CHAIN, TAP, LOSSLESS] {
        row(
            format!("full-rate latency p50, {}, µs", NAMES[i]),
            Box::new(move |r| r.burst[i].p50),
            0,
            None,
        );
    }
    for i in [CHAIN, TAP, LOSSLESS] {
        let goal = if i == TAP { None } else { at_most(0.0) };
        row(
            format!("full rate, lost by the reader, {}, %", NAMES[i]),
            Box::new(move |r| r.burst[i].lost),
            2,
            goal,
        );
    }
    row(
        "idle CPU, 5 stages, % of a core".into(),
        Box::new(|r| r.idle_stages),
        2,
        Some(("≈ 0".into(), Box::new(|m| m <= 1.0))),
    );
    row(
        "idle CPU, launcher, % of a core".into(),
        Box::new(|r| r.idle_launcher),
        2,
        None,
    );
    for (label, get, digits, goal) in rows {
        let (values, m) = column(&*get);
        let cells: Vec<String> = values.iter().map(|v| fmt(*v, digits)).collect();
        let (goal_text, met) = match goal {
            Some((text, ok)) => (text, if ok(m) { "yes" } else { "**no**" }),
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
