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
use calflow::runtime::port::{event, lossless_name, public_name, Flavour};
use calflow::runtime::records::{flags, Sample};
use common::raw::{iox, raw_node, RawReader, RawWriter};
use common::report::{at_least, at_most, machine, Getter, Goal, Table};
use common::stream::{
    one_repeat, open_reader, publish, read_to_end, role_source, source_stage, Lengths, Mode, Stats,
    BURST_BATCH, CALIBRATION, PACED_HZ, WARMUP_SECONDS,
};
use common::{arg_value, children_of, cpu_ticks, launch, log_of, mono, Guard, Settings};
use iceoryx2::prelude::*;

/// Correcting stages after the source: five stage processes in all.
const CORRECT_STAGES: usize = 4;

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

/// `sample` corrected by `model` in place: the arithmetic of
/// `stages::correct::Correction::correct` (`T·e + S·(e∘e) + b`, flag CORRECTED), written here
/// so that it is compiled into the relay's loop as `correct`'s is into its own.
#[inline(always)]
fn correct(model: &Model, sample: &mut Sample) {
    let e = nalgebra::Vector3::new(sample.ax, sample.ay, sample.az);
    let a = model.t * e + model.s * e.component_mul(&e) + model.b;
    (sample.ax, sample.ay, sample.az) = (a.x, a.y, a.z);
    sample.flags |= flags::CORRECTED;
}

/// `--role relay-stage --input NAME --output NAME --calibration FILE`: one relay of the raw
/// chain, what a `correct` stage is without calflow's runtime: it blocks on a WaitSet with
/// its input's listener attached, and sends each batch it receives corrected as `correct`
/// does (a 3×3 matrix and a bias, and the quadratic term, zero here): copied into a loan on its
/// output and corrected there. It subscribes only once its own reader has, so that a source that waits for its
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
            outcome = reader.drain(|batch| writer.send_updated(batch, |s| correct(&model, s)));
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
        let mut text = format!("name = \"{name}\"\n\n[supervisor]\nmax_restarts = 0\n");
        text += &source_stage("src", &self.exe, mode, self.lengths.of(mode), go, "");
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

    /// source → c1 → c2 → c3 → c4; the bench reads c4's public stream or lossless edge.
    fn pipeline(&self, mode: Mode, read: Read) -> anyhow::Result<(Stats, f64)> {
        let name = self.unique(mode.label());
        let go = self.dir.path().join(format!("{name}.go"));
        let file = self.pipeline_file(&name, mode, &go)?;
        let mut launcher = launch(self.dir.path(), &name, &file, &[])?;
        let log = || log_of(self.dir.path(), &name);
        let last = format!("c{CORRECT_STAGES}");
        let (service, flavour) = match read {
            Read::Tap => (public_name(&name, &last, "samples"), Flavour::Public),
            Read::Lossless => (lossless_name(&name, &last, "samples"), Flavour::Lossless),
        };
        let reader = open_reader(&self.node, &service, flavour, || launcher.running())
            .map_err(|e| anyhow::anyhow!("calflow run: {e}\n{}", log()))?;
        fs::write(&go, "")?;
        let mut stats = Stats::default();
        let mut cpu = CpuMeter::new();
        let launcher_pid = launcher.pid();
        read_to_end(&reader, &mut stats, |stats| {
            cpu.poll(stats, || children_of(launcher_pid))
        })
        .map_err(|e| anyhow::anyhow!("pipeline {name}: {e}\n{}", log()))?;
        let cpu = cpu.finish(&stats);
        drop(reader);
        match launcher.wait_timeout(Duration::from_secs(15)) {
            Some(status) if status.success() => Ok((stats, cpu)),
            Some(status) => bail!("calflow run {status}:\n{}", log()),
            None => bail!("pipeline {name} did not drain:\n{}", log()),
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
        let mut launcher = launch(self.dir.path(), &name, &file, &[])?;
        let log = || log_of(self.dir.path(), &name);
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
                bail!("idle pipeline never ran:\n{}", log());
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
            other => bail!("idle pipeline stop: {other:?}\n{}", log()),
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
    let Settings { quick, repeats } = Settings::from_env();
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
        let [burst, paced] = one_repeat(SUBJECTS, r, |s, m| bench.measure(s, m))?;
        let mut run = Run {
            burst,
            paced,
            ..Run::default()
        };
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
    println!();
    println!("## calflow runtime benchmark");
    println!();
    println!(
        "`cargo bench --bench pipeline`{}: {} repeats, {}, {:.0} s.",
        if quick { " (CALFLOW_BENCH_QUICK)" } else { "" },
        runs.len(),
        machine(),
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
    let mut table = Table::<Run>::new();
    let mut row = |label: String, get: Getter<Run>, digits: usize, goal: Goal| {
        table.row(label, get, digits, goal)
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
    table.print(runs);
}
