//! The bridge stage of a pipeline split across hosts (`calflow run FILE --host NAME`): it
//! carries every edge between this host and the others over Zenoh, so that the stages on
//! either side read and write their local iceoryx2 streams as if the pipeline ran on one
//! machine (docs/hosts.md).
//!
//! - An **export** reads a stream of this host's stages on its lossless edge, as any reader
//!   does, and puts each batch on the Zenoh key `calflow/<pipeline>/<stage>/<port>` with
//!   blocking congestion control: a slow network holds the writer back, as a slow reader
//!   would. It sends nothing until the other host's import has subscribed (what Zenoh sends
//!   to no subscriber is lost), and after the end of the stream it stays until that import
//!   has let go, so that nothing still queued is lost with its session.
//! - An **import** subscribes to that key once this host's readers of the stream are there,
//!   and publishes the records under their producer's name with the sequence numbers they
//!   came with: a gap anywhere upstream reaches the readers here as a gap.
//!
//! - A **tap** offers a stream of this host's stages to `calflow tap --zenoh` on any machine,
//!   under `calflow/<pipeline>/<stage>/<port>/tap`: while a remote tap subscribes, the bridge
//!   reads the public stream, as a local tap would, and puts it with congestion control
//!   `drop`, so that a slow network loses tap batches and never slows the pipeline.
//!
//! A batch is the records' bytes as they are in memory (C layout; hosts of one byte order),
//! with the record's type name as its attachment, checked on arrival; the end of a stream is
//! an empty payload with the attachment `end`.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::rc::Rc;
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, Sender};
use serde::{Deserialize, Serialize};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::CongestionControl;
use zenoh::query::{Query, Queryable};
use zenoh::Wait;

use super::checkpoint::{MAX_UNSAVED, RUN_DIR_ENV};
use super::driver::{drive, stats, Ending, LauncherView, Stage, Step};
use super::links::{self, Direction, HostReport, Link, LinkState};
use super::port::{
    batches, public_name, Flavour, Input, InputEvents, Output, OutputPort, PortCounters, Recent,
};
use super::records::{
    CalibrationRecord, MarkAck, NoiseRecord, Record, ReferenceRecord, RegressorRecord, Sample,
    SegmentRecord,
};
use super::stage::StageContext;
use super::status::{unix_time, StageStats};
use crate::pipeline::{Bridge, BridgeEdge, Host};

/// The attachment that ends a stream.
pub const END: &[u8] = b"end";
/// The attachment that ends a stream because the sending host's run was stopped (Ctrl-C):
/// the payload is the count, as [`END`]'s; the other host's stages then finish with what
/// they had, as the stages of a run on one host do when it is stopped.
const STOPPED: &[u8] = b"stopped";
/// How long a stopped bridge waits for the other host to take the end of its streams.
const STOP_LINGER: Duration = Duration::from_secs(1);
/// The attachment that starts an export's answer to a replay request: the payload is the
/// sequence number asked from and the first one the export still had (both u64, little
/// endian); the batches it sends again follow, then [`REPLAYED`].
const REPLAY: &[u8] = b"replay";
/// The attachment that ends the batches sent again.
const REPLAYED: &[u8] = b"replayed";
/// Records of a low-rate stream (segments, regressors, calibrations) an export keeps for a
/// replay: its local writers keep a history instead, in batches.
const KEPT_LOW_RATE: usize = 4096;
/// How far ahead of its position, or of a batch that waits for the save, a low-rate stream's
/// import writes its bound (see [`ImportEdge::published_below`]): a few minutes of a
/// session, one save each. A successor that must go on beyond the bound (the other host's
/// run restarted with another stream) then drops a few records past what may have been
/// published, not the whole stream; a sample stream's bound is [`MAX_UNSAVED`] ahead, what
/// a checkpoint leaves unsaved anyway.
const LOW_RATE_HEADROOM: u64 = 64;
/// How often an import asks again while no answer has come (its request may have gone
/// before the other host's export was there), and how long it waits for one.
const ASK_AGAIN: Duration = Duration::from_secs(1);
const REPLAY_WAIT: Duration = Duration::from_secs(5);
/// How long an export takes a request for what it has just sent again as the same request
/// asked again.
const ANSWERED: Duration = Duration::from_secs(2);
/// The request an import puts once it has taken the end of its stream: the export, which
/// stays until then (or [`LINGER`]), may go.
const END_TAKEN: u64 = u64::MAX;
/// How far back a restarted export reads again, of a sample stream, what it had put: what
/// was in flight when it was killed, which its local writer still keeps.
const IN_FLIGHT: u64 = 4096;
/// How often a bridge that waits on its exports' inputs looks whether an import has received
/// a batch or a tap someone reads has records: neither wakes that wait. A bridge with
/// imports alone waits for their batches instead, and one with neither looks every [`LOOK`].
const POLL: Duration = Duration::from_millis(1);
/// How long an export whose stream has ended waits for the import to let go.
const LINGER: Duration = Duration::from_secs(10);
/// How long a put blocked by a slow other host may wait before Zenoh closes the link.
const BLOCKED_PUT_LIMIT: Duration = Duration::from_secs(60);
/// Batches an import holds that the bridge has not taken yet (as Zenoh's FIFO handler).
const IMPORT_QUEUE: usize = 256;
/// How long an export waits for the other host before it says so.
const WAITING: Duration = Duration::from_secs(5);
/// How often a tap looks whether a remote tap has come or gone, and the bridge whether the
/// stages it stays for have finished.
const LOOK: Duration = Duration::from_millis(100);

pub fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    drive(ctx, Bridging::open)
}

/// The Zenoh session of a host: its own endpoints, nothing else.
pub fn session(host: &Host) -> anyhow::Result<zenoh::Session> {
    zenoh::open(zenoh_config(host)?)
        .wait()
        .map_err(|e| anyhow::anyhow!("cannot open the Zenoh session: {e}"))
}

/// The Zenoh configuration of a host (checked by `calflow run` before it starts a stage).
pub fn zenoh_config(host: &Host) -> anyhow::Result<zenoh::Config> {
    let mut config = match &host.zenoh_config {
        Some(path) => zenoh::Config::from_file(path)
            .map_err(|e| anyhow::anyhow!("{}: not a Zenoh configuration: {e}", path.display()))?,
        None => zenoh::Config::default(),
    };
    let set = |config: &mut zenoh::Config, key: &str, value: String| {
        config
            .insert_json5(key, &value)
            .map_err(|e| anyhow::anyhow!("Zenoh configuration `{key}` = {value}: {e}"))
    };
    // Listening only where the pipeline says (Zenoh's default is every interface), and no
    // multicast scouting: a host meets exactly the endpoints it is given.
    set(
        &mut config,
        "listen/endpoints",
        serde_json::to_string(&host.listen)?,
    )?;
    set(
        &mut config,
        "connect/endpoints",
        serde_json::to_string(&host.connect)?,
    )?;
    set(&mut config, "scouting/multicast/enabled", "false".into())?;
    // Open once the endpoints given are connected, not after waiting for the peers they
    // tell of: what a bridge or a tap needs arrives through them.
    set(
        &mut config,
        "open/return_conditions/connect_scouted",
        "false".into(),
    )?;
    // A blocked put waits as long as a reader on the other host is slow (Zenoh's default
    // closes the link after 5 s, and what was in flight with it); a host that is gone is
    // found by Zenoh's lease, not by this.
    set(
        &mut config,
        "transport/link/tx/queue/congestion_control/block/wait_before_close",
        BLOCKED_PUT_LIMIT.as_micros().to_string(),
    )?;
    Ok(config)
}

/// An exported stream, of whatever record type.
trait Export {
    fn listener(&self) -> Rc<InputEvents>;
    /// Puts what its input holds on Zenoh; whether it is done (ended and let go of).
    fn forward(&mut self) -> anyhow::Result<bool>;
    /// The run stops: puts what its input holds and a [`STOPPED`] end, if the other host
    /// listens.
    fn stop(&mut self) -> anyhow::Result<()>;
    /// Whether the other host's import has taken the end (or never listened).
    fn taken(&mut self) -> anyhow::Result<bool>;
    fn next_seq(&self) -> Option<u64>;
    fn counters(&self) -> PortCounters;
    fn link(&self) -> Link;
}

/// An imported stream, of whatever record type.
trait Import {
    /// Publishes what Zenoh has received; whether its stream has ended.
    fn receive(&mut self, session: &zenoh::Session) -> anyhow::Result<bool>;
    /// Where it stands, for a restarted bridge to ask from; called to save it.
    fn state(&mut self) -> ImportState;
    /// Whether its state is to be saved at once: it ended or published its first records
    /// since last asked, or it waits for a save before it publishes more (see
    /// [`ImportEdge::published_below`]).
    fn save_now(&mut self) -> bool;
    /// Whether it waits for a save before it goes on.
    fn waits_for_save(&self) -> bool;
    fn output(&self) -> &dyn OutputPort;
    fn counters(&self) -> PortCounters;
    fn link(&self) -> Link;
}

struct ExportEdge<T: Record> {
    key: String,
    /// `stage/port`, and the host whose stages read it.
    stream: String,
    peer: String,
    input: Input<T>,
    publisher: Publisher<'static>,
    /// The first record read while the other host did not subscribe, and not sent since (it
    /// is kept, and sent when the other host asks): where a restarted bridge resumes.
    unsent_from: Option<u64>,
    /// Since when the other host has not subscribed, and whether that was said.
    alone_since: Option<(Instant, bool)>,
    /// The end, once put.
    end: Option<PutEnd>,
    /// Records put on Zenoh.
    sent: u64,
    /// The last records read, put or not, for the other host to ask for (again), and its
    /// requests (the sequence number each asks from) with their subscriber.
    recent: Recent<T>,
    requests: Receiver<u64>,
    _requests: Subscriber<()>,
    /// The last request answered, and when.
    served: Option<(u64, Instant)>,
    /// The attachments of its batches, live and sent again (see [`batch_tag`]), made once.
    live_tag: String,
    again_tag: String,
}

/// An end an export has put: when, with which count, and which kind ([`END`] or [`STOPPED`]);
/// whether the import took it, and whether it subscribed when last looked (one that comes
/// back, after the link broke, is sent the end again).
struct PutEnd {
    at: Instant,
    count: u64,
    kind: &'static [u8],
    taken: bool,
    matched: bool,
}

impl<T: Record> ExportEdge<T> {
    /// Sends again what the other host asked for (from the oldest number asked), between a
    /// [`REPLAY`] and a [`REPLAYED`]; after the end, the end again. Its import may have
    /// restarted, or missed what was in flight when the link between the hosts broke. A
    /// request for what was just sent again is the same import asking again while the answer
    /// is on its way: not answered twice.
    fn serve_replays(&mut self) -> anyhow::Result<()> {
        let mut from: Option<u64> = None;
        for request in self.requests.try_iter() {
            match (request, &mut self.end) {
                (END_TAKEN, Some(end)) => end.taken = true,
                (END_TAKEN, None) => {}
                (request, _) => from = Some(from.map_or(request, |f| f.min(request))),
            }
        }
        let Some(from) = from else {
            return Ok(());
        };
        if self
            .served
            .is_some_and(|(served, at)| served == from && at.elapsed() < ANSWERED)
        {
            return Ok(());
        }
        self.served = Some((from, Instant::now()));
        if self.unsent_from.is_some_and(|unsent| from <= unsent) {
            self.unsent_from = None;
        }
        let records = self.recent.since(from);
        // What is sent again starts where this export's keeping does, or, with nothing kept
        // from there, where its next record will.
        let first = match records.first() {
            Some(record) => record.seq(),
            None => Export::next_seq(self).unwrap_or(from),
        }
        .max(from);
        if first > from {
            tracing::warn!(
                key = %self.key,
                "the other host asked for the stream again from seq {from}; this host keeps it from seq {first} only: the records before are lost (a gap)"
            );
        }
        // Every import asks when it subscribes: at the start of a run that is nothing to say.
        if !records.is_empty() {
            tracing::info!(
                key = %self.key,
                "the other host asked for the stream again from seq {from}: sending {} records from seq {first}",
                records.len()
            );
        }
        let marker = [from.to_le_bytes(), first.to_le_bytes()].concat();
        self.put(&marker, REPLAY)?;
        let again = self.again_tag.clone();
        for batch in batches(&records) {
            self.put(as_bytes(batch), again.as_bytes())?;
        }
        self.put(&[], REPLAYED)?;
        if let Some(end) = &mut self.end {
            end.at = Instant::now();
            let (count, kind) = (end.count, end.kind);
            self.put(&count.to_le_bytes(), kind)?;
        }
        Ok(())
    }

    /// Puts the end of the stream, of `kind`, with the writer's count: records it sent that
    /// never reached this input are a gap at the end of the stream on the other host too.
    fn put_end(&mut self, kind: &'static [u8]) -> anyhow::Result<()> {
        let count = self.input.next_seq().unwrap_or(0);
        self.put(&count.to_le_bytes(), kind)?;
        self.end = Some(PutEnd {
            at: Instant::now(),
            count,
            kind,
            taken: false,
            matched: true,
        });
        Ok(())
    }

    /// Reads what the input holds: each batch is put if `put` (the other host subscribes),
    /// and kept for a replay either way. The input is read even while the other host has not
    /// subscribed, since a writer gives up a reader that never reads: the other host's import
    /// asks for what it missed when it subscribes, as far as this keeps it.
    fn take_input(&mut self, put: bool) -> anyhow::Result<()> {
        let Self {
            live_tag: tag,
            input,
            publisher,
            key,
            recent,
            sent,
            unsent_from,
            ..
        } = self;
        let mut failed = None;
        input.drain(|batch, _lost| {
            if failed.is_some() {
                return;
            }
            if put {
                match put_on(publisher, key, as_bytes(batch), tag.as_bytes()) {
                    Ok(()) => *sent += batch.len() as u64,
                    Err(e) => failed = Some(e),
                }
            } else if let Some(first) = batch.first() {
                unsent_from.get_or_insert(first.seq());
            }
            recent.keep(batch);
        })?;
        failed.map_or(Ok(()), Err)
    }

    /// Whether the other host's import subscribes now.
    fn matched(&self) -> anyhow::Result<bool> {
        self.publisher
            .matching_status()
            .wait()
            .map(|m| m.matching())
            .map_err(|e| anyhow::anyhow!("{}: {e}", self.key))
    }

    fn put(&self, payload: &[u8], attachment: &[u8]) -> anyhow::Result<()> {
        put_on(&self.publisher, &self.key, payload, attachment)
    }
}

fn put_on(
    publisher: &Publisher<'static>,
    key: &str,
    payload: &[u8],
    attachment: &[u8],
) -> anyhow::Result<()> {
    publisher
        .put(payload)
        .attachment(attachment)
        .wait()
        .map_err(|e| anyhow::anyhow!("{key}: cannot send: {e}"))
}

impl<T: Record> Export for ExportEdge<T> {
    fn listener(&self) -> Rc<InputEvents> {
        self.input.listener_handle()
    }

    fn forward(&mut self) -> anyhow::Result<bool> {
        self.serve_replays()?;
        // Looked at before every send: what is put while nobody subscribes is lost (and asked
        // for again when the other host subscribes).
        let matched = self.matched()?;
        if let Some(end) = &mut self.end {
            // Stays until the import says it took the end: one that lost it (the link broke,
            // its bridge restarted) asks again, or is sent it again when it comes back.
            let back = matched && !end.matched;
            end.matched = matched;
            let done = end.taken || end.at.elapsed() > LINGER;
            if back && !done {
                put_on(
                    &self.publisher,
                    &self.key,
                    &end.count.to_le_bytes(),
                    end.kind,
                )?;
            }
            return Ok(done);
        }
        self.take_input(matched)?;
        if !matched {
            let (since, said) = self.alone_since.get_or_insert((Instant::now(), false));
            if !*said && since.elapsed() > WAITING {
                *said = true;
                tracing::warn!(
                    key = %self.key,
                    "waiting for the other host to subscribe (is its run started, with endpoints that meet this host's?)"
                );
            }
            return Ok(false);
        }
        if self.alone_since.take().is_some_and(|(_, said)| said) {
            tracing::info!(key = %self.key, "the other host subscribed");
        }
        if self.input.ended() {
            // The writer's count: records it sent that never reached this input are a gap
            // at the end of the stream on the other host too.
            self.put_end(END)?;
        }
        Ok(false)
    }

    fn stop(&mut self) -> anyhow::Result<()> {
        if self.end.is_some() || !self.matched()? {
            return Ok(());
        }
        self.serve_replays()?;
        self.take_input(true)?;
        self.put_end(STOPPED)
    }

    fn taken(&mut self) -> anyhow::Result<bool> {
        self.serve_replays()?;
        Ok(self.end.as_ref().is_none_or(|end| end.taken))
    }

    fn next_seq(&self) -> Option<u64> {
        // A sample stream resumes a little before what it read: what was put last may have
        // been lost with the bridge, and the writer here still keeps it.
        let back = match T::DELIVERY.replay {
            0 => 0,
            kept => IN_FLIGHT.min(kept as u64 / 2),
        };
        let read = self.input.next_seq().map(|next| next.saturating_sub(back));
        match (self.unsent_from, read) {
            (Some(unsent), Some(read)) => Some(unsent.min(read)),
            (unsent, read) => unsent.or(read),
        }
    }

    fn counters(&self) -> PortCounters {
        self.input.counters()
    }

    fn link(&self) -> Link {
        let state = if self.end.is_some() {
            LinkState::Ended
        } else if self.alone_since.is_some() {
            LinkState::Waiting
        } else {
            LinkState::Up
        };
        Link {
            stream: self.stream.clone(),
            direction: Direction::To,
            peer: self.peer.clone(),
            state,
            records: self.sent,
        }
    }
}

/// The attachment of a batch: the record type and its size, so that two builds whose records
/// differ do not read each other's bytes.
pub fn record_tag<T: Record>() -> String {
    format!("{}/{}", T::TYPE_NAME, std::mem::size_of::<T>())
}

/// The id of this host's run: its launcher's pid and start time (a pid alone repeats: a
/// launcher in a container is pid 1 every time).
fn run_id() -> String {
    let launcher = std::os::unix::process::parent_id();
    // The 22nd field of /proc/PID/stat, after the command's parenthesis.
    let started = std::fs::read_to_string(format!("/proc/{launcher}/stat"))
        .ok()
        .and_then(|stat| {
            let after = stat.rsplit_once(')')?.1.to_string();
            after.split_whitespace().nth(19).map(str::to_string)
        })
        .unwrap_or_default();
    format!("{launcher}.{started}")
}

/// The attachment of a batch an export puts: [`record_tag`], the id of the sending host's
/// run, and ` again` when it is sent again in answer to a request.
fn batch_tag<T: Record>(run: &str, again: bool) -> String {
    format!(
        "{} {run}{}",
        record_tag::<T>(),
        if again { " again" } else { "" }
    )
}

/// The run and whether it is sent again, of a batch's attachment; none if it is no batch of
/// the record whose [`record_tag`] is given.
fn parse_batch_tag<'a>(record_tag: &str, tag: &'a [u8]) -> Option<(&'a str, bool)> {
    let tag = std::str::from_utf8(tag).ok()?;
    let rest = tag.strip_prefix(record_tag)?.strip_prefix(' ')?;
    let (run, again) = match rest.strip_suffix(" again") {
        Some(run) => (run, true),
        None => (rest, false),
    };
    (!run.is_empty() && !run.contains(' ')).then_some((run, again))
}

/// A stream offered to remote taps, of whatever record type.
trait Tap {
    fn serve(&mut self, ctx: &StageContext) -> anyhow::Result<()>;
    /// A remote tap reads it, and it has not ended.
    fn busy(&self) -> bool;
}

struct TapEdge<T: Record> {
    key: String,
    /// The public stream here.
    service: String,
    publisher: Publisher<'static>,
    /// Reading the public stream, while a remote tap subscribes.
    input: Option<Input<T>>,
    looked_at: Option<Instant>,
    /// The stream's end was passed on.
    ended: bool,
}

impl<T: Record> Tap for TapEdge<T> {
    fn serve(&mut self, ctx: &StageContext) -> anyhow::Result<()> {
        if self.looked_at.is_none_or(|at| at.elapsed() >= LOOK) {
            self.looked_at = Some(Instant::now());
            let tapped = self
                .publisher
                .matching_status()
                .wait()
                .map_err(|e| anyhow::anyhow!("{}: {e}", self.key))?
                .matching();
            match (tapped, self.input.is_some()) {
                // The stream may not exist yet: looked for again next time.
                (true, false) => {
                    self.input =
                        Input::open_existing(ctx.node(), &self.service, Flavour::Public).ok()
                }
                (false, true) => self.input = None,
                _ => {}
            }
        }
        let Some(input) = self.input.as_ref().filter(|_| !self.ended) else {
            return Ok(());
        };
        let (publisher, key) = (&self.publisher, &self.key);
        input.drain(|batch, _lost| {
            // Dropped, not refused, when the network is slow: a tap loses, the pipeline not.
            if let Err(e) = publisher
                .put(as_bytes(batch))
                .attachment(record_tag::<T>())
                .wait()
            {
                tracing::warn!(key = %key, "tap batch not sent: {e}");
            }
        })?;
        if input.ended() {
            self.ended = true;
            let _ = publisher.put(Vec::<u8>::new()).attachment(END).wait();
        }
        Ok(())
    }

    fn busy(&self) -> bool {
        self.input.is_some() && !self.ended
    }
}

struct ImportEdge<T: Record> {
    key: String,
    replay_key: String,
    /// [`record_tag`], made once: every batch's attachment starts with it.
    record_tag: String,
    /// `stage/port`, and the host of that stage.
    stream: String,
    peer: String,
    output: Output<T>,
    /// This host's readers of the stream; the subscription waits for all of them, so that
    /// none misses the start.
    readers: usize,
    subscriber: Option<Subscriber<()>>,
    /// Where requests for a replay go, declared with the subscriber.
    requests: Option<Publisher<'static>>,
    /// What the subscriber has received, and the bridge's wake-up when it comes.
    batches: (
        Sender<zenoh::sample::Sample>,
        Receiver<zenoh::sample::Sample>,
    ),
    arrived: Sender<()>,
    ended: bool,
    /// Restarted after its stream had ended: the end, to pass on again once the readers are
    /// there.
    resumed_end: Option<u64>,
    records: Vec<T>,
    /// The number after the last record published here.
    next_seq: u64,
    /// The last record published here.
    last: Option<T>,
    /// The other host's run whose stream is published here.
    run: Option<String>,
    /// Restarted, the number below which it may have published before it crashed (its
    /// checkpoint lags): a stream that breaks there must break beyond it for the readers.
    unsaved_until: u64,
    /// The number below which every record it publishes lies, as its last checkpoint says:
    /// what its successor takes for `unsaved_until`. A live stream cannot be asked for again
    /// once the other host's run restarted, so this is written ahead: a record numbered at or
    /// beyond it waits, unhandled, until a save has moved it (a catch-up publishes tens of
    /// thousands of records at once, and a stream may jump ahead at a gap).
    published_below: u64,
    /// A save is due before what waits can be published: the bound it needs.
    wanted_bound: Option<u64>,
    /// The run the last save named. Before its first record of any run is published, a save
    /// names that run (written ahead, as the bound): a successor then knows whose records its
    /// readers may have, and takes another run's stream for a restarted one.
    named_run: Option<String>,
    /// A save is due that names this run, before its first records can be published.
    wanted_run: Option<String>,
    /// A batch that waits for that save, taken first in the next receive.
    waiting: Option<zenoh::sample::Sample>,
    /// Its checkpoint is saved at the next look: the import ended, or published its first
    /// records (a successor then asks for the stream from there, not from the start).
    save_soon: bool,
    /// A restarted run on the other host, while it has not caught up.
    restart: Option<Restart>,
    catch_up: CatchUp<T>,
}

/// Where an import stands, for its restarted successor.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
struct ImportState {
    next_seq: u64,
    run: Option<String>,
    ended: bool,
    /// The last record published, as its bytes: a restarted import can then tell the same
    /// stream again from another.
    #[serde(default)]
    last: Option<Vec<u8>>,
    /// Every record published until the next save is numbered below this (see
    /// [`ImportEdge::published_below`]).
    published_below: u64,
}

/// The end of a stream as it came: the writer's count, and whether the other host's run was
/// stopped ([`STOPPED`]) rather than its stream ended.
#[derive(Debug, Clone, Copy)]
struct EndOf {
    count: u64,
    stopped: bool,
}

/// An import's replay from the other host's export, which sends again what the import asks
/// for: all it had missed when it (re)subscribes, the hole when records are lost on the way.
/// While the answer has not come, what arrives live is held, and published after the answer
/// (less what the answer brought).
struct CatchUp<T: Record> {
    asked: Option<Asked>,
    /// What arrived live while asking, batch by batch with the run that sent it; how many
    /// records, since when; and the end, if it came.
    held: Vec<(String, Vec<T>)>,
    held_records: usize,
    held_since: Option<Instant>,
    held_end: Option<EndOf>,
}

struct Asked {
    from: u64,
    /// When the request was first put, and last (none yet: at the next look).
    sent: Option<(Instant, Instant)>,
    /// Its answer has begun (a [`REPLAY`] from no later than asked), and when the last of it
    /// came: an answer that stops coming (the link broke) is asked for again.
    answered: Option<Instant>,
}

impl<T: Record> CatchUp<T> {
    fn asking(from: u64) -> Self {
        let mut catch_up = Self {
            asked: None,
            held: Vec::new(),
            held_records: 0,
            held_since: None,
            held_end: None,
        };
        catch_up.ask_from(from);
        catch_up
    }

    fn ask_from(&mut self, from: u64) {
        self.asked = Some(Asked {
            from,
            sent: None,
            answered: None,
        });
    }

    fn hold(&mut self, run: &str, records: Vec<T>) {
        self.held_since.get_or_insert_with(Instant::now);
        self.held_records += records.len();
        self.held.push((run.to_string(), records));
    }

    fn hold_end(&mut self, end: EndOf) {
        self.held_since.get_or_insert_with(Instant::now);
        self.held_end = Some(end);
    }

    /// The highest number among the records held.
    fn held_last(&self) -> Option<u64> {
        let last = |records: &[T]| records.iter().map(Record::seq).max();
        self.held
            .iter()
            .filter_map(|(_, records)| last(records))
            .max()
    }

    /// Most records held while waiting: what the export keeps, no more.
    fn hold_limit() -> usize {
        T::DELIVERY.replay.max(KEPT_LOW_RATE)
    }
}

impl<T: Record> ImportEdge<T> {
    /// Whether records of `run` numbered up to `last` may be published before the next save
    /// (see [`ImportEdge::published_below`] and [`ImportEdge::named_run`]); if not, that
    /// save is asked for.
    fn may_publish(&mut self, run: Option<&str>, last: Option<u64>) -> bool {
        let unnamed = self.run.is_none() && run.is_some() && self.named_run.as_deref() != run;
        if unnamed {
            self.wanted_run = run.map(str::to_string);
        }
        match last {
            Some(last) if last >= self.published_below => {
                self.wanted_bound = Some(last + 1);
                false
            }
            _ => !unnamed,
        }
    }

    /// How far ahead of its position the bound is saved: one save for that many records.
    fn headroom() -> u64 {
        match T::DELIVERY.replay as u64 >= MAX_UNSAVED {
            true => MAX_UNSAVED,
            false => LOW_RATE_HEADROOM,
        }
    }

    /// [`ImportEdge::may_publish`] for what the catch-up holds.
    fn may_publish_held(&mut self) -> bool {
        let run = self.catch_up.held.first().map(|(run, _)| run.clone());
        let last = self.catch_up.held_last();
        self.may_publish(run.as_deref(), last)
    }

    /// Puts the request, again every [`ASK_AGAIN`] while no answer has begun (a request put
    /// before the export's subscription reached this host is lost), and from where it stands
    /// when an answer stops coming. It waits while the export is away (it may come back, or
    /// its run start again); [`REPLAY_WAIT`] after the last sign of the answer, or once it
    /// holds what the export would keep, it goes on with what it holds: a hole then reaches
    /// the readers here as a gap. Whether the stream ended.
    fn ask(&mut self) -> anyhow::Result<bool> {
        let (Some(requests), Some(asked)) = (&self.requests, &mut self.catch_up.asked) else {
            return Ok(false);
        };
        let heard = requests
            .matching_status()
            .wait()
            .map_err(|e| anyhow::anyhow!("{}: {e}", self.replay_key))?
            .matching();
        let since = [
            self.catch_up.held_since,
            asked.sent.map(|(first, _)| first),
            asked.answered,
        ]
        .into_iter()
        .flatten()
        .max();
        let too_many = self.catch_up.held_records > CatchUp::<T>::hold_limit();
        if too_many || (heard && since.is_some_and(|at| at.elapsed() > REPLAY_WAIT)) {
            let from = asked.from;
            if !self.may_publish_held() {
                return Ok(false);
            }
            if self.catch_up.held_records > 0 || self.catch_up.held_end.is_some() {
                tracing::warn!(
                    key = %self.key,
                    "the other host did not send the stream again from seq {from}: what it had sent from there and did not arrive is lost (a gap)"
                );
            }
            return self.caught_up();
        }
        if asked.answered.is_some_and(|at| at.elapsed() >= ASK_AGAIN) {
            // The answer stopped before its end: the rest is asked for.
            *asked = Asked {
                from: self.next_seq,
                sent: None,
                answered: None,
            };
        }
        if asked.answered.is_none()
            && asked
                .sent
                .is_none_or(|(_, last)| last.elapsed() >= ASK_AGAIN)
        {
            let now = Instant::now();
            asked.sent = Some((asked.sent.map_or(now, |(first, _)| first), now));
            requests
                .put(asked.from.to_le_bytes())
                .wait()
                .map_err(|e| anyhow::anyhow!("{}: cannot ask: {e}", self.replay_key))?;
        }
        Ok(false)
    }

    /// The export's [`REPLAY`]: the answer to this import's request if it sends from no
    /// later than asked (an earlier one's may come first, and is taken as it comes). What
    /// the export no longer had is a gap, said here.
    fn replay_starts(&mut self, payload: &[u8]) {
        let number = |k: usize| {
            payload
                .get(8 * k..8 * k + 8)
                .and_then(|b| <[u8; 8]>::try_from(b).ok())
                .map(u64::from_le_bytes)
        };
        let (Some(from), Some(first)) = (number(0), number(1)) else {
            return;
        };
        let Some(asked) = self
            .catch_up
            .asked
            .as_mut()
            .filter(|a| a.answered.is_none() && from <= a.from)
        else {
            return;
        };
        asked.answered = Some(Instant::now());
        if first > asked.from {
            tracing::warn!(
                key = %self.key,
                "the other host no longer had the records from seq {} to {}: they are lost (a gap)",
                asked.from,
                first - 1
            );
        } else if from > 0 {
            tracing::info!(key = %self.key, "the other host sends the stream again from seq {from}");
        }
    }

    /// The request answered, or given up: publishes what was held (less what the answer
    /// brought), then the end, if it came meanwhile. Whether the stream ended.
    fn caught_up(&mut self) -> anyhow::Result<bool> {
        let catch_up = &mut self.catch_up;
        catch_up.asked = None;
        catch_up.held_since = None;
        catch_up.held_records = 0;
        let held = std::mem::take(&mut catch_up.held);
        let end = catch_up.held_end.take();
        for (run, records) in held {
            self.publish(&run, records)?;
        }
        match end {
            Some(end) => {
                self.end(end);
                Ok(true)
            }
            None => Ok(false),
        }
    }

    /// A batch that came live: held while a replay is awaited; a hole before it in the
    /// numbering of the run published here is asked for (and the batch held). Whether it is
    /// to be published now (else it was held).
    fn admit_live(&mut self, run: &str, records: Vec<T>) -> Option<Vec<T>> {
        if self.catch_up.asked.is_some() {
            self.catch_up.hold(run, records);
            return None;
        }
        let first = records.first()?.seq();
        let new_run = self.run.as_deref().is_some_and(|r| r != run)
            && self.restart.as_ref().is_none_or(|r| r.run != run)
            && self.next_seq > 0;
        if new_run {
            // What it sent before this batch may not have reached this host (its export
            // keeps what it read before it saw this import): asked for from the record that
            // tells whether it is the same stream again.
            self.catch_up.ask_from(self.next_seq - 1);
            self.catch_up.hold(run, records);
            return None;
        }
        let hole =
            self.run.as_deref() == Some(run) && self.restart.is_none() && first > self.next_seq;
        if !hole {
            return Some(records);
        }
        tracing::warn!(
            key = %self.key,
            "records from seq {} to {} did not arrive: asking the other host for them again",
            self.next_seq,
            first - 1
        );
        self.catch_up.ask_from(self.next_seq);
        self.catch_up.hold(run, records);
        None
    }

    /// An end that came: held while a replay is awaited, or when records before it did not
    /// arrive (they are asked for first). Whether the stream ended.
    fn admit_end(&mut self, end: EndOf) -> bool {
        if self.catch_up.asked.is_none() && end.count > self.next_seq && self.restart.is_none() {
            tracing::warn!(
                key = %self.key,
                "records from seq {} to {} did not arrive before the end: asking the other host for them again",
                self.next_seq,
                end.count - 1
            );
            self.catch_up.ask_from(self.next_seq);
        }
        if self.catch_up.asked.is_some() {
            self.catch_up.hold_end(end);
            return false;
        }
        self.end(end);
        true
    }

    /// Publishes a batch of `run`, less the records numbered below those already published:
    /// sent again in a replay, or by a restarted run on the other host, which numbers its
    /// stream from 0 again (the readers here would take them for records they already had).
    /// A batch of a run other than the one published here is such a restart, said with what
    /// it cost. When the restarted run catches up, its record numbered like the last one
    /// published here tells whether it sends the same stream again (the simulator, from its
    /// seed) or another (a live sensor): then the first new record is dropped too, so that
    /// the readers here see a gap where the stream breaks, and no motion is integrated across
    /// it. A break in the numbering starts a batch of its own, so that readers see the gap.
    fn publish(&mut self, run: &str, mut records: Vec<T>) -> anyhow::Result<()> {
        let Some(first) = records.first().map(Record::seq) else {
            return Ok(());
        };
        let next = self.next_seq;
        let restarting = self.restart.as_ref().is_some_and(|r| r.run == run);
        let published = self.run.as_deref() == Some(run);
        if !restarting && !published {
            // A successor whose predecessor's last save named a run but no record yet may
            // have published that run's first records, up to its bound: with no record to
            // compare, the new stream cannot be told for the same, and goes on beyond it.
            let had = match next {
                0 => self.unsaved_until,
                _ => next,
            };
            if self.run.is_some() && had > 0 {
                let dropped = match next {
                    0 => format!("its records numbered up to {had} are dropped, this host may have had records of those numbers"),
                    _ => format!("its records numbered below {next} are dropped, this host had records of those numbers"),
                };
                tracing::warn!(
                    key = %self.key,
                    "the other host's stream started again (its run restarted; its first batch here is seq {first}): {dropped}"
                );
                self.restart = Some(Restart {
                    run: run.to_string(),
                    ..Restart::default()
                });
            } else {
                self.run = Some(run.to_string());
                self.save_soon = true;
            }
        }
        match &mut self.restart {
            Some(restart) if restart.run == run => {
                // Told for the same stream again only by what this host knows it published:
                // below its bound a predecessor may have published another run after its last
                // save (a run switch is not written ahead), after which the old stream would
                // follow without a gap.
                let known = next > self.unsaved_until;
                if let Some(again) = records.iter().find(|r| r.seq() + 1 == next) {
                    restart.same = known
                        && self
                            .last
                            .is_some_and(|last| as_bytes(&[last]) == as_bytes(&[*again]));
                }
                let before = records.len();
                records.retain(|r| r.seq() >= next);
                restart.dropped += (before - records.len()) as u64;
                if !records.is_empty() {
                    let restart = self.restart.take().expect("a restart is under way");
                    let mut dropped = restart.dropped;
                    if !restart.same {
                        // Beyond whatever may have reached the readers here before this
                        // import was restarted, else they would take the rest as the old
                        // stream's.
                        let beyond = next.max(self.unsaved_until) + 1;
                        let kept = records.len();
                        records.retain(|r| r.seq() >= beyond);
                        dropped += (kept - records.len()) as u64;
                    }
                    tracing::warn!(
                        key = %self.key,
                        "the other host's restarted stream caught up at seq {next}: {dropped} of its records were dropped{}",
                        if restart.same { ", the same as this host had" } else { "; it is not the stream this host had, so it goes on after a gap" }
                    );
                    self.run = Some(restart.run);
                    if records.is_empty() {
                        // Dropped to the gap: the next batch of the run goes on from here.
                        self.next_seq = next.max(self.unsaved_until) + 1;
                        return Ok(());
                    }
                }
            }
            _ => records.retain(|r| r.seq() >= next),
        }
        let Some(last) = records.last().copied() else {
            return Ok(());
        };
        self.next_seq = last.seq() + 1;
        self.last = Some(last);
        for batch in batches(&records) {
            self.output.send_numbered(batch)?;
        }
        Ok(())
    }

    /// The end of the stream, with the writer's count of records: what it sent and never came
    /// is a gap at the end here too, and so is a restarted run that ends before it caught up
    /// (the stream broke). Letting go tells the other host's export that the end has arrived.
    fn end(&mut self, end: EndOf) {
        if end.stopped {
            tracing::warn!(
                key = %self.key,
                "the other host's run was stopped: the stream ends here, and the stages here finish with what they had"
            );
        } else {
            tracing::info!(key = %self.key, "the stream ended on the other host");
        }
        let mut count = end.count;
        if self.restart.take().is_some() {
            tracing::warn!(
                key = %self.key,
                "the other host's restarted stream ended before it caught up: the stream is cut there (a gap)"
            );
            count = count.max(self.next_seq + 1);
        }
        if count > self.next_seq {
            self.output.resume_at(count);
            self.next_seq = count;
        }
        self.ended = true;
        self.save_soon = true;
        self.output.end();
        if let Some(requests) = self.requests.take() {
            // Best effort: an export that does not hear it goes after a while.
            let _ = requests.put(END_TAKEN.to_le_bytes()).wait();
        }
        self.subscriber = None;
    }

    fn subscribe(&mut self, session: &zenoh::Session) -> anyhow::Result<()> {
        let (batches, arrived) = (self.batches.0.clone(), self.arrived.clone());
        let subscriber = session
            .declare_subscriber(self.key.clone())
            .callback(move |sample| {
                // Blocks Zenoh's receiving while the bridge is behind, as its own FIFO
                // handler would; then wakes the bridge if it waits.
                if batches.send(sample).is_ok() {
                    let _ = arrived.try_send(());
                }
            })
            .wait()
            .map_err(|e| anyhow::anyhow!("{}: cannot subscribe: {e}", self.key))?;
        let requests = session
            .declare_publisher(self.replay_key.clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("{}: cannot publish: {e}", self.replay_key))?;
        self.subscriber = Some(subscriber);
        self.requests = Some(requests);
        Ok(())
    }
}

/// A restarted run on the other host, until it has caught up.
#[derive(Default)]
struct Restart {
    /// The restarted run.
    run: String,
    /// Its records dropped so far.
    dropped: u64,
    /// Its record numbered like the last one published here was that record.
    same: bool,
}

/// The count an end carries (0 if it carries none).
fn end_count(payload: &[u8]) -> u64 {
    <[u8; 8]>::try_from(payload)
        .map(u64::from_le_bytes)
        .unwrap_or(0)
}

impl<T: Record> Import for ImportEdge<T> {
    fn receive(&mut self, session: &zenoh::Session) -> anyhow::Result<bool> {
        if self.ended {
            return Ok(true);
        }
        if let Some(count) = self.resumed_end.take() {
            // Its readers may have finished already: the end is passed on whether or not
            // they are there.
            self.end(EndOf {
                count,
                stopped: false,
            });
            return Ok(true);
        }
        if self.subscriber.is_none() {
            if self.output.readers() < self.readers {
                return Ok(false);
            }
            self.subscribe(session)?;
        }
        while let Some(sample) = self
            .waiting
            .take()
            .or_else(|| self.batches.1.try_recv().ok())
        {
            let kind = sample.attachment().map(|a| a.to_bytes().into_owned());
            let payload = sample.payload().to_bytes();
            let kind = kind.as_deref().unwrap_or_default();
            match kind {
                END | STOPPED => {
                    let end = EndOf {
                        count: end_count(&payload),
                        stopped: kind == STOPPED,
                    };
                    if self.admit_end(end) {
                        return Ok(true);
                    }
                }
                REPLAY => self.replay_starts(&payload),
                REPLAYED
                    if self
                        .catch_up
                        .asked
                        .as_ref()
                        .is_some_and(|a| a.answered.is_some()) =>
                {
                    if !self.may_publish_held() {
                        self.waiting = Some(sample);
                        return Ok(false);
                    }
                    if self.caught_up()? {
                        return Ok(true);
                    }
                }
                REPLAYED => {}
                tag => {
                    let (run, again) = parse_batch_tag(&self.record_tag, tag).ok_or_else(|| {
                        anyhow::anyhow!(
                            "{}: the other host sends `{}`, this host expects `{}` (do both hosts run the same calflow and the same pipeline file?)",
                            self.key,
                            String::from_utf8_lossy(tag),
                            self.record_tag
                        )
                    })?;
                    from_bytes(&payload, &mut self.records).map_err(|n| {
                        anyhow::anyhow!(
                            "{}: a batch of {n} bytes is no whole number of {} records",
                            self.key,
                            T::TYPE_NAME
                        )
                    })?;
                    let records = std::mem::take(&mut self.records);
                    // What is sent again is published at once, in order; what it holds is
                    // dropped as had.
                    let admitted = match again {
                        true => {
                            if let Some(asked) = &mut self.catch_up.asked {
                                asked.answered = asked.answered.map(|_| Instant::now());
                            }
                            Some(records)
                        }
                        false => self.admit_live(run, records),
                    };
                    if let Some(records) = admitted {
                        if !self.may_publish(Some(run), records.iter().map(Record::seq).max()) {
                            // Taken again after the save; admitting it changed nothing
                            // (what is held waits for its own check when published).
                            self.waiting = Some(sample);
                            return Ok(false);
                        }
                        self.publish(run, records)?;
                    }
                }
            }
        }
        // After what has arrived: an answer waiting there is no reason to give up.
        self.ask()
    }

    fn state(&mut self) -> ImportState {
        // Being saved: up to here may be published before the next save, and what waits for
        // this save then can be.
        let wanted = self.wanted_bound.take().unwrap_or(0);
        // Never lowered: a predecessor may have published up to the bound it saved.
        self.published_below = self
            .published_below
            .max(self.next_seq.max(wanted) + Self::headroom());
        // Not yet publishing any run: the one about to be published, if any.
        self.named_run = self.run.clone().or(self.wanted_run.take());
        ImportState {
            next_seq: self.next_seq,
            run: self.named_run.clone(),
            ended: self.ended,
            last: self.last.map(|last| as_bytes(&[last]).to_vec()),
            published_below: self.published_below,
        }
    }

    fn save_now(&mut self) -> bool {
        std::mem::take(&mut self.save_soon) || self.waits_for_save()
    }

    fn waits_for_save(&self) -> bool {
        self.wanted_bound.is_some() || self.wanted_run.is_some()
    }

    fn output(&self) -> &dyn OutputPort {
        &self.output
    }

    fn counters(&self) -> PortCounters {
        self.output.counters()
    }

    fn link(&self) -> Link {
        let state = if self.ended {
            LinkState::Ended
        } else if self.restart.is_some() {
            LinkState::Restarted
        } else if self.last.is_none() {
            LinkState::Waiting
        } else if self.catch_up.asked.is_some() {
            LinkState::Replaying
        } else {
            LinkState::Up
        };
        Link {
            stream: self.stream.clone(),
            direction: Direction::From,
            peer: self.peer.clone(),
            state,
            records: self.output.counters().records,
        }
    }
}

/// The records of a batch as bytes, as they cross between hosts.
pub fn as_bytes<T: Record>(records: &[T]) -> &[u8] {
    // SAFETY: records are `#[repr(C)]` plain data, read as bytes for as long as they live.
    unsafe { std::slice::from_raw_parts(records.as_ptr().cast(), std::mem::size_of_val(records)) }
}

/// Records from bytes made by [`as_bytes`] (of any alignment); the byte count if it is no
/// whole number of records.
pub fn from_bytes<T: Record>(bytes: &[u8], out: &mut Vec<T>) -> Result<(), usize> {
    let size = std::mem::size_of::<T>();
    if !bytes.len().is_multiple_of(size) {
        return Err(bytes.len());
    }
    out.clear();
    out.extend(bytes.chunks_exact(size).map(|chunk| {
        // SAFETY: `chunk` holds the bytes of one record of this type, whose fields are all
        // plain numbers (any bit pattern is a value); read unaligned.
        unsafe { std::ptr::read_unaligned(chunk.as_ptr().cast::<T>()) }
    }));
    Ok(())
}

/// Opens an export from where a restarted bridge left off.
type OpenExport =
    fn(&StageContext, &zenoh::Session, &BridgeEdge, Option<u64>) -> anyhow::Result<Box<dyn Export>>;
type OpenImport = fn(
    &StageContext,
    &BridgeEdge,
    &Sender<()>,
    Option<ImportState>,
) -> anyhow::Result<Box<dyn Import>>;
type OpenTap = fn(&StageContext, &zenoh::Session, &BridgeEdge) -> anyhow::Result<Box<dyn Tap>>;

/// How an edge of each record type is opened: one table, as for the tools.
struct EdgeKind {
    record: &'static str,
    export: OpenExport,
    import: OpenImport,
    tap: OpenTap,
}

const fn edge_kind<T: Record>() -> EdgeKind {
    EdgeKind {
        record: T::TYPE_NAME,
        export: open_export::<T>,
        import: open_import::<T>,
        tap: open_tap::<T>,
    }
}

static EDGE_KINDS: [EdgeKind; 7] = [
    edge_kind::<Sample>(),
    edge_kind::<SegmentRecord>(),
    edge_kind::<RegressorRecord>(),
    edge_kind::<CalibrationRecord>(),
    edge_kind::<ReferenceRecord>(),
    edge_kind::<MarkAck>(),
    edge_kind::<NoiseRecord>(),
];

fn edge_kind_of(edge: &BridgeEdge) -> anyhow::Result<&'static EdgeKind> {
    EDGE_KINDS
        .iter()
        .find(|k| k.record == edge.record)
        .ok_or_else(|| {
            anyhow::anyhow!(
                "`{}/{}` carries {} records, which cannot cross between hosts",
                edge.stage,
                edge.port,
                edge.record
            )
        })
}

fn open_export<T: Record>(
    ctx: &StageContext,
    session: &zenoh::Session,
    edge: &BridgeEdge,
    from: Option<u64>,
) -> anyhow::Result<Box<dyn Export>> {
    let key = edge.key(&ctx.spec().pipeline);
    let input = ctx.input::<T>(&edge.input_port())?;
    input.resume(ctx.node(), from)?;
    let publisher = session
        .declare_publisher(key.clone())
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("{key}: cannot publish: {e}"))?;
    // A restarted run on this host is told from this one by the other host, whatever its
    // numbers.
    let run = run_id();
    let (ask, requests) = crossbeam_channel::bounded(16);
    let replay_key = edge.replay_key(&ctx.spec().pipeline);
    let requests_subscriber = session
        .declare_subscriber(replay_key.clone())
        .callback(move |request| {
            // A request that is no sequence number is no request; one that finds the queue
            // full is asked again.
            if let Ok(from) = <[u8; 8]>::try_from(request.payload().to_bytes().as_ref()) {
                let _ = ask.try_send(u64::from_le_bytes(from));
            }
        })
        .wait()
        .map_err(|e| anyhow::anyhow!("{replay_key}: cannot subscribe: {e}"))?;
    Ok(Box::new(ExportEdge {
        key,
        stream: format!("{}/{}", edge.stage, edge.port),
        peer: edge.peer.clone(),
        input,
        publisher,
        unsent_from: None,
        alone_since: None,
        end: None,
        sent: 0,
        recent: Recent::with_capacity(T::DELIVERY.replay.max(KEPT_LOW_RATE)),
        requests,
        _requests: requests_subscriber,
        served: None,
        live_tag: batch_tag::<T>(&run, false),
        again_tag: batch_tag::<T>(&run, true),
    }))
}

fn open_tap<T: Record>(
    ctx: &StageContext,
    session: &zenoh::Session,
    edge: &BridgeEdge,
) -> anyhow::Result<Box<dyn Tap>> {
    let key = edge.tap_key(&ctx.spec().pipeline);
    let publisher = session
        .declare_publisher(key.clone())
        .congestion_control(CongestionControl::Drop)
        .wait()
        .map_err(|e| anyhow::anyhow!("{key}: cannot publish: {e}"))?;
    Ok(Box::new(TapEdge::<T> {
        key,
        service: public_name(&ctx.spec().pipeline, &edge.stage, &edge.port),
        publisher,
        input: None,
        looked_at: None,
        ended: false,
    }))
}

fn open_import<T: Record>(
    ctx: &StageContext,
    edge: &BridgeEdge,
    arrived: &Sender<()>,
    resumed: Option<ImportState>,
) -> anyhow::Result<Box<dyn Import>> {
    let pipeline = &ctx.spec().pipeline;
    let output = Output::<T>::open(ctx.node(), pipeline, &edge.stage, &edge.port)?;
    Ok(Box::new(ImportEdge::new(
        output, edge, pipeline, arrived, resumed,
    )))
}

impl<T: Record> ImportEdge<T> {
    /// The import of `edge` into `output`, from where its checkpoint `resumed` left off.
    fn new(
        mut output: Output<T>,
        edge: &BridgeEdge,
        pipeline: &str,
        arrived: &Sender<()>,
        resumed: Option<ImportState>,
    ) -> Self {
        // What it published after its last checkpoint is not known: below this.
        let unsaved_until = resumed.as_ref().map_or(0, |r| r.published_below);
        let resumed = resumed.unwrap_or_default();
        output.resume_at(resumed.next_seq);
        let mut last = Vec::new();
        let last = match &resumed.last {
            Some(bytes) => from_bytes::<T>(bytes, &mut last)
                .ok()
                .and_then(|()| last.first().copied()),
            None => None,
        };
        ImportEdge {
            key: edge.key(pipeline),
            replay_key: edge.replay_key(pipeline),
            record_tag: record_tag::<T>(),
            stream: format!("{}/{}", edge.stage, edge.port),
            peer: edge.peer.clone(),
            output,
            readers: edge.readers,
            subscriber: None,
            requests: None,
            batches: crossbeam_channel::bounded(IMPORT_QUEUE),
            arrived: arrived.clone(),
            ended: false,
            resumed_end: resumed.ended.then_some(resumed.next_seq),
            records: Vec::new(),
            next_seq: resumed.next_seq,
            last,
            unsaved_until,
            // Nothing is published before the first save but what the last one allowed.
            published_below: resumed.published_below,
            wanted_bound: None,
            named_run: resumed.run.clone(),
            wanted_run: None,
            waiting: None,
            save_soon: false,
            run: resumed.run,
            restart: None,
            // Whatever this host missed: all of the stream, or, restarted, the rest from where
            // its checkpoint left off.
            catch_up: CatchUp::asking(resumed.next_seq),
        }
    }
}

/// Where each stream stands, for a restarted bridge to ask for the rest: an exported one of
/// its writer here, an imported one of the other host's export.
#[derive(Default, Serialize, Deserialize)]
struct Checkpointed {
    exports_next: BTreeMap<String, u64>,
    // absent from the checkpoints of bridges that did not save it: all is asked for again
    #[serde(default)]
    imports: BTreeMap<String, ImportState>,
}

struct Bridging {
    host: String,
    exports: Vec<(String, Box<dyn Export>)>,
    imports: Vec<(String, Box<dyn Import>)>,
    /// Signalled when an import's subscriber has received a batch.
    arrived: Receiver<()>,
    taps: Vec<Box<dyn Tap>>,
    /// The stages here it stays for (see [`Bridge::stays_for`]), and when it last looked.
    stays_for: Vec<String>,
    launcher: LauncherView,
    looked_at: Instant,
    state: Checkpointed,
    /// Answers `calflow list --zenoh` with [`Bridging::report`], under its own key: replies
    /// under the query's (a wildcard) would be taken for one and the same.
    queryable: Queryable<FifoChannelHandler<Query>>,
    report_key: String,
    /// The links as last written into the run directory (none without one), and when.
    reported: Vec<Link>,
    reported_at: Option<Instant>,
    report_failed: bool,
    run_dir: Option<PathBuf>,
    /// Last, so that it closes after the imports, whose receivers its callbacks may block on.
    session: zenoh::Session,
}

impl Bridging {
    fn open(ctx: &StageContext, resumed: Option<Checkpointed>) -> anyhow::Result<Self> {
        let bridge: Bridge = ctx
            .spec()
            .config
            .clone()
            .try_into()
            .map_err(|e| anyhow::anyhow!("not a bridge's keys: {e}"))?;
        let session = session(&bridge.zenoh)?;
        let resumed = resumed.unwrap_or_default();
        let mut exports = Vec::new();
        for edge in &bridge.exports {
            let port = edge.input_port();
            let from = resumed.exports_next.get(&port).copied();
            exports.push((
                port,
                (edge_kind_of(edge)?.export)(ctx, &session, edge, from)?,
            ));
        }
        let arrived = crossbeam_channel::bounded(1);
        let imports = bridge
            .imports
            .iter()
            .map(|edge| {
                let from = resumed.imports.get(&edge.input_port()).cloned();
                Ok((
                    edge.input_port(),
                    (edge_kind_of(edge)?.import)(ctx, edge, &arrived.0, from)?,
                ))
            })
            .collect::<anyhow::Result<_>>()?;
        let taps = bridge
            .taps
            .iter()
            .map(|edge| (edge_kind_of(edge)?.tap)(ctx, &session, edge))
            .collect::<anyhow::Result<_>>()?;
        let key = links::key(&ctx.spec().pipeline, &bridge.host);
        let queryable = session
            .declare_queryable(key.clone())
            .wait()
            .map_err(|e| anyhow::anyhow!("{key}: cannot answer queries: {e}"))?;
        Ok(Self {
            session,
            host: bridge.host,
            exports,
            imports,
            arrived: arrived.1,
            taps,
            stays_for: bridge.stays_for,
            launcher: LauncherView::open(ctx),
            looked_at: Instant::now(),
            state: Checkpointed::default(),
            queryable,
            report_key: key,
            reported: Vec::new(),
            reported_at: None,
            report_failed: false,
            run_dir: std::env::var_os(RUN_DIR_ENV).map(PathBuf::from),
        })
    }

    /// This host's stages and links, as JSON, and the links alone (to tell a change).
    fn report(&self, ctx: &StageContext) -> (Vec<u8>, Vec<Link>) {
        let status = self.launcher.latest();
        let report = HostReport {
            pipeline: ctx.spec().pipeline.clone(),
            host: self.host.clone(),
            launcher_pid: status.map_or(0, |s| s.launcher_pid),
            bridge_pid: std::process::id(),
            written_at: unix_time(),
            stages: status.map(HostReport::stages_of).unwrap_or_default(),
            links: (self.exports.iter().map(|(_, e)| e.link()))
                .chain(self.imports.iter().map(|(_, i)| i.link()))
                .collect(),
        };
        let json = serde_json::to_vec(&report).expect("a report serialises");
        (json, report.links)
    }

    /// Answers the queries that have come, and writes the report into the run directory
    /// when it has changed, and every [`links::REWRITE`] seconds so that a stale one shows.
    /// The report is for people: a failure to write it is said once, and the bridge goes on.
    fn tell(&mut self, ctx: &StageContext, looked: bool) {
        let mut report = None;
        while let Ok(Some(query)) = self.queryable.try_recv() {
            let (json, _) = report.get_or_insert_with(|| self.report(ctx));
            // A reply to a query already given up is nothing to stop for.
            let _ = query.reply(self.report_key.clone(), json.clone()).wait();
        }
        let Some(dir) = self.run_dir.as_ref().filter(|_| looked) else {
            return;
        };
        let (json, links) = report.unwrap_or_else(|| self.report(ctx));
        let due = self
            .reported_at
            .is_none_or(|at| at.elapsed().as_secs_f64() >= links::REWRITE);
        if links == self.reported && !due {
            return;
        }
        match links::save(dir, &json) {
            Ok(()) => {
                (self.reported, self.reported_at) = (links, Some(Instant::now()));
            }
            Err(e) if !self.report_failed => {
                self.report_failed = true;
                tracing::warn!("{}: cannot write the links' report: {e}", dir.display());
            }
            Err(_) => {}
        }
    }
}

impl Stage for Bridging {
    type State = Checkpointed;

    // A bridge that only receives has no input to wake its first wait, and subscribes to the
    // other host's streams in a step: a tick late, had it waited.
    const STEP_AT_ONCE: bool = true;

    fn listeners(&self) -> Vec<Rc<InputEvents>> {
        self.exports.iter().map(|(_, e)| e.listener()).collect()
    }

    fn step(&mut self, ctx: &StageContext) -> anyhow::Result<Step> {
        let mut done = true;
        for (_, export) in &mut self.exports {
            done &= export.forward()?;
        }
        let mut receiving = false;
        for (_, import) in &mut self.imports {
            let ended = import.receive(&self.session)?;
            receiving |= !ended;
            done &= ended;
        }
        for tap in &mut self.taps {
            tap.serve(ctx)?;
        }
        let look = self.looked_at.elapsed() >= LOOK;
        if look {
            self.looked_at = Instant::now();
            // Read before the report, which shows what the launcher said.
            let finished = self.launcher.finished(&self.stays_for);
            self.tell(ctx, true);
            if done && finished {
                return Ok(Step::Done);
            }
        } else {
            self.tell(ctx, false);
        }
        let tapped = self.taps.iter().any(|t| t.busy());
        if self.imports.iter().any(|(_, i)| i.waits_for_save()) {
            // Saved as this step ends; then what waits for it goes on at once.
            Ok(Step::Within(Duration::ZERO))
        } else if receiving && self.exports.is_empty() && !tapped {
            // Nothing else to wake for (no export's input): waits here for a batch, which
            // then is taken at once, not at the next look.
            let _ = self.arrived.recv_timeout(LOOK);
            Ok(Step::Within(Duration::ZERO))
        } else if receiving || tapped {
            Ok(Step::Within(POLL))
        } else {
            Ok(Step::Within(LOOK))
        }
    }

    /// Ctrl-C on this host: the other hosts' stages reading its streams are told that they
    /// end here, as this host's stages are, instead of waiting for more.
    fn interrupted(&mut self, _: &StageContext) -> anyhow::Result<()> {
        for (_, export) in &mut self.exports {
            export.stop()?;
        }
        let deadline = Instant::now() + STOP_LINGER;
        while Instant::now() < deadline {
            let mut taken = true;
            for (_, export) in &mut self.exports {
                taken &= export.taken()?;
            }
            if taken {
                break;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        Ok(())
    }

    fn save_now(&mut self) -> bool {
        let mut now = false;
        for (_, import) in &mut self.imports {
            now |= import.save_now();
        }
        now
    }

    fn state(&mut self) -> anyhow::Result<&Checkpointed> {
        self.state.exports_next = self
            .exports
            .iter()
            .filter_map(|(port, e)| Some((port.clone(), e.next_seq()?)))
            .collect();
        self.state.imports = self
            .imports
            .iter_mut()
            .map(|(port, i)| (port.clone(), i.state()))
            .collect();
        Ok(&self.state)
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        self.imports.iter().map(|(_, i)| i.output()).collect()
    }

    fn stats(&self) -> StageStats {
        let inputs: Vec<PortCounters> = self.exports.iter().map(|(_, e)| e.counters()).collect();
        let outputs: Vec<PortCounters> = self.imports.iter().map(|(_, i)| i.counters()).collect();
        stats(&inputs, &outputs, 0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn records_cross_as_their_bytes() {
        let samples: Vec<Sample> = (0..5)
            .map(|i| {
                let mut s = Sample::default();
                s.set_seq(i);
                s
            })
            .collect();
        let bytes = as_bytes(&samples).to_vec();
        let mut back = Vec::new();
        from_bytes::<Sample>(&bytes, &mut back).unwrap();
        assert_eq!(
            back.iter().map(Record::seq).collect::<Vec<_>>(),
            [0, 1, 2, 3, 4]
        );
        assert_eq!(
            from_bytes::<Sample>(&bytes[1..], &mut back),
            Err(bytes.len() - 1)
        );
    }

    /// A batch's attachment names its record type, the sending run, and whether it is sent
    /// again; another type's, or a tap's, is no batch of this one.
    #[test]
    fn a_batch_says_its_type_its_run_and_whether_it_is_sent_again() {
        let samples = record_tag::<Sample>();
        assert_eq!(
            parse_batch_tag(&samples, batch_tag::<Sample>("42.7", false).as_bytes()),
            Some(("42.7", false))
        );
        assert_eq!(
            parse_batch_tag(&samples, batch_tag::<Sample>("7.1", true).as_bytes()),
            Some(("7.1", true))
        );
        assert_eq!(
            parse_batch_tag(
                &samples,
                batch_tag::<SegmentRecord>("7.1", false).as_bytes()
            ),
            None
        );
        assert_eq!(parse_batch_tag(&samples, samples.as_bytes()), None);
    }

    /// An import of host `sensor`'s sample stream, fed by hand: a real iceoryx2 output, and
    /// a Zenoh session that reaches no one (to build what the other host would send).
    struct Fixture {
        pipeline: String,
        node: iceoryx2::prelude::Node<iceoryx2::prelude::ipc::Service>,
        edge: BridgeEdge,
        session: zenoh::Session,
        arrived: (Sender<()>, crossbeam_channel::Receiver<()>),
    }

    impl Fixture {
        fn new(tag: &str) -> Self {
            use iceoryx2::prelude::*;
            let mut config = zenoh::Config::default();
            config
                .insert_json5("scouting/multicast/enabled", "false")
                .unwrap();
            config.insert_json5("listen/endpoints", "[]").unwrap();
            Self {
                pipeline: format!("bridge_{tag}_{}", std::process::id()),
                node: NodeBuilder::new().create::<ipc::Service>().unwrap(),
                edge: BridgeEdge {
                    stage: "sensor".into(),
                    port: "samples".into(),
                    record: Sample::TYPE_NAME.into(),
                    readers: 0,
                    peer: "sensor".into(),
                },
                session: zenoh::open(config).wait().unwrap(),
                arrived: crossbeam_channel::bounded(1),
            }
        }

        /// The import, from `resumed` as a restarted bridge's would be.
        fn import<T: Record>(&self, resumed: Option<ImportState>) -> ImportEdge<T> {
            let edge = &self.edge;
            let output =
                Output::<T>::open(&self.node, &self.pipeline, &edge.stage, &edge.port).unwrap();
            ImportEdge::new(output, edge, &self.pipeline, &self.arrived.0, resumed)
        }

        /// A put of the other host's export, with its attachment `tag`.
        fn put(&self, payload: Vec<u8>, tag: &[u8]) -> zenoh::sample::Sample {
            let key = zenoh::key_expr::KeyExpr::try_from(self.edge.key(&self.pipeline)).unwrap();
            zenoh::sample::SampleBuilder::put(key, payload)
                .attachment(tag.to_vec())
                .into()
        }
    }

    /// An import publishes no record numbered at or beyond what its last save lets a successor
    /// assume it published (`unsaved_until` after a restart): not as the other host's answer
    /// comes, not when it publishes at once what it held meanwhile, and not where the stream
    /// jumps ahead at a gap the other host no longer had. Each time it waits for a save, and
    /// after the save goes on; in the end every record has been published.
    #[test]
    fn an_import_publishes_nothing_beyond_what_its_last_save_allows() {
        use std::ops::Range;

        let fixture = Fixture::new("bound");
        let mut import = fixture.import::<Sample>(None);
        let put = |payload, tag: &[u8]| fixture.put(payload, tag);
        let batch = |seqs: Range<u64>, again: bool| {
            let records: Vec<Sample> = seqs
                .map(|seq| {
                    let mut s = Sample::default();
                    s.set_seq(seq);
                    s
                })
                .collect();
            put(
                as_bytes(&records).to_vec(),
                batch_tag::<Sample>("7.1", again).as_bytes(),
            )
        };
        let replay =
            |from: u64, first: u64| put([from.to_le_bytes(), first.to_le_bytes()].concat(), REPLAY);
        let batches = |from: u64, count: u64, again: bool| {
            (0..count)
                .map(move |k| from + k * 1024..from + (k + 1) * 1024)
                .map(move |seqs| batch(seqs, again))
        };
        let sent = import.batches.0.clone();
        let send = |samples: &mut dyn Iterator<Item = zenoh::sample::Sample>| {
            samples.for_each(|s| sent.send(s).unwrap())
        };
        // The answer to its first request (all from 0), 60 batches, with 40 live ones held
        // meanwhile: almost twice MAX_UNSAVED at once when the answer ends.
        send(&mut std::iter::once(replay(0, 0)));
        send(&mut batches(0, 60, true));
        send(&mut batches(60 * 1024, 40, false));
        send(&mut std::iter::once(put(Vec::new(), REPLAYED)));
        // Then a hole, which the other host no longer has: the stream goes on ten million on.
        let far = 10_000_000;
        send(&mut batches(far, 1, false));
        send(&mut std::iter::once(replay(100 * 1024, far)));
        send(&mut std::iter::once(put(Vec::new(), REPLAYED)));

        let mut saved: Option<ImportState> = None;
        let mut forced = 0;
        // The save asked for last: what a crash right after the records it let through leaves.
        let mut last_asked: Option<ImportState> = None;
        for round in 0..1000 {
            import.receive(&fixture.session).unwrap();
            let allowed = saved.as_ref().map_or(0, |s| s.published_below);
            assert!(
                import.output.next_seq() <= allowed,
                "published up to seq {} while the last save allows below {allowed}",
                import.output.next_seq() - 1
            );
            // Asked for, and now and then as the driver's periodic saves come. Counted: the
            // saves asked for by the bound (not those naming the run or after its first records).
            forced += usize::from(import.wanted_bound.is_some());
            let asked = import.save_now();
            if asked | (round % 5 == 4) {
                saved = Some(import.state());
            }
            if asked {
                last_asked = saved.clone();
            }
            if import.output.next_seq() == far + 1024 {
                break;
            }
        }
        assert_eq!(import.output.next_seq(), far + 1024);
        assert_eq!(import.output.counters().records, 101 * 1024);
        // At least the held records and the jump needed a save of their own.
        assert!(forced >= 2, "{forced} saves asked for");
        // Killed right after the jump, its successor resumes from the save that let the jump
        // through, far behind it, and takes all of it for what the readers here may have had;
        // its own first save keeps that bound for the next one.
        drop(import);
        let resumed = last_asked.expect("saves were asked for");
        assert!(resumed.next_seq < far);
        let mut successor = fixture.import::<Sample>(Some(resumed));
        assert!(successor.unsaved_until >= far + 1024);
        assert!(successor.state().published_below >= far + 1024);
    }

    /// A bridge killed after it published the first records of the other host's run, with
    /// no save since its start-up one, leaves its successor knowing whose records its readers
    /// may have: the run is saved before its first record is published. When the other host
    /// restarted too, with another stream numbered from 0 again, the successor takes it for
    /// a restart and goes on beyond what the readers may have had (a gap), rather than
    /// publishing it as the numbers they had and drop.
    #[test]
    fn an_import_saves_the_run_it_publishes_before_its_first_record() {
        // The first records come live after the (empty) answer to the request every import
        // puts when it subscribes, or while it awaited the answer: held, then published with it.
        for held in [false, true] {
            let fixture = Fixture::new(if held { "run_held" } else { "run_live" });
            let put = |payload, tag: &[u8]| fixture.put(payload, tag);
            // 1024 records of `run` from seq 0, their time telling two streams apart.
            let stream = |run: &str, t: f64| {
                let records: Vec<Sample> = (0..1024)
                    .map(|seq| {
                        let mut s = Sample::default();
                        s.set_seq(seq);
                        s.t = t;
                        s
                    })
                    .collect();
                let answer = put([0u64.to_le_bytes(), 0u64.to_le_bytes()].concat(), REPLAY);
                let answered = put(Vec::new(), REPLAYED);
                let batch = put(
                    as_bytes(&records).to_vec(),
                    batch_tag::<Sample>(run, false).as_bytes(),
                );
                match held {
                    false => [answer, answered, batch],
                    true => [answer, batch, answered],
                }
            };
            // Receives until `import` has published `records`, saving as the driver does:
            // once at start-up, then whenever asked (the periodic save 0.5 s on never comes).
            // The last save before it published them: what a kill right after leaves.
            let run_until = |import: &mut ImportEdge<Sample>, records: u64| {
                let mut saved = import.state();
                for _ in 0..10 {
                    import.receive(&fixture.session).unwrap();
                    if import.output.counters().records == records {
                        break;
                    }
                    if import.save_now() {
                        saved = import.state();
                    }
                }
                saved
            };
            let feed = |import: &ImportEdge<Sample>, run: &str, t: f64| {
                stream(run, t)
                    .into_iter()
                    .for_each(|s| import.batches.0.send(s).unwrap())
            };
            let mut import = fixture.import::<Sample>(None);
            feed(&import, "7.1", 1.0);
            let saved = run_until(&mut import, 1024);
            assert_eq!(import.output.next_seq(), 1024, "held {held}: not published");
            assert_eq!(saved.run.as_deref(), Some("7.1"), "held {held}: {saved:?}");
            assert!(saved.published_below >= 1024);
            // Saved again at once, so that a successor asks from there, not from the start.
            assert!(
                import.save_now(),
                "held {held}: no save after the first records"
            );
            assert_eq!(import.state().next_seq, 1024);
            drop(import);

            // Killed there; the other host's run restarted meanwhile, with another stream.
            let mut successor = fixture.import::<Sample>(Some(saved.clone()));
            feed(&successor, "8.2", 2.0);
            run_until(&mut successor, 1024);
            assert_eq!(
                successor.output.counters().records,
                0,
                "held {held}: the new stream's records numbered like those the readers had were published"
            );
            assert!(successor.next_seq >= 1024, "{}", successor.next_seq);
            drop(successor);

            // Or the other host's run went on: its stream is published again from 0 (the
            // readers drop what they had), not taken for another.
            let mut successor = fixture.import::<Sample>(Some(saved));
            feed(&successor, "7.1", 1.0);
            run_until(&mut successor, 1024);
            assert_eq!(successor.output.next_seq(), 1024, "held {held}");
        }
    }

    /// A successor does not take the other host's restarted stream for the one it was
    /// publishing, however alike, while it stands below its predecessor's bound: the
    /// predecessor may have published another run's records there after its last save, and
    /// the old stream would then follow them with no gap. It goes on beyond the bound.
    #[test]
    fn a_successor_below_its_bound_takes_no_restarted_stream_for_the_same() {
        let fixture = Fixture::new("same_unsaved");
        let put = |payload, tag: &[u8]| fixture.put(payload, tag);
        let batch = |run: &str, from: u64| {
            let records: Vec<Sample> = (from..from + 1024)
                .map(|seq| {
                    let mut s = Sample::default();
                    s.set_seq(seq);
                    s.t = seq as f64;
                    s
                })
                .collect();
            put(
                as_bytes(&records).to_vec(),
                batch_tag::<Sample>(run, false).as_bytes(),
            )
        };
        let answer = |from: u64| {
            [
                put([from.to_le_bytes(), from.to_le_bytes()].concat(), REPLAY),
                put(Vec::new(), REPLAYED),
            ]
        };
        let run_for = |import: &mut ImportEdge<Sample>, samples: Vec<zenoh::sample::Sample>| {
            samples
                .into_iter()
                .for_each(|s| import.batches.0.send(s).unwrap());
            for _ in 0..10 {
                import.receive(&fixture.session).unwrap();
                if import.save_now() {
                    import.state();
                }
            }
        };
        let mut import = fixture.import(None);
        let [asked, answered] = answer(0);
        run_for(&mut import, vec![asked, answered, batch("7.1", 0)]);
        assert_eq!(import.output.next_seq(), 1024);
        let saved = import.state();
        drop(import);

        // The other host's run restarted with the very same stream (the simulator, from its
        // seed): its record 1023 is the one the checkpoint ends with.
        let mut successor = fixture.import(Some(saved.clone()));
        let [asked, answered] = answer(1024);
        let [asked_again, answered_again] = answer(1023);
        run_for(
            &mut successor,
            vec![
                asked,
                answered,
                batch("9.3", 0),
                asked_again,
                answered_again,
                batch("9.3", 1024),
            ],
        );
        assert_eq!(
            successor.output.counters().records,
            0,
            "published again at {} as the same stream",
            saved.next_seq
        );
        assert!(successor.next_seq > saved.published_below);
    }

    /// A low-rate stream's bound lies a few records ahead of its position, a sample stream's
    /// a checkpoint's worth: a successor that must go on beyond it (the other host's run
    /// restarted with another stream) drops a few segments, not all of them.
    #[test]
    fn a_low_rate_import_saves_its_bound_a_few_records_ahead() {
        let segments = Fixture::new("low_rate").import::<SegmentRecord>(None);
        let samples = Fixture::new("full_rate").import::<Sample>(None);
        let ahead = |mut import: Box<dyn Import>| import.state().published_below;
        assert_eq!(ahead(Box::new(segments)), LOW_RATE_HEADROOM);
        assert_eq!(ahead(Box::new(samples)), MAX_UNSAVED);
    }

    /// Every record type a stage writes can cross.
    #[test]
    fn every_stream_record_has_an_edge_kind() {
        for kind in crate::stages::kinds() {
            for port in kind.outputs {
                assert!(
                    EDGE_KINDS.iter().any(|k| k.record == port.record),
                    "{}/{}: {}",
                    kind.kind,
                    port.name,
                    port.record
                );
            }
        }
    }
}
