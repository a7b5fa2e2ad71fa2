//! `kind = "replay"`: a sample CSV at its recorded rate (times `speed`), or as fast as
//! possible, optionally looping. Without `loop`, the end of the file ends the pipeline.

use super::{KeyDefault, KeyError, Keys, KindSpec, PortSpec, ValueType};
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
    keys: Config::SPECS,
    check: super::check::<Config>,
    paths: &[PathKey::new("path", Access::Read)],
    run: Some(run),
};

stage_keys! {
    struct Config {
        path: String = KeyDefault::Required(ValueType::String),
            "the CSV file (relative to the working directory)";
        speed: f64 = KeyDefault::Float(1.0),
            "1 real time, 20 twenty times faster, 0 as fast as possible";
        repeat as "loop": bool = KeyDefault::Bool(false),
            "start again at the end of the file (the run then never ends by itself)";
        batch: i64 = KeyDefault::Integer(256),
            "most samples per published batch";
    }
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
