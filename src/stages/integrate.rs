//! `kind = "integrate"`: for every motion, the position and velocity regressors of DESIGN §1
//! from the rests before and after (in f64, without assuming uniform time steps); rests pass
//! on for their static equations. It checkpoints the integrator, so that after a crash it
//! carries on from the detector's replay as if it had never stopped.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use super::{KindSpec, PortSpec};
use crate::calib::detector::{DetectorConfig, Segment};
use crate::calib::integrate::{Integrator, IntegratorConfig};
use crate::calib::model::Reading;
use crate::runtime::records::{Record, RegressorRecord, Sample, SegmentRecord};
use crate::runtime::stage::{Flow, StageContext, Wake, STATS_PERIOD};

pub const SPEC: KindSpec = KindSpec {
    kind: "integrate",
    summary: "integrates each motion twice into the regressors of the slide equations",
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
    run: Some(run),
};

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

fn run(ctx: &mut StageContext) -> anyhow::Result<()> {
    let config = IntegratorConfig::for_detector(&DetectorConfig::default());
    let segments_in = ctx.input::<SegmentRecord>("segments")?;
    let samples_in = ctx.input::<Sample>("samples")?;
    let mut output = ctx.output::<RegressorRecord>("regressors")?;
    let mut checkpoint = ctx.checkpoint::<Checkpointed>();
    let (mut state, resumed) = checkpoint.load_or_start(|| Checkpointed {
        regressors: Regressors {
            integrator: Integrator::new(config),
            rests: 0,
            motions: 0,
        },
        samples_next: 0,
        segments_next: 0,
        regressors_next: 0,
    })?;
    samples_in.resume(ctx.node(), resumed.then_some(state.samples_next))?;
    segments_in.resume(ctx.node(), resumed.then_some(state.segments_next))?;
    output.resume_at(state.regressors_next);
    ctx.ready();
    let mut pending: VecDeque<SegmentRecord> = VecDeque::new();
    let mut out = Vec::new();
    let listeners = [segments_in.listener(), samples_in.listener()];
    ctx.wait_loop(&listeners, STATS_PERIOD, |wake| {
        // Samples before segments: the detector sends a segment before the sample ending it,
        // so once that sample is here the segment is too. Drained the other way round, a
        // segment sent between the two drains would come after the samples it needed.
        let mut received = Vec::new();
        let samples = samples_in.drain(|batch, lost| received.push((batch.to_vec(), lost)))?;
        let mut hole = false;
        segments_in.drain(|batch, lost| {
            hole |= lost > 0;
            pending.extend(batch.iter().copied());
        })?;
        out.clear();
        for (batch, lost) in received {
            // A motion whose samples or rests are not all here (the detector or this stage
            // restarted, a device reconnected) would give a wrong equation: drop it.
            if hole || lost > 0 {
                hole = false;
                tracing::warn!(
                    "input gap before t = {:.3} s: the motion in flight, if any, is dropped",
                    batch[0].t
                );
                state.regressors.integrator = Integrator::new(config);
            }
            for s in &batch {
                state
                    .regressors
                    .integrator
                    .push_sample(&Reading::new(s.t, s.a()));
                while pending.front().is_some_and(|seg| seg.after_seq <= s.seq) {
                    let segment = pending.pop_front().expect("front exists");
                    state.regressors.segment(&segment, &mut out);
                }
            }
        }
        if samples_in.ended() {
            // The detector's last segments end with the stream.
            segments_in.drain(|batch, _| pending.extend(batch.iter().copied()))?;
            while let Some(segment) = pending.pop_front() {
                state.regressors.segment(&segment, &mut out);
            }
        }
        output.send(&mut out)?;
        state.samples_next = samples_in.next_seq().unwrap_or(0);
        state.segments_next = pending
            .front()
            .map_or(segments_in.next_seq().unwrap_or(0), |s| s.seq);
        state.regressors_next = output.next_seq();
        checkpoint.save_if_due(samples, &state)?;
        if wake == Wake::Tick {
            // Hands a restarted estimator the history it missed without waiting for the next
            // regressor, which may be a whole slide away.
            output.update_connections();
            ctx.publish_stats(
                &[samples_in.counters(), segments_in.counters()],
                &[output.counters()],
                0,
            );
        }
        Ok(Flow::stop_if(samples_in.ended()))
    })?;
    output.finish(ctx.node());
    Ok(())
}
