//! The stream every process-starting benchmark measures: what its source publishes (a
//! full-rate burst or a paced 1 kHz run, each batch stamped with the monotonic clock), the
//! `command` stage that publishes it in a calflow pipeline, and what a reader makes of it.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context as _};
use calflow::runtime::driver::pause;
use calflow::runtime::port::{event, Flavour, Input};
use calflow::runtime::records::Sample;
use calflow::runtime::stage::StageContext;
use iceoryx2::prelude::*;

use super::raw::iox;
use super::{median, mono};

/// Records per batch at full rate (the issue's batch size; also the relay's).
pub const BURST_BATCH: usize = 256;
/// Rate of a paced run (batch 1).
pub const PACED_HZ: f64 = 1000.0;
/// Received data before this much time after the first record is warm-up, not measured.
pub const WARMUP_SECONDS: f64 = 0.2;
/// Throughput windows.
pub const WINDOW_SECONDS: f64 = 0.1;

/// The calibration every correcting stage applies.
pub const CALIBRATION: &str = r#"{"T": [[1.01,0.002,-0.001],[0.0,0.99,0.003],[0.0,0.0,1.005]], "S": [[0,0,0],[0,0,0],[0,0,0]], "b": [0.01, -0.02, 0.03], "g": 9.80665}"#;

/// How long each kind of run lasts, seconds.
#[derive(Debug, Clone, Copy)]
pub struct Lengths {
    /// A full-rate run publishes this long.
    pub burst: f64,
    /// A paced run publishes this long.
    pub paced: f64,
    /// The idle pipeline's CPU is sampled this long.
    pub idle: f64,
}

impl Lengths {
    pub const FULL: Lengths = Lengths {
        burst: 2.0,
        paced: 3.0,
        idle: 5.0,
    };
    /// `CALFLOW_BENCH_QUICK=1`: a smoke run, figures too short to quote.
    pub const QUICK: Lengths = Lengths {
        burst: 1.0,
        paced: 1.0,
        idle: 1.0,
    };

    pub fn of(&self, mode: Mode) -> f64 {
        match mode {
            Mode::Burst => self.burst,
            Mode::Paced => self.paced,
            Mode::Idle => 0.0,
        }
    }
}

/// What a source publishes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mode {
    /// As fast as the pipeline takes it, batches of [`BURST_BATCH`], for [`Lengths::burst`].
    Burst,
    /// [`PACED_HZ`], batch 1, for [`Lengths::paced`].
    Paced,
    /// Nothing: ready, then sleep until SIGTERM.
    Idle,
}

impl Mode {
    pub fn label(self) -> &'static str {
        match self {
            Mode::Burst => "burst",
            Mode::Paced => "paced",
            Mode::Idle => "idle",
        }
    }

    pub fn parse(s: &str) -> anyhow::Result<Self> {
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
pub fn publish(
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
/// whose existence starts the run, so that the bench's reader is attached first), `prime`
/// (one record sent before waiting for `go`, see [`await_prime`]).
pub fn role_source() -> anyhow::Result<()> {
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
    let prime = config
        .get("prime")
        .and_then(|v| v.as_bool())
        .unwrap_or(false);
    let mut output = ctx.output::<Sample>("samples")?;
    ctx.ready();
    if prime {
        output.send(&mut [Sample::new(mono(), [0.0; 3])])?;
    }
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

/// One repeat: every subject at full rate, then every subject at 1 kHz, interleaved so that
/// all see the same machine, in an order rotated by `repeat` so that none always runs first
/// or after the same one. The figures of each mode, indexed like `subjects`.
pub fn one_repeat<S: Copy + PartialEq + std::fmt::Debug, M: Default + Copy, const N: usize>(
    subjects: [S; N],
    repeat: usize,
    mut measure: impl FnMut(S, Mode) -> anyhow::Result<M>,
) -> anyhow::Result<[[M; N]; 2]> {
    let mut figures = [[M::default(); N]; 2];
    let mut order = subjects;
    order.rotate_left(repeat % N);
    for (m, mode) in [Mode::Burst, Mode::Paced].into_iter().enumerate() {
        for subject in order {
            let i = subjects.iter().position(|s| *s == subject).unwrap_or(0);
            figures[m][i] =
                measure(subject, mode).with_context(|| format!("{subject:?}, {}", mode.label()))?;
        }
    }
    Ok(figures)
}

/// The `[stages.NAME]` table of a `command` stage that runs `exe --role source` (the
/// benchmark binary, see [`role_source`]); `extra` adds keys (a `host`).
pub fn source_stage(
    name: &str,
    exe: &Path,
    mode: Mode,
    seconds: f64,
    go: &Path,
    extra: &str,
) -> String {
    format!(
        r#"
[stages.{name}]
kind = "command"
executable = "{exe}"
args = ["--role", "source"]
mode = "{mode}"
seconds = {seconds:?}
go = "{go}"
{extra}"#,
        exe = exe.display(),
        mode = mode.label(),
        go = go.display(),
    )
}

/// Opens `service` of a pipeline once it exists; fails after 15 s without it, or as soon as
/// `running` fails (a launcher that exited).
pub fn open_reader(
    node: &Node<ipc::Service>,
    service: &str,
    flavour: Flavour,
    mut running: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<Input<Sample>> {
    let deadline = Instant::now() + Duration::from_secs(15);
    loop {
        match Input::<Sample>::open_existing(node, service, flavour) {
            Ok(reader) => return Ok(reader),
            Err(e) if Instant::now() > deadline => bail!("{service}: {e}"),
            Err(_) => {
                running()?;
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    }
}

/// Waits for a `prime` source's one record: once it has come, the chain carries records end
/// to end (a split pipeline's receiving bridge subscribes only at its first tick, 1 s in), and
/// `go` starts a run that is measured from its first record, not held up behind the chain's
/// start. Fails after 15 s, or as soon as `running` fails.
pub fn await_prime(
    reader: &Input<Sample>,
    mut running: impl FnMut() -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let deadline = Instant::now() + Duration::from_secs(15);
    let mut primed = false;
    while !primed {
        reader
            .listener()
            .timed_wait(|_| {}, Duration::from_millis(10))
            .map_err(iox)?;
        reader.drain(|batch, _| primed |= !batch.is_empty())?;
        running()?;
        if Instant::now() > deadline {
            bail!("the source's first record never came");
        }
    }
    Ok(())
}

/// Reads `reader` into `stats` to its end of stream, `poll` after each drain; fails after
/// 30 s.
pub fn read_to_end(
    reader: &Input<Sample>,
    stats: &mut Stats,
    mut poll: impl FnMut(&Stats),
) -> anyhow::Result<()> {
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
        poll(stats);
        if Instant::now() > deadline {
            bail!("the stream never ended");
        }
    }
    Ok(())
}

/// What a reader saw.
#[derive(Default)]
pub struct Stats {
    /// (latency seconds, records with it), from records after the warm-up.
    latency: Vec<(f64, u64)>,
    /// (receive time, sequence number after the batch), one per batch.
    marks: Vec<(f64, u64)>,
    records: u64,
    lost: u64,
    pub next_seq: Option<u64>,
    pub first_receive: Option<f64>,
}

impl Stats {
    pub fn batch(&mut self, records: &[Sample], now: f64) {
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
    pub fn latency_us(&mut self, q: f64) -> f64 {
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
    pub fn late_percent(&self, seconds: f64) -> f64 {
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
    pub fn throughput(&self) -> f64 {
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
    pub fn mean_throughput(&self) -> f64 {
        let Some(&(t0, _)) = self.marks.first() else {
            return f64::NAN;
        };
        let start = self.marks.iter().find(|m| m.0 - t0 >= WARMUP_SECONDS);
        match (start, self.marks.last()) {
            (Some(a), Some(b)) if b.0 > a.0 => (b.1 - a.1) as f64 / (b.0 - a.0),
            _ => f64::NAN,
        }
    }

    pub fn lost_percent(&self) -> f64 {
        100.0 * self.lost as f64 / (self.lost + self.records).max(1) as f64
    }
}
