//! `calflow tap STAGE[/PORT] [--count N] [--format csv|json]`: print a running stream.
//!
//! A tap reads the public stream, never the lossless edge: if it cannot keep up it loses its
//! own oldest batches (and says so on stderr), and the pipeline never waits for it.

use std::io::Write;
use std::time::Duration;

use iceoryx2::prelude::*;

use super::discover;
use crate::runtime::port::{Flavour, Input};
use crate::runtime::records::{CalibrationRecord, Record, Sample};
use crate::runtime::status::StageStats;

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Csv,
    Json,
}

#[derive(clap::Args, Debug)]
pub struct TapArgs {
    /// `STAGE` (its `samples` port) or `STAGE/PORT`.
    pub stream: String,
    /// Stop after this many records.
    #[arg(long)]
    pub count: Option<u64>,
    #[arg(long, value_enum, default_value_t = Format::Csv)]
    pub format: Format,
    /// The pipeline, when several are running.
    #[arg(long)]
    pub pipeline: Option<String>,
    /// Give up if nothing arrives for this many seconds (default: wait forever).
    #[arg(long)]
    pub timeout: Option<f64>,
}

pub fn run(args: &TapArgs) -> anyhow::Result<()> {
    let streams = discover::streams()?;
    let node = discover::tool_node("tap")?;
    let pipeline = discover::choose_pipeline(&node, args.pipeline.as_deref(), &streams)?;
    let (stage, port) = args
        .stream
        .split_once('/')
        .unwrap_or((args.stream.as_str(), "samples"));
    let stream = streams
        .iter()
        .find(|s| s.pipeline == pipeline && s.stage == stage && s.port == port)
        .ok_or_else(|| {
            let known: Vec<String> = streams
                .iter()
                .filter(|s| s.pipeline == pipeline && !discover::is_bookkeeping(s))
                .map(|s| format!("{}/{}", s.stage, s.port))
                .collect();
            anyhow::anyhow!(
                "pipeline `{pipeline}` has no stream `{stage}/{port}` (streams: {})",
                known.join(", ")
            )
        })?;
    let mut out = std::io::stdout().lock();
    match stream.type_name.as_str() {
        Sample::TYPE_NAME => tap::<Sample>(&node, &stream.service, args, &mut out),
        CalibrationRecord::TYPE_NAME => {
            tap::<CalibrationRecord>(&node, &stream.service, args, &mut out)
        }
        StageStats::TYPE_NAME => tap::<StageStats>(&node, &stream.service, args, &mut out),
        other => anyhow::bail!(
            "`{}` carries {other} records, which tap cannot print",
            stream.service
        ),
    }
}

fn json_of<T: Record>(record: &T) -> String {
    let header: Vec<&str> = T::csv_header().split(',').collect();
    let row = record.csv_row();
    let fields: Vec<String> = header
        .iter()
        .zip(row.split(','))
        .map(|(k, v)| {
            let value = if v.parse::<f64>().is_ok() {
                v.to_string()
            } else {
                format!("\"{v}\"")
            };
            let value = if value == "NaN" {
                "null".to_string()
            } else {
                value
            };
            format!("\"{k}\":{value}")
        })
        .collect();
    format!("{{{}}}", fields.join(","))
}

/// Prints records of `service` until `--count` is reached, the stream ends, or Ctrl-C.
pub fn tap<T: Record>(
    node: &Node<ipc::Service>,
    service: &str,
    args: &TapArgs,
    out: &mut impl Write,
) -> anyhow::Result<()> {
    let input = Input::<T>::open_existing(node, service, Flavour::Public)?;
    if args.format == Format::Csv {
        writeln!(out, "{}", T::csv_header())?;
    }
    let wanted = args.count.unwrap_or(u64::MAX);
    let mut printed = 0u64;
    let timeout = args.timeout.map(Duration::from_secs_f64);
    let mut write_error = None;
    let mut batches = 0u64;
    while printed < wanted {
        input.drain(|batch, lost| {
            batches += 1;
            // The first batch may be the stream's history, sent long before the tap joined:
            // the jump after it is not a loss.
            if lost > 0 && batches > 2 {
                eprintln!(
                    "tap: {lost} records lost before seq {} (tap too slow)",
                    batch[0].seq()
                );
            }
            for record in batch {
                if printed >= wanted || write_error.is_some() {
                    return;
                }
                let line = match args.format {
                    Format::Csv => record.csv_row(),
                    Format::Json => json_of(record),
                };
                if let Err(e) = writeln!(out, "{line}") {
                    write_error = Some(e);
                }
                printed += 1;
            }
        })?;
        if let Some(e) = write_error {
            // A closed pipe (`| head`) is a normal way to stop reading.
            if e.kind() == std::io::ErrorKind::BrokenPipe {
                return Ok(());
            }
            return Err(e.into());
        }
        out.flush()?;
        if printed >= wanted || input.ended() {
            break;
        }
        let woke = input
            .listener()
            .timed_wait(|_| {}, timeout.unwrap_or(Duration::from_millis(500)));
        match woke {
            Ok(0) if timeout.is_some() => {
                anyhow::bail!(
                    "no data on `{service}` for {:?}",
                    timeout.unwrap_or_default()
                )
            }
            Ok(_) => {}
            Err(_) => break,
        }
        if node.wait(Duration::ZERO).is_err() {
            break;
        }
    }
    Ok(())
}
