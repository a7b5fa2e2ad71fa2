//! The bodies of the subcommands. Each file is one command; `main.rs` only parses arguments.

pub mod allan;
pub mod apply;
pub mod calibrate;
pub mod discover;
pub mod known;
pub mod list;
pub mod logs;
pub mod mark;
pub mod record;
pub mod remote_list;
pub mod remote_tap;
pub mod report;

pub mod run;
pub mod sim;
pub mod stage;
pub mod tap;
pub mod train;

use std::path::{Path, PathBuf};

use serde::Deserialize;

/// The project defaults in `config.toml`.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProjectConfig {
    /// The pipeline `calflow run` starts when none is named.
    pub pipeline: Option<PathBuf>,
    /// The stream `calflow run` summarises as it flows (`STAGE` or `STAGE/PORT`).
    pub show: Option<String>,
}

impl ProjectConfig {
    /// Reads `config.toml` from the current directory, if there is one.
    pub fn load() -> anyhow::Result<Self> {
        let path = Path::new("config.toml");
        if !path.exists() {
            return Ok(Self::default());
        }
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("{}: cannot read: {e}", path.display()))?;
        let config: Self = toml::from_str(&text)
            .map_err(|e| anyhow::anyhow!(crate::io::toml_error::one_line(path, &text, &e)))?;
        Ok(config)
    }
}
