//! `calflow record STAGE[/PORT] --output FILE.csv [--count N]`: a running sample stream to a
//! replayable CSV, checked for gaps.
//!
//! It reads the public stream, as a tap does, so the pipeline never waits for it. What it loses
//! instead is reported hole by hole on stderr, flagged GAP in the file, and makes it exit
//! non-zero at the end: a recording that exits 0 is complete. The rows are those of the
//! `record` stage, written as it writes them (`io::streamed`): beside the output, each batch
//! in one write of whole lines (so that a recording cut short, even by SIGKILL, is a valid
//! CSV up to its last line), renamed over the output only when it exits 0; otherwise the
//! output is left as it was and the rows are kept in `NAME.partial.EXT`.

use std::path::{Path, PathBuf};

use super::discover;
use super::tap::{follow, Joint};
use crate::io::csv::Layout;
use crate::io::streamed::Streamed;
use crate::runtime::records::{Record, Sample};
use crate::stages::record::push_rows;

#[derive(clap::Args, Debug)]
pub struct RecordArgs {
    /// `STAGE` (its `samples` port) or `STAGE/PORT`: a stream of samples.
    pub stream: String,
    /// The CSV file to write, replaced only by a complete recording (the one replaced is kept
    /// as NAME.prev; an incomplete one goes to NAME.partial.csv).
    #[arg(long)]
    pub output: PathBuf,
    /// Stop after this many samples.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub count: Option<u64>,
    /// The pipeline, when several are running.
    #[arg(long)]
    pub pipeline: Option<String>,
}

pub fn run(args: &RecordArgs) -> anyhow::Result<()> {
    let node = discover::tool_node("record")?;
    let stream = discover::stream(&node, args.pipeline.as_deref(), &args.stream)?;
    if stream.type_name != Sample::TYPE_NAME {
        anyhow::bail!(
            "`{}` carries {} records; record writes only {} streams",
            stream.service,
            stream.type_name,
            Sample::TYPE_NAME
        );
    }
    let mut recording = Recording::create(&args.output, args.count.unwrap_or(u64::MAX))?;
    let followed = follow::<Sample>(&node, &stream.service, None, |batch, joint| {
        recording.take(batch, joint)
    });
    match followed {
        Ok(()) => recording.close(),
        Err(e) => Err(recording.abandon(e)),
    }
}

/// The file being written and what has been lost so far.
struct Recording {
    path: PathBuf,
    /// `None` once kept as a partial recording.
    file: Option<Streamed>,
    wanted: u64,
    written: u64,
    /// Whether the first batch has come.
    started: bool,
    /// The first batch, until the second shows whether it was stale history.
    first: Option<Vec<Sample>>,
    holes: u64,
    lost: u64,
    text: String,
}

impl Recording {
    fn create(path: &Path, count: u64) -> anyhow::Result<Self> {
        let mut recording = Self {
            path: path.to_path_buf(),
            file: Some(
                Streamed::create(path)
                    .map_err(|e| anyhow::anyhow!("{}: cannot create: {e}", path.display()))?,
            ),
            wanted: count,
            written: 0,
            started: false,
            first: None,
            holes: 0,
            lost: 0,
            text: format!("{}\n", Layout::stream().header()),
        };
        recording.write()?;
        Ok(recording)
    }

    /// Takes a batch of the stream; whether more are wanted.
    fn take(&mut self, batch: &[Sample], joint: Joint) -> anyhow::Result<bool> {
        let lost = match joint {
            Joint::Unbroken => 0,
            // The recording starts after the stale batch.
            Joint::AfterHistory => {
                self.first = None;
                0
            }
            Joint::Lost(lost) => {
                let next = batch[0].seq();
                eprintln!(
                    "record: {lost} samples lost, seq {}..={} (record too slow)",
                    next - lost,
                    next - 1
                );
                self.holes += 1;
                self.lost += lost;
                lost
            }
        };
        if !self.started {
            self.started = true;
            self.first = Some(batch.to_vec());
            return Ok(true);
        }
        if let Some(first) = self.first.take() {
            self.append(&first, 0)?;
        }
        self.append(batch, lost)?;
        Ok(self.written < self.wanted)
    }

    fn append(&mut self, batch: &[Sample], lost: u64) -> anyhow::Result<()> {
        let left = self.wanted - self.written;
        let take = usize::try_from(left).map_or(batch.len(), |n| n.min(batch.len()));
        push_rows(&mut self.text, &batch[..take], lost);
        self.written += take as u64;
        self.write()
    }

    /// Writes the rows so far in one write, so that the file only ever ends with a whole line.
    fn write(&mut self) -> anyhow::Result<()> {
        let written = match &mut self.file {
            Some(file) => file.append(self.text.as_bytes()),
            None => return Ok(()),
        };
        if let Err(e) = written {
            return Err(self.abandon(anyhow::anyhow!(
                "{}: cannot write: {e}",
                self.path.display()
            )));
        }
        self.text.clear();
        Ok(())
    }

    /// The recording is not complete: its rows go to `NAME.partial.EXT`, the output is left as
    /// it was; `error` says so in its one line.
    fn abandon(&mut self, error: anyhow::Error) -> anyhow::Error {
        let Some(file) = self.file.take() else {
            return error;
        };
        match file.keep_partial() {
            Ok(Some(partial)) => anyhow::anyhow!(
                "{}; the rows recorded are kept in {}, {} is as it was",
                crate::io::text::error_line(&error),
                partial.display(),
                self.path.display()
            ),
            Ok(None) => error,
            Err(e) => anyhow::anyhow!(
                "{}; the rows recorded could not be kept: {e}",
                crate::io::text::error_line(&error)
            ),
        }
    }

    /// Writes what is held back and fails if anything was lost; a complete recording
    /// replaces the output.
    fn close(mut self) -> anyhow::Result<()> {
        if let Some(first) = self.first.take() {
            self.append(&first, 0)?;
        }
        if self.lost > 0 {
            let lost = anyhow::anyhow!(
                "{}: {} samples lost in {} hole{} (flagged GAP in the file)",
                self.path.display(),
                self.lost,
                self.holes,
                if self.holes == 1 { "" } else { "s" }
            );
            return Err(self.abandon(lost));
        }
        if let Some(file) = self.file.take() {
            file.commit()
                .map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", self.path.display()))?;
        }
        eprintln!(
            "record: {} samples to {}, none lost",
            self.written,
            self.path.display()
        );
        Ok(())
    }
}
