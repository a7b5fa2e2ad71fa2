//! `kind = "rls"`: the recursive least-squares estimator. Takes rests and motion regressors,
//! matches motions to references (a file, or live `calflow mark`), updates the estimate once
//! per equation, and after each update publishes it, rewrites the calibration JSON and saves
//! its state, all atomically, so a restart resumes where it stopped.

use std::path::PathBuf;
use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use super::{KeyDefault, KeyError, Keys, KindSpec, PortSpec, ValueType};
use crate::calib::calibrator::{Calibrator, CalibratorConfig, Status};
use crate::calib::params::{ModelKind, Thermal};
use crate::calib::references::{check_face_angle, Faces};
use crate::io::references::{self, Reference};
use crate::io::streamed::previous_name;
use std::rc::Rc;

use crate::pipeline::{Access, PathKey};
use crate::runtime::driver::{drive, stats, Ending, Stage, Step};
use crate::runtime::port::{Input, InputEvents, Output, OutputPort};
use crate::runtime::records::{
    segment_kind, CalibrationRecord, Record, RegressorRecord, THERMAL_NAMES,
};
use crate::runtime::stage::StageContext;
use crate::runtime::status::StageStats;

/// How often new readers of the calibration are connected (and the counters published).
const CONNECT_PERIOD: std::time::Duration = std::time::Duration::from_millis(100);

pub const SPEC: KindSpec = KindSpec {
    kind: "rls",
    summary: "estimates T, S and b by recursive least squares, one update per equation",
    latency_ms: 10.0,
    inputs: &[PortSpec {
        name: "regressors",
        record: RegressorRecord::TYPE_NAME,
        required: true,
        help: "rests and motion regressors (`integrate/regressors`)",
    }],
    outputs: &[PortSpec {
        name: "calibration",
        record: CalibrationRecord::TYPE_NAME,
        required: false,
        help: "the estimate after every update, with standard deviations",
    }],
    keys: Config::SPECS,
    check: super::check::<Config>,
    paths: &[
        PathKey {
            not_paths: &["live", "none"],
            ..PathKey::new("references", Access::Follow)
        },
        PathKey::new("output", Access::Replace),
        PathKey::new("state", Access::Replace),
    ],
    run: Some(run),
};

stage_keys! {
    struct Config {
        references: String = KeyDefault::Str("live"),
            "a references TOML (re-read when it changes), `live` for `calflow mark`, or `none`: every rest of unknown orientation";
        output: Option<String> = KeyDefault::Optional(ValueType::String),
            "the calibration JSON kept current (rewritten atomically after each update)";
        state: Option<String> = KeyDefault::Optional(ValueType::String),
            "where the estimate is saved for a later session (the one it replaces is kept as NAME.prev)";
        resume: bool = KeyDefault::Bool(false),
            "start from the estimate saved in `state` (made under the same model, thermal, gravity, forgetting, rail_up, faces and face_angle) instead of afresh";
        model: String = KeyDefault::Str("quadratic"),
            "linear (T, b), quadratic (T, diagonal S, b) or full (T, S, b)";
        thermal: String = KeyDefault::Str("none"),
            "temperature terms: none, linear (scale and bias linear in temperature) or quadratic (bias quadratic); needs samples with `temp` (docs/thermal.md)";
        gravity: f64 = KeyDefault::Float(crate::calib::model::STANDARD_GRAVITY),
            "local gravity, m/s^2";
        forgetting: f64 = KeyDefault::Float(1.0),
            "forgetting factor in (0, 1]; below 1 tracks slow drift";
        sensor: Option<String> = KeyDefault::Optional(ValueType::String),
            "the sensor's id, written into the calibration JSON";
        rail_up: String = KeyDefault::Str("+z"),
            "the face up at the rests of the rail, or `unknown`";
        faces: String = KeyDefault::Str("marked"),
            "`marked`: only references declare a rest's face; `auto`: a rest no reference declares is declared the face its mean points to, when within `face_angle` of a sensor axis";
        face_angle: f64 = KeyDefault::Float(crate::calib::references::DEFAULT_FACE_ANGLE),
            "`faces = \"auto\"`: how far a rest's mean may point from a sensor axis, degrees (at most 45)";
    }
}

impl Config {
    fn source(&self) -> Source {
        match self.references.as_str() {
            "live" => Source::Live,
            "none" => Source::None,
            path => Source::File(PathBuf::from(path)),
        }
    }
}

impl Keys for Config {
    fn check(&self) -> Result<(), KeyError> {
        calibrator_config(self, &self.source())?;
        if self.resume && self.state.is_none() {
            return Err(KeyError::new(
                "resume",
                "needs `state`, the file to resume from",
            ));
        }
        Ok(())
    }

    fn check_files(&self) -> Result<(), KeyError> {
        for (key, path) in [("output", &self.output), ("state", &self.state)] {
            if let Some(path) = path {
                super::writable(key, path)?;
            }
        }
        match &self.state {
            Some(path) if self.resume && !std::path::Path::new(path).is_file() => {
                Err(KeyError::new(
                    "resume",
                    format!("`state` file `{path}` does not exist: nothing to resume from"),
                ))
            }
            _ => Ok(()),
        }
    }
}

/// Where references come from.
enum Source {
    File(PathBuf),
    Live,
    None,
}

/// What survives a restart: the estimator and how far it had read.
#[derive(Serialize, Deserialize)]
struct State {
    calibrator: Calibrator,
    /// Where in the session the last regressor record used stands (see [`position`]).
    last_regressor: Option<(f64, u32)>,
    /// References taken from the file or from marks.
    references_used: usize,
    /// Sequence number of the next calibration record, so a restart continues the stream.
    next_calibration: u64,
    /// Whether the files this session replaces were kept as `NAME.prev`.
    kept_previous: bool,
    /// The sequence number of the next regressor record, for a restart in this run.
    #[serde(default)]
    regressors_next: u64,
    /// The ids of the live marks taken and the motions seen, to answer `calflow mark`.
    #[serde(default)]
    marks: super::live_marks::TakenMarks,
}

/// A regressor record's place in the session: the end of the rest that closed it (a motion is
/// closed by the rest after it and sent just after that rest). Unlike sequence numbers, which
/// start over when `integrate` restarts, source time only grows, so a restarted estimator can
/// tell the records it has used (replayed from the edge's history) from new ones.
fn position(r: &RegressorRecord) -> (f64, u32) {
    match r.kind {
        segment_kind::REST => (r.t1, 0),
        _ => (r.after.t1, 1),
    }
}

pub use super::live_marks::marks_service;

fn calibrator_config(config: &Config, source: &Source) -> Result<CalibratorConfig, KeyError> {
    let bad = KeyError::new;
    let model: ModelKind = config.model.parse().map_err(|e: String| bad("model", e))?;
    let thermal: Thermal = config
        .thermal
        .parse()
        .map_err(|e: String| bad("thermal", e))?;
    if !(config.gravity.is_finite() && config.gravity > 0.0) {
        return Err(bad(
            "gravity",
            format!("must be positive, not {}", config.gravity),
        ));
    }
    if !(config.forgetting > 0.0 && config.forgetting <= 1.0) {
        return Err(bad(
            "forgetting",
            format!("must be in (0, 1], not {}", config.forgetting),
        ));
    }
    let faces: Faces = config.faces.parse().map_err(|e: String| bad("faces", e))?;
    check_face_angle(config.face_angle).map_err(|m| bad("face_angle", m))?;
    let rail_up = match config.rail_up.as_str() {
        "unknown" => None,
        face => Some(references::parse_axis(face).map_err(|m| bad("rail_up", m))?),
    };
    Ok(CalibratorConfig {
        model,
        gravity: config.gravity,
        forgetting: config.forgetting,
        references: !matches!(source, Source::None),
        rail_up,
        faces,
        face_angle: config.face_angle,
        thermal,
        ..CalibratorConfig::default()
    })
}

/// The references file, re-read when it changes on disk (the sim writes it after this stage
/// starts; an operator may add to it as the session goes).
struct ReferenceFile {
    path: PathBuf,
    seen: Option<SystemTime>,
}

impl ReferenceFile {
    /// All references, if the file changed since the last look.
    fn changed(&mut self) -> anyhow::Result<Option<Vec<Reference>>> {
        let Ok(modified) = std::fs::metadata(&self.path).and_then(|m| m.modified()) else {
            return Ok(None);
        };
        if self.seen == Some(modified) {
            return Ok(None);
        }
        self.seen = Some(modified);
        Ok(Some(references::load(&self.path)?))
    }
}

/// The estimate as a record, with per-entry standard deviations and the unobservable mask.
fn record(state: &State, t: f64) -> CalibrationRecord {
    let calibrator = &state.calibrator;
    let status = calibrator.status();
    let kind = calibrator.config().model;
    let mut r = CalibrationRecord::from_model(&status.model, calibrator.config().gravity);
    r.t = t;
    r.equations = calibrator.rows().count() as u64;
    r.rejected = calibrator.rejections().len() as u64;
    r.model = kind as u32;
    r.references = state.references_used as u64;
    r.motions = calibrator.motions() as u64;
    let names = kind.names();
    let bit = |index: usize, position: usize, r: &mut CalibrationRecord| {
        if status.unobservable.contains(&names[index]) {
            r.unobservable |= 1 << position;
        }
    };
    for row in 0..3 {
        for col in 0..3 {
            let i = kind.t_index(row, col);
            r.std_t[3 * row + col] = status.std[i];
            bit(i, 3 * row + col, &mut r);
            if let Some(i) = kind.s_index(row, col) {
                r.std_s[3 * row + col] = status.std[i];
                bit(i, 9 + 3 * row + col, &mut r);
            }
        }
        let i = kind.b_index(row);
        r.std_b[row] = status.std[i];
        bit(i, 18 + row, &mut r);
    }
    thermal_terms(calibrator, &status, &mut r);
    let suspects = calibrator.suspect_slides();
    r.suspects = suspects.len() as u64;
    if let Some(worst) = suspects.iter().max_by(|a, b| a.score.total_cmp(&b.score)) {
        let slide = &worst.slide;
        r.suspect_reference = slide.motion as u64 + 1;
        r.suspect_t0 = slide.t0;
        r.suspect_t1 = slide.t1;
        r.suspect_direction = slide.direction.into();
        r.suspect_distance = slide.distance;
        r.suspect_residual = worst.residual.norm();
        r.suspect_score = worst.score;
    }
    r
}

/// The thermal terms' standard deviations and unobservable bits, the temperatures the rests
/// covered, and the terms the estimator fits (even while they are zero).
fn thermal_terms(calibrator: &Calibrator, status: &Status, r: &mut CalibrationRecord) {
    let layout = calibrator.config().layout();
    r.thermal = layout.thermal as u32;
    if let Some(coverage) = status.coverage {
        r.temp_range = [coverage.low, coverage.high];
        r.temp_levels = coverage.levels as u32;
    }
    let names = layout.names();
    for k in 0..THERMAL_NAMES.len() {
        let Some(i) = layout.thermal_term_index(k) else {
            continue;
        };
        let std = [
            &mut r.std_thermal_scale,
            &mut r.std_thermal_bias,
            &mut r.std_thermal_bias2,
        ];
        std[k / 3][k % 3] = status.std[i];
        if status.unobservable.contains(&names[i]) {
            r.thermal_unobservable |= 1 << k;
        }
    }
}

struct Rls {
    regressors: Input<RegressorRecord>,
    marks: Option<super::live_marks::LiveMarks>,
    output: Output<CalibrationRecord>,
    file: Option<ReferenceFile>,
    output_path: Option<PathBuf>,
    sensor: Option<String>,
    state_path: Option<PathBuf>,
    state: State,
    keys: SessionKeys,
    last_t: f64,
    last_hints: Vec<String>,
}

fn run(ctx: &mut StageContext) -> anyhow::Result<Ending> {
    drive(ctx, Rls::open)
}

impl Rls {
    fn open(ctx: &StageContext, resumed: Option<State>) -> anyhow::Result<Self> {
        let config: Config = ctx.config()?;
        let source = config.source();
        let state_path = config.state.as_ref().map(PathBuf::from);
        let keys = SessionKeys::of(&config);
        let state = match resumed {
            // A restart in this run: the checkpoint has everything.
            Some(state) => state,
            None => {
                let calibrator = match (&state_path, config.resume) {
                    (Some(path), true) => saved::resume(path, &keys)?,
                    (path, _) => {
                        if let Some(path) = path.as_ref().filter(|p| p.exists()) {
                            tracing::info!(
                                "{}: a saved estimate, not resumed (set `resume = true` to add this session to it); it is kept as {} once this session has its own",
                                path.display(),
                                previous_name(path).display()
                            );
                        }
                        Calibrator::new(calibrator_config(&config, &source)?)
                    }
                };
                State {
                    calibrator,
                    last_regressor: None,
                    references_used: 0,
                    next_calibration: 0,
                    kept_previous: false,
                    regressors_next: 0,
                    marks: Default::default(),
                }
            }
        };
        let file = match &source {
            Source::File(path) => Some(ReferenceFile {
                path: path.clone(),
                seen: None,
            }),
            _ => None,
        };
        let regressors = ctx.input::<RegressorRecord>("regressors")?;
        // The edge's history hands a restarted estimator what it missed; what it had is
        // dropped by seq (and by session time, see `position`).
        regressors.expect_from(state.regressors_next);
        let marks = match source {
            Source::Live => Some(super::live_marks::LiveMarks::open(
                ctx.node(),
                &ctx.spec().pipeline,
            )?),
            _ => None,
        };
        let mut output = ctx.output::<CalibrationRecord>("calibration")?;
        output.resume_at(state.next_calibration);
        Ok(Self {
            regressors,
            marks,
            output,
            file,
            output_path: config.output.as_ref().map(PathBuf::from),
            sensor: config.sensor.clone(),
            state_path,
            state,
            keys,
            last_t: 0.0,
            last_hints: Vec::new(),
        })
    }

    /// Publishes the estimate and rewrites the calibration and state files, each atomically.
    /// A file is replaced only by an estimate that rests on data, and the first time in a
    /// session the file it replaces is kept as `NAME.prev`.
    fn publish(&mut self) -> anyhow::Result<()> {
        let state = &mut self.state;
        self.output.send(&mut [record(state, self.last_t)])?;
        state.next_calibration = self.output.next_seq();
        if state.calibrator.rows().count() == 0 {
            return Ok(());
        }
        if !state.kept_previous {
            for path in self.output_path.iter().chain(&self.state_path) {
                saved::keep_previous(path)?;
            }
            state.kept_previous = true;
        }
        if let Some(path) = &self.output_path {
            let mut file = state.calibrator.calibration_file();
            file.sensor = self.sensor.clone();
            file.save(path)?;
        }
        if let Some(path) = &self.state_path {
            saved::save(path, &self.keys, &state.calibrator)?;
        }
        Ok(())
    }
}

impl Stage for Rls {
    type State = State;
    // The calibration edge hands its history to a restarted corrector only when this side
    // updates its connections, so tick often: a restarted `correct` is correcting again
    // within a tick.
    const TICK: std::time::Duration = CONNECT_PERIOD;

    fn listeners(&self) -> Vec<Rc<InputEvents>> {
        let mut listeners = vec![self.regressors.listener_handle()];
        listeners.extend(self.marks.as_ref().map(|m| m.listener_handle()));
        listeners
    }

    fn step(&mut self, _: &StageContext) -> anyhow::Result<Step> {
        let state = &mut self.state;
        let before = (
            state.calibrator.rows().count(),
            state.references_used,
            state.calibrator.motions(),
        );
        let mut new_references = Vec::new();
        if let Some(file) = self.file.as_mut() {
            if let Some(all) = file.changed()? {
                new_references.extend(all.into_iter().skip(state.references_used));
            }
        }
        if let Some(marks) = &self.marks {
            new_references.extend(marks.receive(&mut state.marks, state.references_used)?);
        }
        for reference in new_references {
            state.references_used += 1;
            state.calibrator.push_reference(reference)?;
        }
        let mut failure = None;
        let last_t = &mut self.last_t;
        self.regressors.drain(|batch, _| {
            for r in batch {
                let at = position(r);
                if failure.is_some() || state.last_regressor.is_some_and(|last| at <= last) {
                    continue;
                }
                let pushed = match r.kind {
                    segment_kind::REST => state.calibrator.push_rest((&r.before).into()),
                    _ => {
                        state.marks.motion(r.t0, r.t1);
                        state.calibrator.push_motion(r.regressors())
                    }
                };
                if let Err(e) = pushed {
                    failure = Some(e);
                }
                state.last_regressor = Some(at);
                *last_t = r.t1;
            }
        })?;
        if let Some(e) = failure {
            return Err(e.into());
        }
        let ended = self.regressors.ended();
        if ended {
            state.calibrator.finish()?;
        }
        // A new reference or motion is published even before it gives an equation: the
        // status view follows the motions and references as they come.
        let after = (
            state.calibrator.rows().count(),
            state.references_used,
            state.calibrator.motions(),
        );
        if after != before {
            self.publish()?;
            let status = self.state.calibrator.status();
            // Say what is still missing when that changes, not at every update. The status
            // view's `next:` line says the same; at info level these would crowd a terminal.
            if status.hints != self.last_hints {
                for hint in &status.hints {
                    tracing::debug!("poorly determined: {hint}");
                }
                if status.hints.is_empty() {
                    tracing::info!("every parameter is determined");
                }
                self.last_hints = status.hints;
            }
        }
        // Answered once published, so that a mark's answer never runs ahead of the estimate.
        if let Some(marks) = &self.marks {
            marks.answer(&self.state.marks)?;
        }
        Ok(Step::done_if(ended))
    }

    fn finish(&mut self, ctx: &StageContext) -> anyhow::Result<()> {
        self.publish()?;
        if let Some(marks) = &self.marks {
            marks.end();
        }
        if self.output_path.is_some() {
            print_summary(ctx.name(), &self.state.calibrator.summary());
        }
        Ok(())
    }

    fn state(&mut self) -> anyhow::Result<&State> {
        self.state.regressors_next = self.regressors.next_seq().unwrap_or(0);
        Ok(&self.state)
    }

    fn outputs(&self) -> Vec<&dyn OutputPort> {
        vec![&self.output]
    }

    fn stats(&self) -> StageStats {
        let mut inputs = vec![self.regressors.counters()];
        inputs.extend(self.marks.as_ref().map(|m| m.counters()));
        stats(&inputs, &[self.output.counters()], 0)
    }
}

/// The keys an estimate depends on: a saved estimate resumes only under the same ones.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
struct SessionKeys {
    model: String,
    /// Saved before the thermal terms: `none`.
    #[serde(default = "no_thermal")]
    thermal: String,
    gravity: f64,
    forgetting: f64,
    rail_up: String,
    /// Saved before faces could be found from the data: `marked`.
    #[serde(default = "marked")]
    faces: String,
    #[serde(default = "default_face_angle")]
    face_angle: f64,
}

fn no_thermal() -> String {
    Thermal::None.name().into()
}

fn marked() -> String {
    Faces::Marked.name().into()
}

fn default_face_angle() -> f64 {
    crate::calib::references::DEFAULT_FACE_ANGLE
}

impl SessionKeys {
    fn of(config: &Config) -> Self {
        Self {
            model: config.model.clone(),
            thermal: config.thermal.clone(),
            gravity: config.gravity,
            forgetting: config.forgetting,
            rail_up: config.rail_up.clone(),
            faces: config.faces.clone(),
            face_angle: config.face_angle,
        }
    }
}

/// The estimator's file named by `state`: what a later session resumes from, explicitly.
mod saved {
    use std::path::Path;

    use serde::{Deserialize, Serialize};

    use super::SessionKeys;
    use crate::calib::calibrator::Calibrator;
    use crate::io::streamed::previous_name;

    /// Version of the file's layout.
    const FORMAT: u32 = 2;

    /// Saved with a borrowed calibrator (`&Calibrator`), read back with an owned one.
    #[derive(Serialize, Deserialize)]
    struct SavedEstimate<C = Calibrator> {
        format: u32,
        /// When it was saved, seconds since 1970 (UTC).
        saved_at: f64,
        keys: SessionKeys,
        calibrator: C,
    }

    /// Renames `path`, if it exists, to `NAME.prev`, replacing an older one.
    pub fn keep_previous(path: &Path) -> anyhow::Result<()> {
        match std::fs::rename(path, previous_name(path)) {
            Err(e) if e.kind() != std::io::ErrorKind::NotFound => Err(anyhow::anyhow!(
                "{}: cannot keep it as {}: {e}",
                path.display(),
                previous_name(path).display()
            )),
            _ => Ok(()),
        }
    }

    pub fn save(path: &Path, keys: &SessionKeys, calibrator: &Calibrator) -> anyhow::Result<()> {
        let saved_at = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        let file = SavedEstimate {
            format: FORMAT,
            saved_at,
            keys: keys.clone(),
            calibrator,
        };
        // Streamed into the file: the estimator's history, as text, grows with the session.
        crate::io::atomic::write_with(path, |w| {
            serde_json::to_writer(w, &file).map_err(std::io::Error::from)
        })
        .map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", path.display()))
    }

    /// The estimate saved in `path`, to which this session's equations are added: refused
    /// when it was made under other keys.
    pub fn resume(path: &Path, keys: &SessionKeys) -> anyhow::Result<Calibrator> {
        let text = std::fs::read_to_string(path).map_err(|e| {
            anyhow::anyhow!(
                "{}: cannot resume from it (`resume = true`): {e}",
                path.display()
            )
        })?;
        let saved: SavedEstimate = serde_json::from_str(&text).map_err(|e| {
            anyhow::anyhow!(
                "{}: not a saved estimate of this calflow: {e}",
                path.display()
            )
        })?;
        let differ = |key: &str, saved: String, now: String| {
            anyhow::anyhow!(
                "{}: saved with `{key}` = {saved}, this stage has {now}: resume only under the keys it was made with",
                path.display()
            )
        };
        if saved.keys.model != keys.model {
            return Err(differ("model", saved.keys.model, keys.model.clone()));
        }
        if saved.keys.thermal != keys.thermal {
            return Err(differ("thermal", saved.keys.thermal, keys.thermal.clone()));
        }
        if saved.keys.gravity != keys.gravity {
            return Err(differ(
                "gravity",
                saved.keys.gravity.to_string(),
                keys.gravity.to_string(),
            ));
        }
        if saved.keys.forgetting != keys.forgetting {
            return Err(differ(
                "forgetting",
                saved.keys.forgetting.to_string(),
                keys.forgetting.to_string(),
            ));
        }
        if saved.keys.rail_up != keys.rail_up {
            return Err(differ("rail_up", saved.keys.rail_up, keys.rail_up.clone()));
        }
        if saved.keys.faces != keys.faces {
            return Err(differ("faces", saved.keys.faces, keys.faces.clone()));
        }
        if saved.keys.face_angle != keys.face_angle {
            return Err(differ(
                "face_angle",
                saved.keys.face_angle.to_string(),
                keys.face_angle.to_string(),
            ));
        }
        tracing::info!(
            "resuming the estimate saved in {} ({} equations): this session's add to it",
            path.display(),
            saved.calibrator.rows().count()
        );
        Ok(saved.calibrator)
    }
}

/// The end-of-run summary: on stderr, or, when the run logs to files (on a terminal, where
/// the status view owns the screen), into the log directory for the view to print last.
fn print_summary(stage: &str, summary: &str) {
    use crate::runtime::logs;
    if let Some(dir) = std::env::var_os(logs::LOG_DIR_ENV) {
        let path = logs::summary_file(std::path::Path::new(&dir), stage);
        if crate::io::atomic::write(&path, summary.as_bytes()).is_ok() {
            return;
        }
    }
    eprint!("{summary}");
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::harness::Harness;

    /// A session's regressors with their references through the real stage, in-process:
    /// the last estimate uses every motion and is close to the simulated truth.
    #[test]
    fn a_session_is_estimated_close_to_the_truth() {
        let dir = tempfile::tempdir().unwrap();
        let (regressors, scenario) = super::super::test_regressors();
        let refs = dir.path().join("refs.toml");
        std::fs::write(&refs, crate::io::references::to_toml(&scenario.references)).unwrap();
        let keys = format!("references = {:?}", refs.display().to_string());
        let mut stage = Harness::new("rls", &keys)
            .output::<CalibrationRecord>("calibration")
            .start()
            .unwrap();
        stage.send("regressors", &regressors).unwrap();
        stage.end_input::<RegressorRecord>("regressors").unwrap();
        assert_eq!(stage.finish().unwrap(), Ending::Finished);
        let last = *stage
            .received::<CalibrationRecord>("calibration")
            .last()
            .unwrap();
        assert_eq!(last.references as usize, scenario.references.len());
        let model = last.model();
        let truth = &scenario.truth.model;
        assert!(
            (model.t - truth.t).abs().max() < 1e-2,
            "{model:?} vs {truth:?}"
        );
        assert!(
            (model.b - truth.b).abs().max() < 1e-2,
            "{model:?} vs {truth:?}"
        );
    }

    #[test]
    fn resuming_needs_a_state_file() {
        let table: toml::Table = toml::from_str(
            "references = \"live\"\nmodel = \"quadratic\"\nthermal = \"none\"\ngravity = 9.8\nforgetting = 1.0\nrail_up = \"+z\"\nfaces = \"marked\"\nface_angle = 10.0\nresume = true",
        )
        .unwrap();
        assert_eq!(Config::parse(&table).unwrap_err().key, "resume");
    }

    #[test]
    fn faces_and_their_angle_are_checked_by_key() {
        let keys = |faces: &str, angle: f64| {
            let text = format!(
                "references = \"none\"\nmodel = \"quadratic\"\nthermal = \"none\"\ngravity = 9.8\nforgetting = 1.0\nrail_up = \"+z\"\nresume = false\nfaces = \"{faces}\"\nface_angle = {angle:?}"
            );
            Config::parse(&toml::from_str(&text).unwrap())
        };
        let config = keys("auto", 5.0).unwrap();
        let calibrator = calibrator_config(&config, &config.source()).unwrap();
        assert_eq!(calibrator.faces, Faces::Auto);
        assert_eq!(calibrator.face_angle, 5.0);
        let err = keys("cube", 10.0).unwrap_err();
        assert_eq!(err.key, "faces");
        assert!(err.message.contains("marked or auto"), "{err}");
        assert_eq!(keys("auto", 60.0).unwrap_err().key, "face_angle");
        assert_eq!(keys("auto", 0.0).unwrap_err().key, "face_angle");
    }
}
