//! `kind = "record"`: writes a stream to a sample CSV without loss (it reads the lossless
//! edge, so the pipeline waits for the disk rather than drop a sample). The file replays into
//! the same pipeline with `kind = "replay"`. A restarted recorder cuts the file back to its
//! last checkpoint and appends from the writer's replay, so a crash costs the recording
//! nothing.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::Path;

use serde::{Deserialize, Serialize};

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

/// Appends the rows of `batch` to `text`, flagging the first one GAP when `lost` samples are
/// missing before it, so that the file itself says where it has a hole.
pub fn push_rows(text: &mut String, batch: &[Sample], lost: u64) {
    for (i, s) in batch.iter().enumerate() {
        let mut s = *s;
        if i == 0 && lost > 0 {
            s.flags |= flags::GAP;
        }
        text.push_str(&row(&s));
        text.push('\n');
    }
}

/// How far the recording is on disk.
#[derive(Serialize, Deserialize)]
struct Checkpointed {
    /// Bytes of the file written and flushed, whole rows only.
    bytes: u64,
    /// The first sample not yet in them.
    next_seq: u64,
}

/// The recording cut back to `bytes` (rows written after the checkpoint may be partial),
/// ready to append to.
fn reopen(path: &Path, bytes: u64) -> std::io::Result<BufWriter<File>> {
    let mut file = OpenOptions::new().write(true).open(path)?;
    file.set_len(bytes)?;
    file.seek(SeekFrom::End(0))?;
    Ok(BufWriter::new(file))
}

fn run(ctx: &mut StageContext) -> anyhow::Result<()> {
    let config: Config = ctx.config()?;
    let path = std::path::PathBuf::from(&config.path);
    let write_error = |e: std::io::Error| anyhow::anyhow!("{}: cannot write: {e}", path.display());
    let input = ctx.input::<Sample>("samples")?;
    let mut checkpoint = ctx.checkpoint::<Checkpointed>();
    // Not `Checkpoint::load_or_start`: a fresh start makes the file before its checkpoint
    // says the header is there, since a restart appends to it.
    let (mut file, mut state, resumed) = match checkpoint.load()? {
        Some(saved) => {
            tracing::info!("resuming from the checkpoint");
            (
                reopen(&path, saved.bytes).map_err(write_error)?,
                saved,
                true,
            )
        }
        None => {
            let mut file = crate::io::csv::create_writer(&path)?;
            writeln!(file, "{HEADER}").map_err(write_error)?;
            file.flush().map_err(write_error)?;
            let fresh = Checkpointed {
                bytes: HEADER.len() as u64 + 1,
                next_seq: 0,
            };
            checkpoint.save(&fresh)?;
            (file, fresh, false)
        }
    };
    input.resume(ctx.node(), resumed.then_some(state.next_seq))?;
    ctx.ready();
    let mut text = String::new();
    ctx.wait_loop(&[input.listener()], STATS_PERIOD, |wake| {
        let received = input.drain(|batch, lost| {
            if lost > 0 {
                tracing::warn!(lost, "samples missing before seq {}", batch[0].seq);
            }
            push_rows(&mut text, batch, lost);
        })?;
        file.write_all(text.as_bytes()).map_err(write_error)?;
        state.bytes += text.len() as u64;
        text.clear();
        if checkpoint.due(received) {
            // At most a checkpoint period of samples is ever only in memory.
            file.flush().map_err(write_error)?;
            state.next_seq = input.next_seq().unwrap_or(0);
            checkpoint.save(&state)?;
        }
        if wake == Wake::Tick {
            ctx.publish_stats(&[input.counters()], &[], 0);
        }
        Ok(Flow::stop_if(input.ended()))
    })?;
    file.flush().map_err(write_error)?;
    file.get_ref().sync_all().map_err(write_error)?;
    ctx.publish_stats(&[input.counters()], &[], 0);
    tracing::info!(records = input.counters().records, path = %path.display(), "recording closed");
    Ok(())
}
