//! Pipeline files: parse, apply `--set`, validate against the stage kinds, order the graph.
//!
//! ```toml
//! name = "demo"                     # optional; the file's stem otherwise
//!
//! [supervisor]                      # optional
//! restart_backoff_ms = 200
//!
//! [stages.source]
//! kind = "sim"
//! seed = 7
//!
//! [stages.correct]
//! kind = "correct"
//! inputs = { samples = "source", calibration = "rls" }   # or `input = "source"`
//! ```
//!
//! Every error is one line naming the file, the line and the key (or the `--set` at fault).

mod hosts;
mod overrides;
mod paths;

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

use serde::Deserialize;
use toml::Spanned;

use crate::io::toml_error::{line_of, one_line};
use crate::runtime::port::Qos;
use crate::runtime::records::Record as _;
use crate::runtime::stage::StageSpec;
use crate::stages::{self, ValueType};

pub use hosts::{Bridge, BridgeEdge, Host, BRIDGE};
pub use overrides::Override;
pub use paths::{Access, PathKey};

/// How the launcher supervises stages.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Supervisor {
    /// First wait before restarting a crashed stage; doubles with each crash in a row.
    #[serde(default = "defaults::backoff")]
    pub restart_backoff_ms: u64,
    #[serde(default = "defaults::backoff_max")]
    pub restart_backoff_max_ms: u64,
    /// Crashes after which a stage is given up (and the run fails).
    #[serde(default = "defaults::max_restarts")]
    pub max_restarts: u32,
    /// How long a stage may take to create its ports.
    #[serde(default = "defaults::ready_timeout")]
    pub ready_timeout_ms: u64,
    /// How long stages get to flush after SIGINT/SIGTERM before they are killed.
    #[serde(default = "defaults::grace")]
    pub shutdown_grace_ms: u64,
}

mod defaults {
    pub fn backoff() -> u64 {
        200
    }
    pub fn backoff_max() -> u64 {
        5_000
    }
    pub fn max_restarts() -> u32 {
        10
    }
    pub fn ready_timeout() -> u64 {
        10_000
    }
    pub fn grace() -> u64 {
        5_000
    }
}

impl Default for Supervisor {
    fn default() -> Self {
        toml::from_str("").expect("supervisor defaults")
    }
}

/// A validated stage: its spec (what its process receives) and the executable of a
/// `command` stage.
#[derive(Debug, Clone, PartialEq)]
pub struct Stage {
    pub spec: StageSpec,
    /// `Some` for `command` stages: the program and its arguments.
    pub command: Option<(PathBuf, Vec<String>)>,
    /// Output ports and their record types.
    pub outputs: Vec<(String, String)>,
    /// Key → where it was set (`FILE:LINE` or `--set ...`); "" → the stage's table.
    pub locations: BTreeMap<String, String>,
    /// The `[hosts.NAME]` it runs on (`None` in a pipeline without hosts).
    pub host: Option<String>,
}

/// A validated pipeline, stages in start order (every stage after those it reads from).
#[derive(Debug, Clone, PartialEq)]
pub struct Pipeline {
    pub name: String,
    pub path: PathBuf,
    pub supervisor: Supervisor,
    pub stages: Vec<Stage>,
    /// `[hosts.NAME]`: where the stages run and how the hosts meet over Zenoh; empty for a
    /// pipeline on one machine.
    pub hosts: BTreeMap<String, Host>,
}

#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    #[error("{path}: cannot read: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    /// One line: `FILE:LINE: message` or `--set ...: message`.
    #[error("{0}")]
    Invalid(String),
}

/// An invalid-pipeline error, kept to one line: a value quoted from the file may hold a
/// newline or another control character, which is shown escaped.
fn invalid(message: String) -> PipelineError {
    PipelineError::Invalid(crate::io::one_line(&message))
}

type Value = Spanned<toml::Value>;
type StageTable = BTreeMap<Spanned<String>, Value>;

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct RawPipeline {
    name: Option<Spanned<String>>,
    supervisor: Option<StageTable>,
    #[serde(default)]
    hosts: BTreeMap<Spanned<String>, Host>,
    #[serde(default)]
    stages: BTreeMap<Spanned<String>, Spanned<StageTable>>,
}

/// Where an error points: a line of the file, or a `--set` from the command line.
#[derive(Debug, Clone)]
enum Origin {
    Line(usize),
    Set(String),
}

struct Locator<'a> {
    path: &'a Path,
    text: &'a str,
}

impl Locator<'_> {
    fn at(&self, origin: &Origin, message: impl std::fmt::Display) -> PipelineError {
        invalid(format!("{}: {message}", self.prefix(origin)))
    }

    /// `FILE:LINE` or `--set ...`.
    fn prefix(&self, origin: &Origin) -> String {
        match origin {
            Origin::Line(line) => format!("{}:{line}", self.path.display()),
            Origin::Set(set) => format!("--set {set}"),
        }
    }

    fn line<T>(&self, spanned: &Spanned<T>) -> Origin {
        Origin::Line(line_of(self.text, spanned.span().start))
    }
}

/// A stage table being validated: key → (value, where it came from).
type Keys = BTreeMap<String, (toml::Value, Origin)>;

impl Pipeline {
    /// Reads, overrides and validates a pipeline file.
    pub fn load(path: &Path, overrides: &[Override]) -> Result<Self, PipelineError> {
        let text = std::fs::read_to_string(path).map_err(|source| PipelineError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(path, &text, overrides)
    }

    pub fn parse(path: &Path, text: &str, overrides: &[Override]) -> Result<Self, PipelineError> {
        let loc = Locator { path, text };
        let raw: RawPipeline =
            toml::from_str(text).map_err(|e| invalid(one_line(path, text, &e)))?;

        let name = match &raw.name {
            Some(n) => {
                check_name(n.get_ref()).map_err(|m| loc.at(&loc.line(n), format!("name: {m}")))?;
                n.get_ref().clone()
            }
            None => {
                let stem = path
                    .file_stem()
                    .unwrap_or_default()
                    .to_string_lossy()
                    .to_string();
                check_name(&stem).map_err(|m| {
                    invalid(format!(
                        "{}: the file name gives the pipeline name `{stem}`: {m}; set `name`",
                        path.display()
                    ))
                })?;
                stem
            }
        };
        let supervisor = match &raw.supervisor {
            Some(table) => parse_supervisor(&loc, table)?,
            None => Supervisor::default(),
        };

        // Stage name → (kind, keys, line of its table), with overrides applied.
        let mut tables: BTreeMap<String, (Keys, usize)> = BTreeMap::new();
        for (stage_name, table) in &raw.stages {
            let origin = loc.line(stage_name);
            check_name(stage_name.get_ref())
                .map_err(|m| loc.at(&origin, format!("stage `{}`: {m}", stage_name.get_ref())))?;
            let keys = table
                .get_ref()
                .iter()
                .map(|(k, v)| (k.get_ref().clone(), (v.get_ref().clone(), loc.line(k))))
                .collect();
            tables.insert(
                stage_name.get_ref().clone(),
                (keys, stage_name.span().start),
            );
        }
        for o in overrides {
            let origin = Origin::Set(o.text.clone());
            let (keys, _) = tables.get_mut(&o.stage).ok_or_else(|| {
                loc.at(&origin, format!("the pipeline has no stage `{}`", o.stage))
            })?;
            overrides::apply(keys, o).map_err(|m| loc.at(&origin, m))?;
        }
        if tables.is_empty() {
            return Err(invalid(format!(
                "{}: the pipeline has no stages (add a [stages.NAME] table)",
                path.display()
            )));
        }

        let mut stages = Vec::new();
        for (stage_name, (keys, start)) in &tables {
            let header = Origin::Line(line_of(text, *start));
            stages.push(validate_stage(
                &loc,
                &name,
                stage_name,
                header,
                keys.clone(),
            )?);
        }
        let hosts = hosts::check(&loc, &raw.hosts, &stages)?;
        check_wiring(&loc, &tables, &stages)?;
        paths::check(&loc, &tables, &stages)?;
        let order = start_order(&loc, &tables, &stages)?;
        let configs: BTreeMap<String, toml::Table> = stages
            .iter()
            .map(|s| (s.spec.name.clone(), s.spec.config.clone()))
            .collect();
        let mut readers: BTreeMap<String, Vec<String>> = BTreeMap::new();
        for stage in &stages {
            for producer in stage.spec.inputs.values() {
                let producer = producer.split_once('/').map_or(producer.as_str(), |p| p.0);
                let names = readers.entry(producer.to_string()).or_default();
                if !names.contains(&stage.spec.name) {
                    names.push(stage.spec.name.clone());
                }
            }
        }
        for stage in &mut stages {
            stage.spec.readers = readers.remove(&stage.spec.name).unwrap_or_default();
            stage.spec.upstream = stage
                .spec
                .inputs
                .iter()
                .filter_map(|(port, producer)| {
                    let producer = producer.split_once('/').map_or(producer.as_str(), |p| p.0);
                    Some((port.clone(), configs.get(producer)?.clone()))
                })
                .collect();
        }
        let mut by_name: BTreeMap<String, Stage> = stages
            .into_iter()
            .map(|s| (s.spec.name.clone(), s))
            .collect();
        let stages = order
            .into_iter()
            .filter_map(|n| by_name.remove(&n))
            .collect();
        Ok(Pipeline {
            name,
            path: path.to_path_buf(),
            supervisor,
            stages,
            hosts,
        })
    }

    /// Runs the pipeline under another name (its streams become `calflow/NAME/...`).
    pub fn rename(&mut self, name: &str) -> Result<(), PipelineError> {
        check_name(name).map_err(|m| invalid(format!("--name: {m}")))?;
        let old = std::mem::replace(&mut self.name, name.to_string());
        // The run's own output files take its name, so that a renamed copy does not
        // overwrite the original's: `demo-calibration.json` becomes `NAME-calibration.json`,
        // and a stage reading such a file (rls reading the sim's references) follows.
        let mut renamed = std::collections::BTreeMap::new();
        for stage in &mut self.stages {
            stage.spec.pipeline = name.to_string();
            for (key, value) in stage.spec.config.iter_mut() {
                if !OUTPUT_KEYS.contains(&(stage.spec.kind.as_str(), key.as_str())) {
                    continue;
                }
                if let toml::Value::String(path) = value {
                    if let Some(new) = renamed_path(path, &old, name) {
                        renamed.insert(path.clone(), new.clone());
                        *path = new;
                    }
                }
            }
        }
        for stage in &mut self.stages {
            for (_, value) in stage.spec.config.iter_mut() {
                if let toml::Value::String(path) = value {
                    if let Some(new) = renamed.get(path.as_str()) {
                        *path = new.clone();
                    }
                }
            }
        }
        Ok(())
    }

    /// Checks the files the stages' keys name, from the working directory: one to read that
    /// is missing or invalid, one to write where it cannot be written. `calflow run` does
    /// this before it starts any stage.
    pub fn check_files(&self) -> Result<(), PipelineError> {
        for stage in &self.stages {
            let Some(kind) = stages::kind(&stage.spec.kind) else {
                continue;
            };
            (kind.check)(&stage.spec.config, stages::Checks::Files).map_err(|e| {
                let at = stage
                    .locations
                    .get(&e.key)
                    .or_else(|| stage.locations.get(""))
                    .cloned()
                    .unwrap_or_default();
                invalid(format!(
                    "{at}: stage `{}` ({}): {e}",
                    stage.spec.name, kind.kind
                ))
            })?;
        }
        Ok(())
    }

    pub fn stage(&self, name: &str) -> Option<&Stage> {
        self.stages.iter().find(|s| s.spec.name == name)
    }
}

/// `[supervisor]`, each key checked on its own so an error names its line.
fn parse_supervisor(loc: &Locator, table: &StageTable) -> Result<Supervisor, PipelineError> {
    let mut plain = toml::Table::new();
    for (key, value) in table {
        let one: toml::Table = [(key.get_ref().clone(), value.get_ref().clone())]
            .into_iter()
            .collect();
        // Deserialising the key alone finds an unknown key or a wrong type at its own line.
        toml::Value::Table(one)
            .try_into::<Supervisor>()
            .map_err(|e| loc.at(&loc.line(key), format!("[supervisor]: {}", e.message())))?;
        plain.insert(key.get_ref().clone(), value.get_ref().clone());
    }
    Ok(toml::Value::Table(plain)
        .try_into()
        .expect("every key was checked on its own"))
}

/// Pipeline and stage names become parts of iceoryx2 service names (and a domain's name, of
/// its files' names).
pub(crate) fn check_name(name: &str) -> Result<(), String> {
    let ok = !name.is_empty()
        && name.len() <= 32
        && !name.starts_with('_')
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
    if ok {
        Ok(())
    } else {
        Err(format!(
            "`{name}` must be 1 to 32 letters, digits, `_` or `-`, not starting with `_`"
        ))
    }
}

fn take_string(
    loc: &Locator,
    stage: &str,
    keys: &mut Keys,
    key: &str,
) -> Result<Option<(String, Origin)>, PipelineError> {
    match keys.remove(key) {
        None => Ok(None),
        Some((toml::Value::String(s), origin)) => Ok(Some((s, origin))),
        Some((other, origin)) => Err(loc.at(
            &origin,
            format!(
                "stage `{stage}`: `{key}` must be a string, not {}",
                ValueType::of(&other).label()
            ),
        )),
    }
}

/// Checks one stage's kind and keys, fills in defaults, and resolves its inputs.
fn validate_stage(
    loc: &Locator,
    pipeline: &str,
    name: &str,
    table_origin: Origin,
    mut keys: Keys,
) -> Result<Stage, PipelineError> {
    let (kind_name, kind_origin) = take_string(loc, name, &mut keys, "kind")?
        .ok_or_else(|| loc.at(&table_origin, format!("stage `{name}` has no `kind`")))?;
    let kind = stages::kind(&kind_name).ok_or_else(|| {
        let known: Vec<_> = stages::kinds().iter().map(|k| k.kind).collect();
        loc.at(
            &kind_origin,
            format!(
                "stage `{name}`: unknown kind `{kind_name}` (known: {})",
                known.join(", ")
            ),
        )
    })?;

    // `input = "..."` wires the kind's first input port (`samples` for a command stage).
    let first_port = kind.inputs.first().map_or("samples", |p| p.name);
    let inputs = take_inputs(loc, name, first_port, &mut keys)?;
    let latency_ms = take_latency(loc, name, &mut keys)?.unwrap_or(kind.latency_ms);
    let host = take_string(loc, name, &mut keys, "host")?;
    let is_command = kind.run.is_none();
    let (command, outputs) = if is_command {
        command_parts(loc, name, &mut keys, &table_origin)?
    } else {
        let outputs = kind
            .outputs
            .iter()
            .map(|p| (p.name.to_string(), p.record.to_string()))
            .collect();
        (None, outputs)
    };

    // A command stage's remaining keys belong to the user's program; it checks them itself.
    let mut config = toml::Table::new();
    let origins: BTreeMap<String, Origin> = keys
        .iter()
        .map(|(k, (_, o))| (k.clone(), o.clone()))
        .collect();
    for (key, (value, origin)) in keys {
        if let Some(bad) = non_finite(&value) {
            return Err(loc.at(
                &origin,
                format!("stage `{name}`: `{key}` must be a finite number, not {bad}"),
            ));
        }
        if is_command {
            config.insert(key, value);
            continue;
        }
        let spec = kind.key(&key).ok_or_else(|| {
            let known: Vec<_> = kind.keys.iter().map(|k| k.name).collect();
            loc.at(
                &origin,
                format!(
                    "stage `{name}` ({kind_name}): unknown key `{key}` (known: {})",
                    if known.is_empty() {
                        "none".to_string()
                    } else {
                        known.join(", ")
                    }
                ),
            )
        })?;
        let expected = spec.default.value_type();
        let found = ValueType::of(&value);
        if !expected.accepts(found) {
            return Err(loc.at(
                &origin,
                format!(
                    "stage `{name}`: `{key}` must be {}, not {}",
                    expected.label(),
                    found.label()
                ),
            ));
        }
        let value = match (expected, value) {
            (ValueType::Float, toml::Value::Integer(i)) => toml::Value::Float(i as f64),
            (_, v) => v,
        };
        config.insert(key, value);
    }
    if !is_command {
        for spec in kind.keys {
            if config.contains_key(spec.name) {
                continue;
            }
            match (spec.default.value(), spec.default) {
                (Some(v), _) => {
                    config.insert(spec.name.to_string(), v);
                }
                (None, stages::KeyDefault::Required(t)) => {
                    return Err(loc.at(
                        &table_origin,
                        format!(
                            "stage `{name}` ({kind_name}) needs `{}` ({})",
                            spec.name,
                            t.label()
                        ),
                    ))
                }
                (None, _) => {}
            }
        }
    }

    let mut locations: BTreeMap<String, String> = origins
        .iter()
        .map(|(key, origin)| (key.clone(), loc.prefix(origin)))
        .chain([(String::new(), loc.prefix(&table_origin))])
        .collect();
    if let Some((_, origin)) = &host {
        locations.insert("host".into(), loc.prefix(origin));
    }
    if !is_command {
        (kind.check)(&config, stages::Checks::Values).map_err(|e| {
            let origin = origins.get(&e.key).unwrap_or(&table_origin);
            loc.at(origin, format!("stage `{name}` ({kind_name}): {e}"))
        })?;
    }

    Ok(Stage {
        spec: StageSpec {
            pipeline: pipeline.to_string(),
            name: name.to_string(),
            kind: kind_name,
            inputs: inputs.into_iter().map(|(k, (v, _))| (k, v)).collect(),
            config,
            upstream: BTreeMap::new(),
            readers: Vec::new(),
            latency_ms,
        },
        command,
        outputs,
        locations,
        host: host.map(|(host, _)| host),
    })
}

/// Largest `latency_ms`. A pipeline reader's buffer holds [`Qos::LOSSLESS_BUFFER`] batches,
/// and a source sends at most one batch per millisecond of its default budget: 64 ms of the
/// stream, of which a reader that waits this long uses a third.
pub const MAX_LATENCY_MS: f64 = 20.0;

/// `latency_ms = N`, a key every stage has (its default is the kind's).
fn take_latency(loc: &Locator, stage: &str, keys: &mut Keys) -> Result<Option<f64>, PipelineError> {
    let Some((value, origin)) = keys.remove("latency_ms") else {
        return Ok(None);
    };
    let ms = match value {
        toml::Value::Float(f) => f,
        toml::Value::Integer(i) => i as f64,
        other => {
            return Err(loc.at(
                &origin,
                format!(
                    "stage `{stage}`: `latency_ms` must be a number, not {}",
                    ValueType::of(&other).label()
                ),
            ))
        }
    };
    if !(0.0..=MAX_LATENCY_MS).contains(&ms) {
        return Err(loc.at(
            &origin,
            format!(
                "stage `{stage}`: `latency_ms` must be between 0 and {MAX_LATENCY_MS}, not {ms}"
            ),
        ));
    }
    Ok(Some(ms))
}

/// The first float in `value` (or in its arrays and tables) that is NaN or infinite: no
/// stage can run with one, and JSON, which hands the keys to a stage, has none.
fn non_finite(value: &toml::Value) -> Option<f64> {
    match value {
        toml::Value::Float(f) if !f.is_finite() => Some(*f),
        toml::Value::Array(items) => items.iter().find_map(non_finite),
        toml::Value::Table(table) => table.values().find_map(non_finite),
        _ => None,
    }
}

/// `input = "stage[/port]"` (the input `first_port`) or `inputs = { port = "stage[/port]" }`.
fn take_inputs(
    loc: &Locator,
    stage: &str,
    first_port: &str,
    keys: &mut Keys,
) -> Result<BTreeMap<String, (String, Origin)>, PipelineError> {
    let mut inputs = BTreeMap::new();
    if let Some((producer, origin)) = take_string(loc, stage, keys, "input")? {
        inputs.insert(first_port.to_string(), (producer, origin));
    }
    match keys.remove("inputs") {
        None => {}
        Some((toml::Value::Table(table), origin)) => {
            for (port, producer) in table {
                let producer = match producer {
                    toml::Value::String(s) => s,
                    other => {
                        return Err(loc.at(
                            &origin,
                            format!(
                                "stage `{stage}`: inputs.{port} must be a string \"stage/port\", not {}",
                                ValueType::of(&other).label()
                            ),
                        ))
                    }
                };
                if inputs
                    .insert(port.clone(), (producer, origin.clone()))
                    .is_some()
                {
                    return Err(loc.at(
                        &origin,
                        format!("stage `{stage}`: input `{port}` is wired twice"),
                    ));
                }
            }
        }
        Some((other, origin)) => {
            return Err(loc.at(
                &origin,
                format!(
                    "stage `{stage}`: `inputs` must be a table {{ port = \"stage/port\" }}, not {}",
                    ValueType::of(&other).label()
                ),
            ))
        }
    }
    // Normalise `stage` to `stage/samples`, keeping where each came from for later checks.
    Ok(inputs
        .into_iter()
        .map(|(port, (producer, origin))| {
            let producer = if producer.contains('/') {
                producer
            } else {
                format!("{producer}/samples")
            };
            (port, (producer, origin))
        })
        .collect())
}

/// A command stage's `executable`, `args` and declared `outputs` (all of Sample records).
#[allow(clippy::type_complexity)]
fn command_parts(
    loc: &Locator,
    stage: &str,
    keys: &mut Keys,
    table_origin: &Origin,
) -> Result<(Option<(PathBuf, Vec<String>)>, Vec<(String, String)>), PipelineError> {
    let (executable, exe_origin) =
        take_string(loc, stage, keys, "executable")?.ok_or_else(|| {
            loc.at(
                table_origin,
                format!("stage `{stage}` (command) needs `executable`"),
            )
        })?;
    let strings = |key: &str, keys: &mut Keys| -> Result<Option<Vec<String>>, PipelineError> {
        match keys.remove(key) {
            None => Ok(None),
            Some((toml::Value::Array(items), origin)) => items
                .into_iter()
                .map(|v| match v {
                    toml::Value::String(s) => Ok(s),
                    _ => Err(loc.at(
                        &origin,
                        format!("stage `{stage}`: `{key}` must be an array of strings"),
                    )),
                })
                .collect::<Result<Vec<_>, _>>()
                .map(Some),
            Some((_, origin)) => Err(loc.at(
                &origin,
                format!("stage `{stage}`: `{key}` must be an array of strings"),
            )),
        }
    };
    let args = strings("args", keys)?.unwrap_or_default();
    let outputs = strings("outputs", keys)?.unwrap_or_else(|| vec!["samples".into()]);
    for port in &outputs {
        check_name(port)
            .map_err(|m| loc.at(table_origin, format!("stage `{stage}`: output {m}")))?;
    }
    let path = PathBuf::from(&executable);
    let resolved = if path.is_relative() && executable.contains('/') {
        // Relative to the pipeline file, so a pipeline can ship with its own programs.
        loc.path.parent().unwrap_or(Path::new(".")).join(&path)
    } else {
        path
    };
    if resolved.components().count() > 1 {
        paths::check_executable(&resolved)
            .map_err(|m| loc.at(&exe_origin, format!("stage `{stage}`: {m}")))?;
    }
    let record = crate::runtime::records::Sample::TYPE_NAME.to_string();
    Ok((
        Some((resolved, args)),
        outputs.into_iter().map(|p| (p, record.clone())).collect(),
    ))
}

/// Every input names an existing output of the same record type; required inputs are wired.
fn check_wiring(
    loc: &Locator,
    tables: &BTreeMap<String, (Keys, usize)>,
    stages: &[Stage],
) -> Result<(), PipelineError> {
    let origin_of = |stage: &str| -> Origin {
        let keys = &tables[stage].0;
        keys.get("inputs")
            .or_else(|| keys.get("input"))
            .map(|(_, o)| o.clone())
            .unwrap_or_else(|| Origin::Line(line_of(loc.text, tables[stage].1)))
    };
    let outputs: BTreeMap<String, &str> = stages
        .iter()
        .flat_map(|s| {
            s.outputs
                .iter()
                .map(move |(port, record)| (format!("{}/{port}", s.spec.name), record.as_str()))
        })
        .collect();
    let mut readers: BTreeMap<&str, usize> = BTreeMap::new();
    for stage in stages {
        let kind = stages::kind(&stage.spec.kind).expect("validated kind");
        let is_command = kind.run.is_none();
        for (port, producer) in &stage.spec.inputs {
            let origin = origin_of(&stage.spec.name);
            let count = readers.entry(producer.as_str()).or_default();
            *count += 1;
            if *count > Qos::MAX_PIPELINE_SUBSCRIBERS {
                return Err(loc.at(
                    &origin,
                    format!(
                        "stage `{}`: `{producer}` has more than {} readers in the pipeline (a tap reads it without limit)",
                        stage.spec.name,
                        Qos::MAX_PIPELINE_SUBSCRIBERS
                    ),
                ));
            }
            let expected = match kind.inputs.iter().find(|p| p.name == port) {
                Some(p) => p.record,
                None if is_command => crate::runtime::records::Sample::TYPE_NAME,
                None => {
                    let known: Vec<_> = kind.inputs.iter().map(|p| p.name).collect();
                    return Err(loc.at(
                        &origin,
                        format!(
                            "stage `{}` ({}): no input port `{port}` (known: {})",
                            stage.spec.name,
                            kind.kind,
                            if known.is_empty() {
                                "none, it is a source".into()
                            } else {
                                known.join(", ")
                            }
                        ),
                    ));
                }
            };
            let found = outputs.get(producer).ok_or_else(|| {
                loc.at(
                    &origin,
                    format!(
                        "stage `{}`: input `{port}` reads `{producer}`, which no stage produces",
                        stage.spec.name
                    ),
                )
            })?;
            if *found != expected {
                return Err(loc.at(
                    &origin,
                    format!(
                        "stage `{}`: input `{port}` takes {expected} records but `{producer}` produces {found}",
                        stage.spec.name
                    ),
                ));
            }
        }
        for port in kind.inputs.iter().filter(|p| p.required) {
            if !stage.spec.inputs.contains_key(port.name) {
                let origin = Origin::Line(line_of(loc.text, tables[&stage.spec.name].1));
                return Err(loc.at(
                    &origin,
                    format!(
                        "stage `{}` ({}): input `{}` is not wired (add `inputs.{} = \"stage/port\"`)",
                        stage.spec.name, kind.kind, port.name, port.name
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// Topological order (Kahn), ties broken by position in the file; a cycle is an error.
fn start_order(
    loc: &Locator,
    tables: &BTreeMap<String, (Keys, usize)>,
    stages: &[Stage],
) -> Result<Vec<String>, PipelineError> {
    let upstream: BTreeMap<&str, BTreeSet<&str>> = stages
        .iter()
        .map(|s| {
            let producers = s
                .spec
                .inputs
                .values()
                .map(|p| p.split('/').next().unwrap_or(p))
                .collect();
            (s.spec.name.as_str(), producers)
        })
        .collect();
    let mut placed: Vec<String> = Vec::new();
    let mut left: Vec<&str> = upstream.keys().copied().collect();
    left.sort_by_key(|n| tables[*n].1);
    while !left.is_empty() {
        let next = left
            .iter()
            .position(|n| upstream[n].iter().all(|u| placed.iter().any(|p| p == u)));
        match next {
            Some(i) => placed.push(left.remove(i).to_string()),
            None => {
                let first = left[0];
                let origin = Origin::Line(line_of(loc.text, tables[first].1));
                return Err(loc.at(
                    &origin,
                    format!("stages {} read from each other in a cycle", left.join(", ")),
                ));
            }
        }
    }
    Ok(placed)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<Pipeline, String> {
        Pipeline::parse(Path::new("p.toml"), text, &[]).map_err(|e| e.to_string())
    }

    const GOOD: &str = r#"
name = "demo"
[stages.correct]
kind = "correct"
input = "source"

[stages.source]
kind = "replay"
path = "in.csv"
"#;

    #[test]
    fn a_good_pipeline_is_ordered_and_filled_with_defaults() {
        let p = parse(GOOD).unwrap();
        let names: Vec<&str> = p.stages.iter().map(|s| s.spec.name.as_str()).collect();
        assert_eq!(names, ["source", "correct"], "producers before consumers");
        let source = p.stage("source").unwrap();
        assert_eq!(source.spec.config["speed"], toml::Value::Float(1.0));
        assert_eq!(
            source.spec.config["path"],
            toml::Value::String("in.csv".into())
        );
        let correct = p.stage("correct").unwrap();
        assert_eq!(correct.spec.inputs["samples"], "source/samples");
        assert_eq!(p.supervisor, Supervisor::default());
    }

    #[test]
    fn overrides_replace_keys_and_name_the_set_at_fault() {
        let set = |s: &str| s.parse::<Override>().unwrap();
        let p = Pipeline::parse(
            Path::new("p.toml"),
            GOOD,
            &[set("source.speed=20"), set("source.path=other.csv")],
        )
        .unwrap();
        let config = &p.stage("source").unwrap().spec.config;
        assert_eq!(
            config["speed"],
            toml::Value::Float(20.0),
            "an integer is a valid float"
        );
        assert_eq!(config["path"], toml::Value::String("other.csv".into()));
        let err = Pipeline::parse(Path::new("p.toml"), GOOD, &[set("source.speed=fast")])
            .unwrap_err()
            .to_string();
        assert_eq!(
            err,
            "--set source.speed=fast: stage `source`: `speed` must be a number, not a string"
        );
    }

    #[test]
    fn every_mistake_is_one_line_with_file_line_and_key() {
        let cases = [
            (
                "[stages.a]\nkind = \"replay\"\npath = \"x\"\nsped = 2\n",
                "p.toml:4: stage `a` (replay): unknown key `sped` (known: path, speed, loop, batch)",
            ),
            ("[stages.a]\nkind = \"telepathy\"\n", "p.toml:2: stage `a`: unknown kind `telepathy`"),
            // A value quoted in the message stays on the message's one line.
            ("[stages.a]\nkind = \"s\\nt\"\n", "p.toml:2: stage `a`: unknown kind `s\\nt`"),
            ("[stages.a]\npath = \"x\"\n", "p.toml:1: stage `a` has no `kind`"),
            ("[stages.a]\nkind = \"replay\"\n", "p.toml:1: stage `a` (replay) needs `path`"),
            (
                "[stages.a]\nkind = \"replay\"\npath = \"x\"\n[stages.b]\nkind = \"correct\"\ninput = \"nobody\"\n",
                "p.toml:6: stage `b`: input `samples` reads `nobody/samples`, which no stage produces",
            ),
            (
                "[stages.b]\nkind = \"correct\"\n",
                "p.toml:1: stage `b` (correct): input `samples` is not wired",
            ),
            (
                "[stages.a]\nkind = \"replay\"\npath = \"x\"\n[stages.b]\nkind = \"correct\"\ninputs = { samples = \"a\", calibration = \"a\" }\n",
                "p.toml:6: stage `b`: input `calibration` takes calflow::Calibration records but `a/samples` produces calflow::Sample",
            ),
            (
                "[stages.b]\nkind = \"correct\"\ninput = \"c\"\n[stages.c]\nkind = \"correct\"\ninput = \"b\"\n",
                "p.toml:1: stages b, c read from each other in a cycle",
            ),
            (
                "[stages.a]\nkind = \"replay\"\npath = 3\n",
                "p.toml:3: stage `a`: `path` must be a string, not an integer",
            ),
            ("[stages.a]\nkind = \"replay\"\npath = \"x\"\n[supervisor]\nretries = 3\n", "p.toml:5: [supervisor]: unknown field `retries`"),
            ("[stages.a\nkind = 1", "p.toml:1: "),
            ("", "p.toml: the pipeline has no stages"),
            ("[stages.\"a b\"]\nkind = \"replay\"\n", "p.toml:1: stage `a b`: `a b` must be"),
        ];
        for (text, expected) in cases {
            let err = parse(text).unwrap_err();
            assert!(
                err.starts_with(expected),
                "for\n{text}\nexpected `{expected}`, got `{err}`"
            );
            assert!(!err.contains('\n'), "one line: {err}");
        }
    }

    #[test]
    fn a_command_stage_keeps_its_own_keys_for_the_program() {
        let p = parse(
            "[stages.a]\nkind = \"replay\"\npath = \"x\"\n[stages.f]\nkind = \"command\"\nexecutable = \"lowpass\"\ninput = \"a\"\nalpha = 0.5\noutputs = [\"samples\", \"extra\"]\n",
        )
        .unwrap();
        let f = p.stage("f").unwrap();
        assert_eq!(f.spec.config["alpha"], toml::Value::Float(0.5));
        assert_eq!(f.command.as_ref().unwrap().0, PathBuf::from("lowpass"));
        let ports: Vec<&str> = f.outputs.iter().map(|(p, _)| p.as_str()).collect();
        assert_eq!(ports, ["samples", "extra"]);
        let err =
            parse("[stages.f]\nkind = \"command\"\nexecutable = \"./nope/prog\"\n").unwrap_err();
        assert!(
            err.starts_with("p.toml:3: stage `f`: executable `./nope/prog` does not exist"),
            "{err}"
        );
    }
}

/// The keys that name files a stage writes: `(kind, key)`.
const OUTPUT_KEYS: &[(&str, &str)] = &[
    ("rls", "output"),
    ("rls", "state"),
    ("sim", "truth"),
    ("sim", "references"),
    ("record", "path"),
];

/// `path` with its pipeline name `old` replaced by `new`, for a relative path whose file name
/// starts with `old-` (the pipeline's own output, as the shipped pipelines name them).
fn renamed_path(path: &str, old: &str, new: &str) -> Option<String> {
    if old == new || path.starts_with('/') {
        return None;
    }
    let (dir, file) = match path.rsplit_once('/') {
        Some((dir, file)) => (format!("{dir}/"), file),
        None => (String::new(), path),
    };
    let rest = file.strip_prefix(old)?.strip_prefix('-')?;
    Some(format!("{dir}{new}-{rest}"))
}

#[cfg(test)]
mod rename_tests {
    use super::renamed_path;

    #[test]
    fn a_renamed_run_renames_its_own_files_only() {
        let r = |p| renamed_path(p, "demo", "smoothdemo");
        assert_eq!(
            r("demo-calibration.json").as_deref(),
            Some("smoothdemo-calibration.json")
        );
        assert_eq!(
            r("out/demo-truth.json").as_deref(),
            Some("out/smoothdemo-truth.json")
        );
        assert_eq!(r("/abs/demo-calibration.json"), None);
        assert_eq!(r("refs.toml"), None);
        assert_eq!(r("demonstration.json"), None);
        assert_eq!(r("live"), None);
    }
}
