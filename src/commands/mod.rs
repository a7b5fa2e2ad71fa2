//! The bodies of the subcommands. Each file is one command; `main.rs` only parses arguments.

pub mod apply;
pub mod calibrate;
pub mod discover;
pub mod list;
pub mod mark;
pub mod record;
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

/// The longest error line printed; a longer one keeps its start (file, line, key) and its end
/// (the last reason).
const ERROR_LINE_MAX: usize = 1000;

/// An error and its causes as the one line `main` prints: each reason once (a message that
/// already quotes its source, as `"{path}: cannot open: {source}"` does, is not followed by
/// the source again), control characters escaped, the length bounded.
pub fn error_line(error: &anyhow::Error) -> String {
    let mut line = error.to_string();
    for cause in error.chain().skip(1) {
        let reason = cause.to_string();
        if !line.contains(&reason) {
            line.push_str(": ");
            line.push_str(&reason);
        }
    }
    let line: String = line
        .chars()
        .map(|c| match c.is_control() {
            true => c.escape_default().to_string(),
            false => c.to_string(),
        })
        .collect();
    let count = line.chars().count();
    if count <= ERROR_LINE_MAX {
        return line;
    }
    let head: String = line.chars().take(ERROR_LINE_MAX * 2 / 3).collect();
    let tail: String = line.chars().skip(count - ERROR_LINE_MAX / 3).collect();
    format!("{head} … {tail}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_reason_appears_once() {
        let source = std::io::Error::from_raw_os_error(libc::ENOENT);
        let e = crate::io::csv::CsvError::Open {
            path: "x.csv".into(),
            source,
        };
        assert_eq!(
            error_line(&anyhow::Error::new(e)),
            "x.csv: cannot open: No such file or directory (os error 2)"
        );
        let e = anyhow::Error::new(std::io::Error::from_raw_os_error(libc::ENOTTY))
            .context("/dev/ttyS0: not a serial port");
        assert_eq!(
            error_line(&e),
            "/dev/ttyS0: not a serial port: Inappropriate ioctl for device (os error 25)"
        );
        let long = anyhow::anyhow!("{}", "y".repeat(100_000));
        assert!(error_line(&long).chars().count() < ERROR_LINE_MAX + 10);
    }
}
