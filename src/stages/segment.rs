//! `kind = "segment"`: motion-segment detection. Passes every sample on, flagged MOTION while
//! the carriage moves and numbered by segment, and publishes each rest and each motion as
//! soon as it has ended. It checkpoints the detector, so that after a crash it carries on
//! from the source's replay as if it had never stopped.

use serde::{Deserialize, Serialize};

use super::{KeyDefault, KeySpec, KindSpec, PortSpec};
use crate::calib::detector::{Activity, Detector, DetectorConfig, Segment};
use crate::calib::model::Reading;
use crate::runtime::records::{flags, Record, Sample, SegmentRecord};
use crate::runtime::stage::{Flow, StageContext, Wake, STATS_PERIOD};

pub const SPEC: KindSpec = KindSpec {
    kind: "segment",
    summary: "detects rests and motions (windowed variance and mean shift, with hysteresis)",
    inputs: &[PortSpec {
        name: "samples",
        record: Sample::TYPE_NAME,
        required: true,
        help: "raw samples; the stream must start at rest (the noise is learned there)",
    }],
    outputs: &[
        PortSpec {
            name: "samples",
            record: Sample::TYPE_NAME,
            required: false,
            help: "the same samples, flagged MOTION in motion, `segment` = segments ended so far",
        },
        PortSpec {
            name: "segments",
            record: SegmentRecord::TYPE_NAME,
            required: false,
            help: "each rest (mean, std, count, times) and motion (start, end) once it has ended",
        },
    ],
    keys: &[
        KeySpec {
            name: "window",
            default: KeyDefault::Float(0.2),
            help: "variance window, s",
        },
        KeySpec {
            name: "learn",
            default: KeyDefault::Float(2.0),
            help: "initial rest over which the noise is learned, s",
        },
        KeySpec {
            name: "motion_ratio",
            default: KeyDefault::Float(4.0),
            help: "window variance over noise variance that starts a motion",
        },
        KeySpec {
            name: "rest_ratio",
            default: KeyDefault::Float(2.0),
            help: "ratio below which a rest may begin (hysteresis)",
        },
        KeySpec {
            name: "min_rest",
            default: KeyDefault::Float(1.0),
            help: "shortest rest, s",
        },
        KeySpec {
            name: "min_motion",
            default: KeyDefault::Float(0.3),
            help: "shortest motion, s (shorter disturbances stay part of the rest)",
        },
    ],
    run: Some(run),
};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    window: f64,
    learn: f64,
    motion_ratio: f64,
    rest_ratio: f64,
    min_rest: f64,
    min_motion: f64,
}

impl Config {
    fn detector(&self) -> DetectorConfig {
        DetectorConfig {
            window: self.window,
            learn: self.learn,
            motion_ratio: self.motion_ratio,
            rest_ratio: self.rest_ratio,
            min_rest: self.min_rest,
            min_motion: self.min_motion,
            ..DetectorConfig::default()
        }
    }
}

/// Numbers segments by kind, as [`SegmentRecord::index`] says.
#[derive(Default, Serialize, Deserialize)]
struct Counts {
    rests: u32,
    motions: u32,
}

impl Counts {
    fn record(&mut self, segment: &Segment, after_seq: u64) -> SegmentRecord {
        let counter = match segment {
            Segment::Rest(_) => &mut self.rests,
            Segment::Motion { .. } => &mut self.motions,
        };
        let record = SegmentRecord::from_segment(segment, *counter, after_seq);
        *counter += 1;
        record
    }
}

/// What a restart needs: the detector mid-stream and where each stream stands.
#[derive(Serialize, Deserialize)]
struct Checkpointed {
    detector: Detector,
    counts: Counts,
    /// The first sample not yet detected.
    samples_next: u64,
    /// The number of the next segment record.
    segments_next: u64,
}

fn run(ctx: &mut StageContext) -> anyhow::Result<()> {
    let config: Config = ctx.config()?;
    let input = ctx.input::<Sample>("samples")?;
    let mut samples_out = ctx.output::<Sample>("samples")?;
    let mut segments_out = ctx.output::<SegmentRecord>("segments")?;
    let mut checkpoint = ctx.checkpoint::<Checkpointed>();
    let (mut state, resumed) = checkpoint.load_or_start(|| Checkpointed {
        detector: Detector::new(config.detector()),
        counts: Counts::default(),
        samples_next: 0,
        segments_next: 0,
    })?;
    input.resume(ctx.node(), resumed.then_some(state.samples_next))?;
    segments_out.resume_at(state.segments_next);
    ctx.ready();
    let mut samples = Vec::new();
    let mut segments = Vec::new();
    let mut failure: Option<anyhow::Error> = None;
    ctx.wait_loop(&[input.listener()], STATS_PERIOD, |wake| {
        let Checkpointed {
            detector, counts, ..
        } = &mut state;
        let received = input.drain(|batch, lost| {
            if failure.is_some() {
                return;
            }
            samples.clear();
            segments.clear();
            for (i, s) in batch.iter().enumerate() {
                let reading = Reading::new(s.t, s.a());
                if let Some(segment) = detector.push(&reading) {
                    segments.push(counts.record(&segment, s.seq));
                }
                let mut out = *s;
                if detector.activity() == Activity::Motion {
                    out.flags |= flags::MOTION;
                }
                if i == 0 && lost > 0 {
                    out.flags |= flags::GAP;
                }
                out.segment = counts.rests + counts.motions;
                samples.push(out);
            }
            // Segments before the samples that ended them: a reader of both that drains the
            // segments first has every segment when it reaches the sample that ended it.
            // The samples keep the source's numbering (see `Output::send_numbered`), so that
            // after a restart the stream goes on where the source's replay starts.
            let sent = segments_out
                .send(&mut segments)
                .and_then(|_| samples_out.send_numbered(&samples));
            if let Err(e) = sent {
                failure = Some(e.into());
            }
        })?;
        if let Some(e) = failure.take() {
            return Err(e);
        }
        state.samples_next = input.next_seq().unwrap_or(0);
        state.segments_next = segments_out.next_seq();
        checkpoint.save_if_due(received, &state)?;
        if wake == Wake::Tick {
            ctx.publish_stats(
                &[input.counters()],
                &[samples_out.counters(), segments_out.counters()],
                0,
            );
        }
        Ok(Flow::stop_if(input.ended()))
    })?;
    // The last segment ends with the stream.
    let last_seq = samples_out.next_seq().saturating_sub(1);
    let mut rest: Vec<SegmentRecord> = state
        .detector
        .finish()
        .iter()
        .map(|s| state.counts.record(s, last_seq))
        .collect();
    segments_out.send(&mut rest)?;
    samples_out.end();
    segments_out.end();
    samples_out.linger(ctx.node());
    segments_out.linger(ctx.node());
    Ok(())
}
