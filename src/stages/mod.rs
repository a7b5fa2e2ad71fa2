//! The stage kinds. Each file is one kind: its [`KindSpec`] (ports and keys, used to validate
//! pipeline files and to write the reference in `docs/pipeline.md`) and its loop.

/// Declares a stage kind's keys once: each key's name, Rust type, default (a [`KeyDefault`])
/// and help make both the struct its table is deserialised into and the `SPECS` its
/// [`KindSpec::keys`] are. Written apart, the two could disagree on a key's name or type and
/// only a run-time parse would tell. A key that is not a Rust identifier is written
/// `field as "key"`. The struct's checks, its `impl Keys`, stay written by hand beside it.
///
/// ```ignore
/// stage_keys! {
///     struct Config {
///         path: String = KeyDefault::Required(ValueType::String), "the CSV file";
///         repeat as "loop": bool = KeyDefault::Bool(false), "start again at the end";
///     }
/// }
/// ```
macro_rules! stage_keys {
    (
        $(#[$meta:meta])*
        $vis:vis struct $name:ident {
            $($field:ident $(as $key:literal)?: $ty:ty = $default:expr, $help:literal;)*
        }
    ) => {
        $(#[$meta])*
        #[derive(Debug, serde::Deserialize)]
        #[serde(deny_unknown_fields)]
        $vis struct $name {
            $(
                #[doc = $help]
                $(#[serde(rename = $key)])?
                $field: $ty,
            )*
        }

        impl $name {
            /// The keys, in the order `calflow stage` and the docs show them.
            $vis const SPECS: &'static [$crate::stages::KeySpec] = &[$($crate::stages::KeySpec {
                name: $crate::stages::stage_keys!(@key $field $($key)?),
                default: $default,
                help: $help,
            },)*];
        }
    };
    (@key $field:ident $key:literal) => {
        $key
    };
    (@key $field:ident) => {
        stringify!($field)
    };
}
pub(crate) use stage_keys;

pub mod allan;
pub mod command;
pub mod correct;
pub mod infer;
pub mod integrate;
pub mod live_marks;
pub mod record;
pub mod replay;
pub mod rls;
pub mod segment;
pub mod serial;
pub mod sim;
pub mod source;

use crate::runtime::driver::Ending;
use crate::runtime::stage::StageContext;

/// A port of a stage kind.
#[derive(Debug, Clone, Copy)]
pub struct PortSpec {
    pub name: &'static str,
    /// iceoryx2 type name of its records.
    pub record: &'static str,
    pub required: bool,
    pub help: &'static str,
}

/// The type of a key's value.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ValueType {
    Float,
    Integer,
    String,
    Bool,
    Array,
    Table,
}

impl ValueType {
    pub fn of(value: &toml::Value) -> Self {
        match value {
            toml::Value::Float(_) => ValueType::Float,
            toml::Value::Integer(_) => ValueType::Integer,
            toml::Value::String(_) => ValueType::String,
            toml::Value::Boolean(_) => ValueType::Bool,
            toml::Value::Array(_) => ValueType::Array,
            toml::Value::Table(_) | toml::Value::Datetime(_) => ValueType::Table,
        }
    }

    /// Whether a value of type `found` may stand for this type (an integer is a valid float).
    pub fn accepts(self, found: ValueType) -> bool {
        self == found || (self == ValueType::Float && found == ValueType::Integer)
    }

    pub fn label(self) -> &'static str {
        match self {
            ValueType::Float => "a number",
            ValueType::Integer => "an integer",
            ValueType::String => "a string",
            ValueType::Bool => "true or false",
            ValueType::Array => "an array",
            ValueType::Table => "a table",
        }
    }
}

/// The default of a key: the single place defaults live (stages' config structs have none).
#[derive(Debug, Clone, Copy)]
pub enum KeyDefault {
    Float(f64),
    Integer(i64),
    Str(&'static str),
    Bool(bool),
    /// No default: the pipeline must give it.
    Required(ValueType),
    /// No default: absent means "not used".
    Optional(ValueType),
}

impl KeyDefault {
    pub fn value_type(self) -> ValueType {
        match self {
            KeyDefault::Float(_) => ValueType::Float,
            KeyDefault::Integer(_) => ValueType::Integer,
            KeyDefault::Str(_) => ValueType::String,
            KeyDefault::Bool(_) => ValueType::Bool,
            KeyDefault::Required(t) | KeyDefault::Optional(t) => t,
        }
    }

    pub fn value(self) -> Option<toml::Value> {
        match self {
            KeyDefault::Float(v) => Some(toml::Value::Float(v)),
            KeyDefault::Integer(v) => Some(toml::Value::Integer(v)),
            KeyDefault::Str(v) => Some(toml::Value::String(v.into())),
            KeyDefault::Bool(v) => Some(toml::Value::Boolean(v)),
            KeyDefault::Required(_) | KeyDefault::Optional(_) => None,
        }
    }
}

/// A kind-specific key of a stage.
#[derive(Debug, Clone, Copy)]
pub struct KeySpec {
    pub name: &'static str,
    pub default: KeyDefault,
    pub help: &'static str,
}

/// Everything the launcher and the validator know about a kind of stage.
pub struct KindSpec {
    pub kind: &'static str,
    pub summary: &'static str,
    /// The default of the stage's `latency_ms` (see [`crate::pipeline::MAX_LATENCY_MS`]):
    /// stages on the calibration path take their records in batches, those on the
    /// correction path at once.
    pub latency_ms: f64,
    pub inputs: &'static [PortSpec],
    pub outputs: &'static [PortSpec],
    pub keys: &'static [KeySpec],
    /// Checks the stage's keys (defaults filled in): their values when the pipeline loads,
    /// and with [`Checks::Files`] the files they name before the run starts, so that every
    /// value the stage would refuse is refused there, naming its key.
    pub check: fn(&toml::Table, Checks) -> Result<(), KeyError>,
    /// Which keys name files, and how the stage uses them (checked at pipeline load).
    pub paths: &'static [crate::pipeline::PathKey],
    /// The stage's process body; `None` for `command`, which runs the user's executable.
    pub run: Option<fn(&mut StageContext) -> anyhow::Result<Ending>>,
}

/// What a stage that passes one stream of samples on needs after a restart: where its input
/// stands, to ask its writer for the rest.
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
pub struct Resume {
    pub samples_next: u64,
}

/// A value a stage kind refuses: its key and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{}{message}", if key.is_empty() { String::new() } else { format!("`{key}` ") })]
pub struct KeyError {
    pub key: String,
    pub message: String,
}

impl KeyError {
    pub fn new(key: &str, message: impl Into<String>) -> Self {
        Self {
            key: key.to_string(),
            message: message.into(),
        }
    }
}

/// What [`KindSpec::check`] looks at.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Checks {
    /// The values alone: a pipeline file is valid anywhere.
    Values,
    /// The values and the files they name, from the run's working directory.
    Files,
}

/// A stage kind's keys as one typed struct: deserialised from the stage's table (defaults
/// filled in from its [`KeySpec`]s) and checked, the same way when the pipeline loads and when
/// the stage starts.
pub trait Keys: serde::de::DeserializeOwned {
    /// Refuses values the stage cannot run with.
    fn check(&self) -> Result<(), KeyError> {
        Ok(())
    }

    /// Refuses files the stage cannot use: one to read that is not there or not valid, one
    /// to write in a directory that is not writable.
    fn check_files(&self) -> Result<(), KeyError> {
        Ok(())
    }

    fn parse(table: &toml::Table) -> Result<Self, KeyError> {
        let keys: Self = toml::Value::Table(table.clone())
            .try_into()
            .map_err(|e: toml::de::Error| KeyError::new("", e.message().to_string()))?;
        keys.check()?;
        Ok(keys)
    }
}

/// [`KindSpec::check`] of a kind whose keys are `K`.
pub fn check<K: Keys>(table: &toml::Table, checks: Checks) -> Result<(), KeyError> {
    let keys = K::parse(table)?;
    match checks {
        Checks::Values => Ok(()),
        Checks::Files => keys.check_files(),
    }
}

/// [`KindSpec::check`] of a kind that has nothing to check.
pub fn no_check(_: &toml::Table, _: Checks) -> Result<(), KeyError> {
    Ok(())
}

/// `value` lies in `[min, max]`.
pub fn in_range(key: &str, value: f64, min: f64, max: f64) -> Result<(), KeyError> {
    if value >= min && value <= max {
        Ok(())
    } else {
        Err(KeyError::new(
            key,
            format!("must be between {min} and {max}, not {value}"),
        ))
    }
}

/// `value` is above zero and at most `max`.
pub fn positive(key: &str, value: f64, max: f64) -> Result<(), KeyError> {
    if value > 0.0 && value <= max {
        Ok(())
    } else {
        Err(KeyError::new(
            key,
            format!("must be above 0 and at most {max}, not {value}"),
        ))
    }
}

/// `value` is one of `choices`.
pub fn one_of(key: &str, value: &str, choices: &[&str]) -> Result<(), KeyError> {
    if choices.contains(&value) {
        Ok(())
    } else {
        Err(KeyError::new(
            key,
            format!("must be one of {}, not `{value}`", choices.join(", ")),
        ))
    }
}

/// A file the stage will write: its directory must exist and be writable by this user.
pub fn writable(key: &str, path: &str) -> Result<(), KeyError> {
    let path = std::path::Path::new(path);
    if path.is_dir() {
        return Err(KeyError::new(
            key,
            format!("`{}` is a directory", path.display()),
        ));
    }
    let dir = match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => std::path::Path::new("."),
    };
    if !dir.is_dir() {
        return Err(KeyError::new(
            key,
            format!("`{}`: no directory `{}`", path.display(), dir.display()),
        ));
    }
    // Tried for real: permissions alone do not tell (root, a read-only mount).
    if let Err(e) = tempfile::NamedTempFile::new_in(dir) {
        return Err(KeyError::new(
            key,
            format!(
                "`{}`: cannot write in `{}`: {e}",
                path.display(),
                dir.display()
            ),
        ));
    }
    Ok(())
}

impl KindSpec {
    pub fn key(&self, name: &str) -> Option<&KeySpec> {
        self.keys.iter().find(|k| k.name == name)
    }
}

/// Every kind a pipeline file may name.
pub fn kinds() -> &'static [&'static KindSpec] {
    &[
        &replay::SPEC,
        &serial::SPEC,
        &sim::SPEC,
        &segment::SPEC,
        &integrate::SPEC,
        &rls::SPEC,
        &infer::SPEC,
        &correct::SPEC,
        &record::SPEC,
        &allan::SPEC,
        &command::SPEC,
    ]
}

pub fn kind(name: &str) -> Option<&'static KindSpec> {
    kinds().iter().copied().find(|k| k.kind == name)
}

/// What the stages' own tests run on: the simulator's rail session (slides and the tumble)
/// as samples, with its references.
#[cfg(test)]
pub(crate) fn test_session() -> (Vec<crate::runtime::records::Sample>, crate::sim::Scenario) {
    let scenario = crate::sim::rail(&crate::sim::RailConfig {
        seed: 3,
        ..crate::sim::RailConfig::default()
    })
    .expect("a valid scenario");
    let samples = scenario
        .readings
        .iter()
        .map(|r| crate::runtime::records::Sample::new(r.t, [r.a.x, r.a.y, r.a.z]))
        .collect();
    (samples, scenario)
}

/// The test session through the real `segment` and `integrate` stages, in-process: the
/// regressors an estimator gets.
#[cfg(test)]
pub(crate) fn test_regressors() -> (
    Vec<crate::runtime::records::RegressorRecord>,
    crate::sim::Scenario,
) {
    use crate::runtime::harness::Harness;
    use crate::runtime::records::{RegressorRecord, Sample, SegmentRecord};
    let (samples, scenario) = test_session();
    let mut segment = Harness::new("segment", "")
        .output::<Sample>("samples")
        .output::<SegmentRecord>("segments")
        .start()
        .unwrap();
    segment.send("samples", &samples).unwrap();
    segment.end_input::<Sample>("samples").unwrap();
    segment.finish().unwrap();
    let mut integrate = Harness::new("integrate", "")
        .output::<RegressorRecord>("regressors")
        .start()
        .unwrap();
    integrate
        .send("segments", &segment.received::<SegmentRecord>("segments"))
        .unwrap();
    integrate
        .send("samples", &segment.received::<Sample>("samples"))
        .unwrap();
    integrate.end_input::<SegmentRecord>("segments").unwrap();
    integrate.end_input::<Sample>("samples").unwrap();
    assert_eq!(
        integrate.finish().unwrap(),
        crate::runtime::driver::Ending::Finished
    );
    (integrate.received("regressors"), scenario)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A value of `value_type` for a key with no default.
    fn sample(value_type: ValueType) -> toml::Value {
        match value_type {
            ValueType::Float => toml::Value::Float(100.0),
            ValueType::Integer => toml::Value::Integer(1),
            ValueType::String => toml::Value::String("sample".into()),
            ValueType::Bool => toml::Value::Boolean(false),
            ValueType::Array => toml::Value::Array(Vec::new()),
            ValueType::Table => toml::Value::Table(toml::Table::new()),
        }
    }

    /// Every kind's keys as its spec declares them (defaults, and a value of the declared type
    /// where there is none) are what its struct parses and its checks accept: a key's name,
    /// type or default that the two disagree on fails here, not in a user's pipeline.
    #[test]
    fn every_kind_takes_its_own_defaults() {
        for kind in kinds() {
            let table: toml::Table = kind
                .keys
                .iter()
                .filter_map(|key| match key.default {
                    KeyDefault::Optional(_) => None,
                    KeyDefault::Required(t) => Some((key.name.to_string(), sample(t))),
                    default => Some((key.name.to_string(), default.value().unwrap())),
                })
                .collect();
            if let Err(e) = (kind.check)(&table, Checks::Values) {
                panic!("kind `{}`: its own defaults are refused: {e}", kind.kind);
            }
        }
    }
}
