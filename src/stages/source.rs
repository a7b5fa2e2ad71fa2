//! What every source shares: pace readings to their timestamps at a speed factor (or as fast
//! as the pipeline takes them), publish them in batches, end the stream when done. Sources
//! checkpoint how far they have sent, so that a restarted one neither starts its stream over
//! nor reuses sequence numbers its readers already had.

use std::rc::Rc;
use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use super::KeyError;
use crate::runtime::driver::{drive, stats, Ending, Stage, Step};
use crate::runtime::port::{InputEvents, Output, OutputPort, Qos};
use crate::runtime::records::Sample;
use crate::runtime::stage::StageContext;
use crate::runtime::status::StageStats;

/// How far a source has sent.
#[derive(Serialize, Deserialize)]
pub struct SourceCheckpoint {
    pub next_seq: u64,
}

/// Maps sample time to wall-clock time: `speed` 1 is real time, 20 twenty times faster,
/// 0 as fast as possible. Paced from the first sample it is asked about (after a restart,
/// the first one not yet sent).
pub struct Pacer {
    speed: f64,
    origin: Option<Origin>,
    /// Whether samples carry the host's monotonic clock ([`Pacer::monotonic`]).
    monotonic: bool,
}

/// When the pacing started: the instant, the sample time and the monotonic clock then.
#[derive(Clone, Copy)]
struct Origin {
    at: Instant,
    t: f64,
    clock: f64,
}

/// The host's monotonic clock (`CLOCK_MONOTONIC`), seconds: one clock for every process.
pub fn monotonic_seconds() -> f64 {
    let mut now = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: a valid timespec to write into.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut now) };
    now.tv_sec as f64 + now.tv_nsec as f64 * 1e-9
}

impl Pacer {
    pub fn new(speed: f64) -> Self {
        Self {
            speed,
            origin: None,
            monotonic: false,
        }
    }

    /// Real time, each sample stamped with the host's monotonic clock when it is due (see
    /// [`Pacer::stamp`]).
    pub fn monotonic() -> Self {
        Self {
            speed: 1.0,
            origin: None,
            monotonic: true,
        }
    }

    /// When a sample at time `t` is due; `None` as fast as possible.
    pub fn due(&mut self, t: f64) -> Option<Instant> {
        if self.speed <= 0.0 {
            return None;
        }
        let origin = *self.origin.get_or_insert_with(|| Origin {
            at: Instant::now(),
            t,
            clock: monotonic_seconds(),
        });
        Some(origin.at + Duration::from_secs_f64(((t - origin.t) / self.speed).max(0.0)))
    }

    /// The time a sample at `t` carries: `t`, or for [`Pacer::monotonic`] the monotonic
    /// clock's reading when it is due.
    pub fn stamp(&self, t: f64) -> f64 {
        match self.origin {
            Some(origin) if self.monotonic => origin.clock + (t - origin.t),
            _ => t,
        }
    }

    /// How long to wait before a sample at time `t` is due (zero when it already is).
    pub fn wait_for(&mut self, t: f64) -> Duration {
        self.due(t).map_or(Duration::ZERO, |due| {
            due.saturating_duration_since(Instant::now())
        })
    }
}

/// The samples once, or for ever (`repeat`), each pass shifted in time to follow the last
/// one `period` seconds after its final sample.
pub fn passes(samples: Vec<Sample>, period: f64, repeat: bool) -> impl Iterator<Item = Sample> {
    let span = match (samples.first(), samples.last()) {
        (Some(first), Some(last)) => last.t - first.t,
        _ => 0.0,
    };
    let count = if repeat { u64::MAX } else { 1 };
    (0..count).flat_map(move |pass| {
        let offset = pass as f64 * (span + period);
        samples.clone().into_iter().map(move |mut s| {
            s.t += offset;
            s
        })
    })
}

/// Checks a source's `speed` and `batch` keys.
pub fn check_pacing(speed: f64, batch: i64) -> Result<(), KeyError> {
    if !(speed.is_finite() && (0.0..=1e6).contains(&speed)) {
        return Err(KeyError::new(
            "speed",
            format!("must be 0 (as fast as possible) or up to 1e6 times real time, not {speed}"),
        ));
    }
    if batch < 1 || batch as usize > Qos::MAX_BATCH {
        return Err(KeyError::new(
            "batch",
            format!("must be between 1 and {}, not {batch}", Qos::MAX_BATCH),
        ));
    }
    Ok(())
}

/// A source of samples known in advance (a simulation, a file): the same every time, so a
/// restarted one skips what it had sent and goes on from there, paced from its restart.
pub struct Playback<I: Iterator<Item = Sample>> {
    samples: std::iter::Peekable<I>,
    output: Output<Sample>,
    pacer: Pacer,
    batch: usize,
    /// The stage's latency budget: a batch is sent at most this long after the due time of
    /// the last one sent, so a sensor faster than the budget is sent in batches, one slower
    /// sample by sample as each is due.
    latency: Duration,
    /// When the last batch sent was due, and when the newest sample pending is.
    last_due: Option<Instant>,
    newest_due: Option<Instant>,
    pending: Vec<Sample>,
    state: SourceCheckpoint,
}

impl<I: Iterator<Item = Sample>> Playback<I> {
    pub fn open(
        ctx: &StageContext,
        samples: I,
        pacer: Pacer,
        batch: usize,
        resumed: Option<SourceCheckpoint>,
    ) -> anyhow::Result<Self> {
        let mut output = ctx.output("samples")?;
        let mut samples = samples.peekable();
        if let Some(saved) = &resumed {
            output.resume_at(saved.next_seq);
            if saved.next_seq > 0 {
                samples.nth(saved.next_seq as usize - 1);
            }
        }
        Ok(Self {
            samples,
            output,
            pacer,
            batch,
            latency: ctx.spec().latency(),
            last_due: None,
            newest_due: None,
            pending: Vec::with_capacity(batch),
            state: SourceCheckpoint {
                next_seq: resumed.map_or(0, |s| s.next_seq),
            },
        })
    }
}

impl<I: Iterator<Item = Sample>> Playback<I> {
    /// How long the latency budget still holds back what is due.
    fn held(&self) -> Duration {
        self.last_due.map_or(Duration::ZERO, |due| {
            (due + self.latency).saturating_duration_since(Instant::now())
        })
    }

    /// Sends the samples that are due.
    fn send(&mut self) -> anyhow::Result<()> {
        if !self.pending.is_empty() {
            self.last_due = self.newest_due;
        }
        self.output.send(&mut self.pending)?;
        self.pending.clear();
        Ok(())
    }
}

/// Runs a playback source until its samples are exhausted or the process is stopped.
pub fn play(
    ctx: &mut StageContext,
    samples: impl Iterator<Item = Sample>,
    pacer: Pacer,
    batch: usize,
) -> anyhow::Result<Ending> {
    drive(ctx, |ctx, resumed| {
        Playback::open(ctx, samples, pacer, batch, resumed)
    })
}

impl<I: Iterator<Item = Sample>> Stage for Playback<I> {
    type State = SourceCheckpoint;

    fn listeners(&self) -> Vec<Rc<InputEvents>> {
        Vec::new()
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        while let Some(next) = self.samples.peek() {
            let wait = self.pacer.wait_for(next.t);
            if !wait.is_zero() {
                // Send what is due before sleeping, unless the budget holds it for company;
                // either way nothing can be sent before the budget is spent.
                if !self.pending.is_empty() && self.held().is_zero() {
                    self.send()?;
                }
                let next = if self.pending.is_empty() {
                    wait
                } else {
                    Duration::ZERO
                };
                return Ok(Step::Within(next.max(self.held())));
            }
            let mut sample = self.samples.next().expect("peeked");
            self.newest_due = self.pacer.due(sample.t);
            sample.t = self.pacer.stamp(sample.t);
            self.pending.push(sample);
            if self.pending.len() >= self.batch {
                self.send()?;
                // Back to the driver between batches: statistics, checkpoints, SIGTERM.
                return Ok(Step::Within(Duration::ZERO));
            }
        }
        Ok(Step::Done)
    }

    fn finish(&mut self, _: &StageContext) -> anyhow::Result<()> {
        self.send()?;
        tracing::info!(records = self.output.counters().records, "source ended");
        Ok(())
    }

    fn state(&mut self) -> anyhow::Result<&SourceCheckpoint> {
        self.state.next_seq = self.output.next_seq();
        Ok(&self.state)
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        vec![&self.output]
    }

    fn stats(&self) -> StageStats {
        stats(&[], &[self.output.counters()], 0)
    }
}
