//! The demo pipeline (a source, the detector, the integrator, the estimator) as TOML, which
//! most tests run with a few keys changed and a few stages added.

use std::path::Path;

/// Builds the demo's TOML. Keys are given one `key = value` a line, as in the file.
pub struct Demo {
    name: Option<String>,
    source: String,
    segment_input: String,
    rls: String,
    stages: String,
}

impl Demo {
    /// A simulated source with `keys`.
    pub fn sim(keys: &str) -> Self {
        Self::source("sim", keys)
    }

    /// A source of `kind` with `keys`.
    pub fn source(kind: &str, keys: &str) -> Self {
        Self {
            name: None,
            source: table("source", &format!("kind = \"{kind}\"\n{keys}")),
            segment_input: "source".into(),
            rls: String::new(),
            stages: String::new(),
        }
    }

    /// The pipeline's `name`.
    pub fn name(mut self, name: &str) -> Self {
        self.name = Some(name.into());
        self
    }

    /// The detector reads `input` rather than the source (a stage in between).
    pub fn segment_input(mut self, input: &str) -> Self {
        self.segment_input = input.into();
        self
    }

    /// The estimator's keys besides its input.
    pub fn rls(mut self, keys: &str) -> Self {
        self.rls = keys.into();
        self
    }

    /// Another stage, `[stages.<name>]` with `keys`, after the demo's.
    pub fn stage(mut self, name: &str, keys: &str) -> Self {
        self.stages.push_str(&table(name, keys));
        self
    }

    /// The `correct` stage on the source with the estimator's calibration.
    pub fn corrected(self) -> Self {
        self.stage(
            "correct",
            "kind = \"correct\"\ninputs = { samples = \"source\", calibration = \"rls/calibration\" }",
        )
    }

    /// A `record` stage `name` writing `input` to `path`.
    pub fn record(self, name: &str, input: &str, path: &str) -> Self {
        self.stage(
            name,
            &format!("kind = \"record\"\ninput = \"{input}\"\npath = \"{path}\""),
        )
    }

    pub fn text(&self) -> String {
        let name = self
            .name
            .as_ref()
            .map(|n| format!("name = \"{n}\"\n"))
            .unwrap_or_default();
        let segment = table(
            "segment",
            &format!("kind = \"segment\"\ninput = \"{}\"", self.segment_input),
        );
        let integrate = table(
            "integrate",
            "kind = \"integrate\"\ninputs = { samples = \"segment/samples\", segments = \"segment/segments\" }",
        );
        let rls = table(
            "rls",
            &format!(
                "kind = \"rls\"\ninput = \"integrate/regressors\"\n{}",
                self.rls
            ),
        );
        format!(
            "{name}{}{segment}{integrate}{rls}{}",
            self.source, self.stages
        )
    }

    /// Writes the text to `path`.
    pub fn write(&self, path: &Path) {
        std::fs::write(path, self.text()).unwrap();
    }
}

/// `[stages.<name>]` and its keys, each line trimmed, one blank line before.
fn table(name: &str, keys: &str) -> String {
    let mut text = format!("\n[stages.{name}]\n");
    for line in keys.lines().map(str::trim).filter(|l| !l.is_empty()) {
        text.push_str(line);
        text.push('\n');
    }
    text
}
