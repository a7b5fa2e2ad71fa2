//! The loop every source shares: pace readings to their timestamps at a speed factor (or as
//! fast as the pipeline takes them), publish them in batches, end the stream when done.

use std::time::{Duration, Instant};

use crate::runtime::port::{Output, Qos};
use crate::runtime::records::Sample;
use crate::runtime::stage::{StageContext, STATS_PERIOD};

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
/// the stream is ended) or the process is asked to stop.
pub fn run_source(
    ctx: &mut StageContext,
    samples: impl Iterator<Item = Sample>,
    speed: f64,
    batch: usize,
    bad_input: impl Fn() -> u64,
) -> anyhow::Result<()> {
    let mut output: Output<Sample> = ctx.output("samples")?;
    ctx.ready();
    let mut pacer = Pacer::new(speed);
    let mut pending: Vec<Sample> = Vec::with_capacity(batch);
    let mut next_stats = Instant::now() + STATS_PERIOD;
    let mut samples = samples.peekable();
    let mut stopped = false;
    while let Some(next) = samples.peek() {
        let wait = pacer.wait_for(next.t);
        if !wait.is_zero() {
            // Send what is due before sleeping, so latency stays at one sample period.
            if !pending.is_empty() {
                output.send(&mut pending)?;
                pending.clear();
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
            pending.clear();
        }
        if Instant::now() >= next_stats {
            next_stats = Instant::now() + STATS_PERIOD;
            ctx.publish_stats(&[], &[output.counters()], bad_input());
            if !ctx.sleep(Duration::ZERO) {
                stopped = true;
                break;
            }
        }
    }
    output.send(&mut pending)?;
    ctx.publish_stats(&[], &[output.counters()], bad_input());
    output.finish(ctx.node());
    if stopped {
        tracing::info!("stopped");
    } else {
        tracing::info!(records = output.counters().records, "source ended");
    }
    Ok(())
}
