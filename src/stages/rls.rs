//! `kind = "rls"`: the recursive least-squares estimator. Takes rests and motion regressors,
//! matches motions to references (a file, or live `calflow mark`), updates the estimate once
//! per equation, and after each update publishes it, rewrites the calibration JSON and saves
//! its state, all atomically, so a restart resumes where it stopped.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use super::{KeyDefault, KeySpec, KindSpec, PortSpec, ValueType};
use crate::calib::calibrator::{Calibrator, CalibratorConfig};
use crate::calib::params::ModelKind;
use crate::io::references::{self, Reference};
use crate::runtime::port::{Flavour, Input};
use crate::runtime::records::{
    segment_kind, CalibrationRecord, Record, ReferenceRecord, RegressorRecord,
};
use crate::runtime::stage::{Flow, StageContext, Wake};

/// How often new readers of the calibration are connected (and the counters published).
const CONNECT_PERIOD: std::time::Duration = std::time::Duration::from_millis(100);

pub const SPEC: KindSpec = KindSpec {
    kind: "rls",
    summary: "estimates T, S and b by recursive least squares, one update per equation",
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
    keys: &[
        KeySpec {
            name: "references",
            default: KeyDefault::Str("live"),
            help: "a references TOML (re-read when it changes), `live` for `calflow mark`, or `none`: every rest of unknown orientation",
        },
        KeySpec {
            name: "output",
            default: KeyDefault::Optional(ValueType::String),
            help: "the calibration JSON kept current (rewritten atomically after each update)",
        },
        KeySpec {
            name: "state",
            default: KeyDefault::Optional(ValueType::String),
            help: "the estimator's saved state; resumed from at start when it exists",
        },
        KeySpec {
            name: "model",
            default: KeyDefault::Str("quadratic"),
            help: "linear (T, b), quadratic (T, diagonal S, b) or full (T, S, b)",
        },
        KeySpec {
            name: "gravity",
            default: KeyDefault::Float(crate::calib::model::STANDARD_GRAVITY),
            help: "local gravity, m/s^2",
        },
        KeySpec {
            name: "forgetting",
            default: KeyDefault::Float(1.0),
            help: "forgetting factor in (0, 1]; below 1 tracks slow drift",
        },
        KeySpec {
            name: "rail_up",
            default: KeyDefault::Str("+z"),
            help: "the face up at the rests of the rail, or `unknown`",
        },
    ],
    run: Some(run),
};

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct Config {
    references: String,
    output: Option<String>,
    state: Option<String>,
    model: String,
    gravity: f64,
    forgetting: f64,
    rail_up: String,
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

/// The service `calflow mark` publishes to, and every `rls` stage of the pipeline reads.
pub fn marks_service(pipeline: &str) -> String {
    crate::runtime::port::lossless_name(pipeline, "_operator", "marks")
}

fn calibrator_config(
    config: &Config,
    source: &Source,
    stage: &str,
) -> anyhow::Result<CalibratorConfig> {
    let bad = |key: &str, m: String| anyhow::anyhow!("stage `{stage}`: `{key}`: {m}");
    let model: ModelKind = config.model.parse().map_err(|e: String| bad("model", e))?;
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
    r
}

fn run(ctx: &mut StageContext) -> anyhow::Result<()> {
    let config: Config = ctx.config()?;
    let source = match config.references.as_str() {
        "live" => Source::Live,
        "none" => Source::None,
        path => Source::File(PathBuf::from(path)),
    };
    let state_path = config.state.as_ref().map(PathBuf::from);
    let mut state = match state_path.as_deref().filter(|p| p.exists()) {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", path.display()))?;
            let state: State = serde_json::from_str(&text)
                .map_err(|e| anyhow::anyhow!("{}: not an estimator state: {e}", path.display()))?;
            tracing::info!(path = %path.display(), references = state.references_used, "resuming");
            state
        }
        None => State {
            calibrator: Calibrator::new(calibrator_config(&config, &source, ctx.name())?),
            last_regressor: None,
            references_used: 0,
            next_calibration: 0,
        },
    };
    let mut file = match &source {
        Source::File(path) => Some(ReferenceFile {
            path: path.clone(),
            seen: None,
        }),
        _ => None,
    };
    let regressors = ctx.input::<RegressorRecord>("regressors")?;
    let marks = match source {
        Source::Live => Some(Input::<ReferenceRecord>::open(
            ctx.node(),
            &marks_service(&ctx.spec().pipeline),
            Flavour::Lossless,
        )?),
        _ => None,
    };
    let mut output = ctx.output::<CalibrationRecord>("calibration")?;
    output.resume_at(state.next_calibration);
    ctx.ready();

    let output_path = config.output.as_ref().map(PathBuf::from);
    let mut last_t = 0.0;
    let mut last_hints: Vec<String> = Vec::new();
    let mut listeners = vec![regressors.listener()];
    listeners.extend(marks.as_ref().map(|m| m.listener()));
    // The calibration edge hands its history to a restarted corrector only when this side
    // updates its connections, so tick often: a restarted `correct` is correcting again
    // within a tick.
    ctx.wait_loop(&listeners, CONNECT_PERIOD, |wake| {
        let before = (state.calibrator.rows().count(), state.references_used);
        let mut new_references = Vec::new();
        if let Some(file) = file.as_mut() {
            if let Some(all) = file.changed()? {
                new_references.extend(all.into_iter().skip(state.references_used));
            }
        }
        if let Some(marks) = &marks {
            marks.drain(|batch, _| {
                new_references.extend(batch.iter().filter_map(|m| m.reference()))
            })?;
        }
        for reference in new_references {
            state.references_used += 1;
            state.calibrator.push_reference(reference)?;
        }
        let mut failure = None;
        regressors.drain(|batch, _| {
            for r in batch {
                let at = position(r);
                if failure.is_some() || state.last_regressor.is_some_and(|last| at <= last) {
                    continue;
                }
                let pushed = match r.kind {
                    segment_kind::REST => state.calibrator.push_rest((&r.before).into()),
                    _ => state.calibrator.push_motion(r.regressors()),
                };
                if let Err(e) = pushed {
                    failure = Some(e);
                }
                state.last_regressor = Some(at);
                last_t = r.t1;
            }
        })?;
        if let Some(e) = failure {
            return Err(e.into());
        }
        if regressors.ended() {
            state.calibrator.finish()?;
        }
        // A new reference is published even before it gives an equation: `calflow mark`
        // waits for it to be counted.
        if (state.calibrator.rows().count(), state.references_used) != before {
            publish(
                &mut state,
                &mut output,
                output_path.as_deref(),
                state_path.as_deref(),
                last_t,
            )?;
            let status = state.calibrator.status();
            tracing::debug!(
                equations = state.calibrator.rows().count(),
                "estimate updated"
            );
            // Say what is still missing when that changes, not at every update.
            if status.hints != last_hints {
                for hint in &status.hints {
                    tracing::info!("poorly determined: {hint}");
                }
                if status.hints.is_empty() {
                    tracing::info!("every parameter is determined");
                }
                last_hints = status.hints;
            }
        }
        if wake == Wake::Tick {
            output.update_connections();
            let mut inputs = vec![regressors.counters()];
            inputs.extend(marks.as_ref().map(|m| m.counters()));
            ctx.publish_stats(&inputs, &[output.counters()], 0);
        }
        Ok(Flow::stop_if(regressors.ended()))
    })?;
    // Whether the input ended or the run was stopped, the files say where the estimate is.
    publish(
        &mut state,
        &mut output,
        output_path.as_deref(),
        state_path.as_deref(),
        last_t,
    )?;
    if output_path.is_some() {
        eprint!("{}", state.calibrator.summary());
    }
    output.finish(ctx.node());
    Ok(())
}

/// Publishes the estimate and rewrites the calibration and state files, each atomically.
/// The state goes last: a crash in between leaves it behind the calibration file, and the
/// restart redoes the update from the regressors' history.
fn publish(
    state: &mut State,
    output: &mut crate::runtime::port::Output<CalibrationRecord>,
    output_path: Option<&Path>,
    state_path: Option<&Path>,
    t: f64,
) -> anyhow::Result<()> {
    output.send(&mut [record(state, t)])?;
    state.next_calibration = output.next_seq();
    if let Some(path) = output_path {
        state.calibrator.calibration_file().save(path)?;
    }
    if let Some(path) = state_path {
        let text = serde_json::to_vec(state).expect("the estimator state serialises");
        crate::io::atomic::write(path, &text)
            .map_err(|e| anyhow::anyhow!("{}: cannot write: {e}", path.display()))?;
    }
    Ok(())
}
