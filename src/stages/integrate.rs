//! `kind = "integrate"`: for every motion, the position and velocity regressors of docs/method.md §2
//! from the rests before and after (in f64, without assuming uniform time steps); rests pass
//! on for their static equations. It checkpoints the integrator, so that after a crash it
//! carries on from the detector's replay as if it had never stopped.

use std::collections::VecDeque;
use std::rc::Rc;
use std::time::Duration;

use serde::{Deserialize, Serialize};

use super::{KindSpec, PortSpec};
use crate::calib::detector::{DetectorConfig, Segment};
use crate::calib::integrate::{Integrator, IntegratorConfig};
use crate::runtime::driver::{drive, stats, Ending, Stage, Step};
use crate::runtime::port::{Input, InputEvents, Output, OutputPort};
use crate::runtime::records::{Record, RegressorRecord, Sample, SegmentRecord};
use crate::runtime::stage::StageContext;
use crate::runtime::status::StageStats;

pub const SPEC: KindSpec = KindSpec {
    kind: "integrate",
    summary: "integrates each motion twice into the regressors of the slide equations",
    latency_ms: 10.0,
    inputs: &[
        PortSpec {
            name: "samples",
            record: Sample::TYPE_NAME,
            required: true,
            help: "the detector's samples (`segment/samples`)",
        },
        PortSpec {
            name: "segments",
            record: SegmentRecord::TYPE_NAME,
            required: true,
            help: "the detector's segments (`segment/segments`)",
        },
    ],
    outputs: &[PortSpec {
        name: "regressors",
        record: RegressorRecord::TYPE_NAME,
        required: false,
        help: "each rest, and each motion's regressors once the rest after it is known",
    }],
    keys: &[],
    check: super::no_check,
    paths: &[],
    run: Some(run),
};

/// How often a restarted stage looks whether the detector's segments have been replayed.
const REPLAY_POLL: Duration = Duration::from_millis(10);

/// The integrator with the numbering of what it hands on.
#[derive(Serialize, Deserialize)]
struct Regressors {
    integrator: Integrator,
    rests: u32,
    motions: u32,
}

impl Regressors {
    fn segment(&mut self, segment: &SegmentRecord, out: &mut Vec<RegressorRecord>) {
        let segment = segment.segment();
        if let Segment::Rest(rest) = &segment {
            out.push(RegressorRecord::rest(rest, self.rests));
            self.rests += 1;
        }
        if let Some(regressors) = self.integrator.push_segment(&segment) {
            out.push(RegressorRecord::motion(&regressors, self.motions));
            self.motions += 1;
        }
    }
}

/// What a restart needs: the integrator mid-stream and where each stream stands.
#[derive(Serialize, Deserialize)]
struct Checkpointed {
    regressors: Regressors,
    /// The first sample not yet integrated.
    samples_next: u64,
    /// The first segment not yet used (segments wait for the sample that ended them).
    segments_next: u64,
    /// The number of the next regressor record.
    regressors_next: u64,
}

struct Integrate {
    samples_in: Input<Sample>,
    segments_in: Input<SegmentRecord>,
    output: Output<RegressorRecord>,
    state: Checkpointed,
    /// Segments waiting for the sample that ended them.
    pending: VecDeque<SegmentRecord>,
    /// Samples received and not yet integrated, each batch with the records lost before it.
    received: VecDeque<(Vec<Sample>, u64)>,
    /// Segments were lost: the samples that come next start after a hole.
    segments_lost: bool,
    out: Vec<RegressorRecord>,
}

fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    drive(ctx, Integrate::open)
}

impl Integrate {
    fn open(ctx: &StageContext, resumed: Option<Checkpointed>) -> anyhow::Result<Self> {
        // The lookback must cover the detector's latency: its settings are the producer's.
        let detector = match ctx.spec().upstream.get("segments") {
            Some(keys) => super::segment::detector_config(keys)?,
            None => DetectorConfig::default(),
        };
        let config = IntegratorConfig::for_detector(&detector);
        let segments_in = ctx.input::<SegmentRecord>("segments")?;
        let samples_in = ctx.input::<Sample>("samples")?;
        let mut output = ctx.output::<RegressorRecord>("regressors")?;
        samples_in.resume(ctx.node(), resumed.as_ref().map(|s| s.samples_next))?;
        segments_in.resume(ctx.node(), resumed.as_ref().map(|s| s.segments_next))?;
        let state = resumed.unwrap_or_else(|| Checkpointed {
            regressors: Regressors {
                integrator: Integrator::new(config),
                rests: 0,
                motions: 0,
            },
            samples_next: 0,
            segments_next: 0,
            regressors_next: 0,
        });
        output.resume_at(state.regressors_next);
        Ok(Self {
            samples_in,
            segments_in,
            output,
            state,
            pending: VecDeque::new(),
            received: VecDeque::new(),
            segments_lost: false,
            out: Vec::new(),
        })
    }
}

impl Stage for Integrate {
    type State = Checkpointed;

    fn listeners(&self) -> Vec<Rc<InputEvents>> {
        vec![
            self.segments_in.listener_handle(),
            self.samples_in.listener_handle(),
        ]
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        let Self {
            samples_in,
            segments_in,
            output,
            state,
            pending,
            received,
            segments_lost,
            out,
        } = self;
        // Samples before segments: the detector sends a segment before the sample ending it,
        // so once that sample is here the segment is too. Drained the other way round, a
        // segment sent between the two drains would come after the samples it needed.
        samples_in.drain(|batch, lost| received.push_back((batch.to_vec(), lost)))?;
        segments_in.drain(|batch, lost| {
            *segments_lost |= lost > 0;
            pending.extend(batch.iter().copied());
        })?;
        // After a restart the two replays come separately: a sample integrated before the
        // segments' replay is here could miss the motion it belongs to, so samples wait (read,
        // so that the detector, which serves both replays, is never held up sending them).
        if segments_in.replaying() {
            return Ok(Step::Within(REPLAY_POLL));
        }
        out.clear();
        for (batch, lost) in received.drain(..) {
            // A motion whose samples or rests are not all here (the detector or this stage
            // restarted, a device reconnected) would give a wrong equation: it gives none,
            // but keeps its place in the order that references pair with.
            if *segments_lost || lost > 0 {
                *segments_lost = false;
                tracing::warn!(
                    "input gap before t = {:.3} s: the motion in flight, if any, gives no equation",
                    batch[0].t
                );
                state.regressors.integrator.lose_samples();
            }
            for s in &batch {
                state.regressors.integrator.push_sample(&s.reading());
                while pending.front().is_some_and(|seg| seg.after_seq <= s.seq) {
                    let segment = pending.pop_front().expect("front exists");
                    state.regressors.segment(&segment, out);
                }
            }
        }
        if samples_in.ended() {
            // The detector's last segments end with the stream.
            segments_in.drain(|batch, _| pending.extend(batch.iter().copied()))?;
            while let Some(segment) = pending.pop_front() {
                state.regressors.segment(&segment, out);
            }
        }
        output.send(out)?;
        Ok(Step::done_if(samples_in.ended()))
    }

    fn state(&mut self) -> anyhow::Result<&Checkpointed> {
        let state = &mut self.state;
        // Samples held for the segments' replay are not integrated yet (nor the hole before
        // them, which a resumed run sees again).
        state.samples_next = self
            .received
            .front()
            .map_or(self.samples_in.next_seq().unwrap_or(0), |(batch, lost)| {
                batch[0].seq - lost
            });
        state.segments_next = self
            .pending
            .front()
            .map_or(self.segments_in.next_seq().unwrap_or(0), |s| s.seq);
        state.regressors_next = self.output.next_seq();
        Ok(state)
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        // The driver connects new readers every tick, which hands a restarted estimator the
        // history it missed without waiting for the next regressor, a whole slide away.
        vec![&self.output]
    }

    fn stats(&self) -> StageStats {
        stats(
            &[self.samples_in.counters(), self.segments_in.counters()],
            &[self.output.counters()],
            0,
        )
    }
}

#[cfg(test)]
mod tests {
    /// The detector's streams of a session through the real stage, in-process: one rest
    /// record per rest and one regressor record per motion.
    #[test]
    fn every_motion_gives_its_regressors() {
        let (out, scenario) = crate::stages::test_regressors();
        let motions = out
            .iter()
            .filter(|r| r.kind == crate::runtime::records::segment_kind::MOTION)
            .count();
        assert_eq!(motions, scenario.references.len());
        assert_eq!(out.len(), 2 * motions + 1);
    }
}
