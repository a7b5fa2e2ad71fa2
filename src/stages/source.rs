//! The loop every source shares: pace readings to their timestamps at a speed factor (or as
//! fast as the pipeline takes them), publish them in batches, end the stream when done.
//! Sources checkpoint how far they have sent, so that a restarted one neither starts its
//! stream over nor reuses sequence numbers its readers already had.

use std::time::{Duration, Instant};

use serde::{Deserialize, Serialize};

use crate::runtime::checkpoint::Checkpoint;
use crate::runtime::port::{Output, Qos};
use crate::runtime::records::Sample;
use crate::runtime::stage::{StageContext, STATS_PERIOD};

/// How far a source has sent.
#[derive(Serialize, Deserialize)]
pub struct SourceCheckpoint {
    pub next_seq: u64,
}

/// A source's output with its checkpoint: every send is counted towards the next one.
pub struct SourceOutput {
    output: Output<Sample>,
    checkpoint: Checkpoint<SourceCheckpoint>,
}

impl SourceOutput {
    /// Opens the output `samples`; returns the checkpoint of a previous process of this
    /// stage in this run, if it crashed.
    pub fn open(ctx: &StageContext) -> anyhow::Result<(Self, Option<SourceCheckpoint>)> {
        let output = ctx.output("samples")?;
        let mut checkpoint = ctx.checkpoint::<SourceCheckpoint>();
        let (saved, resumed) = checkpoint.load_or_start(|| SourceCheckpoint { next_seq: 0 })?;
        Ok((Self { output, checkpoint }, resumed.then_some(saved)))
    }

    pub fn output(&self) -> &Output<Sample> {
        &self.output
    }

    /// Numbers the next sample `seq`.
    pub fn resume_at(&mut self, seq: u64) {
        self.output.resume_at(seq);
    }

    /// Sends `pending` and empties it.
    pub fn send(&mut self, pending: &mut Vec<Sample>) -> anyhow::Result<()> {
        self.output.send(pending)?;
        let next_seq = self.output.next_seq();
        self.checkpoint
            .save_if_due(pending.len(), &SourceCheckpoint { next_seq })?;
        pending.clear();
        Ok(())
    }
}

/// Maps sample time to wall-clock time: `speed` 1 is real time, 20 twenty times faster,
/// 0 as fast as possible.
pub struct Pacer {
    speed: f64,
    origin: Option<(Instant, f64)>,
}

impl Pacer {
    pub fn new(speed: f64) -> Self {
        Self {
            speed,
            origin: None,
        }
    }

    /// How long to wait before a sample at time `t` is due (zero when it already is).
    pub fn wait_for(&mut self, t: f64) -> Duration {
        if self.speed <= 0.0 {
            return Duration::ZERO;
        }
        let (start, t0) = *self.origin.get_or_insert((Instant::now(), t));
        let due = start + Duration::from_secs_f64(((t - t0) / self.speed).max(0.0));
        due.saturating_duration_since(Instant::now())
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
pub fn check_pacing(ctx: &StageContext, speed: f64, batch: i64) -> anyhow::Result<usize> {
    if !(speed.is_finite() && speed >= 0.0) {
        anyhow::bail!(
            "stage `{}`: `speed` must be 0 (as fast as possible) or more, not {speed}",
            ctx.name()
        );
    }
    if batch < 1 || batch as usize > Qos::MAX_BATCH {
        anyhow::bail!(
            "stage `{}`: `batch` must be between 1 and {}, not {batch}",
            ctx.name(),
            Qos::MAX_BATCH
        );
    }
    Ok(batch as usize)
}

/// Publishes `samples` on the output `samples`, paced; returns when they are exhausted (then
/// the stream is ended) or the process is asked to stop. The samples are the same every time
/// (a simulation, a file), so a restarted source skips what it had sent and goes on from
/// there, paced from its restart.
pub fn run_source(
    ctx: &mut StageContext,
    samples: impl Iterator<Item = Sample>,
    speed: f64,
    batch: usize,
    bad_input: impl Fn() -> u64,
) -> anyhow::Result<()> {
    let (mut output, saved) = SourceOutput::open(ctx)?;
    let mut samples = samples.peekable();
    if let Some(saved) = saved {
        output.resume_at(saved.next_seq);
        if saved.next_seq > 0 {
            samples.nth(saved.next_seq as usize - 1);
        }
    }
    ctx.ready();
    let mut pacer = Pacer::new(speed);
    let mut pending: Vec<Sample> = Vec::with_capacity(batch);
    let mut next_stats = Instant::now() + STATS_PERIOD;
    let mut stopped = false;
    while let Some(next) = samples.peek() {
        let wait = pacer.wait_for(next.t);
        if !wait.is_zero() {
            // Send what is due before sleeping, so latency stays at one sample period.
            if !pending.is_empty() {
                output.send(&mut pending)?;
            }
            if !ctx.sleep(wait) {
                stopped = true;
                break;
            }
            continue;
        }
        pending.push(samples.next().expect("peeked"));
        if pending.len() >= batch {
            output.send(&mut pending)?;
        }
        if Instant::now() >= next_stats {
            next_stats = Instant::now() + STATS_PERIOD;
            ctx.publish_stats(&[], &[output.output().counters()], bad_input());
            if !ctx.sleep(Duration::ZERO) {
                stopped = true;
                break;
            }
        }
    }
    output.send(&mut pending)?;
    let output = output.output();
    ctx.publish_stats(&[], &[output.counters()], bad_input());
    output.finish(ctx.node());
    if stopped {
        tracing::info!("stopped");
    } else {
        tracing::info!(records = output.counters().records, "source ended");
    }
    Ok(())
}
