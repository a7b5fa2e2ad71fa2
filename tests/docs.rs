//! docs/pipeline.md cannot go stale: its reference of stage kinds is generated from the
//! kinds' own specs (`calflow::stages::kinds()`), and this test fails when the two differ.
//! `CALFLOW_BLESS=1 cargo test --test docs` rewrites the generated part.

use std::fmt::Write as _;
use std::path::Path;

use calflow::stages::{kinds, KeyDefault, PortSpec};

const BEGIN: &str = "<!-- BEGIN generated from calflow::stages::kinds() -->\n";
const END: &str = "<!-- END generated -->";

fn default_text(default: KeyDefault) -> String {
    match default {
        KeyDefault::Float(v) => format!("`{v}`"),
        KeyDefault::Integer(v) => format!("`{v}`"),
        KeyDefault::Str(v) => format!("`\"{v}\"`"),
        KeyDefault::Bool(v) => format!("`{v}`"),
        KeyDefault::Required(t) => format!("**required** ({})", t.label()),
        KeyDefault::Optional(t) => format!("not set ({})", t.label()),
    }
}

fn ports(out: &mut String, title: &str, ports: &[PortSpec]) {
    if ports.is_empty() {
        return;
    }
    let _ = writeln!(
        out,
        "{title}:\n\n| port | record | required | |\n|---|---|---|---|"
    );
    for p in ports {
        let required = if p.required { "yes" } else { "no" };
        let _ = writeln!(
            out,
            "| `{}` | `{}` | {required} | {} |",
            p.name, p.record, p.help
        );
    }
    out.push('\n');
}

fn reference() -> String {
    let mut out = String::from(BEGIN);
    for kind in kinds() {
        let mut summary = kind.summary.chars();
        let first = summary.next().map(|c| c.to_uppercase().collect::<String>());
        let summary = format!("{}{}", first.unwrap_or_default(), summary.as_str());
        let _ = writeln!(out, "\n### `{}`\n\n{summary}.\n", kind.kind);
        ports(&mut out, "Inputs", kind.inputs);
        ports(&mut out, "Outputs", kind.outputs);
        if !kind.keys.is_empty() {
            out.push_str("| key | default | |\n|---|---|---|\n");
            for key in kind.keys {
                let help = key.help.replace('|', "\\|");
                let _ = writeln!(
                    out,
                    "| `{}` | {} | {help} |",
                    key.name,
                    default_text(key.default)
                );
            }
        }
    }
    out.push('\n');
    out
}

#[test]
fn pipeline_reference_lists_every_kind_and_key() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("docs/pipeline.md");
    let text = std::fs::read_to_string(&path).unwrap();
    let (head, rest) = text
        .split_once(BEGIN)
        .expect("docs/pipeline.md has the BEGIN marker");
    let (generated, tail) = rest
        .split_once(END)
        .expect("docs/pipeline.md has the END marker");
    let expected = reference();
    if std::env::var_os("CALFLOW_BLESS").is_some() {
        std::fs::write(&path, format!("{head}{expected}{END}{tail}")).unwrap();
        return;
    }
    assert_eq!(
        format!("{BEGIN}{generated}"),
        expected,
        "docs/pipeline.md is stale: run CALFLOW_BLESS=1 cargo test --test docs"
    );
    // And, independently of the generator, every kind and key is named.
    for kind in kinds() {
        assert!(
            text.contains(&format!("### `{}`", kind.kind)),
            "{}",
            kind.kind
        );
        for key in kind.keys {
            assert!(
                text.contains(&format!("| `{}` |", key.name)),
                "{}.{}",
                kind.kind,
                key.name
            );
        }
    }
}
