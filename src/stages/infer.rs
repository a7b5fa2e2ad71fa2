//! `kind = "infer"`: corrects a stream with a trained network (`calflow train`), batch by
//! batch, and picks up a new network file when it is replaced on disk.

use std::path::PathBuf;
use std::rc::Rc;
use std::time::SystemTime;

use super::{KeyDefault, KeyError, Keys, KindSpec, PortSpec, Resume, ValueType};
use crate::nn::network::Network;
use crate::pipeline::{Access, PathKey};
use crate::runtime::driver::{drive, stats, Ending, Stage, Step};
use crate::runtime::port::{Input, InputEvents, Output, OutputPort};
use crate::runtime::records::{flags, Record, Sample};
use crate::runtime::stage::StageContext;
use crate::runtime::status::StageStats;

pub const SPEC: KindSpec = KindSpec {
    kind: "infer",
    summary: "corrects samples with a trained network, reloading it when the file is replaced",
    latency_ms: 0.0,
    inputs: &[PortSpec {
        name: "samples",
        record: Sample::TYPE_NAME,
        required: true,
        help: "raw samples",
    }],
    outputs: &[PortSpec {
        name: "samples",
        record: Sample::TYPE_NAME,
        required: false,
        help: "the network's output (flag CORRECTED)",
    }],
    keys: Config::SPECS,
    check: super::check::<Config>,
    paths: &[PathKey::new("network", Access::Follow)],
    run: Some(run),
};

stage_keys! {
    struct Config {
        network: String = KeyDefault::Required(ValueType::String),
            "the network JSON; replace it atomically (as `calflow train` does) to switch";
    }
}

impl Keys for Config {
    fn check_files(&self) -> Result<(), KeyError> {
        crate::nn::file::load(std::path::Path::new(&self.network))
            .map(|_| ())
            .map_err(|e| KeyError::new("network", e.to_string()))
    }
}

/// The network file and the version of it in use.
struct Watched {
    path: PathBuf,
    modified: Option<SystemTime>,
    network: Network,
}

impl Watched {
    fn load(path: PathBuf) -> anyhow::Result<Self> {
        let modified = std::fs::metadata(&path).and_then(|m| m.modified()).ok();
        let network = crate::nn::file::load(&path)?;
        Ok(Self {
            path,
            modified,
            network,
        })
    }

    /// Reloads the network if the file was replaced; a bad new file keeps the old network.
    fn refresh(&mut self) {
        let modified = std::fs::metadata(&self.path)
            .and_then(|m| m.modified())
            .ok();
        if modified == self.modified {
            return;
        }
        self.modified = modified;
        match crate::nn::file::load(&self.path) {
            Ok(network) => {
                self.network = network;
                tracing::info!(path = %self.path.display(), "network reloaded");
            }
            Err(e) => tracing::warn!("{e}; keeping the network in use"),
        }
    }
}

struct Infer {
    input: Input<Sample>,
    output: Output<Sample>,
    watched: Watched,
    raw: Vec<[f64; 3]>,
    corrected: Vec<[f64; 3]>,
    out: Vec<Sample>,
    resume: Resume,
}

fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    drive(ctx, Infer::open)
}

impl Infer {
    fn open(ctx: &StageContext, resumed: Option<Resume>) -> anyhow::Result<Self> {
        let config: Config = ctx.config()?;
        let input = ctx.input::<Sample>("samples")?;
        input.resume(ctx.node(), resumed.map(|r| r.samples_next))?;
        Ok(Self {
            watched: Watched::load(PathBuf::from(&config.network))?,
            input,
            output: ctx.output::<Sample>("samples")?,
            raw: Vec::new(),
            corrected: Vec::new(),
            out: Vec::new(),
            resume: Resume::default(),
        })
    }
}

impl Stage for Infer {
    type State = Resume;

    fn listeners(&self) -> Vec<Rc<InputEvents>> {
        vec![self.input.listener_handle()]
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        let Self {
            input,
            output,
            watched,
            raw,
            corrected,
            out,
            ..
        } = self;
        let mut failure = None;
        input.drain(|batch, lost| {
            raw.clear();
            raw.extend(batch.iter().map(Sample::a));
            corrected.resize(raw.len(), [0.0; 3]);
            watched.network.infer_batch(raw, corrected);
            out.clear();
            out.extend(batch.iter().zip(corrected.iter()).map(|(s, a)| {
                let mut s = *s;
                s.set_a(*a);
                s.flags |= flags::CORRECTED;
                s
            }));
            Sample::flag_gap(out, lost > 0);
            // The input's numbering, so that after a restart the stream goes on from where
            // the input is (renumbered from 0, readers would drop it as already seen).
            if let Err(e) = output.send_numbered(out) {
                failure = Some(e);
            }
        })?;
        match failure {
            Some(e) => Err(e.into()),
            None => Ok(Step::done_if(input.ended())),
        }
    }

    fn tick(&mut self, _: &StageContext) -> anyhow::Result<()> {
        self.watched.refresh();
        Ok(())
    }

    fn state(&mut self) -> anyhow::Result<&Resume> {
        self.resume.samples_next = self.input.next_seq().unwrap_or(0);
        Ok(&self.resume)
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        vec![&self.output]
    }

    fn stats(&self) -> StageStats {
        stats(&[self.input.counters()], &[self.output.counters()], 0)
    }
}
