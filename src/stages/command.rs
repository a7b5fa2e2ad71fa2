//! `kind = "command"`: a user's own executable as a stage. The launcher runs it with the
//! stage spec in `CALFLOW_STAGE_SPEC`; the program uses [`crate::runtime::stage::StageContext`]
//! like any built-in stage (see `examples/lowpass`). Its inputs and outputs carry `Sample`
//! records; keys other than those below are passed to the program untouched. The pipeline
//! loader reads these itself (there is no struct of them to declare with `stage_keys!`).

use super::{KeyDefault, KeySpec, KindSpec, ValueType};

pub const SPEC: KindSpec = KindSpec {
    kind: "command",
    summary: "runs a user's executable as a stage (ports of Sample records)",
    latency_ms: 0.0,
    inputs: &[],
    outputs: &[],
    keys: &[
        KeySpec {
            name: "executable",
            default: KeyDefault::Required(ValueType::String),
            help: "the program: a path (relative to the pipeline file when it contains `/`) or a name on PATH",
        },
        KeySpec {
            name: "args",
            default: KeyDefault::Optional(ValueType::Array),
            help: "its arguments",
        },
        KeySpec {
            name: "outputs",
            default: KeyDefault::Optional(ValueType::Array),
            help: "its output port names (default [\"samples\"])",
        },
    ],
    check: super::no_check,
    paths: &[],
    run: None,
};
