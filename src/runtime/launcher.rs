//! `calflow run`: starts every stage of a pipeline as its own process, supervises them, and
//! shuts them down.
//!
//! - Stages start consumers first, each waited for until it says it is ready (its ports
//!   exist), so no producer sends before its readers are subscribed. One that crashes before
//!   it is ready is started again before its producers; one that exits otherwise before it is
//!   ready ends the run: its ports never existed.
//! - A stage's exit code says how it ended (`driver::exit`). Finished (0): its input ended.
//!   Crashed, or stopped by anyone but the launcher: restarted after a back-off that doubles
//!   with each crash in a row, up to `max_restarts`; a stage up for [`HEALTHY_AFTER`] is
//!   healthy again. Fatal (a configuration or disk error a restart would meet again): the run
//!   ends at once, with that stage's one-line error.
//! - SIGINT/SIGTERM stop the run: stages get SIGINT, save and exit; after the grace period
//!   any left are killed.
//! - Each stage runs in a process group of its own and is stopped as a group, so a command
//!   stage's children go with it; each gets `PR_SET_PDEATHSIG`, so killing the launcher
//!   never leaves an orphan.

use std::os::unix::process::{CommandExt, ExitStatusExt};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

use crossbeam_channel::{Receiver, RecvTimeoutError};
use iceoryx2::node::NodeView;
use iceoryx2::prelude::*;
use signal_hook::consts::{SIGCHLD, SIGINT, SIGTERM};

use super::checkpoint::{RunDir, RUN_DIR_ENV};
use super::driver::{exit, STATS_PERIOD as STATUS_PERIOD};
use super::port::{Output, PortError};
use super::stage::{FINISHED_ENV, READY_FD_ENV, SPEC_ENV};
use super::status::{
    fixed_text, LauncherStatus, StageState, StageStatus, LAUNCHER, MAX_STAGES, STATUS_PORT,
};
use crate::pipeline::{Pipeline, Stage};

#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("pipeline `{0}` has {1} stages; at most {MAX_STAGES} are supported")]
    TooManyStages(String, usize),
    #[error("pipeline `{0}` is already running (see `calflow list`)")]
    AlreadyRunning(String),
    #[error("cannot set up the launcher: {0}")]
    Setup(String),
    #[error(transparent)]
    Port(#[from] PortError),
    #[error("stage `{stage}` did not start: {reason}")]
    Start { stage: String, reason: String },
    #[error("stage `{stage}` stopped the run: {reason}")]
    Fatal { stage: String, reason: String },
    #[error("stage `{stage}` failed {crashes} times in a row (last: {last}); giving up")]
    GaveUp {
        stage: String,
        crashes: u32,
        last: String,
    },
    #[error("stopped; stages that did not exit cleanly: {0}")]
    UncleanShutdown(String),
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RunEnd {
    /// Every stage finished: a finite source ended and everything drained.
    Drained,
    /// SIGINT/SIGTERM, and every stage exited cleanly.
    Stopped,
}

/// What the launcher keeps per stage.
struct Supervised {
    stage: Stage,
    child: Option<Child>,
    state: StageState,
    restarts: u32,
    crashes_in_a_row: u32,
    last_exit: i32,
    restart_at: Option<Instant>,
    /// When it last said it was ready: once up this long it is healthy again.
    ready_at: Option<Instant>,
}

/// A stage up this long since it was ready is healthy: its crashes in a row start over.
const HEALTHY_AFTER: Duration = Duration::from_secs(2);

/// How a stage process ended, from its exit status (see [`exit`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Exit {
    /// Its inputs ended and its streams were drained.
    Finished,
    /// It stopped on SIGTERM, or was killed by it (a program without a handler).
    Terminated,
    /// It cannot run, and a restart cannot help.
    Fatal,
    /// It crashed: restart it.
    Crashed,
}

impl Exit {
    fn of(status: ExitStatus) -> Self {
        match (status.code(), status.signal()) {
            (Some(exit::FINISHED), _) => Exit::Finished,
            (Some(exit::TERMINATED), _) | (None, Some(libc::SIGTERM | libc::SIGINT)) => {
                Exit::Terminated
            }
            (Some(exit::FATAL), _) => Exit::Fatal,
            _ => Exit::Crashed,
        }
    }
}

/// Options of a run besides the pipeline file.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// The calflow executable, started in stage mode for built-in stages.
    pub executable: PathBuf,
    /// Called about every second with the launcher's status (the CLI prints a summary).
    pub status_every: Duration,
}

pub struct Launcher {
    pipeline: Pipeline,
    options: RunOptions,
    node: Node<ipc::Service>,
    status: Output<LauncherStatus>,
    stages: Vec<Supervised>,
    signals: Receiver<i32>,
    /// Where restarted stages find their checkpoints; removed when the run ends.
    run_dir: RunDir,
    /// Held while the run lives: a second run of the same name is refused.
    _lock: NameLock,
}

/// An exclusive lock on `$TMPDIR/calflow-NAME.lock`, released by the kernel however the
/// launcher ends, and the file removed when it ends cleanly.
struct NameLock {
    path: PathBuf,
    _file: std::fs::File,
}

impl Drop for NameLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

fn describe(status: ExitStatus) -> (String, i32) {
    match (status.code(), status.signal()) {
        (Some(exit::TERMINATED), _) => ("stopped by SIGTERM".into(), exit::TERMINATED),
        (Some(exit::FATAL), _) => ("an error a restart cannot mend".into(), exit::FATAL),
        (Some(code), _) => (format!("exit status {code}"), code),
        (None, Some(sig)) => (format!("killed by signal {sig}"), -sig),
        _ => ("unknown exit".into(), -1),
    }
}

/// Why `stage` ended the run: the line it left, else how it exited (`text`).
fn fatal_reason(run_dir: &RunDir, stage: &str, text: &str) -> String {
    run_dir
        .fatal_reason(stage)
        .unwrap_or_else(|| format!("{text} (its error is above)"))
}

/// Removes what crashed calflow processes (or any iceoryx2 process) left in shared memory.
pub fn clean_stale_resources() {
    let config = crate::runtime::domain::config();
    remove_unfinished_shared_memory(config, Duration::from_secs(1));
    let _ = Node::<ipc::Service>::list(config, |state| {
        if let NodeState::Dead(dead) = state {
            let id = dead.id().value();
            let name = dead.details().as_ref().map(|d| d.name().to_string());
            match (dead.try_remove_stale_resources(), name) {
                (Ok(()), name) => tracing::info!(
                    node = %name.unwrap_or_default(),
                    "removed stale resources of a dead process"
                ),
                // A process killed as its node is made or dropped can leave the node without
                // its details, and iceoryx2's clean-up then fails on it at every start. Whose
                // it was cannot be read, but its process is gone: its files are no one's.
                (Err(_), None) => remove_unreadable_node(config, id),
                (Err(e), Some(name)) => {
                    tracing::warn!(node = %name, "cannot remove stale resources: {e:?}")
                }
            }
        }
        CallbackProgression::Continue
    });
}

/// Where POSIX shared memory lives on Linux, which iceoryx2's segments use.
const SHARED_MEMORY_DIR: &str = "/dev/shm";

/// Removes iceoryx2 shared-memory segments still unfinished `older` after they were made:
/// empty, or not yet readable by their owner (iceoryx2 grants read access once a segment is
/// initialised). A process killed while creating one leaves it, and iceoryx2 0.10, cleaning
/// up that process's node, waits for ever for an empty one to be sized. A live creator
/// finishes its segment within microseconds.
pub fn remove_unfinished_shared_memory(config: &iceoryx2::config::Config, older: Duration) {
    let prefix = config.global.prefix.to_string();
    let Ok(entries) = std::fs::read_dir(SHARED_MEMORY_DIR) else {
        return;
    };
    for entry in entries.flatten() {
        use std::os::unix::fs::PermissionsExt;
        let unfinished = entry
            .metadata()
            .ok()
            .filter(|m| m.is_file() && (m.len() == 0 || m.permissions().mode() & 0o400 == 0));
        let age = unfinished.and_then(|m| m.modified().ok()?.elapsed().ok());
        if entry.file_name().to_string_lossy().starts_with(&prefix)
            && age.is_some_and(|a| a >= older)
        {
            match std::fs::remove_file(entry.path()) {
                Ok(()) => tracing::info!(
                    segment = %entry.path().display(),
                    "removed an unfinished shared-memory segment a killed process left"
                ),
                Err(e) => tracing::warn!(
                    segment = %entry.path().display(),
                    "cannot remove an unfinished shared-memory segment: {e}"
                ),
            }
        }
    }
}

/// Removes the files of dead node `id` whose details cannot be read: its directory of tags,
/// then its monitor token (the context file last, as iceoryx2 does, so that the node reads as
/// absent only once the rest is gone).
fn remove_unreadable_node(config: &iceoryx2::config::Config, id: u128) {
    let global = &config.global;
    let dir = PathBuf::from(global.node_dir().to_string());
    let monitor = format!("{}{id}{}", global.prefix, global.node.monitor_suffix);
    let tags = dir.join(id.to_string());
    let token = ["", "_owner_lock", "_context"].map(|end| dir.join(format!("{monitor}{end}")));
    let removed = remove(&tags).and_then(|()| token.iter().try_for_each(|path| remove(path)));
    if let Err((path, e)) = removed {
        tracing::warn!(
            node = %id,
            "cannot remove a dead node whose details were lost: {}: {e}",
            path.display()
        );
        return;
    }
    tracing::info!(node = %id, "removed a dead node whose details were lost");
}

/// Removes the file or directory `path`, one already gone counting as removed.
fn remove(path: &std::path::Path) -> Result<(), (PathBuf, std::io::Error)> {
    let removed = if path.is_dir() {
        std::fs::remove_dir_all(path)
    } else {
        std::fs::remove_file(path)
    };
    match removed {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err((path.to_path_buf(), e)),
        _ => Ok(()),
    }
}

impl Launcher {
    pub fn new(pipeline: Pipeline, options: RunOptions) -> Result<Self, RunError> {
        if pipeline.stages.len() > MAX_STAGES {
            return Err(RunError::TooManyStages(
                pipeline.name.clone(),
                pipeline.stages.len(),
            ));
        }
        let lock = lock_name(&pipeline.name)?;
        clean_stale_resources();
        let signals = forward_signals()?;
        let node = NodeBuilder::new()
            .config(crate::runtime::domain::config())
            .name(
                &NodeName::new(&format!("calflow/{}/{LAUNCHER}", pipeline.name))
                    .map_err(|e| RunError::Setup(format!("{e:?}")))?,
            )
            // The launcher handles signals itself (signal-hook), to forward them.
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .map_err(|e| RunError::Setup(format!("cannot create iceoryx2 node: {e:?}")))?;
        let status_service = super::port::public_name(&pipeline.name, LAUNCHER, STATUS_PORT);
        if super::status::has_writer::<LauncherStatus>(&node, &status_service) {
            return Err(RunError::AlreadyRunning(pipeline.name.clone()));
        }
        let status = Output::open(&node, &pipeline.name, LAUNCHER, STATUS_PORT)?;
        let run_dir = RunDir::create(&pipeline.name).map_err(|e| {
            RunError::Setup(format!(
                "cannot create the run directory in {}: {e}",
                std::env::temp_dir().display()
            ))
        })?;
        let stages = pipeline
            .stages
            .iter()
            .map(|stage| Supervised {
                stage: stage.clone(),
                child: None,
                state: StageState::Starting,
                restarts: 0,
                crashes_in_a_row: 0,
                last_exit: 0,
                restart_at: None,
                ready_at: None,
            })
            .collect();
        Ok(Self {
            pipeline,
            options,
            node,
            status,
            stages,
            signals,
            run_dir,
            _lock: lock,
        })
    }

    pub fn node(&self) -> &Node<ipc::Service> {
        &self.node
    }

    pub fn pipeline(&self) -> &Pipeline {
        &self.pipeline
    }

    /// Starts the stages and supervises them until the pipeline drains or is stopped.
    /// `on_status` is called about every `status_every` while it runs.
    pub fn run(&mut self, mut on_status: impl FnMut(&LauncherStatus)) -> Result<RunEnd, RunError> {
        // Consumers first: stages are in start order (producers first), so go backwards.
        for index in (0..self.stages.len()).rev() {
            if let Err(e) = self.start(index) {
                self.shutdown();
                return Err(e);
            }
        }
        // Crashes before ready count towards giving up at start, not afterwards.
        for s in &mut self.stages {
            s.crashes_in_a_row = 0;
        }
        tracing::info!(
            pipeline = %self.pipeline.name,
            stages = self.stages.len(),
            "all stages running"
        );
        let mut next_publish = Instant::now();
        let mut next_report = Instant::now();
        loop {
            let states: Vec<StageState> = self.stages.iter().map(|s| s.state).collect();
            if let Some(end) = self.reap()? {
                self.publish_status();
                return Ok(end);
            }
            self.restart_due()?;
            let now = Instant::now();
            // At once when a stage changed: a finished stage waits for its readers to finish.
            let changed = self
                .stages
                .iter()
                .map(|s| s.state)
                .ne(states.iter().copied());
            if changed || now >= next_publish {
                // Published every period: a reader that joins late gets the stream's history
                // only with the next publication.
                let status = self.publish_status();
                next_publish = now + STATUS_PERIOD;
                if now >= next_report {
                    on_status(&status);
                    next_report = now + self.options.status_every;
                }
            }
            let wake = self
                .stages
                .iter()
                .filter_map(|s| s.restart_at)
                .chain([next_publish])
                .min()
                .unwrap_or(next_publish);
            match self
                .signals
                .recv_timeout(wake.saturating_duration_since(Instant::now()))
            {
                Ok(SIGCHLD) | Err(RecvTimeoutError::Timeout) => {}
                Ok(signal) => {
                    tracing::info!(signal, "stopping the pipeline");
                    return self.stop();
                }
                Err(RecvTimeoutError::Disconnected) => return self.stop(),
            }
        }
    }

    fn publish_status(&mut self) -> LauncherStatus {
        let mut status = LauncherStatus {
            stage_count: self.stages.len() as u32,
            ..LauncherStatus::default()
        };
        for (slot, s) in status.stages.iter_mut().zip(&self.stages) {
            *slot = StageStatus {
                name: fixed_text(&s.stage.spec.name),
                kind: fixed_text(&s.stage.spec.kind),
                pid: s.child.as_ref().map(|c| c.id()).unwrap_or(0),
                state: s.state as u32,
                restarts: s.restarts,
                last_exit: s.last_exit,
            };
        }
        status.stamp();
        let _ = self.status.send(&mut [status]);
        status
    }

    fn command_for(&self, stage: &Stage) -> Command {
        let mut cmd = match &stage.command {
            Some((program, args)) => {
                let mut cmd = Command::new(program);
                cmd.args(args);
                cmd
            }
            None => {
                let mut cmd = Command::new(&self.options.executable);
                cmd.arg("stage").arg(&stage.spec.name);
                cmd
            }
        };
        cmd.env(
            SPEC_ENV,
            serde_json::to_string(&stage.spec).expect("stage specs serialise"),
        );
        cmd.env(RUN_DIR_ENV, self.run_dir.path());
        super::logs::redirect(&mut cmd, &stage.spec.name);
        // A stage restarted after a producer of its has finished will never hear that
        // producer's end of stream: tell it.
        let finished: Vec<&str> = self
            .stages
            .iter()
            .filter(|s| s.state == StageState::Finished)
            .map(|s| s.stage.spec.name.as_str())
            .collect();
        cmd.env(FINISHED_ENV, finished.join(","));
        cmd
    }

    /// Starts stage `index` and waits until it is ready. A stage that crashes before it is
    /// ready is started again (its producers wait), up to `max_restarts` in a row; one that
    /// exits otherwise before it is ready ends the run.
    fn start(&mut self, index: usize) -> Result<(), RunError> {
        loop {
            let status = match self.spawn(index)? {
                Ready::Yes => return Ok(()),
                Ready::Exited(status) => status,
                Ready::TimedOut => {
                    let s = &mut self.stages[index];
                    let pid = s.child.as_ref().map_or(0, |c| c.id());
                    return Err(RunError::Start {
                        stage: s.stage.spec.name.clone(),
                        reason: format!(
                            "not ready after {} ms (pid {pid})",
                            self.pipeline.supervisor.ready_timeout_ms
                        ),
                    });
                }
            };
            let s = &mut self.stages[index];
            let (text, code) = describe(status);
            s.last_exit = code;
            let name = s.stage.spec.name.clone();
            match Exit::of(status) {
                Exit::Crashed if s.crashes_in_a_row < self.pipeline.supervisor.max_restarts => {
                    s.crashes_in_a_row += 1;
                    s.restarts += 1;
                    let crashes = s.crashes_in_a_row;
                    let backoff = self.backoff(crashes);
                    tracing::warn!(stage = %name, "stage crashed before it was ready ({text}); starting it again in {backoff:?}");
                    std::thread::sleep(backoff);
                }
                Exit::Crashed => {
                    return Err(RunError::GaveUp {
                        stage: name,
                        crashes: s.crashes_in_a_row + 1,
                        last: text,
                    })
                }
                Exit::Fatal => {
                    return Err(RunError::Fatal {
                        reason: fatal_reason(&self.run_dir, &name, &text),
                        stage: name,
                    })
                }
                Exit::Finished | Exit::Terminated => {
                    return Err(RunError::Start {
                        stage: name,
                        reason: format!(
                            "it exited before it was ready ({text}), so its ports never existed"
                        ),
                    })
                }
            }
        }
    }

    /// The pause before restarting a stage after its `crashes`-th crash in a row.
    fn backoff(&self, crashes: u32) -> Duration {
        let supervisor = &self.pipeline.supervisor;
        Duration::from_millis(
            supervisor
                .restart_backoff_ms
                .saturating_mul(1 << crashes.saturating_sub(1).min(16))
                .min(supervisor.restart_backoff_max_ms),
        )
    }

    /// Spawns stage `index` in a process group of its own (stopped as a group, so a
    /// command stage's children go with it) and waits until it says it is ready.
    fn spawn(&mut self, index: usize) -> Result<Ready, RunError> {
        let stage = self.stages[index].stage.clone();
        let start_error = |reason: String| RunError::Start {
            stage: stage.spec.name.clone(),
            reason,
        };
        let mut cmd = self.command_for(&stage);
        let (read_fd, write_fd) = ready_pipe().map_err(|e| start_error(e.to_string()))?;
        cmd.env(READY_FD_ENV, write_fd.to_string());
        cmd.process_group(0);
        let parent = std::process::id() as i32;
        // SAFETY: only async-signal-safe calls between fork and exec.
        unsafe {
            cmd.pre_exec(move || {
                libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM);
                if libc::getppid() != parent {
                    libc::_exit(1);
                }
                // Let the ready fd survive exec.
                libc::fcntl(write_fd, libc::F_SETFD, 0);
                Ok(())
            });
        }
        let spawned = cmd.spawn();
        // SAFETY: our copy of the write end; the child has its own.
        unsafe { libc::close(write_fd) };
        let mut child = match spawned {
            Ok(child) => child,
            Err(e) => {
                unsafe { libc::close(read_fd) };
                let program = cmd.get_program().to_string_lossy().to_string();
                return Err(start_error(format!("cannot run `{program}`: {e}")));
            }
        };
        let pid = child.id();
        let timeout = Duration::from_millis(self.pipeline.supervisor.ready_timeout_ms);
        let ready = wait_ready(read_fd, timeout);
        unsafe { libc::close(read_fd) };
        let supervised = &mut self.stages[index];
        match ready {
            ReadyByte::Yes => {
                supervised.child = Some(child);
                supervised.state = StageState::Running;
                supervised.ready_at = Some(Instant::now());
                tracing::info!(stage = %stage.spec.name, pid, "stage ready");
                Ok(Ready::Yes)
            }
            ReadyByte::Exited => {
                // The pipe closed: it exited (or closed the fd and will not say ready).
                let status = child.wait().map_err(|e| start_error(e.to_string()))?;
                stop_group(pid);
                Ok(Ready::Exited(status))
            }
            ReadyByte::TimedOut => {
                supervised.child = Some(child);
                Ok(Ready::TimedOut)
            }
        }
    }

    /// Collects exited stages; returns the end of the run once every stage has finished.
    fn reap(&mut self) -> Result<Option<RunEnd>, RunError> {
        for index in 0..self.stages.len() {
            let s = &mut self.stages[index];
            let Some(child) = s.child.as_mut() else {
                continue;
            };
            let Ok(Some(status)) = child.try_wait() else {
                continue;
            };
            stop_group(child.id());
            s.child = None;
            let (text, code) = describe(status);
            s.last_exit = code;
            let name = s.stage.spec.name.clone();
            match Exit::of(status) {
                Exit::Finished => {
                    s.state = StageState::Finished;
                    tracing::info!(stage = %name, "stage finished");
                    continue;
                }
                Exit::Fatal => {
                    s.state = StageState::Failed;
                    let err = RunError::Fatal {
                        reason: fatal_reason(&self.run_dir, &name, &text),
                        stage: name,
                    };
                    self.shutdown();
                    return Err(err);
                }
                // Stopped by someone else: it did not finish, so it must go on.
                Exit::Terminated | Exit::Crashed => {}
            }
            s.crashes_in_a_row += 1;
            if s.crashes_in_a_row > self.pipeline.supervisor.max_restarts {
                s.state = StageState::Failed;
                let err = RunError::GaveUp {
                    stage: name,
                    crashes: s.crashes_in_a_row,
                    last: text,
                };
                self.shutdown();
                return Err(err);
            }
            let backoff = self.backoff(self.stages[index].crashes_in_a_row);
            tracing::warn!(stage = %name, "stage ended ({text}) before its input did; restarting it in {backoff:?}");
            let s = &mut self.stages[index];
            s.state = StageState::Restarting;
            s.restart_at = Some(Instant::now() + backoff);
        }
        let all_finished = self.stages.iter().all(|s| s.state == StageState::Finished);
        Ok(all_finished.then_some(RunEnd::Drained))
    }

    fn restart_due(&mut self) -> Result<(), RunError> {
        let now = Instant::now();
        for index in 0..self.stages.len() {
            if self.stages[index].restart_at.is_some_and(|t| t <= now) {
                self.stages[index].restart_at = None;
                self.stages[index].restarts += 1;
                if let Err(e) = self.start(index) {
                    self.shutdown();
                    return Err(e);
                }
            }
        }
        // A stage that stays up for a while is healthy again.
        for s in &mut self.stages {
            if s.state == StageState::Running
                && s.ready_at.is_some_and(|t| t.elapsed() >= HEALTHY_AFTER)
            {
                s.crashes_in_a_row = 0;
            }
        }
        Ok(())
    }

    /// SIGINT to every stage's process group (the run stops: a stage saves, tells its taps
    /// the streams end, and exits), waits for them, kills what is left. Bounded by the grace
    /// period.
    fn shutdown(&mut self) -> Vec<String> {
        for s in &mut self.stages {
            s.restart_at = None;
            if let Some(child) = &s.child {
                s.state = StageState::Stopping;
                // SAFETY: plain kill(2) to the stage's group.
                unsafe { libc::kill(-(child.id() as i32), libc::SIGINT) };
            }
        }
        let deadline =
            Instant::now() + Duration::from_millis(self.pipeline.supervisor.shutdown_grace_ms);
        let mut unclean = Vec::new();
        for s in &mut self.stages {
            let Some(mut child) = s.child.take() else {
                continue;
            };
            let status = loop {
                match child.try_wait() {
                    Ok(Some(status)) => break Some(status),
                    Ok(None) if Instant::now() < deadline => {
                        let _ = self.signals.recv_timeout(Duration::from_millis(20));
                    }
                    _ => break None,
                }
            };
            match status.map(Exit::of) {
                Some(Exit::Finished | Exit::Terminated) => s.state = StageState::Finished,
                Some(_) => {
                    s.state = StageState::Failed;
                    let text = describe(status.expect("some")).0;
                    unclean.push(format!("{} ({text})", s.stage.spec.name));
                }
                None => {
                    let _ = child.kill();
                    let _ = child.wait();
                    s.state = StageState::Failed;
                    unclean.push(format!(
                        "{} (killed after the grace period)",
                        s.stage.spec.name
                    ));
                }
            }
            stop_group(child.id());
        }
        unclean
    }

    fn stop(&mut self) -> Result<RunEnd, RunError> {
        let unclean = self.shutdown();
        self.publish_status();
        if unclean.is_empty() {
            Ok(RunEnd::Stopped)
        } else {
            Err(RunError::UncleanShutdown(unclean.join(", ")))
        }
    }
}

impl Drop for Launcher {
    fn drop(&mut self) {
        // Stages still running here were not stopped by a request: the run failed.
        if self.stages.iter().any(|s| s.child.is_some()) {
            self.run_dir.mark_failed();
            self.shutdown();
        }
    }
}

/// Takes the pipeline's name for this run. Looking for a running launcher's status stream
/// instead let two runs started together both pass.
fn lock_name(pipeline: &str) -> Result<NameLock, RunError> {
    use std::os::unix::fs::{MetadataExt, OpenOptionsExt};
    use std::os::unix::io::AsRawFd;
    let path = std::env::temp_dir().join(format!(
        "calflow-{pipeline}{}.lock",
        super::domain::suffix()
    ));
    let cannot = |e: std::io::Error| {
        RunError::Setup(format!(
            "{}: cannot lock the pipeline's name: {e}",
            path.display()
        ))
    };
    loop {
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .mode(0o600)
            .custom_flags(libc::O_NOFOLLOW | libc::O_CLOEXEC)
            .open(&path)
            .map_err(cannot)?;
        // SAFETY: flock(2) on a descriptor we own.
        if unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) } != 0 {
            return Err(RunError::AlreadyRunning(pipeline.to_string()));
        }
        // The run before may have removed the file between our open and our lock: then the
        // lock is on a file nobody else will find, so take the new one.
        let same = std::fs::metadata(&path)
            .is_ok_and(|m| file.metadata().is_ok_and(|f| f.ino() == m.ino()));
        if same {
            return Ok(NameLock { path, _file: file });
        }
    }
}

/// Delivers SIGINT, SIGTERM and SIGCHLD to the supervisor loop as channel messages.
fn forward_signals() -> Result<Receiver<i32>, RunError> {
    let mut signals = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGCHLD])
        .map_err(|e| RunError::Setup(format!("cannot handle signals: {e}")))?;
    let (tx, rx) = crossbeam_channel::unbounded();
    std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || {
            for signal in signals.forever() {
                if tx.send(signal).is_err() {
                    break;
                }
            }
        })
        .map_err(|e| RunError::Setup(format!("cannot start the signal thread: {e}")))?;
    Ok(rx)
}

fn ready_pipe() -> std::io::Result<(i32, i32)> {
    let mut fds = [0; 2];
    // SAFETY: fds has room for the two descriptors.
    if unsafe { libc::pipe2(fds.as_mut_ptr(), libc::O_CLOEXEC) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok((fds[0], fds[1]))
}

/// What came of starting a stage.
enum Ready {
    Yes,
    /// It exited before it was ready.
    Exited(ExitStatus),
    TimedOut,
}

/// What the ready pipe said.
enum ReadyByte {
    Yes,
    Exited,
    TimedOut,
}

/// Kills whatever is left of a stage's process group (a command stage's children).
fn stop_group(pid: u32) {
    // SAFETY: plain kill(2); the group may be gone already.
    unsafe { libc::kill(-(pid as i32), libc::SIGKILL) };
}

/// Waits for the stage's one byte on the ready pipe; EOF means it exited first.
fn wait_ready(fd: i32, timeout: Duration) -> ReadyByte {
    let deadline = Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        if left.is_zero() {
            return ReadyByte::TimedOut;
        }
        let mut pfd = libc::pollfd {
            fd,
            events: libc::POLLIN,
            revents: 0,
        };
        // SAFETY: one valid pollfd.
        let n = unsafe { libc::poll(&mut pfd, 1, left.as_millis().min(i32::MAX as u128) as i32) };
        if n < 0 {
            if std::io::Error::last_os_error().kind() == std::io::ErrorKind::Interrupted {
                continue;
            }
            return ReadyByte::Exited;
        }
        if n == 0 {
            return ReadyByte::TimedOut;
        }
        let mut byte = 0u8;
        // SAFETY: reading one byte into a local.
        let read = unsafe { libc::read(fd, (&mut byte as *mut u8).cast(), 1) };
        return if read == 1 {
            ReadyByte::Yes
        } else {
            ReadyByte::Exited
        };
    }
}
