//! `kind = "correct"`: applies a calibration to a stream: a file given in `calibration`, then
//! whatever the estimator publishes on the `calibration` input as it improves.

use std::rc::Rc;

use super::{KeyDefault, KeyError, Keys, KindSpec, PortSpec, Resume, ValueType};
use crate::calib::model::Model;
use crate::io::calibration_file::CalibrationFile;
use crate::pipeline::{Access, PathKey};
use crate::runtime::driver::{drive, stats, Ending, Fatal, Stage, Step};
use crate::runtime::port::{Input, InputEvents, Output, OutputPort, PortCounters};
use crate::runtime::records::{flags, CalibrationRecord, Record, Sample};
use crate::runtime::stage::StageContext;
use crate::runtime::status::StageStats;

pub const SPEC: KindSpec = KindSpec {
    kind: "correct",
    summary: "applies the latest calibration to a stream of samples",
    latency_ms: 0.0,
    inputs: &[
        PortSpec {
            name: "samples",
            record: Sample::TYPE_NAME,
            required: true,
            help: "raw samples",
        },
        PortSpec {
            name: "calibration",
            record: CalibrationRecord::TYPE_NAME,
            required: false,
            help: "calibrations from an estimator; each replaces the one in use",
        },
    ],
    outputs: &[PortSpec {
        name: "samples",
        record: Sample::TYPE_NAME,
        required: false,
        help: "corrected samples (flag CORRECTED once a calibration is in use)",
    }],
    keys: Config::SPECS,
    check: super::check::<Config>,
    paths: &[PathKey::new("calibration", Access::Read)],
    run: Some(run),
};

stage_keys! {
    struct Config {
        calibration: Option<String> = KeyDefault::Optional(ValueType::String),
            "a calibration JSON to start with (identity if absent)";
    }
}

impl Keys for Config {
    fn check_files(&self) -> Result<(), KeyError> {
        match &self.calibration {
            Some(path) => CalibrationFile::load(std::path::Path::new(path))
                .map(|_| ())
                .map_err(|e| KeyError::new("calibration", e.to_string())),
            None => Ok(()),
        }
    }
}

/// A calibration to apply to samples: its model and, for a thermal one, the temperatures its
/// data covered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correction {
    model: Model,
    range: Option<[f64; 2]>,
    /// Whether `model` is the identity, which changes nothing and flags nothing: known once,
    /// not compared for every sample (so the fields are not changed after it is made).
    identity: bool,
}

/// A thermal calibration met a sample without a temperature.
#[derive(Debug, Clone, Copy, PartialEq, thiserror::Error)]
#[error("sample {index} (t = {t} s) has no temperature, and the calibration is thermal")]
pub struct NoTemperature {
    /// From 1, in the order the samples came.
    pub index: u64,
    pub t: f64,
}

impl Correction {
    fn new(model: Model, range: Option<[f64; 2]>) -> Self {
        Self {
            identity: model == Model::identity(),
            model,
            range,
        }
    }

    pub fn of_file(file: &CalibrationFile) -> Self {
        Self::new(file.model(), file.thermal.as_ref().and_then(|t| t.range))
    }

    /// An estimator's record: its model, thermal terms included, and the temperatures its
    /// rests covered so far.
    pub fn of_record(record: &CalibrationRecord) -> Self {
        Self::new(record.model(), record.temperature_range())
    }

    /// Whether the model moves with temperature (samples then need one).
    pub fn is_thermal(&self) -> bool {
        self.model.thermal.is_some()
    }

    /// `sample` (the `index`-th, from 1) corrected, see [`Correction::correct`].
    pub fn apply(&self, sample: &Sample, index: u64) -> Result<Sample, NoTemperature> {
        let mut out = *sample;
        self.correct(&mut out, index)?;
        Ok(out)
    }

    /// Corrects `sample` (the `index`-th, from 1) in place, and flags it CORRECTED unless the
    /// model is the identity. A thermal model is taken at the sample's own temperature, and
    /// flags OUTSIDE_TEMPERATURE_RANGE when that lies outside the calibration's range.
    // In place and always inlined, the thermal part apart: called for every sample of a
    // stream, a call returning a whole sample through the stack was a quarter of `correct`'s
    // CPU at full rate (the caller's wide loads waited for the narrow stores before them).
    #[inline(always)]
    pub fn correct(&self, sample: &mut Sample, index: u64) -> Result<(), NoTemperature> {
        if self.identity {
            return Ok(());
        }
        let a = match self.is_thermal() {
            false => self.model.apply(&sample.a().into()),
            true => self.thermal_reading(sample, index)?,
        };
        sample.set_a([a.x, a.y, a.z]);
        sample.flags |= flags::CORRECTED;
        Ok(())
    }

    /// The reading of `sample` corrected at its temperature, which it must have; flags it
    /// OUTSIDE_TEMPERATURE_RANGE as [`Correction::outside`] says.
    #[inline(never)]
    fn thermal_reading(
        &self,
        sample: &mut Sample,
        index: u64,
    ) -> Result<nalgebra::Vector3<f64>, NoTemperature> {
        if !sample.temp.is_finite() {
            return Err(NoTemperature { index, t: sample.t });
        }
        if self.outside(sample) {
            sample.flags |= flags::OUTSIDE_TEMPERATURE_RANGE;
        }
        Ok(self.model.apply_at(&sample.a().into(), sample.temp))
    }

    /// Whether a thermal calibration corrects `sample` by extrapolation: its temperature lies
    /// outside the range the calibration's data covered (every temperature does when no
    /// range is known: no rest with a temperature has informed the thermal terms).
    pub fn outside(&self, sample: &Sample) -> bool {
        self.is_thermal()
            && !self
                .range
                .is_some_and(|[low, high]| (low..=high).contains(&sample.temp))
    }
}

/// The calibration an estimator's record gives, if any: before its first equation it
/// publishes its prior (counting motions and references), which is no calibration.
fn calibration_of(record: &CalibrationRecord) -> Option<Correction> {
    (record.equations > 0).then(|| Correction::of_record(record))
}

/// A record whose thermal terms this calflow does not know (a newer or a foreign writer):
/// applying it without them would correct at T_ref without a word.
fn unknown_thermal(batch: &[CalibrationRecord]) -> Option<u32> {
    batch
        .iter()
        .map(|r| r.thermal)
        .find(|code| CalibrationRecord::thermal_of_code(*code).is_none())
}

struct Correct {
    samples: Input<Sample>,
    calibrations: Option<Input<CalibrationRecord>>,
    output: Output<Sample>,
    model: Option<Correction>,
    /// Samples corrected so far, for naming one in an error.
    corrected: u64,
    /// Of those, corrected outside the calibration's temperature range.
    extrapolated: u64,
    resume: Resume,
}

fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    drive(ctx, Correct::open)
}

impl Correct {
    fn open(ctx: &StageContext, resumed: Option<Resume>) -> anyhow::Result<Self> {
        let config: Config = ctx.config()?;
        let model = match &config.calibration {
            Some(path) => Some(Correction::of_file(&CalibrationFile::load(
                std::path::Path::new(path),
            )?)),
            None => None,
        };
        let calibrations = match ctx.has_input("calibration") {
            true => Some(ctx.input::<CalibrationRecord>("calibration")?),
            false => None,
        };
        let samples = ctx.input::<Sample>("samples")?;
        samples.resume(ctx.node(), resumed.map(|r| r.samples_next))?;
        Ok(Self {
            samples,
            calibrations,
            output: ctx.output::<Sample>("samples")?,
            model,
            corrected: 0,
            extrapolated: 0,
            resume: Resume::default(),
        })
    }
}

impl Stage for Correct {
    type State = Resume;

    fn listeners(&self) -> Vec<Rc<InputEvents>> {
        let mut listeners = vec![self.samples.listener_handle()];
        listeners.extend(self.calibrations.as_ref().map(|c| c.listener_handle()));
        listeners
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        let Self {
            samples,
            calibrations,
            output,
            model,
            corrected,
            extrapolated,
            ..
        } = self;
        if let Some(calibrations) = calibrations {
            let mut unknown = None;
            calibrations.drain(|batch, _| {
                unknown = unknown.or(unknown_thermal(batch));
                if let Some(latest) = batch.iter().rev().find_map(calibration_of) {
                    *model = Some(latest);
                }
            })?;
            if let Some(code) = unknown {
                return Err(Fatal(anyhow::anyhow!(
                    "calibration: a record's `thermal` is {code}, which this calflow does not know (0 none, 1 linear, 2 quadratic)"
                ))
                .into());
            }
        }
        let mut failure = None;
        let mut missing = None;
        samples.drain(|batch, lost| {
            if let Some(correction) = model.as_ref().filter(|c| c.is_thermal()) {
                // Checked before anything is sent: a thermal calibration cannot correct a
                // sample without a temperature, and must not pass it on as if it had.
                if let Some(k) = batch.iter().position(|s| !s.temp.is_finite()) {
                    missing = correction.apply(&batch[k], *corrected + k as u64 + 1).err();
                    return;
                }
            }
            let sent = output.send_updated(batch, |i, out| {
                if let Some(correction) = &model {
                    correction
                        .correct(out, 0)
                        .expect("temperatures checked above");
                }
                Sample::flag_gap(std::slice::from_mut(out), i == 0 && lost > 0);
            });
            *corrected += batch.len() as u64;
            // Only a thermal calibration extrapolates: no second pass over the batch otherwise.
            if let Some(correction) = model.as_ref().filter(|c| c.is_thermal()) {
                *extrapolated += batch.iter().filter(|s| correction.outside(s)).count() as u64;
            }
            if let Err(e) = sent {
                failure = Some(e);
            }
        })?;
        if let Some(e) = missing {
            // The same sample would meet the same calibration after a restart.
            return Err(Fatal(anyhow::anyhow!(
                "calibration: {e} (a `temp` in every sample, or a calibration without `thermal`)"
            ))
            .into());
        }
        match failure {
            Some(e) => Err(e.into()),
            None => Ok(Step::done_if(samples.ended())),
        }
    }

    fn state(&mut self) -> anyhow::Result<&Resume> {
        self.resume.samples_next = self.samples.next_seq().unwrap_or(0);
        Ok(&self.resume)
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        vec![&self.output]
    }

    fn stats(&self) -> StageStats {
        let mut inputs = vec![self.samples.counters()];
        // Only the latest calibration matters: older ones a restart never saw are no loss.
        inputs.extend(self.calibrations.as_ref().map(|c| PortCounters {
            gaps: 0,
            lost: 0,
            ..c.counters()
        }));
        StageStats {
            extrapolated: self.extrapolated,
            ..stats(&inputs, &[self.output.counters()], 0)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::harness::Harness;

    /// Samples before any calibration pass unchanged; after one, they are corrected by it.
    #[test]
    fn samples_are_corrected_by_the_latest_calibration() {
        let mut stage = Harness::new("correct", "")
            .output::<Sample>("samples")
            .start()
            .unwrap();
        stage
            .send("samples", &[Sample::new(0.0, [1.0, 2.0, 3.0])])
            .unwrap();
        let mut model = Model::identity();
        model.b = nalgebra::Vector3::new(0.5, 0.0, 0.0);
        std::thread::sleep(std::time::Duration::from_millis(200));
        // An estimate that rests on an equation (the estimator's prior does not count).
        let mut estimate = CalibrationRecord::from_model(&model, 9.80665);
        estimate.equations = 1;
        stage.send("calibration", &[estimate]).unwrap();
        std::thread::sleep(std::time::Duration::from_millis(200));
        stage
            .send("samples", &[Sample::new(0.1, [1.0, 2.0, 3.0])])
            .unwrap();
        stage.end_input::<CalibrationRecord>("calibration").unwrap();
        stage.end_input::<Sample>("samples").unwrap();
        assert_eq!(stage.finish().unwrap(), Ending::Finished);
        let out: Vec<Sample> = stage.received("samples");
        assert_eq!(out.len(), 2);
        assert_eq!(out[0].a(), [1.0, 2.0, 3.0]);
        let expected = model.apply(&nalgebra::Vector3::new(1.0, 2.0, 3.0));
        assert_eq!(out[1].a(), [expected.x, expected.y, expected.z]);
        assert_ne!(out[1].a(), out[0].a());
    }

    /// A thermal estimate, `range` the temperatures its rests covered, `code` its `thermal`.
    fn thermal_estimate(range: [f64; 2], code: u32) -> CalibrationRecord {
        let mut model = Model::identity();
        model.thermal = Some(crate::calib::model::Drift {
            t_ref: 25.0,
            bias: nalgebra::Vector3::new(0.01, 0.0, 0.0),
            ..Default::default()
        });
        let mut estimate = CalibrationRecord::from_model(&model, 9.80665);
        estimate.equations = 1;
        estimate.temp_range = range;
        estimate.thermal = code;
        estimate
    }

    /// Samples at 20 and 40 °C through a stage that has `estimate`.
    fn correct_with(estimate: CalibrationRecord) -> anyhow::Result<Vec<Sample>> {
        let mut stage = Harness::new("correct", "")
            .output::<Sample>("samples")
            .start()?;
        stage.send("calibration", &[estimate])?;
        std::thread::sleep(std::time::Duration::from_millis(200));
        let samples: Vec<Sample> = [20.0, 40.0]
            .iter()
            .enumerate()
            .map(|(k, temp)| {
                let mut s = Sample::new(k as f64 * 0.01, [0.0, 0.0, 9.8]);
                s.temp = *temp;
                s
            })
            .collect();
        stage.send("samples", &samples)?;
        stage.end_input::<CalibrationRecord>("calibration")?;
        stage.end_input::<Sample>("samples")?;
        stage.finish()?;
        Ok(stage.received("samples"))
    }

    /// A live thermal estimate is taken at each sample's temperature and flags what its
    /// rests did not cover, all of it while they covered none; a `thermal` code this calflow
    /// does not know ends the stage instead of correcting at T_ref.
    #[test]
    fn a_live_thermal_estimate_flags_what_its_rests_did_not_cover() {
        let outside = |s: &Sample| s.flags & flags::OUTSIDE_TEMPERATURE_RANGE != 0;
        let out = correct_with(thermal_estimate([15.0, 30.0], 1)).unwrap();
        assert_eq!(out.len(), 2);
        assert!(
            (out[0].ax - 0.01 * (20.0 - 25.0)).abs() < 1e-12,
            "{:?}",
            out[0]
        );
        assert!(
            (out[1].ax - 0.01 * (40.0 - 25.0)).abs() < 1e-12,
            "{:?}",
            out[1]
        );
        assert_eq!([outside(&out[0]), outside(&out[1])], [false, true]);
        let out = correct_with(thermal_estimate([f64::NAN; 2], 1)).unwrap();
        assert!(out.iter().all(outside), "{out:?}");
        let error = correct_with(thermal_estimate([15.0, 30.0], 7)).unwrap_err();
        assert!(error.to_string().contains("`thermal` is 7"), "{error:#}");
    }
}
