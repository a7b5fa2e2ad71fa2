//! `kind = "segment"`: motion-segment detection. Passes every sample on, flagged MOTION while
//! the carriage moves and numbered by segment, and publishes each rest and each motion as
//! soon as it has ended. It checkpoints the detector, so that after a crash it carries on
//! from the source's replay as if it had never stopped.

use serde::{Deserialize, Serialize};

use std::rc::Rc;

use super::{in_range, positive, KeyDefault, KeyError, Keys, KindSpec, PortSpec};
use crate::calib::detector::{Activity, Detector, DetectorConfig, Segment};
use crate::runtime::driver::{drive, stats, Ending, Stage, Step};
use crate::runtime::port::{Input, InputEvents, Output, OutputPort};
use crate::runtime::records::{flags, Record, Sample, SegmentRecord};
use crate::runtime::stage::StageContext;
use crate::runtime::status::StageStats;

pub const SPEC: KindSpec = KindSpec {
    kind: "segment",
    summary: "detects rests and motions (windowed variance and mean shift, with hysteresis)",
    latency_ms: 10.0,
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
    keys: Config::SPECS,
    check: super::check::<Config>,
    paths: &[],
    run: Some(run),
};

stage_keys! {
    struct Config {
        window: f64 = KeyDefault::Float(DetectorConfig::DEFAULT.window),
            "variance window, s";
        learn: f64 = KeyDefault::Float(DetectorConfig::DEFAULT.learn),
            "initial rest over which the noise is learned, s";
        motion_ratio: f64 = KeyDefault::Float(DetectorConfig::DEFAULT.motion_ratio),
            "window variance over noise variance that starts a motion";
        rest_ratio: f64 = KeyDefault::Float(DetectorConfig::DEFAULT.rest_ratio),
            "ratio below which a rest may begin (hysteresis)";
        min_rest: f64 = KeyDefault::Float(DetectorConfig::DEFAULT.min_rest),
            "shortest rest, s";
        min_motion: f64 = KeyDefault::Float(DetectorConfig::DEFAULT.min_motion),
            "shortest motion, s (shorter disturbances stay part of the rest)";
    }
}

impl Keys for Config {
    fn check(&self) -> Result<(), KeyError> {
        positive("window", self.window, 60.0)?;
        positive("learn", self.learn, 3600.0)?;
        positive("min_rest", self.min_rest, 3600.0)?;
        positive("min_motion", self.min_motion, 3600.0)?;
        in_range("rest_ratio", self.rest_ratio, 1.0, 1e6)?;
        in_range("motion_ratio", self.motion_ratio, self.rest_ratio, 1e6).map_err(|e| {
            KeyError::new(
                "motion_ratio",
                format!(
                    "{} (rest_ratio {} is its lower end)",
                    e.message, self.rest_ratio
                ),
            )
        })?;
        if self.learn < self.window {
            return Err(KeyError::new(
                "learn",
                format!(
                    "must be at least `window` ({} s), not {} s",
                    self.window, self.learn
                ),
            ));
        }
        Ok(())
    }
}

/// The detector settings of a `segment` stage's keys (for a stage downstream of it).
pub fn detector_config(keys: &toml::Table) -> anyhow::Result<DetectorConfig> {
    Ok(Config::parse(keys)
        .map_err(|e| anyhow::anyhow!("the detector's {e}"))?
        .detector())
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

struct Segmenter {
    input: Input<Sample>,
    samples_out: Output<Sample>,
    segments_out: Output<SegmentRecord>,
    state: Checkpointed,
    samples: Vec<Sample>,
    segments: Vec<SegmentRecord>,
}

fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    drive(ctx, Segmenter::open)
}

impl Segmenter {
    fn open(ctx: &StageContext, resumed: Option<Checkpointed>) -> anyhow::Result<Self> {
        let config: Config = ctx.config()?;
        let input = ctx.input::<Sample>("samples")?;
        let samples_out = ctx.output::<Sample>("samples")?;
        let mut segments_out = ctx.output::<SegmentRecord>("segments")?;
        input.resume(ctx.node(), resumed.as_ref().map(|s| s.samples_next))?;
        let state = resumed.unwrap_or_else(|| Checkpointed {
            detector: Detector::new(config.detector()),
            counts: Counts::default(),
            samples_next: 0,
            segments_next: 0,
        });
        segments_out.resume_at(state.segments_next);
        Ok(Self {
            input,
            samples_out,
            segments_out,
            state,
            samples: Vec::new(),
            segments: Vec::new(),
        })
    }
}

impl Stage for Segmenter {
    type State = Checkpointed;

    fn listeners(&self) -> Vec<Rc<InputEvents>> {
        vec![self.input.listener_handle()]
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        let Self {
            input,
            samples_out,
            segments_out,
            state,
            samples,
            segments,
        } = self;
        let Checkpointed {
            detector, counts, ..
        } = state;
        // What one step received goes on in one batch per output (a wake takes many under
        // the latency budget); a gap starts a new one, so that a batch's numbering never
        // has a hole its reader would not see.
        // Segments before the samples that ended them: a reader of both that drains the
        // segments first has every segment when it reaches the sample that ended it.
        // The samples keep the source's numbering (see `Output::send_numbered`), so that
        // after a restart the stream goes on where the source's replay starts.
        let mut flush = |samples: &mut Vec<Sample>, segments: &mut Vec<SegmentRecord>| {
            let sent = segments_out
                .send(segments)
                .and_then(|_| samples_out.send_numbered(samples));
            samples.clear();
            segments.clear();
            sent
        };
        samples.clear();
        segments.clear();
        let mut failure: Option<anyhow::Error> = None;
        input.drain(|batch, lost| {
            if failure.is_some() {
                return;
            }
            if lost > 0 && !samples.is_empty() {
                if let Err(e) = flush(samples, segments) {
                    failure = Some(e.into());
                    return;
                }
            }
            let first = samples.len();
            for s in batch {
                let reading = s.reading();
                if let Some(segment) = detector.push(&reading) {
                    segments.push(counts.record(&segment, s.seq));
                }
                let mut out = *s;
                if detector.activity() == Activity::Motion {
                    out.flags |= flags::MOTION;
                }
                out.segment = counts.rests + counts.motions;
                samples.push(out);
            }
            Sample::flag_gap(&mut samples[first..], lost > 0);
        })?;
        if let Some(e) = failure {
            return Err(e);
        }
        flush(samples, segments)?;
        Ok(Step::done_if(input.ended()))
    }

    fn finish(&mut self, _: &StageContext) -> anyhow::Result<()> {
        // The last segment ends with the stream.
        let last_seq = self.samples_out.next_seq().saturating_sub(1);
        let state = &mut self.state;
        let mut rest: Vec<SegmentRecord> = state
            .detector
            .finish()
            .iter()
            .map(|s| state.counts.record(s, last_seq))
            .collect();
        Ok(self.segments_out.send(&mut rest)?)
    }

    fn state(&mut self) -> anyhow::Result<&Checkpointed> {
        self.state.samples_next = self.input.next_seq().unwrap_or(0);
        self.state.segments_next = self.segments_out.next_seq();
        Ok(&self.state)
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        vec![&self.samples_out, &self.segments_out]
    }

    fn stats(&self) -> StageStats {
        stats(
            &[self.input.counters()],
            &[self.samples_out.counters(), self.segments_out.counters()],
            0,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::harness::Harness;

    /// A rail session through the real stage, in-process: every motion is one segment, each
    /// between two rests, and every sample passes on, those in motion flagged.
    #[test]
    fn every_motion_of_a_session_is_one_segment_between_rests() {
        let (samples, scenario) = super::super::test_session();
        let mut stage = Harness::new("segment", "")
            .output::<Sample>("samples")
            .output::<SegmentRecord>("segments")
            .start()
            .unwrap();
        stage.send("samples", &samples).unwrap();
        stage.end_input::<Sample>("samples").unwrap();
        assert_eq!(stage.finish().unwrap(), Ending::Finished);
        let segments: Vec<SegmentRecord> = stage.received("segments");
        let motions = segments
            .iter()
            .filter(|s| s.kind == crate::runtime::records::segment_kind::MOTION)
            .count();
        assert_eq!(motions, scenario.references.len());
        assert_eq!(segments.len(), 2 * motions + 1, "rest, motion, rest, ...");
        let out: Vec<Sample> = stage.received("samples");
        assert_eq!(out.len(), samples.len());
        assert!(out.iter().any(|s| s.flags & flags::MOTION != 0));
        assert!(out
            .iter()
            .zip(&samples)
            .enumerate()
            .all(|(k, (o, i))| o.seq == k as u64 && o.a() == i.a()));
    }

    #[test]
    fn keys_that_cannot_work_are_refused_naming_the_key() {
        let table: toml::Table = toml::from_str(
            "window = 0.2\nlearn = 0.1\nmotion_ratio = 4.0\nrest_ratio = 2.0\nmin_rest = 1.0\nmin_motion = 0.3",
        )
        .unwrap();
        assert_eq!(Config::parse(&table).unwrap_err().key, "learn");
    }
}
