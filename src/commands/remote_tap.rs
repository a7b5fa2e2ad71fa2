//! `calflow tap --zenoh ENDPOINT [--pipeline P] STAGE[/PORT]`: print a stream of a pipeline
//! on another machine, through the Zenoh endpoint of one of its hosts. The host's bridge
//! offers every stream of its stages under `calflow/<pipeline>/<stage>/<port>/tap` and sends
//! it while someone subscribes (docs/hosts.md); batches are the records' bytes, their type
//! named by the attachment, so the first batch says how to print them all.

use std::io::Write;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample as ZenohSample;
use zenoh::Wait;

use super::tap::{printer, Joint, TapArgs};
use crate::pipeline::Host;
use crate::runtime::bridge::{from_bytes, record_tag, session, END};
use crate::runtime::records::Record;

/// How long one wait for a batch lasts before Ctrl-C and `--timeout` are looked at.
const WAKE: Duration = Duration::from_millis(200);

type Batches = Subscriber<FifoChannelHandler<ZenohSample>>;

pub fn run(endpoint: &str, args: &TapArgs) -> anyhow::Result<()> {
    let (stage, port) = args
        .stream
        .split_once('/')
        .unwrap_or((args.stream.as_str(), "samples"));
    let pipeline = args.pipeline.as_deref().unwrap_or("*");
    let key = format!("calflow/{pipeline}/{stage}/{port}/tap");
    let session = session(&Host {
        connect: vec![endpoint.to_string()],
        ..Host::default()
    })?;
    let batches = session
        .declare_subscriber(key.clone())
        .wait()
        .map_err(|e| anyhow::anyhow!("{key}: cannot subscribe: {e}"))?;
    let stop = Arc::new(AtomicBool::new(false));
    for signal in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(signal, Arc::clone(&stop))?;
    }
    let timeout = args.timeout.map(Duration::from_secs_f64);
    let Some(first) = next(&batches, &key, timeout, &stop)? else {
        return Ok(());
    };
    let tag = first
        .attachment()
        .map(|a| String::from_utf8_lossy(&a.to_bytes()).into_owned())
        .unwrap_or_default();
    // `TYPE/SIZE` (see `bridge::record_tag`).
    let type_name = tag.rsplit_once('/').map_or(tag.as_str(), |(name, _)| name);
    let Some(known) = super::known::known(type_name) else {
        anyhow::bail!(
            "`{}` carries `{type_name}` records, which tap cannot print",
            first.key_expr()
        );
    };
    let remote = Remote {
        key,
        batches,
        first,
        timeout,
        stop,
    };
    (known.tap_remote)(remote, args, &mut std::io::stdout().lock())
}

/// A subscription to a remote stream, with its first batch.
pub struct Remote {
    key: String,
    batches: Batches,
    first: ZenohSample,
    timeout: Option<Duration>,
    stop: Arc<AtomicBool>,
}

/// The next batch, or `None` on Ctrl-C; an error after `timeout` without one.
fn next(
    batches: &Batches,
    key: &str,
    timeout: Option<Duration>,
    stop: &AtomicBool,
) -> anyhow::Result<Option<ZenohSample>> {
    let since = Instant::now();
    while !stop.load(Ordering::Relaxed) {
        if let Some(sample) = batches
            .recv_timeout(WAKE)
            .map_err(|e| anyhow::anyhow!("{key}: {e}"))?
        {
            return Ok(Some(sample));
        }
        if let Some(limit) = timeout.filter(|&t| since.elapsed() >= t) {
            anyhow::bail!("no data on `{key}` for {limit:?}");
        }
    }
    Ok(None)
}

/// Prints the remote stream's records until `--count`, its end, or Ctrl-C.
pub fn tap_remote<T: Record>(
    remote: Remote,
    args: &TapArgs,
    out: &mut dyn Write,
) -> anyhow::Result<()> {
    let mut print = printer::<T>(args, out)?;
    let mut records: Vec<T> = Vec::new();
    let mut expected: Option<u64> = None;
    // One pipeline's stream: with no `--pipeline`, the first batch's.
    let pipeline_key = remote.first.key_expr().to_string();
    let mut sample = Some(remote.first);
    while let Some(batch) = sample.take() {
        let kind = batch.attachment().map(|a| a.to_bytes().into_owned());
        if kind.as_deref() == Some(END) {
            return Ok(());
        }
        if kind.as_deref() != Some(record_tag::<T>().as_bytes()) {
            anyhow::bail!(
                "{}: the host sends `{}`, this calflow reads `{}` (another version?)",
                remote.key,
                String::from_utf8_lossy(kind.as_deref().unwrap_or_default()),
                record_tag::<T>()
            );
        }
        if batch.key_expr().as_str() != pipeline_key {
            anyhow::bail!(
                "`{}` and `{}` both stream: name the pipeline with --pipeline",
                pipeline_key,
                batch.key_expr()
            );
        }
        from_bytes::<T>(&batch.payload().to_bytes(), &mut records).map_err(|n| {
            anyhow::anyhow!(
                "{}: {n} bytes are no whole number of {} records",
                remote.key,
                T::TYPE_NAME
            )
        })?;
        if let Some(first) = records.first() {
            let joint = match expected {
                Some(seq) if first.seq() > seq => Joint::Lost(first.seq() - seq),
                _ => Joint::Unbroken,
            };
            expected = records.last().map(|r| r.seq() + 1);
            if !print(&records, joint)? {
                return Ok(());
            }
        }
        sample = next(&remote.batches, &remote.key, remote.timeout, &remote.stop)?;
    }
    Ok(())
}
