//! `kind = "record"`: writes a stream to a sample CSV without loss (it reads the lossless
//! edge, so the pipeline waits for the disk rather than drop a sample). The file replays into
//! the same pipeline with `kind = "replay"`.

use std::io::Write;

use serde::Deserialize;

use super::{KeyDefault, KeySpec, KindSpec, PortSpec, ValueType};
use crate::runtime::records::{flags, Record, Sample};
use crate::runtime::stage::{Flow, StageContext, Wake, STATS_PERIOD};

pub const SPEC: KindSpec = KindSpec {
    kind: "record",
    summary: "writes a stream of samples to a CSV file, losing nothing",
    inputs: &[PortSpec {
        name: "samples",
        record: Sample::TYPE_NAME,
        required: true,
        help: "the stream to record",
    }],
    outputs: &[],
    keys: &[KeySpec {
        name: "path",
        default: KeyDefault::Required(ValueType::String),
        help: "the CSV file to write (replaced if it exists)",
    }],
    run: Some(run),
};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    path: String,
}

/// Header of a recording: replayable (`t,ax,ay,az` first), with what the stream said of each
/// sample after it.
pub const HEADER: &str = "t,ax,ay,az,temp,seq,flags";

pub fn row(s: &Sample) -> String {
    format!(
        "{:.6},{:.9},{:.9},{:.9},{},{},{}",
        s.t, s.ax, s.ay, s.az, s.temp, s.seq, s.flags
    )
}

fn run(ctx: &mut StageContext) -> anyhow::Result<()> {
    let config: Config = ctx.config()?;
    let path = std::path::PathBuf::from(&config.path);
    let mut file = crate::io::csv::create_writer(&path)?;
    writeln!(file, "{HEADER}").map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let input = ctx.input::<Sample>("samples")?;
    ctx.ready();
    let write_error = |e: std::io::Error| anyhow::anyhow!("{}: cannot write: {e}", path.display());
    ctx.wait_loop(&[input.listener()], STATS_PERIOD, |wake| {
        let mut failure = None;
        input.drain(|batch, lost| {
            if lost > 0 {
                tracing::warn!(lost, "samples missing before seq {}", batch[0].seq);
            }
            for (i, s) in batch.iter().enumerate() {
                let mut s = *s;
                if i == 0 && lost > 0 {
                    s.flags |= flags::GAP;
                }
                if let Err(e) = writeln!(file, "{}", row(&s)) {
                    failure = Some(e);
                    return;
                }
            }
        })?;
        if let Some(e) = failure {
            return Err(write_error(e));
        }
        if wake == Wake::Tick {
            // At most a second of samples is ever only in memory.
            file.flush().map_err(write_error)?;
            ctx.publish_stats(&[input.counters()], &[], 0);
        }
        Ok(if input.ended() {
            Flow::Stop
        } else {
            Flow::Continue
        })
    })?;
    file.flush().map_err(write_error)?;
    file.get_ref().sync_all().map_err(write_error)?;
    ctx.publish_stats(&[input.counters()], &[], 0);
    tracing::info!(records = input.counters().records, path = %path.display(), "recording closed");
    Ok(())
}
