//! `calflow tap STAGE[/PORT] [--count N] [--format csv|json]`: print a running stream.
//!
//! A tap reads the public stream, never the lossless edge: if it cannot keep up it loses its
//! own oldest batches (and says so on stderr), and the pipeline never waits for it.

use std::io::Write;
use std::time::Duration;

use iceoryx2::port::listener::ListenerWaitError;
use iceoryx2::prelude::*;

use super::discover;
use crate::io::fields;
use crate::runtime::port::{event, Flavour, Input};
use crate::runtime::records::Record;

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
    /// Tap a pipeline on another machine through the Zenoh endpoint of one of its hosts
    /// (`tcp/HOST:PORT`, a `listen` of its `[hosts.NAME]`; docs/hosts.md).
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh: Option<String>,
}

pub fn run(args: &TapArgs) -> anyhow::Result<()> {
    if let Some(endpoint) = &args.zenoh {
        return super::remote_tap::run(endpoint, args);
    }
    let node = discover::tool_node("tap")?;
    let stream = discover::stream(&node, args.pipeline.as_deref(), &args.stream)?;
    let Some(known) = super::known::known(&stream.type_name) else {
        anyhow::bail!(
            "`{}` carries {} records, which tap cannot print",
            stream.service,
            stream.type_name
        );
    };
    (known.tap)(&node, &stream.service, args, &mut std::io::stdout().lock())
}

/// Prints records of `service` until `--count` is reached, the stream ends, or Ctrl-C: their
/// fields as CSV (a stream of samples in the sample CSV's columns) or one JSON object a line.
pub fn tap<T: Record>(
    node: &Node<ipc::Service>,
    service: &str,
    args: &TapArgs,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let timeout = args.timeout.map(Duration::from_secs_f64);
    follow::<T>(node, service, timeout, printer(args, out)?)
}

/// Prints the header, then hands back what prints each batch (`--count`, `--format`), saying
/// whether more are wanted.
pub fn printer<'a, T: Record>(
    args: &TapArgs,
    out: &'a mut dyn Write,
) -> anyhow::Result<impl FnMut(&[T], Joint) -> anyhow::Result<bool> + 'a> {
    if args.format == Format::Csv {
        writeln!(out, "{}", fields::csv_header(&T::default().fields()))?;
    }
    let wanted = args.count.unwrap_or(u64::MAX);
    let format = args.format;
    let mut printed = 0u64;
    Ok(move |batch: &[T], joint| {
        if let Joint::Lost(lost) = joint {
            eprintln!(
                "tap: {lost} records lost before seq {} (tap too slow)",
                batch[0].seq()
            );
        }
        let take = usize::try_from(wanted - printed).map_or(batch.len(), |n| n.min(batch.len()));
        let written = batch[..take]
            .iter()
            .try_for_each(|record| match format {
                Format::Csv => writeln!(out, "{}", fields::csv_row(&record.fields())),
                Format::Json => writeln!(out, "{}", fields::json_object(&record.fields())),
            })
            .and_then(|()| out.flush());
        printed += take as u64;
        match written {
            Ok(()) => Ok(printed < wanted),
            // A closed pipe (`| head`) is a normal way to stop reading.
            Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(false),
            Err(e) => Err(e.into()),
        }
    })
}

/// How a batch of a public stream follows the one before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Joint {
    /// The first batch, or one with no hole before it.
    Unbroken,
    /// A hole right after the first batch. That batch was the stream's history, which may date
    /// from long before this reader joined (the public copy is skipped while nobody reads), so
    /// the hole is not a loss.
    AfterHistory,
    /// This many records were lost just before the batch: the reader was too slow.
    Lost(u64),
}

/// Reads the public stream `service`, handing every batch to `each`, until `each` returns
/// `Ok(false)`, the stream ends, nothing arrives for `timeout`, or Ctrl-C.
pub fn follow<T: Record>(
    node: &Node<ipc::Service>,
    service: &str,
    timeout: Option<Duration>,
    mut each: impl FnMut(&[T], Joint) -> anyhow::Result<bool>,
) -> anyhow::Result<()> {
    let input = Input::<T>::open_existing(node, service, Flavour::Public)?;
    let mut batches = 0u64;
    let mut more = Ok(true);
    // Set when the wait below takes the end marker, which `drain` then no longer sees.
    let mut end_seen = false;
    loop {
        input.drain(|batch, lost| {
            if !matches!(more, Ok(true)) {
                return;
            }
            batches += 1;
            let joint = match (lost, batches) {
                (0, _) => Joint::Unbroken,
                (_, 2) => Joint::AfterHistory,
                (lost, _) => Joint::Lost(lost),
            };
            more = each(batch, joint);
        })?;
        if !std::mem::replace(&mut more, Ok(true))? || input.ended() || end_seen {
            return Ok(());
        }
        let woke = input.listener().timed_wait(
            |activation| end_seen |= activation.id.as_value() == event::END_OF_STREAM,
            timeout.unwrap_or(Duration::from_millis(500)),
        );
        match woke {
            Ok(0) if timeout.is_some() => {
                anyhow::bail!(
                    "no data on `{service}` for {:?}",
                    timeout.unwrap_or_default()
                )
            }
            // A signal: Ctrl-C (seen below), or a stop and continue (`kill -STOP`, Ctrl-Z).
            Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
            Err(e) => anyhow::bail!("cannot wait on `{service}`: {e:?}"),
        }
        if node.wait(Duration::ZERO).is_err() {
            return Ok(());
        }
    }
}
