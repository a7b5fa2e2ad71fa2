//! `kind = "replay"`: a sample CSV at its recorded rate (times `speed`), or as fast as
//! possible, optionally looping. Without `loop`, the end of the file ends the pipeline.

use serde::Deserialize;

use super::{KeyDefault, KeyError, KeySpec, Keys, KindSpec, PortSpec, ValueType};
use crate::io::csv::{read, Units};
use crate::pipeline::{Access, PathKey};
use crate::runtime::driver::Ending;
use crate::runtime::records::{flags, Record, Sample};
use crate::runtime::stage::StageContext;

pub const SPEC: KindSpec = KindSpec {
    kind: "replay",
    summary: "replays a sample CSV file (t,ax,ay,az first) at its recorded rate",
    latency_ms: 1.0,
    inputs: &[],
    outputs: &[PortSpec {
        name: "samples",
        record: Sample::TYPE_NAME,
        required: false,
        help: "the file's samples",
    }],
    keys: &[
        KeySpec {
            name: "path",
            default: KeyDefault::Required(ValueType::String),
            help: "the CSV file (relative to the working directory)",
        },
        KeySpec {
            name: "speed",
            default: KeyDefault::Float(1.0),
            help: "1 real time, 20 twenty times faster, 0 as fast as possible",
        },
        KeySpec {
            name: "loop",
            default: KeyDefault::Bool(false),
            help: "start again at the end of the file (the run then never ends by itself)",
        },
        KeySpec {
            name: "batch",
            default: KeyDefault::Integer(256),
            help: "most samples per published batch",
        },
    ],
    check: super::check::<Config>,
    paths: &[PathKey::new("path", Access::Read)],
    run: Some(run),
};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    path: String,
    speed: f64,
    #[serde(rename = "loop")]
    repeat: bool,
    batch: i64,
}

impl Keys for Config {
    fn check(&self) -> Result<(), KeyError> {
        super::source::check_pacing(self.speed, self.batch)
    }

    fn check_files(&self) -> Result<(), KeyError> {
        if !std::path::Path::new(&self.path).is_file() {
            return Err(KeyError::new(
                "path",
                format!("`{}`: no such file", self.path),
            ));
        }
        Ok(())
    }
}

fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    let config: Config = ctx.config()?;
    let file = read(std::path::Path::new(&config.path), Units::MetresPerSecond2)?;
    // What the source knew of each sample replays with it (temperature, reference, where
    // samples were lost); what later stages added (seq, motion, segment, correction) is theirs
    // to add again.
    let samples: Vec<Sample> = file
        .samples
        .iter()
        .map(|s| Sample {
            seq: 0,
            flags: s.flags & flags::GAP,
            segment: 0,
            ..*s
        })
        .collect();
    // One mean sample period between the end of one pass and the start of the next.
    let period = (samples[samples.len() - 1].t - samples[0].t) / (samples.len().max(2) - 1) as f64;
    let stream = super::source::passes(samples, period, config.repeat);
    let pacer = super::source::Pacer::new(config.speed);
    super::source::play(ctx, stream, pacer, config.batch as usize)
}
