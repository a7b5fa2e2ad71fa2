//! `kind = "correct"`: applies a calibration to a stream: a file given in `calibration`, then
//! whatever the estimator publishes on the `calibration` input as it improves.

use serde::Deserialize;

use super::{KeyDefault, KeySpec, KindSpec, PortSpec, ValueType};
use crate::calib::model::Model;
use crate::io::calibration_file::CalibrationFile;
use crate::runtime::records::{flags, CalibrationRecord, Record, Sample};
use crate::runtime::stage::{Flow, StageContext, Wake, STATS_PERIOD};

pub const SPEC: KindSpec = KindSpec {
    kind: "correct",
    summary: "applies the latest calibration to a stream of samples",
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
    keys: &[KeySpec {
        name: "calibration",
        default: KeyDefault::Optional(ValueType::String),
        help: "a calibration JSON to start with (identity if absent)",
    }],
    run: Some(run),
};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    calibration: Option<String>,
}

/// `sample` corrected by `model`.
pub fn corrected(model: &Model, sample: &Sample) -> Sample {
    let a = model.apply(&nalgebra::Vector3::from(sample.a()));
    let mut out = *sample;
    out.set_a([a.x, a.y, a.z]);
    out.flags |= flags::CORRECTED;
    out
}

fn run(ctx: &mut StageContext) -> anyhow::Result<()> {
    let config: Config = ctx.config()?;
    let mut model: Option<Model> = match &config.calibration {
        Some(path) => Some(CalibrationFile::load(std::path::Path::new(path))?.model()),
        None => None,
    };
    let samples = ctx.input::<Sample>("samples")?;
    let calibrations = match ctx.has_input("calibration") {
        true => Some(ctx.input::<CalibrationRecord>("calibration")?),
        false => None,
    };
    let mut output = ctx.output::<Sample>("samples")?;
    ctx.ready();
    let mut listeners = vec![samples.listener()];
    listeners.extend(calibrations.as_ref().map(|c| c.listener()));
    ctx.wait_loop(&listeners, STATS_PERIOD, |wake| {
        if let Some(calibrations) = &calibrations {
            calibrations.drain(|batch, _| {
                if let Some(latest) = batch.last() {
                    model = Some(latest.model());
                }
            })?;
        }
        let mut failure = None;
        samples.drain(|batch, lost| {
            // One out for one in, numbered as the input: after a restart the stream goes on
            // at the source's numbering and its readers see the samples missed as a gap.
            let sent = output.send_map(batch, |i, s| {
                let mut out = match &model {
                    Some(model) => corrected(model, s),
                    None => *s,
                };
                if i == 0 && lost > 0 {
                    out.flags |= flags::GAP;
                }
                out
            });
            if let Err(e) = sent {
                failure = Some(e);
            }
        })?;
        if let Some(e) = failure {
            return Err(e.into());
        }
        if wake == Wake::Tick {
            let mut inputs = vec![samples.counters()];
            inputs.extend(calibrations.as_ref().map(|c| c.counters()));
            ctx.publish_stats(&inputs, &[output.counters()], 0);
        }
        Ok(Flow::stop_if(samples.ended()))
    })?;
    output.finish(ctx.node());
    Ok(())
}
