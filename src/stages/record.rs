//! `kind = "record"`: writes a stream to a sample CSV without loss (it reads the lossless
//! edge, so the pipeline waits for the disk rather than drop a sample). The file replays into
//! the same pipeline with `kind = "replay"`. The recording is written beside the path and
//! replaces it only once the stream has ended whole (`io::streamed`); a run that fails or is
//! stopped leaves the path as it was and its rows in `NAME.partial.EXT`. A restarted
//! recorder cuts its temporary back to its last checkpoint and appends from the writer's
//! replay, so a crash costs the recording nothing.

use std::path::{Path, PathBuf};
use std::rc::Rc;

use serde::{Deserialize, Serialize};

use super::{KeyDefault, KeyError, Keys, KindSpec, PortSpec, ValueType};
use crate::io::csv::Layout;
use crate::io::streamed::{Progress, Streamed};
use crate::pipeline::{Access, PathKey};
use crate::runtime::driver::{drive, stats, writers, Ending, Fatal, Stage, Step};
use crate::runtime::port::{Input, InputEvents, OutputPort};
use crate::runtime::records::{Record, Sample};
use crate::runtime::stage::StageContext;
use crate::runtime::status::StageStats;

pub const SPEC: KindSpec = KindSpec {
    kind: "record",
    summary: "writes a stream of samples to a CSV file, losing nothing",
    latency_ms: 10.0,
    inputs: &[PortSpec {
        name: "samples",
        record: Sample::TYPE_NAME,
        required: true,
        help: "the stream to record",
    }],
    outputs: &[],
    keys: Config::SPECS,
    check: super::check::<Config>,
    paths: &[PathKey::new("path", Access::Stream)],
    run: Some(run),
};

stage_keys! {
    struct Config {
        path: String = KeyDefault::Required(ValueType::String),
            "the CSV file to write, replaced once the stream has ended whole (a failed run's rows go to NAME.partial.csv)";
    }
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
    /// Where it is written and its whole rows; `None` once it has replaced the path.
    file: Option<Progress>,
    /// The first sample not yet in it.
    next_seq: u64,
}

struct Recorder {
    path: PathBuf,
    input: Input<Sample>,
    /// `None` once the recording is complete and in place.
    file: Option<Streamed>,
    state: Checkpointed,
    text: String,
}

fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    drive(ctx, Recorder::open)
}

impl Recorder {
    fn open(ctx: &StageContext, resumed: Option<Checkpointed>) -> anyhow::Result<Self> {
        let config: Config = ctx.config()?;
        let path = PathBuf::from(&config.path);
        let input = ctx.input::<Sample>("samples")?;
        input.resume(ctx.node(), resumed.as_ref().map(|s| s.next_seq))?;
        let (file, state) = match resumed {
            // A restart goes on in the file its predecessor wrote.
            Some(saved) => {
                let file = match &saved.file {
                    Some(progress) => {
                        Some(Streamed::resume(progress).map_err(|e| write_error(&path, e))?)
                    }
                    None => None,
                };
                (file, saved)
            }
            None => {
                let mut file = Streamed::create(&path).map_err(|e| write_error(&path, e))?;
                file.append(format!("{}\n", Layout::stream().header()).as_bytes())
                    .map_err(|e| write_error(&path, e))?;
                if let Some(temporary) = file.temporary() {
                    tracing::info!(
                        "recording into {}, which replaces {} once the stream has ended",
                        temporary.display(),
                        path.display()
                    );
                }
                let fresh = Checkpointed {
                    file: Some(file.progress().clone()),
                    next_seq: 0,
                };
                (Some(file), fresh)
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

    /// The recording will not be complete: its rows so far are kept beside the path, which
    /// keeps what it had. Says where, in `what`'s line.
    fn keep_partial(&mut self, what: String) -> String {
        let Some(file) = self.file.take() else {
            return what;
        };
        let path = self.path.display();
        match file.keep_partial() {
            Ok(Some(partial)) => format!(
                "{what}; the rows recorded are kept in {}, {path} is as it was",
                partial.display()
            ),
            Ok(None) => what,
            Err(e) => format!("{what}; the rows recorded could not be kept: {e}"),
        }
    }

    /// The recording ends here: it replaces the path, whose previous file is kept as
    /// `NAME.prev`.
    fn complete(&mut self) -> anyhow::Result<()> {
        let Some(file) = self.file.take() else {
            return Ok(());
        };
        let temporary = file.temporary().map(Path::to_path_buf);
        match file.commit() {
            Ok(previous) => {
                let records = self.input.counters().records;
                let path = self.path.display();
                match previous {
                    Some(previous) => tracing::info!(
                        records,
                        "recording closed: {path} (the one it replaced is {})",
                        previous.display()
                    ),
                    None => tracing::info!(records, "recording closed: {path}"),
                }
                Ok(())
            }
            Err(e) => {
                let kept = temporary.map_or(String::new(), |t| {
                    format!("; the recording is in {}", t.display())
                });
                Err(Fatal(anyhow::anyhow!(
                    "{}: cannot write: {e}{kept}",
                    self.path.display()
                ))
                .into())
            }
        }
    }

    /// A recording that cannot be written ends the run: a restart would meet the same disk.
    fn failed(&mut self, e: std::io::Error) -> anyhow::Error {
        let what = format!("{}: cannot write: {e}", self.path.display());
        Fatal(anyhow::anyhow!(self.keep_partial(what))).into()
    }
}

/// The recording cannot be started: the run ends.
fn write_error(path: &Path, e: std::io::Error) -> anyhow::Error {
    Fatal(anyhow::anyhow!("{}: cannot write: {e}", path.display())).into()
}

impl Stage for Recorder {
    type State = Checkpointed;

    fn listeners(&self) -> Vec<Rc<InputEvents>> {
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
        if !self.text.is_empty() {
            let Some(file) = &mut self.file else {
                anyhow::bail!("samples came after the recording was complete");
            };
            if let Err(e) = file.append(self.text.as_bytes()) {
                return Err(self.failed(e));
            }
            self.text.clear();
        }
        Ok(Step::done_if(self.input.ended()))
    }

    fn finish(&mut self, ctx: &StageContext) -> anyhow::Result<()> {
        // A finished stream with a hole fails the run (the driver's rule): no session's whole
        // recording, it does not replace the user's file.
        let lost = self.input.counters().lost;
        if lost > 0 {
            let by = writers(ctx);
            let what = format!(
                "{lost} samples sent to this stage by {by} never reached it ({by} restarted and could not send them again)"
            );
            return Err(Fatal(anyhow::anyhow!(self.keep_partial(what))).into());
        }
        self.complete()
    }

    fn interrupted(&mut self, _: &StageContext) -> anyhow::Result<()> {
        if self.file.is_none() {
            return Ok(());
        }
        // Stopped by the user, a recording ends there (a live source ends no other way), its
        // holes (a device's, across a restart) flagged GAP; a run that failed leaves the
        // user's file as it was.
        if !crate::runtime::checkpoint::run_failed() {
            return self.complete();
        }
        let line = self.keep_partial("the run failed before the stream ended".into());
        tracing::warn!("{line}");
        Ok(())
    }

    fn state(&mut self) -> anyhow::Result<&Checkpointed> {
        // Every row is written as it comes: the checkpoint counts whole rows on disk.
        self.state.file = self.file.as_ref().map(|f| f.progress().clone());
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
