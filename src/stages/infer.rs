//! `kind = "infer"`: corrects a stream with a trained network (`calflow train`), batch by
//! batch, and picks up a new network file when it is replaced on disk.

use std::path::PathBuf;
use std::time::SystemTime;

use serde::Deserialize;

use super::{KeyDefault, KeySpec, KindSpec, PortSpec, ValueType};
use crate::nn::network::Network;
use crate::runtime::records::{flags, Record, Sample};
use crate::runtime::stage::{Flow, StageContext, Wake, STATS_PERIOD};

pub const SPEC: KindSpec = KindSpec {
    kind: "infer",
    summary: "corrects samples with a trained network, reloading it when the file is replaced",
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
    keys: &[KeySpec {
        name: "network",
        default: KeyDefault::Required(ValueType::String),
        help: "the network JSON; replace it atomically (as `calflow train` does) to switch",
    }],
    run: Some(run),
};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    network: String,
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

fn run(ctx: &mut StageContext) -> anyhow::Result<()> {
    let config: Config = ctx.config()?;
    let mut watched = Watched::load(PathBuf::from(&config.network))?;
    let input = ctx.input::<Sample>("samples")?;
    let mut output = ctx.output::<Sample>("samples")?;
    ctx.ready();
    let (mut raw, mut corrected, mut out) = (Vec::new(), Vec::new(), Vec::new());
    ctx.wait_loop(&[input.listener()], STATS_PERIOD, |wake| {
        if wake == Wake::Tick {
            watched.refresh();
            ctx.publish_stats(&[input.counters()], &[output.counters()], 0);
        }
        let mut failure = None;
        input.drain(|batch, lost| {
            raw.clear();
            raw.extend(batch.iter().map(Sample::a));
            corrected.resize(raw.len(), [0.0; 3]);
            watched.network.infer_batch(&raw, &mut corrected);
            out.clear();
            out.extend(batch.iter().zip(&corrected).map(|(s, a)| {
                let mut s = *s;
                s.set_a(*a);
                s.flags |= flags::CORRECTED;
                s
            }));
            if lost > 0 {
                out[0].flags |= flags::GAP;
            }
            // The input's numbering, so that after a restart the stream goes on from where
            // the input is (renumbered from 0, readers would drop it as already seen).
            if let Err(e) = output.send_numbered(&out) {
                failure = Some(e);
            }
        })?;
        if let Some(e) = failure {
            return Err(e.into());
        }
        Ok(Flow::stop_if(input.ended()))
    })?;
    output.finish(ctx.node());
    Ok(())
}
