//! What every source shares: pace readings to their timestamps at a speed factor (or as fast
//! as the pipeline takes them), publish them in batches, end the stream when done. Sources
//! checkpoint how far they have sent, so that a restarted one neither starts its stream over
//! nor reuses sequence numbers its readers already had.

use std::rc::Rc;
use std::time::{Duration, Instant};

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use super::KeyError;
use crate::runtime::driver::{drive, stats, Ending, Stage, Step};
use crate::runtime::port::{Output, OutputPort, Qos};
use crate::runtime::records::Sample;
use crate::runtime::stage::StageContext;
use crate::runtime::status::StageStats;

/// How far a source has sent.
#[derive(Serialize, Deserialize)]
pub struct SourceCheckpoint {
    pub next_seq: u64,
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
    pending: Vec<Sample>,
    state: SourceCheckpoint,
}

impl<I: Iterator<Item = Sample>> Playback<I> {
    pub fn open(
        ctx: &StageContext,
        samples: I,
        speed: f64,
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
            pacer: Pacer::new(speed),
            batch,
            pending: Vec::with_capacity(batch),
            state: SourceCheckpoint {
                next_seq: resumed.map_or(0, |s| s.next_seq),
            },
        })
    }
}

/// Runs a playback source until its samples are exhausted or the process is stopped.
pub fn play(
    ctx: &mut StageContext,
    samples: impl Iterator<Item = Sample>,
    speed: f64,
    batch: usize,
) -> anyhow::Result<Ending> {
    drive(ctx, |ctx, resumed| {
        Playback::open(ctx, samples, speed, batch, resumed)
    })
}

impl<I: Iterator<Item = Sample>> Stage for Playback<I> {
    type State = SourceCheckpoint;

    fn listeners(&self) -> Vec<Rc<Listener<ipc::Service>>> {
        Vec::new()
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        while let Some(next) = self.samples.peek() {
            let wait = self.pacer.wait_for(next.t);
            if !wait.is_zero() {
                // Send what is due before sleeping, so latency stays at one sample period.
                self.output.send(&mut self.pending)?;
                self.pending.clear();
                return Ok(Step::Within(wait));
            }
            self.pending.push(self.samples.next().expect("peeked"));
            if self.pending.len() >= self.batch {
                self.output.send(&mut self.pending)?;
                self.pending.clear();
                // Back to the driver between batches: statistics, checkpoints, SIGTERM.
                return Ok(Step::Within(Duration::ZERO));
            }
        }
        Ok(Step::Done)
    }

    fn finish(&mut self, _: &StageContext) -> anyhow::Result<()> {
        self.output.send(&mut self.pending)?;
        self.pending.clear();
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
