//! `calflow logs STAGE [--pipeline P] [--follow]`: a stage's log from the last (or the
//! current) run of a pipeline that ran on a terminal (see `runtime::logs`).

use std::io::{Read, Seek, SeekFrom, Write};
use std::time::Duration;

use crate::runtime::logs;

#[derive(clap::Args, Debug)]
pub struct LogsArgs {
    /// The stage (`_launcher` for the launcher itself).
    pub stage: String,
    /// The pipeline, when logs of several are kept.
    #[arg(long)]
    pub pipeline: Option<String>,
    /// Keep printing what the stage logs, until Ctrl-C.
    #[arg(long, short)]
    pub follow: bool,
}

pub fn run(args: &LogsArgs) -> anyhow::Result<()> {
    let base = logs::logs_base();
    let pipeline = match &args.pipeline {
        Some(name) => name.clone(),
        None => {
            let mut kept: Vec<String> = std::fs::read_dir(&base)
                .map(|d| {
                    d.flatten()
                        .filter(|e| e.path().is_dir())
                        .map(|e| e.file_name().to_string_lossy().into_owned())
                        .collect()
                })
                .unwrap_or_default();
            kept.sort();
            match kept.as_slice() {
                [one] => one.clone(),
                [] => anyhow::bail!(
                    "no logs in {} (a run logs to files when its stderr is a terminal)",
                    base.display()
                ),
                many => anyhow::bail!(
                    "logs of several pipelines are kept ({}); name one with --pipeline",
                    many.join(", ")
                ),
            }
        }
    };
    let dir = logs::log_dir(&pipeline);
    let path = logs::stage_log(&dir, &args.stage);
    let mut file = std::fs::File::open(&path).map_err(|e| {
        let stages: Vec<String> = std::fs::read_dir(&dir)
            .map(|d| {
                d.flatten()
                    .filter_map(|e| {
                        e.file_name()
                            .to_string_lossy()
                            .strip_suffix(".log")
                            .map(String::from)
                    })
                    .collect()
            })
            .unwrap_or_default();
        if stages.is_empty() {
            anyhow::anyhow!("no logs of pipeline `{pipeline}` in {}", dir.display())
        } else {
            anyhow::anyhow!(
                "{}: {e} (logs of pipeline `{pipeline}`: {})",
                path.display(),
                stages.join(", ")
            )
        }
    })?;
    let mut out = std::io::stdout().lock();
    let mut buf = Vec::new();
    loop {
        buf.clear();
        file.read_to_end(&mut buf)?;
        if out.write_all(&buf).and_then(|_| out.flush()).is_err() {
            return Ok(()); // the reader went (a pipe into `head`)
        }
        if !args.follow {
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(200));
        // A new run starts the file over.
        let position = file.stream_position()?;
        if std::fs::metadata(&path).is_ok_and(|m| m.len() < position) {
            file = std::fs::File::open(&path)?;
            file.seek(SeekFrom::Start(0))?;
        }
    }
}
