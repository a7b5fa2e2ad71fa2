//! The run's log: one file per stage (and `_launcher.log` for the launcher itself) in
//! `$XDG_STATE_HOME/calflow/logs/<pipeline>/` (default `~/.local/state/calflow/logs/...`),
//! kept after the run and read with `calflow logs STAGE`. A run on a terminal sends its logs
//! there, so that the status view owns the screen; a run whose stderr is not a terminal
//! writes its logs on stderr as plain lines, as before.

use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

/// Set (by `calflow run` on a terminal) to the directory the stages log into; a stage with it
/// writes its end-of-run summary there too, for the view to print after its last redraw.
pub const LOG_DIR_ENV: &str = "CALFLOW_LOG_DIR";

/// The directory of a pipeline's logs.
pub fn log_dir(pipeline: &str) -> PathBuf {
    logs_base().join(pipeline)
}

/// Where every pipeline's logs are.
pub fn logs_base() -> PathBuf {
    let state = std::env::var_os("XDG_STATE_HOME")
        .filter(|v| !v.is_empty())
        .map(PathBuf::from)
        .or_else(|| {
            std::env::var_os("HOME")
                .filter(|v| !v.is_empty())
                .map(|h| PathBuf::from(h).join(".local/state"))
        })
        .unwrap_or_else(std::env::temp_dir);
    state.join("calflow").join("logs")
}

/// The log file of `stage` in `dir`.
pub fn stage_log(dir: &Path, stage: &str) -> PathBuf {
    dir.join(format!("{stage}.log"))
}

/// The end-of-run summary a stage leaves in `dir`.
pub fn summary_file(dir: &Path, stage: &str) -> PathBuf {
    dir.join(format!("{stage}.summary"))
}

/// Starts a run's log in `dir`: the previous run's files go.
pub fn start_run(dir: &Path) -> std::io::Result<()> {
    if dir.exists() {
        for entry in std::fs::read_dir(dir)?.flatten() {
            let _ = std::fs::remove_file(entry.path());
        }
    }
    std::fs::create_dir_all(dir)
}

/// Sends a stage's stderr to its log file when the run logs to files (see [`LOG_DIR_ENV`]).
pub fn redirect(cmd: &mut std::process::Command, stage: &str) {
    let Some(dir) = std::env::var_os(LOG_DIR_ENV) else {
        return;
    };
    let open = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(stage_log(Path::new(&dir), stage));
    if let Ok(file) = open {
        cmd.stderr(file);
    }
}

/// Where this process's own log lines go: stderr, or a file once [`log_to_file`] is called.
static LOG_FILE: Mutex<Option<File>> = Mutex::new(None);

/// From now on this process logs to `path` instead of stderr.
pub fn log_to_file(path: &Path) -> std::io::Result<()> {
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(path)?;
    *LOG_FILE.lock().unwrap_or_else(|e| e.into_inner()) = Some(file);
    Ok(())
}

/// The writer `tracing` logs through.
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let mut file = LOG_FILE.lock().unwrap_or_else(|e| e.into_inner());
        match file.as_mut() {
            Some(file) => file.write(buf),
            None => std::io::stderr().write(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        let mut file = LOG_FILE.lock().unwrap_or_else(|e| e.into_inner());
        match file.as_mut() {
            Some(file) => file.flush(),
            None => std::io::stderr().flush(),
        }
    }
}

/// Whether this process logs to a file (so ANSI colours are off).
pub fn to_file() -> bool {
    LOG_FILE.lock().map(|f| f.is_some()).unwrap_or(false)
}
