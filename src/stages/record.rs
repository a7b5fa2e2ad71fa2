//! `kind = "record"`: writes a stream to a sample CSV without loss (it reads the lossless
//! edge, so the pipeline waits for the disk rather than drop a sample). The file replays into
//! the same pipeline with `kind = "replay"`. A restarted recorder cuts the file back to its
//! last checkpoint and appends from the writer's replay, so a crash costs the recording
//! nothing.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Seek, SeekFrom, Write};
use std::path::Path;

use std::rc::Rc;

use iceoryx2::port::listener::Listener;
use iceoryx2::prelude::*;
use serde::{Deserialize, Serialize};

use super::{KeyDefault, KeyError, KeySpec, Keys, KindSpec, PortSpec, ValueType};
use crate::io::csv::Layout;
use crate::pipeline::{Access, PathKey};
use crate::runtime::driver::{drive, stats, Ending, Fatal, Stage, Step};
use crate::runtime::port::{Input, OutputPort};
use crate::runtime::records::{Record, Sample};
use crate::runtime::stage::StageContext;
use crate::runtime::status::StageStats;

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
    check: super::check::<Config>,
    paths: &[PathKey::new("path", Access::Stream)],
    run: Some(run),
};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    path: String,
}

impl Keys for Config {
    fn check_files(&self) -> Result<(), KeyError> {
        super::writable("path", &self.path)
    }
}

/// Appends the rows of `batch` to `text` in the columns of a recorded stream (every field of
/// the record, `t,ax,ay,az` first, so it replays), flagging the first one GAP when `lost`
/// samples are missing before it, so that the file itself says where it has a hole.
pub fn push_rows(text: &mut String, batch: &[Sample], lost: u64) {
    let layout = Layout::stream();
    for (i, s) in batch.iter().enumerate() {
        let mut s = *s;
        Sample::flag_gap(std::slice::from_mut(&mut s), i == 0 && lost > 0);
        layout.push_row(text, &s, &[]);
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

struct Recorder {
    path: std::path::PathBuf,
    input: Input<Sample>,
    file: BufWriter<File>,
    state: Checkpointed,
    text: String,
}

fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    drive(ctx, Recorder::open)
}

impl Recorder {
    fn open(ctx: &StageContext, resumed: Option<Checkpointed>) -> anyhow::Result<Self> {
        let config: Config = ctx.config()?;
        let path = std::path::PathBuf::from(&config.path);
        let input = ctx.input::<Sample>("samples")?;
        input.resume(ctx.node(), resumed.as_ref().map(|s| s.next_seq))?;
        let (file, state) = match resumed {
            // A restart appends to the file its predecessor made.
            Some(saved) => (
                reopen(&path, saved.bytes).map_err(|e| write_error(&path, e))?,
                saved,
            ),
            None => {
                let mut file = crate::io::csv::create_writer(&path)?;
                let header = Layout::stream().header();
                writeln!(file, "{header}").map_err(|e| write_error(&path, e))?;
                file.flush().map_err(|e| write_error(&path, e))?;
                let fresh = Checkpointed {
                    bytes: header.len() as u64 + 1,
                    next_seq: 0,
                };
                (file, fresh)
            }
        };
        Ok(Self {
            path,
            input,
            file,
            state,
            text: String::new(),
        })
    }
}

/// A recording that cannot be written ends the run: a restart would meet the same disk.
fn write_error(path: &Path, e: std::io::Error) -> anyhow::Error {
    Fatal(anyhow::anyhow!("{}: cannot write: {e}", path.display())).into()
}

impl Stage for Recorder {
    type State = Checkpointed;

    fn listeners(&self) -> Vec<Rc<Listener<ipc::Service>>> {
        vec![self.input.listener_handle()]
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        let text = &mut self.text;
        self.input.drain(|batch, lost| {
            if lost > 0 {
                tracing::warn!(lost, "samples missing before seq {}", batch[0].seq);
            }
            push_rows(text, batch, lost);
        })?;
        self.file
            .write_all(self.text.as_bytes())
            .map_err(|e| write_error(&self.path, e))?;
        self.state.bytes += self.text.len() as u64;
        self.text.clear();
        Ok(Step::done_if(self.input.ended()))
    }

    fn finish(&mut self, _: &StageContext) -> anyhow::Result<()> {
        let path = &self.path;
        self.file.flush().map_err(|e| write_error(path, e))?;
        self.file
            .get_ref()
            .sync_all()
            .map_err(|e| write_error(path, e))?;
        tracing::info!(records = self.input.counters().records, path = %path.display(), "recording closed");
        Ok(())
    }

    fn state(&mut self) -> anyhow::Result<&Checkpointed> {
        // At most a checkpoint period of samples is ever only in memory.
        self.file.flush().map_err(|e| write_error(&self.path, e))?;
        self.state.next_seq = self.input.next_seq().unwrap_or(0);
        Ok(&self.state)
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        Vec::new()
    }

    fn stats(&self) -> StageStats {
        stats(&[self.input.counters()], &[], 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::harness::Harness;

    /// Every sample is a row, in order, and the file is whole once the stage has finished.
    #[test]
    fn every_sample_is_a_row() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.csv");
        let keys = format!("path = {:?}", path.display().to_string());
        let mut stage = Harness::new("record", &keys).start().unwrap();
        let samples: Vec<Sample> = (0..3000)
            .map(|i| Sample::new(i as f64 * 0.005, [i as f64, 0.0, 9.8]))
            .collect();
        stage.send("samples", &samples).unwrap();
        stage.end_input::<Sample>("samples").unwrap();
        assert_eq!(stage.finish().unwrap(), Ending::Finished);
        let text = std::fs::read_to_string(&path).unwrap();
        let rows: Vec<&str> = text.lines().collect();
        assert_eq!(rows[0], Layout::stream().header());
        assert_eq!(rows.len(), samples.len() + 1);
        assert!(rows[2999 + 1].starts_with("14.995000,2999.0"));
    }
}
