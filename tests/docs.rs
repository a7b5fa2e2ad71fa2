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
        let _ = writeln!(out, "`latency_ms` defaults to `{}`.\n", kind.latency_ms);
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

// ---------------------------------------------------------------------------------------
// Every `calflow ...` command in README.md, docs/ and the examples' READMEs is parsed by the
// real command line (`calflow::cli::Cli`); the offline ones are run for real, file by file in
// a scratch directory; every `--set STAGE.KEY` names a key of that stage's kind; and nothing
// points outside the repository.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::process::Command as Process;

use calflow::cli::Cli;
use clap::{CommandFactory, Parser};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The markdown a user reads.
fn markdown_files() -> Vec<PathBuf> {
    let root = root();
    let mut files = vec![root.join("README.md"), root.join("benches/README.md")];
    for dir in ["docs", "examples/lowpass", "examples/python"] {
        let mut found: Vec<PathBuf> = std::fs::read_dir(root.join(dir))
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "md"))
            .collect();
        found.sort();
        files.extend(found);
    }
    files
}

/// How a command appears in the markdown.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Shown {
    /// A line of a code block.
    Block,
    /// An inline code span in prose.
    Inline,
}

/// One `calflow ...` command as shown: file, line, its text from `calflow` on.
#[derive(Debug, Clone)]
struct Shown1 {
    file: String,
    line: usize,
    text: String,
    shown: Shown,
}

impl Shown1 {
    fn at(&self) -> String {
        format!("{}:{}: `{}`", self.file, self.line, self.text)
    }
}

/// The text from `calflow` on, if `line` is a command (`calflow`, `target/release/calflow`,
/// `cargo run --release --`), with a trailing comment removed.
fn command_text(line: &str) -> Option<String> {
    let line = line.trim().trim_start_matches("$ ");
    let rest = [
        "calflow ",
        "target/release/calflow ",
        "./target/release/calflow ",
    ]
    .iter()
    .find_map(|p| line.strip_prefix(p))
    .or_else(|| line.strip_prefix("cargo run --release -- "))?;
    // A comment starts at an unquoted `#` after whitespace.
    let mut quote = None;
    let mut end = rest.len();
    let mut previous = ' ';
    for (i, c) in rest.char_indices() {
        match (quote, c) {
            (None, '"' | '\'') => quote = Some(c),
            (Some(q), c) if c == q => quote = None,
            (None, '#') if previous.is_whitespace() => {
                end = i;
                break;
            }
            _ => {}
        }
        previous = c;
    }
    Some(format!("calflow {}", rest[..end].trim()))
}

/// Every command in the markdown: lines of fenced or indented code blocks (joining `\`
/// continuations) and inline code spans.
fn commands() -> Vec<Shown1> {
    let mut out = Vec::new();
    for path in markdown_files() {
        let file = path.strip_prefix(root()).unwrap().display().to_string();
        let text = std::fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        let mut fenced = false;
        let mut i = 0;
        while i < lines.len() {
            let line = lines[i];
            let number = i + 1;
            i += 1;
            if line.trim_start().starts_with("```") {
                fenced = !fenced;
                continue;
            }
            let in_block = fenced || line.starts_with("    ");
            if in_block {
                let mut joined = line.trim_end().to_string();
                while joined.ends_with('\\') && i < lines.len() {
                    joined.pop();
                    joined.push(' ');
                    joined.push_str(lines[i].trim());
                    i += 1;
                }
                if let Some(text) = command_text(&joined) {
                    out.push(Shown1 {
                        file: file.clone(),
                        line: number,
                        text,
                        shown: Shown::Block,
                    });
                }
                continue;
            }
            // Inline code spans of prose.
            for (k, span) in line.split('`').enumerate() {
                if k % 2 == 1 {
                    if let Some(text) = command_text(&format!("{span} ")) {
                        out.push(Shown1 {
                            file: file.clone(),
                            line: number,
                            text,
                            shown: Shown::Inline,
                        });
                    }
                }
            }
        }
    }
    out
}

/// Splits a command line into words, as a shell would for these simple lines.
fn words(text: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut word = String::new();
    let mut quote = None;
    let mut any = false;
    for c in text.chars() {
        match (quote, c) {
            (None, '"' | '\'') => {
                quote = Some(c);
                any = true;
            }
            (Some(q), c) if c == q => quote = None,
            (None, c) if c.is_whitespace() => {
                if any {
                    out.push(std::mem::take(&mut word));
                    any = false;
                }
            }
            (_, c) => {
                word.push(c);
                any = true;
            }
        }
    }
    if any {
        out.push(word);
    }
    out
}

/// A synopsis (`[--x X]`, `a|b`, `(...)`, `...`) shows a grammar rather than a command.
fn is_synopsis(text: &str) -> bool {
    text.contains('[') || text.contains('|') || text.contains('(') || text.contains("...")
}

/// In prose, `calflow run` or `calflow train --verify` names a command or an option of one:
/// checked as a grammar, not run.
fn is_mention(c: &Shown1, args: &[String]) -> bool {
    c.shown == Shown::Inline && args[2..].iter().all(|a| a.starts_with("--"))
}

/// Every long option of a subcommand and of the subcommands below it.
fn long_options(command: &clap::Command) -> Vec<String> {
    let mut out: Vec<String> = command
        .get_arguments()
        .filter_map(|a| a.get_long().map(str::to_string))
        .collect();
    out.extend(["help".to_string(), "version".to_string()]);
    for sub in command.get_subcommands() {
        out.extend(long_options(sub));
    }
    out
}

/// Stage name → kind, over the shipped pipelines.
fn shipped_stage_kinds() -> BTreeMap<String, Vec<String>> {
    let mut map: BTreeMap<String, Vec<String>> = BTreeMap::new();
    for entry in std::fs::read_dir(root().join("pipelines")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_none_or(|e| e != "toml") {
            continue;
        }
        let text = std::fs::read_to_string(&path).unwrap();
        let table: toml::Table = toml::from_str(&text).unwrap();
        let Some(stages) = table.get("stages").and_then(|s| s.as_table()) else {
            continue;
        };
        for (name, stage) in stages {
            if let Some(kind) = stage.get("kind").and_then(|k| k.as_str()) {
                map.entry(name.clone()).or_default().push(kind.to_string());
            }
        }
    }
    map
}

/// Checks one `STAGE.KEY` named in the docs: the stage is one of the shipped pipelines' (or
/// a kind's name) and the key is a key of its kind, or a port of it (`inputs`, `input`, `kind`).
fn check_set(stage_kinds: &BTreeMap<String, Vec<String>>, at: &str, stage: &str, key: &str) {
    if ["input", "inputs", "kind", "host"].contains(&key) && !stage_kinds.is_empty() {
        return;
    }
    let kinds: Vec<String> = match stage_kinds.get(stage) {
        Some(kinds) => kinds.clone(),
        None if calflow::stages::kind(stage).is_some() => vec![stage.to_string()],
        None => panic!("{at}: `--set {stage}.{key}`: no shipped pipeline has a stage `{stage}`"),
    };
    let known = kinds.iter().any(|kind| {
        calflow::stages::kind(kind).is_some_and(|spec| spec.keys.iter().any(|k| k.name == key))
    });
    let keys: Vec<String> = kinds
        .iter()
        .filter_map(|k| calflow::stages::kind(k))
        .flat_map(|spec| spec.keys.iter().map(|k| k.name.to_string()))
        .collect();
    assert!(
        known,
        "{at}: `--set {stage}.{key}`: `{key}` is not a key of stage `{stage}` \
         (kind {kinds:?}; its keys: {keys:?})"
    );
}

#[test]
fn every_command_in_the_docs_parses() {
    let shown = commands();
    assert!(shown.len() > 30, "found only {} commands", shown.len());
    let cli = Cli::command();
    let stage_kinds = shipped_stage_kinds();
    let mut failures = Vec::new();
    for c in &shown {
        let args = words(&c.text);
        if args.len() < 2 {
            continue;
        }
        if is_synopsis(&c.text) || is_mention(c, &args) {
            // The grammar: the subcommand exists and every option named is one of it.
            let Some(sub) = cli.find_subcommand(&args[1]) else {
                failures.push(format!("{}: no subcommand `{}`", c.at(), args[1]));
                continue;
            };
            let options = long_options(sub);
            for word in &args {
                for option in word
                    .split(|ch: char| "[]()|".contains(ch))
                    .filter_map(|w| w.strip_prefix("--"))
                {
                    let option = option.split('=').next().unwrap();
                    if !options.iter().any(|o| o == option) {
                        failures.push(format!(
                            "{}: `{}` has no option --{option}",
                            c.at(),
                            args[1]
                        ));
                    }
                }
            }
            continue;
        }
        match Cli::try_parse_from(&args) {
            Err(e) => failures.push(format!(
                "{}: {}",
                c.at(),
                e.to_string().lines().next().unwrap_or_default()
            )),
            Ok(parsed) => {
                if let calflow::cli::Command::Run(run) = &parsed.command {
                    for o in &run.overrides {
                        check_set(&stage_kinds, &c.at(), &o.stage, &o.key[0]);
                    }
                    // The pipeline with its overrides validates as `calflow run` would.
                    let pipeline = run.pipeline.clone().unwrap_or("pipelines/demo.toml".into());
                    let path = root().join(&pipeline);
                    if path.exists() {
                        if let Err(e) = calflow::pipeline::Pipeline::load(&path, &run.overrides) {
                            failures.push(format!("{}: {e}", c.at()));
                        }
                    }
                }
            }
        }
    }
    assert!(
        failures.is_empty(),
        "commands in the docs that the CLI rejects:\n{}",
        failures.join("\n")
    );
}

#[test]
fn every_set_in_the_docs_names_a_real_key() {
    let stage_kinds = shipped_stage_kinds();
    let pattern = "--set ";
    let mut checked = 0;
    for path in markdown_files() {
        let file = path.strip_prefix(root()).unwrap().display().to_string();
        let text = std::fs::read_to_string(&path).unwrap();
        for (n, line) in text.lines().enumerate() {
            let mut rest = line;
            while let Some(i) = rest.find(pattern) {
                rest = &rest[i + pattern.len()..];
                let target: String = rest
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '_' || *c == '.')
                    .collect();
                let Some((stage, key)) = target.split_once('.') else {
                    continue;
                };
                if stage == "STAGE" || stage.chars().any(|c| c.is_ascii_uppercase()) {
                    continue;
                }
                let key = key.split('.').next().unwrap();
                check_set(&stage_kinds, &format!("{file}:{}", n + 1), stage, key);
                checked += 1;
            }
        }
    }
    assert!(checked >= 3, "only {checked} --set found");
}

/// Inputs the docs' commands read but no earlier command of the same file makes; the test
/// makes each from the simulator (seed 5) once.
const FIXTURES: &[&str] = &[
    "session.csv",
    "refs.toml",
    "truth.json",
    "cal.json",
    "table-train.csv",
    "table-verify.csv",
    "table-net.json",
    "IN.csv",
    "table-session.csv",
];

fn calflow(dir: &Path, args: &[String]) -> std::process::Output {
    Process::new(env!("CARGO_BIN_EXE_calflow"))
        .args(args)
        .current_dir(dir)
        .output()
        .unwrap()
}

fn run_ok(dir: &Path, args: &[&str]) {
    let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
    let out = calflow(dir, &args);
    assert!(
        out.status.success(),
        "calflow {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn make_fixtures(dir: &Path) {
    run_ok(
        dir,
        &[
            "sim",
            "rail",
            "--seed",
            "5",
            "--out",
            "session.csv",
            "--refs",
            "refs.toml",
            "--truth",
            "truth.json",
        ],
    );
    run_ok(
        dir,
        &[
            "calibrate",
            "--input",
            "session.csv",
            "--references",
            "refs.toml",
            "--output",
            "cal.json",
        ],
    );
    run_ok(
        dir,
        &[
            "sim",
            "table-train",
            "--seed",
            "5",
            "--out",
            "table-train.csv",
        ],
    );
    run_ok(
        dir,
        &[
            "sim",
            "table-verify",
            "--seed",
            "5",
            "--out",
            "table-verify.csv",
        ],
    );
    run_ok(
        dir,
        &[
            "train",
            "--input",
            "table-train.csv",
            "--output",
            "table-net.json",
            "--epochs",
            "20",
        ],
    );
    std::fs::copy(dir.join("session.csv"), dir.join("IN.csv")).unwrap();
    // What `pipelines/table.toml` records, in its columns: a table run with its reference
    // (tests/pipelines.rs records the real one and trains on it).
    let verify = calflow::io::csv::read_table(&dir.join("table-verify.csv")).unwrap();
    let stream = calflow::io::csv::Layout::stream();
    calflow::io::csv::write_samples(&dir.join("table-session.csv"), &stream, &verify).unwrap();
}

/// Subcommands that need no running pipeline and finish in seconds.
const OFFLINE: &[&str] = &["sim", "calibrate", "apply", "train", "allan", "report"];

#[test]
fn the_offline_commands_in_the_docs_run() {
    let fixtures = tempfile::tempdir().unwrap();
    make_fixtures(fixtures.path());
    let mut by_file: BTreeMap<String, Vec<Shown1>> = BTreeMap::new();
    for c in commands() {
        let args = words(&c.text);
        if args.len() > 2
            && !is_synopsis(&c.text)
            && !is_mention(&c, &args)
            && OFFLINE.contains(&args[1].as_str())
        {
            by_file.entry(c.file.clone()).or_default().push(c);
        }
    }
    assert!(
        by_file.values().map(Vec::len).sum::<usize>() >= 6,
        "too few runnable commands: {by_file:?}"
    );
    let mut failures = Vec::new();
    for (file, shown) in &by_file {
        // A fresh directory per file, with the fixtures its commands read.
        let dir = tempfile::tempdir().unwrap();
        for name in FIXTURES {
            std::fs::copy(fixtures.path().join(name), dir.path().join(name)).unwrap();
        }
        for c in shown {
            let mut args = words(&c.text);
            args.remove(0);
            // Training for real takes its full epochs: keep it short here.
            if args[0] == "train" && !args.iter().any(|a| a == "--epochs") {
                args.extend(["--epochs".into(), "20".into()]);
            }
            let out = calflow(dir.path(), &args);
            if !out.status.success() {
                failures.push(format!(
                    "{}: {}",
                    c.at(),
                    String::from_utf8_lossy(&out.stderr).trim()
                ));
            }
        }
        let _ = file;
    }
    assert!(
        failures.is_empty(),
        "commands in the docs that fail when run:\n{}",
        failures.join("\n")
    );
}

#[test]
fn nothing_points_outside_the_repository() {
    let root = root();
    let mut files = markdown_files();
    let mut stack = vec![
        root.join("src"),
        root.join("examples"),
        root.join("pipelines"),
    ];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else if path
                .extension()
                .is_some_and(|e| ["rs", "md", "py", "toml"].contains(&e.to_str().unwrap()))
            {
                files.push(path);
            }
        }
    }
    files.push(root.join("config.toml"));
    files.sort();
    files.dedup();
    let forbidden = ["../shared", "DESIGN", "/work/", "/home/", "/root/"];
    let mut found = Vec::new();
    for path in &files {
        let text = std::fs::read_to_string(path).unwrap();
        for (n, line) in text.lines().enumerate() {
            for word in forbidden {
                if line.contains(word) {
                    found.push(format!(
                        "{}:{}: `{word}`: {}",
                        path.strip_prefix(&root).unwrap().display(),
                        n + 1,
                        line.trim()
                    ));
                }
            }
        }
        // Markdown links must stay inside the repository.
        if path.extension().is_some_and(|e| e == "md") {
            for (n, line) in text.lines().enumerate() {
                for target in line.split("](").skip(1) {
                    let target = target.split(')').next().unwrap().split('#').next().unwrap();
                    if target.is_empty() || target.starts_with("http") {
                        continue;
                    }
                    let resolved = path.parent().unwrap().join(target);
                    let inside = resolved
                        .canonicalize()
                        .map(|p| p.starts_with(root.canonicalize().unwrap()))
                        .unwrap_or(false);
                    if !inside {
                        found.push(format!(
                            "{}:{}: link `{target}` leads nowhere in the repository",
                            path.strip_prefix(&root).unwrap().display(),
                            n + 1
                        ));
                    }
                }
            }
        }
    }
    assert!(
        found.is_empty(),
        "references outside the repository:\n{}",
        found.join("\n")
    );
}
