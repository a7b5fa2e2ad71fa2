//! The one loop every stage process runs. A stage kind is a small [`Stage`]: it opens its
//! ports, does what is due when woken, and says what a restart needs; the driver owns the
//! rest of its life:
//!
//! - readiness: the launcher is told the ports exist only once [`Stage::open`] succeeded;
//! - waiting: on the inputs' listeners, or a source's own deadline, and a periodic tick;
//!   a wait interrupted by a signal (SIGSTOP then SIGCONT, a debugger attaching) is no ending;
//!   records wait up to the stage's latency budget for company, so that one wake takes many,
//!   and an input the wait saw nothing on is not looked at;
//! - statistics for `calflow list`, every [`STATS_PERIOD`];
//! - checkpoints of [`Stage::State`] in the run directory, and handing them back to a
//!   restarted process;
//! - the end: once the stage is done, its streams are ended and it lingers until its readers
//!   have drained them; on SIGTERM it saves its state and leaves at once, never waiting for
//!   readers (which may be waiting for its writers in turn), and is restarted; on SIGINT,
//!   which the launcher sends when the run stops, it also tells its taps the streams end;
//! - the exit code, which tells the launcher which of these happened ([`exit`]).

use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use serde::de::DeserializeOwned;
use serde::Serialize;

use super::checkpoint::CheckpointError;
use super::port::{InputEvents, OutputPort, PortCounters, SendError};
use super::stage::{StageContext, StageError};
use super::status::StageStats;

/// How often a stage publishes its counters for `calflow list`.
pub const STATS_PERIOD: Duration = Duration::from_secs(1);

/// How often a finished writer looks whether its readers have drained.
const LINGER_POLL: Duration = Duration::from_millis(5);
/// How often a finished writer tells its readers again that its streams have ended.
const LINGER_END_AGAIN: Duration = Duration::from_millis(100);

/// Exit codes of a stage process: how the launcher tells a stage that finished from one that
/// was stopped or could not start.
pub mod exit {
    /// Its inputs ended (or its source was exhausted) and its streams were drained.
    pub const FINISHED: i32 = 0;
    /// It failed while running; the launcher restarts it.
    pub const FAILED: i32 = 1;
    /// It stopped on SIGTERM or SIGINT, with its state saved. Unless the launcher asked for
    /// it, the stage did not finish, and is restarted.
    pub const TERMINATED: i32 = 3;
    /// It could not start (its configuration, a file it needs), or met an error a restart
    /// would meet again (a full disk): the run ends.
    pub const FATAL: i32 = 78;
}

/// Why a stage's loop ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Ending {
    /// The stage said it is done and its streams were drained.
    Finished,
    /// SIGINT or SIGTERM.
    Terminated,
}

/// What a stage wants after a step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Step {
    /// Wake me when an input has news (or at the next tick).
    Wait,
    /// Call me again within this long even if no input has news (a source's next sample).
    Within(Duration),
    /// Done: my inputs ended, or my source is exhausted.
    Done,
}

impl Step {
    /// Done once the stream a stage follows has ended, else wait for it.
    pub fn done_if(ended: bool) -> Self {
        if ended {
            Step::Done
        } else {
            Step::Wait
        }
    }
}

/// A stage kind: what the driver calls. The stage is made by an opener handed to [`drive`]
/// with what this stage's crashed predecessor in the same run saved (resume the inputs from
/// it, see [`super::port::Input::resume`]); an error there means the stage cannot start,
/// and ends the run. Ports live in the stage; the driver only shares their listeners.
pub trait Stage: Sized {
    /// What a restarted process needs to carry on where this one stopped; `()` for a stage
    /// that needs nothing. Saved by the driver in the run directory, in serde's binary form
    /// (postcard): plain structs, enums, options, vectors, maps and nalgebra types, not
    /// `serde_json::Value`, untagged or flattened enums or `skip_serializing_if`, which the
    /// first save finds (see [`super::checkpoint::CheckpointError::Unfit`]).
    type State: Serialize + DeserializeOwned;

    /// How often [`Stage::tick`] runs and new readers of the outputs are connected.
    const TICK: Duration = STATS_PERIOD;

    /// Whether the first step comes at once rather than after the first wait (news on an
    /// input, or a tick): for a stage that must act before anything can wake it.
    const STEP_AT_ONCE: bool = false;

    /// The listeners of the inputs to wait on; none for a source.
    fn listeners(&self) -> Vec<Rc<InputEvents>>;

    /// Does what is due: drains the inputs (or produces what is due), sends.
    fn step(&mut self, ctx: &StageContext) -> anyhow::Result<Step>;

    /// Called every [`Stage::TICK`], after the outputs were served.
    fn tick(&mut self, _ctx: &StageContext) -> anyhow::Result<()> {
        Ok(())
    }

    /// Called once after [`Step::Done`], before the streams are ended: send what is held.
    fn finish(&mut self, _ctx: &StageContext) -> anyhow::Result<()> {
        Ok(())
    }

    /// Called when the whole run stops (SIGINT) before this stage finished, after its state
    /// was saved: a stage holding back a result it has not completed says what becomes of it.
    fn interrupted(&mut self, _ctx: &StageContext) -> anyhow::Result<()> {
        Ok(())
    }

    /// The state to save now, everything sent so far accounted for (a stage that writes a
    /// file flushes it here).
    fn state(&mut self) -> anyhow::Result<&Self::State>;

    /// Whether its state changed in a way a restart must not miss, though no record moved
    /// (a bridge's import whose stream ended): then it is saved after this step.
    fn save_now(&mut self) -> bool {
        false
    }

    /// The outputs, for the driver to serve, end and linger on.
    fn outputs(&self) -> Vec<&dyn OutputPort>;

    /// Counters for `calflow list`.
    fn stats(&self) -> StageStats;
}

/// Counters of a stage from its ports' counters.
pub fn stats(inputs: &[PortCounters], outputs: &[PortCounters], bad_input: u64) -> StageStats {
    StageStats::collect(inputs, outputs, bad_input)
}

/// Set by SIGTERM and by SIGINT: this process is to stop. The flags are calflow's own
/// (iceoryx2's signal handling is off in stage processes, as its flag is cleared by whoever
/// reads it first).
fn termination_flag() -> &'static Arc<AtomicBool> {
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    FLAG.get_or_init(|| Arc::new(AtomicBool::new(false)))
}

/// Set by SIGINT alone, which the launcher sends when the whole run stops (Ctrl-C): taps are
/// then told the streams end. SIGTERM from anyone else stops just this process, which the
/// launcher restarts, so its streams go on.
fn run_stop_flag() -> &'static Arc<AtomicBool> {
    static FLAG: OnceLock<Arc<AtomicBool>> = OnceLock::new();
    FLAG.get_or_init(|| Arc::new(AtomicBool::new(false)))
}

/// Installs the SIGTERM and SIGINT handlers of a stage process.
pub fn handle_termination() -> std::io::Result<()> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    signal_hook::flag::register(SIGTERM, Arc::clone(termination_flag()))?;
    signal_hook::flag::register(SIGINT, Arc::clone(termination_flag()))?;
    signal_hook::flag::register(SIGINT, Arc::clone(run_stop_flag()))?;
    Ok(())
}

/// Whether this process was asked to stop.
pub fn terminated() -> bool {
    termination_flag().load(Ordering::Relaxed)
}

/// Whether the whole run is stopping (SIGINT), not just this process.
fn run_stopping() -> bool {
    run_stop_flag().load(Ordering::Relaxed)
}

/// An error a restart would meet again (a full disk): the stage exits [`exit::FATAL`].
#[derive(Debug, thiserror::Error)]
#[error("{}", crate::io::text::error_line(.0))]
pub struct Fatal(pub anyhow::Error);

/// A send or a wait gave up because the process was asked to stop.
#[derive(Debug, thiserror::Error)]
#[error("stopped by a termination request")]
pub struct Terminated;

/// Whether `e` is a send or wait given up for a termination request.
pub fn is_termination(e: &anyhow::Error) -> bool {
    e.is::<Terminated>() || matches!(e.downcast_ref::<SendError>(), Some(SendError::Terminated))
}

/// Sleeps for `duration`, through interruptions; `Err` once a stop is requested.
pub fn pause(duration: Duration) -> Result<(), Terminated> {
    let until = Instant::now() + duration;
    loop {
        if terminated() {
            return Err(Terminated);
        }
        let left = until.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return Ok(());
        }
        // nanosleep(2) itself, which a signal cuts short (std's sleep sleeps on through it,
        // so a stop would wait out the whole pause); the loop sleeps what is left.
        let request = libc::timespec {
            tv_sec: left.as_secs() as libc::time_t,
            tv_nsec: left.subsec_nanos() as libc::c_long,
        };
        // SAFETY: a valid timespec; the remainder is not asked for.
        unsafe { libc::nanosleep(&request, std::ptr::null_mut()) };
    }
}

/// Runs the stage made by `open` until it is done or stopped.
pub fn drive<S: Stage>(
    ctx: &mut StageContext,
    open: impl FnOnce(&StageContext, Option<S::State>) -> anyhow::Result<S>,
) -> anyhow::Result<Ending> {
    let mut checkpoint = ctx.checkpoint::<S::State>();
    let resumed = checkpoint.load()?;
    let restarted = resumed.is_some();
    if restarted {
        tracing::info!("resuming from the checkpoint");
    }
    let mut stage = open(ctx, resumed)?;
    // A crash before the first periodic checkpoint then resumes from the start, asking the
    // writers for everything (a fresh process would count it as lost). A state that does not
    // come back from its checkpoint would not after a restart either.
    checkpoint.save(stage.state()?).map_err(|e| match e {
        CheckpointError::Unfit(..) => Fatal(e.into()).into(),
        e => anyhow::Error::from(e),
    })?;
    let listeners = stage.listeners();
    let waitset = waitset(ctx, &listeners)?;
    let attached = match &waitset {
        Some(waitset) => listeners
            .iter()
            .map(|l| waitset.attach_notification(l.listener()))
            .collect::<Result<Vec<_>, _>>()
            .map_err(|e| wait_error(ctx.name(), e))?,
        None => Vec::new(),
    };
    ctx.ready();

    let latency = ctx.spec().latency();
    let mut next_tick = Instant::now() + S::TICK;
    let mut next_stats = Instant::now();
    let mut processed = 0;
    let mut step = if S::STEP_AT_ONCE {
        Step::Within(Duration::ZERO)
    } else {
        Step::Wait
    };
    let mut last_step = Instant::now();
    loop {
        let now = Instant::now();
        let mut until = next_tick;
        if let Step::Within(d) = step {
            until = until.min(now + d);
        }
        // Which inputs to drain: those the wait saw news on, unless it cannot tell.
        let mut news = None;
        if !matches!(step, Step::Within(Duration::ZERO)) {
            news = wait(
                ctx,
                &waitset,
                &attached,
                until.saturating_duration_since(now),
            )?;
        }
        // A record that woke the stage waits until the budget since the last step is spent,
        // and what comes meanwhile is taken in the same step; the wait then saw only the
        // first arrivals.
        if news.is_some() && !latency.is_zero() {
            let _ = pause((last_step + latency).saturating_duration_since(Instant::now()));
            news = None;
        }
        // At each tick every input is drained whatever the wait saw: a record that ever came
        // without its notification waits a tick, never for ever.
        if Instant::now() >= next_tick {
            news = None;
        }
        for (i, input) in listeners.iter().enumerate() {
            input.set_quiet(news.is_some_and(|news| news & (1 << i) == 0));
        }
        if terminated() {
            return terminate(ctx, &mut stage, &mut checkpoint, true);
        }
        last_step = Instant::now();
        step = match stage.step(ctx) {
            Ok(step) => step,
            Err(e) if is_termination(&e) => {
                // Stopped in the middle of a send: the state is not that of a step's end, so
                // the last checkpoint stands.
                return terminate(ctx, &mut stage, &mut checkpoint, false);
            }
            Err(e) => return Err(e),
        };
        let stats = stage.stats();
        let total = stats.records_in + stats.records_out;
        if checkpoint.due((total - processed) as usize) | stage.save_now() {
            checkpoint.save(stage.state()?)?;
        }
        processed = total;
        let now = Instant::now();
        if now >= next_tick {
            next_tick = now + S::TICK;
            for output in stage.outputs() {
                output.serve_replays()?;
                output.update_connections();
            }
            stage.tick(ctx)?;
        }
        if now >= next_stats {
            next_stats = now + STATS_PERIOD;
            ctx.publish_stats(stats);
        }
        if step == Step::Done {
            break;
        }
    }
    match stage.finish(ctx) {
        Err(e) if is_termination(&e) => return terminate(ctx, &mut stage, &mut checkpoint, false),
        result => result?,
    }
    // A record numbered upstream that never came (a writer restarted without it) means that
    // what this stage made rests on less than the stream: references paired with motions in
    // order would be paired wrongly from there on. Never end such a run as a success.
    let lost = stage.stats().lost;
    if lost > 0 {
        let by = writers(ctx);
        return Err(Fatal(anyhow::anyhow!(
            "{lost} records sent to this stage by {by} never reached it ({by} restarted and could not send them again): what it made rests on less than the stream"
        ))
        .into());
    }
    checkpoint.save(stage.state()?)?;
    ctx.publish_stats(stage.stats());
    let outputs = stage.outputs();
    for output in &outputs {
        output.end();
    }
    if linger(ctx, &outputs) == Ending::Terminated {
        return Ok(Ending::Terminated);
    }
    Ok(Ending::Finished)
}

/// The stages writing this one's inputs, named for a message: "`a`", "`a` or `b`".
pub fn writers(ctx: &StageContext) -> String {
    let mut names: Vec<String> = ctx
        .spec()
        .inputs
        .values()
        .map(|producer| producer.split('/').next().unwrap_or(producer))
        .map(|stage| format!("`{stage}`"))
        .collect();
    names.sort();
    names.dedup();
    match names.len() {
        0 => "a stage upstream".into(),
        _ => names.join(" or "),
    }
}

fn terminate<S: Stage>(
    ctx: &StageContext,
    stage: &mut S,
    checkpoint: &mut super::checkpoint::Checkpoint<S::State>,
    save: bool,
) -> anyhow::Result<Ending> {
    if save {
        checkpoint.save(stage.state()?)?;
    }
    ctx.publish_stats(stage.stats());
    if run_stopping() {
        stage.interrupted(ctx)?;
        for output in stage.outputs() {
            output.end_public();
        }
    }
    tracing::info!("stopped");
    Ok(Ending::Terminated)
}

/// Waits until every pipeline reader has let go of the streams and every stage reading them
/// has finished, serving replays meanwhile. A reader maps a writer's shared memory only when
/// it next receives; were the writer to exit first, the records still queued for that reader
/// would go with the memory. And a reader stopped before it had everything is restarted, and
/// asks for what it missed. Returns when the streams have been consumed, or on SIGTERM.
fn linger(ctx: &StageContext, outputs: &[&dyn OutputPort]) -> Ending {
    let mut alone_since: Vec<Option<Instant>> = vec![None; outputs.len()];
    let mut launcher = LauncherView::open(ctx);
    let mut next_end = Instant::now() + LINGER_END_AGAIN;
    loop {
        // A reader restarted meanwhile subscribed after the end was sent: connect it (it gets
        // the stream's history) and tell it again.
        if Instant::now() >= next_end {
            next_end = Instant::now() + LINGER_END_AGAIN;
            for output in outputs {
                output.update_connections();
                output.remind_end();
            }
        }
        let mut all_alone = true;
        for (output, alone) in outputs.iter().zip(&mut alone_since) {
            if let Err(e) = output.serve_replays() {
                tracing::warn!("{e}");
            }
            if output.readers() > 0 {
                *alone = None;
                all_alone = false;
            } else if alone.get_or_insert_with(Instant::now).elapsed() < output.linger_grace() {
                all_alone = false;
            }
        }
        if all_alone && launcher.finished(&ctx.spec().readers) {
            return Ending::Finished;
        }
        if pause(LINGER_POLL).is_err() {
            return Ending::Terminated;
        }
    }
}

/// What the launcher says of the stages: whether those reading this one have finished.
pub(crate) struct LauncherView {
    status: Option<super::port::Input<super::status::LauncherStatus>>,
    latest: Option<super::status::LauncherStatus>,
}

impl LauncherView {
    pub(crate) fn open(ctx: &StageContext) -> Self {
        use super::status::{LAUNCHER, STATUS_PORT};
        let service = super::port::public_name(&ctx.spec().pipeline, LAUNCHER, STATUS_PORT);
        // A stage run without a launcher (by hand, in a harness) waits for no one.
        let status =
            super::port::Input::open_existing(ctx.node(), &service, super::port::Flavour::Public)
                .ok();
        Self {
            status,
            latest: None,
        }
    }

    /// The launcher's status as last read.
    pub(crate) fn latest(&self) -> Option<&super::status::LauncherStatus> {
        self.latest.as_ref()
    }

    /// Whether every stage in `names` has finished (or the launcher cannot be asked).
    pub(crate) fn finished(&mut self, names: &[String]) -> bool {
        use super::status::{text_of, StageState};
        let Some(status) = &self.status else {
            return true;
        };
        let latest = &mut self.latest;
        if status
            .drain(|batch, _| *latest = batch.last().copied().or(*latest))
            .is_err()
        {
            return true;
        }
        let Some(latest) = latest else {
            return false;
        };
        let stages = &latest.stages[..latest.stage_count as usize];
        names.iter().all(|name| {
            stages
                .iter()
                .find(|s| text_of(&s.name) == *name)
                .is_none_or(|s| s.state == StageState::Finished as u32)
        })
    }
}

/// The WaitSet on a stage's inputs; `None` for a source, which sleeps instead.
fn waitset(
    ctx: &StageContext,
    listeners: &[Rc<InputEvents>],
) -> Result<Option<WaitSet<ipc::Service>>, StageError> {
    if listeners.is_empty() {
        return Ok(None);
    }
    WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map(Some)
        .map_err(|e| wait_error(ctx.name(), e))
}

/// Blocks until an input has news or `timeout` passes. Returns early on a signal; the caller
/// looks whether it was a stop request. Which inputs had news, as bits by their index among
/// `attached`; `None` when none had (a timeout, a signal, a source).
fn wait(
    ctx: &StageContext,
    waitset: &Option<WaitSet<ipc::Service>>,
    attached: &[WaitSetGuard<'_, '_, ipc::Service>],
    timeout: Duration,
) -> Result<Option<u64>, StageError> {
    let Some(waitset) = waitset else {
        let _ = pause(timeout);
        return Ok(None);
    };
    let mut news = 0u64;
    waitset
        .wait_and_process_once_with_timeout(
            |id| {
                for (i, guard) in attached.iter().enumerate() {
                    if id.has_event_from(guard) {
                        news |= 1 << i;
                    }
                }
                CallbackProgression::Continue
            },
            timeout,
        )
        .map_err(|e| wait_error(ctx.name(), e))?;
    Ok((news != 0).then_some(news))
}

fn wait_error(stage: &str, e: impl core::fmt::Debug) -> StageError {
    StageError::Wait {
        stage: stage.to_string(),
        detail: format!("{e:?}"),
    }
}
