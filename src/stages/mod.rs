//! The stage kinds. Each file is one kind: its [`KindSpec`] (ports and keys, used to validate
//! pipeline files and to write the reference in `docs/pipeline.md`) and its loop.

pub mod command;
pub mod correct;
pub mod infer;
pub mod integrate;
pub mod record;
pub mod replay;
pub mod rls;
pub mod segment;
pub mod serial;
pub mod sim;
pub mod source;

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
    pub inputs: &'static [PortSpec],
    pub outputs: &'static [PortSpec],
    pub keys: &'static [KeySpec],
    /// The stage's process body; `None` for `command`, which runs the user's executable.
    pub run: Option<fn(&mut StageContext) -> anyhow::Result<()>>,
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
        &command::SPEC,
    ]
}

pub fn kind(name: &str) -> Option<&'static KindSpec> {
    kinds().iter().copied().find(|k| k.kind == name)
}
