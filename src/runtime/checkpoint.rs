//! A stage's checkpoint: its state and how far it had read each input, saved in the run's
//! private directory, so that a stage restarted after a crash picks up where its last
//! checkpoint left off and asks its writers to replay the rest (see [`Input::resume`]).
//!
//! The directory belongs to one `calflow run`: a new run starts every stage afresh, and the
//! launcher removes it when the run ends. State that should outlive a run (the estimator's)
//! is the stage's own file, named in the pipeline.
//!
//! [`Input::resume`]: super::port::Input::resume

use std::marker::PhantomData;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::io::slot_file::{read_newest, SlotFile, SlotReadError};

/// Environment variable naming the run's private directory.
pub const RUN_DIR_ENV: &str = "CALFLOW_RUN_DIR";

/// A checkpoint is saved at least this often while records flow...
const PERIOD: Duration = Duration::from_millis(500);
/// ...and after at most this many records, so that what a restart must have replayed stays
/// within the writers' replay rings (52,428 samples) even at full speed: at millions of records
/// a second, some hundreds of saves a second, each one write in place (see [`SlotFile`]; a
/// save cut short by a crash leaves the one before it, the last whole one, as a rename did).
pub const RECORDS: usize = 32768;

/// At most this many records are sent after the last checkpoint. A live source, which cannot
/// send again what it sent before a crash, numbers on from its checkpoint plus this after a
/// restart, so that its readers take nothing new for something they already had.
pub const MAX_UNSAVED: u64 = (RECORDS + super::port::Qos::MAX_BATCH) as u64;

/// Why a checkpoint could not be read or written. The message names the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{0}: cannot read the checkpoint: {1}")]
    Read(PathBuf, SlotReadError),
    #[error("{0}: not a checkpoint of this stage: {1}")]
    Parse(PathBuf, postcard::Error),
    #[error("{0}: cannot write the checkpoint: {1}")]
    Write(PathBuf, std::io::Error),
    /// Found at the first save, before the stage is ready: a state that would be saved but
    /// never loaded would end the run at the stage's first restart instead.
    #[error("stage `{0}`: its state does not come back from a checkpoint ({1}); a checkpoint holds serde's plain forms: no serde_json::Value, untagged or flattened enums, or skip_serializing_if")]
    Unfit(String, postcard::Error),
}

/// The checkpoint file of one stage, `<stage>.checkpoint` in the run directory, written in
/// place in one of its two copies (a [`SlotFile`]). Without a run directory (a stage started
/// by hand) it keeps nothing.
///
/// The state is kept in postcard's binary form: a stage holding a motion's samples saves
/// hundreds of kilobytes twice a second, which as JSON text took a fifth of the detector's
/// and two fifths of the integrator's CPU at 10 kHz; binary, a float is its eight bytes (a NaN
/// too, which JSON cannot hold). The file is private to the run and never read by a person.
pub struct Checkpoint<S> {
    stage: String,
    path: Option<PathBuf>,
    saved_at: Instant,
    records_since: usize,
    /// Whether a saved state was read back once (see [`CheckpointError::Unfit`]).
    round_tripped: bool,
    /// The file, once this process saved to it.
    file: Option<SlotFile>,
    /// The last state saved, encoded: one buffer for every save.
    encoded: Vec<u8>,
    _state: PhantomData<S>,
}

impl<S: Serialize + DeserializeOwned> Checkpoint<S> {
    pub(crate) fn new(run_dir: Option<&Path>, stage: &str) -> Self {
        Self {
            stage: stage.to_string(),
            path: run_dir.map(|dir| dir.join(format!("{stage}.checkpoint"))),
            saved_at: Instant::now(),
            records_since: 0,
            round_tripped: false,
            file: None,
            encoded: Vec::new(),
            _state: PhantomData,
        }
    }

    /// What this stage's previous process saved in this run, if it crashed.
    pub fn load(&self) -> Result<Option<S>, CheckpointError> {
        let Some(path) = self.path.as_ref().filter(|p| p.exists()) else {
            return Ok(None);
        };
        let bytes = read_newest(path).map_err(|e| CheckpointError::Read(path.clone(), e))?;
        decode(&bytes)
            .map(Some)
            .map_err(|e| CheckpointError::Parse(path.clone(), e))
    }

    /// Counts `records` more as read; whether a checkpoint is due. Save after the output for
    /// those records has been sent: a restart from an older checkpoint sends it again
    /// (readers drop it by sequence number), never less.
    pub fn due(&mut self, records: usize) -> bool {
        self.records_since += records;
        self.records_since > 0
            && (self.records_since >= RECORDS || self.saved_at.elapsed() >= PERIOD)
    }

    /// Saves `state` now: a crash leaves the previous checkpoint whole. The
    /// first save reads the state back (with or without a run directory, so that a stage's
    /// own tests see it too), see [`CheckpointError::Unfit`].
    pub fn save(&mut self, state: &S) -> Result<(), CheckpointError> {
        self.saved_at = Instant::now();
        self.records_since = 0;
        // Encoded into the kept buffer, then written: an error of the disk then says what it
        // was (postcard's writer says only that its buffer is full).
        let mut buffer = std::mem::take(&mut self.encoded);
        buffer.clear();
        let checked =
            postcard::to_extend(state, buffer).and_then(|encoded| match self.round_tripped {
                true => Ok(encoded),
                false => decode::<S>(&encoded).map(|_| encoded),
            });
        self.encoded = checked.map_err(|e| CheckpointError::Unfit(self.stage.clone(), e))?;
        self.round_tripped = true;
        let Some(path) = &self.path else {
            return Ok(());
        };
        // This process's first save makes the file anew: what a crashed predecessor left in it
        // is read already, and its layout is not this process's to know.
        let written = match &mut self.file {
            Some(file) => file.write(&self.encoded),
            None => SlotFile::create(path, &self.encoded).map(|file| self.file = Some(file)),
        };
        written.map_err(|e| CheckpointError::Write(path.clone(), e))
    }
}

/// The state in `bytes`, all of them: more bytes than a state is another stage's state, or a
/// longer one cut and padded, not this one's.
fn decode<S: DeserializeOwned>(bytes: &[u8]) -> Result<S, postcard::Error> {
    match postcard::take_from_bytes(bytes)? {
        (state, []) => Ok(state),
        _ => Err(postcard::Error::DeserializeBadEncoding),
    }
}

/// The launcher's side: creates the run directory, readable by this user only, and removes
/// it when dropped. Directories of earlier runs whose launcher died are removed too.
pub struct RunDir {
    path: PathBuf,
}

impl RunDir {
    pub fn create(pipeline: &str) -> std::io::Result<Self> {
        let base = std::env::temp_dir();
        remove_abandoned(&base, &Self::prefix(pipeline));
        let path = Self::path_of(pipeline, std::process::id());
        if path.exists() {
            std::fs::remove_dir_all(&path)?;
        }
        std::os::unix::fs::DirBuilderExt::mode(&mut std::fs::DirBuilder::new(), 0o700)
            .create(&path)?;
        Ok(Self { path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Where the launcher `pid` of `pipeline` in this domain has its run directory.
    pub fn path_of(pipeline: &str, pid: u32) -> PathBuf {
        std::env::temp_dir().join(format!("{}{pid}", Self::prefix(pipeline)))
    }

    fn prefix(pipeline: &str) -> String {
        format!("calflow-{pipeline}{}-", super::domain::suffix())
    }
}

/// Made in the run directory by a launcher stopping a run that failed, so that a stage told to
/// stop knows whether what it holds is a result (the user stopped the run) or not.
const FAILED_MARK: &str = "failed";

impl RunDir {
    /// Says to the stages, before they are stopped, that the run failed.
    pub fn mark_failed(&self) {
        let _ = std::fs::write(self.path.join(FAILED_MARK), b"");
    }
}

/// The file in which a stage that ends the run leaves its reason for the launcher.
fn fatal_reason_file(run_dir: &Path, stage: &str) -> PathBuf {
    run_dir.join(format!("{stage}.fatal"))
}

/// Leaves `reason` (one line) for the launcher, which ends the run with it: the run's last
/// line then says what happened, not only which stage ended it. Whether it was left (not
/// without a launcher, or if the run directory cannot be written).
pub fn leave_fatal_reason(stage: &str, reason: &str) -> bool {
    std::env::var_os(RUN_DIR_ENV).is_some_and(|dir| {
        std::fs::write(fatal_reason_file(Path::new(&dir), stage), reason).is_ok()
    })
}

impl RunDir {
    /// What a stage that ended the run left as its reason (see [`leave_fatal_reason`]).
    pub fn fatal_reason(&self, stage: &str) -> Option<String> {
        let text = std::fs::read_to_string(fatal_reason_file(&self.path, stage)).ok()?;
        let line = text.lines().next()?.trim();
        (!line.is_empty()).then(|| line.to_string())
    }
}

/// Whether this stage's run is being stopped because it failed (never, without a launcher).
pub fn run_failed() -> bool {
    std::env::var_os(RUN_DIR_ENV).is_some_and(|dir| Path::new(&dir).join(FAILED_MARK).exists())
}

impl Drop for RunDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.path);
    }
}

/// Removes `base/<prefix><pid>` for every pid that is no longer running.
fn remove_abandoned(base: &Path, prefix: &str) {
    let Ok(entries) = std::fs::read_dir(base) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        let Some(pid) = name
            .strip_prefix(prefix)
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if !Path::new(&format!("/proc/{pid}")).exists() {
            let _ = std::fs::remove_dir_all(entry.path());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn saves_when_due_and_loads_what_it_saved() {
        let dir =
            std::env::temp_dir().join(format!("calflow-checkpoint-test-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let mut checkpoint = Checkpoint::<Vec<u64>>::new(Some(&dir), "stage");
        assert!(
            checkpoint.load().unwrap().is_none(),
            "nothing before the first save"
        );
        if checkpoint.due(1) {
            checkpoint.save(&vec![1]).unwrap();
        }
        assert!(
            checkpoint.load().unwrap().is_none(),
            "one record is not yet due"
        );
        assert!(checkpoint.due(RECORDS));
        checkpoint.save(&vec![1, 2]).unwrap();
        assert_eq!(checkpoint.load().unwrap(), Some(vec![1, 2]));
        std::fs::write(dir.join("stage.checkpoint"), "{").unwrap();
        let error = checkpoint.load().unwrap_err().to_string();
        assert!(error.contains("stage.checkpoint"), "{error}");
        assert!(
            error.contains("neither of its two copies is whole"),
            "{error}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// A float comes back bit for bit, NaN included; a checkpoint holding more than the state
    /// (another stage's, a longer one) is refused rather than read in part.
    #[test]
    fn keeps_floats_exactly_and_refuses_what_is_not_a_whole_state() {
        let dir = tempfile::tempdir().unwrap();
        let mut checkpoint = Checkpoint::<(f64, f64, u64)>::new(Some(dir.path()), "stage");
        let state = (0.1 + 0.2, f64::NAN, 7);
        checkpoint.save(&state).unwrap();
        let (a, nan, n) = checkpoint.load().unwrap().unwrap();
        assert_eq!((a.to_bits(), nan.is_nan(), n), (state.0.to_bits(), true, 7));
        let mut longer = Checkpoint::<(f64, f64, u64, u64)>::new(Some(dir.path()), "stage");
        longer.save(&(1.0, 2.0, 3, 4)).unwrap();
        let error = checkpoint.load().unwrap_err().to_string();
        assert!(error.contains("not a checkpoint of this stage"), "{error}");
    }

    /// Saves go in place, alternately into the file's two copies: every save is read back,
    /// through a state outgrowing the file, and a restarted process's first save starts the
    /// file anew.
    #[test]
    fn every_save_in_place_is_the_one_loaded() {
        let dir = tempfile::tempdir().unwrap();
        let mut checkpoint = Checkpoint::<Vec<u64>>::new(Some(dir.path()), "stage");
        for n in [1, 2, 3, 2000, 5, 6] {
            let state: Vec<u64> = (0..n).collect();
            checkpoint.save(&state).unwrap();
            assert_eq!(checkpoint.load().unwrap(), Some(state));
        }
        let mut restarted = Checkpoint::<Vec<u64>>::new(Some(dir.path()), "stage");
        assert_eq!(restarted.load().unwrap(), Some((0..6).collect()));
        restarted.save(&vec![9]).unwrap();
        assert_eq!(restarted.load().unwrap(), Some(vec![9]));
    }

    /// A state that serde can save but not read back in a binary form is refused at the first
    /// save, naming the stage: not at its first restart, mid-run.
    #[test]
    fn a_state_that_does_not_come_back_is_refused_at_the_first_save() {
        #[derive(Serialize, serde::Deserialize)]
        struct Skipping {
            #[serde(skip_serializing_if = "Option::is_none")]
            a: Option<u32>,
            b: u32,
        }
        let mut checkpoint = Checkpoint::<Skipping>::new(None, "mine");
        let error = checkpoint.save(&Skipping { a: None, b: 0 }).unwrap_err();
        assert!(matches!(error, CheckpointError::Unfit(..)), "{error}");
        assert!(error
            .to_string()
            .starts_with("stage `mine`: its state does not come back"));
        let mut checkpoint = Checkpoint::<serde_json::Value>::new(None, "json");
        let error = checkpoint.save(&serde_json::json!({"a": 1})).unwrap_err();
        assert!(matches!(error, CheckpointError::Unfit(..)), "{error}");
    }

    #[test]
    fn without_a_run_directory_nothing_is_kept() {
        let mut checkpoint = Checkpoint::<u32>::new(None, "stage");
        checkpoint.save(&7).unwrap();
        assert!(checkpoint.load().unwrap().is_none());
    }
}
