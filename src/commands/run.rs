//! `calflow run [PIPELINE.toml] [--set STAGE.KEY=VALUE ...]`.

use std::path::PathBuf;
use std::time::Duration;

use crate::pipeline::{Override, Pipeline};
use crate::runtime::launcher::{Launcher, RunEnd, RunOptions};
use crate::runtime::status::{text_of, StageState};

#[derive(clap::Args, Debug)]
pub struct RunArgs {
    /// The pipeline file (default: `pipeline` in config.toml).
    pub pipeline: Option<PathBuf>,
    /// Override a stage key: `--set source.seed=7`.
    #[arg(long = "set", value_name = "STAGE.KEY=VALUE")]
    pub overrides: Vec<Override>,
    /// Run under another pipeline name (its streams are `calflow/NAME/...`), e.g. to run two
    /// copies side by side.
    #[arg(long)]
    pub name: Option<String>,
    /// Seconds between status lines; 0 for none.
    #[arg(long, default_value_t = 2.0)]
    pub status_every: f64,
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let path = match &args.pipeline {
        Some(p) => p.clone(),
        None => {
            let (config, _) = super::ProjectConfig::load()?;
            config.pipeline.ok_or_else(|| {
                anyhow::anyhow!(
                    "no pipeline given, and config.toml names none (`pipeline = \"...\"`)"
                )
            })?
        }
    };
    let mut pipeline = Pipeline::load(&path, &args.overrides)?;
    if let Some(name) = &args.name {
        pipeline.rename(name)?;
    }
    let options = RunOptions {
        executable: std::env::current_exe()?,
        status_every: Duration::from_secs_f64(if args.status_every > 0.0 {
            args.status_every
        } else {
            3600.0
        }),
    };
    let print_status = args.status_every > 0.0;
    let mut launcher = Launcher::new(pipeline, options)?;
    let name = launcher.pipeline().name.clone();
    let end = launcher.run(|status| {
        if !print_status {
            return;
        }
        let stages: Vec<String> = status
            .stages()
            .iter()
            .map(|s| {
                let state = StageState::from_u32(s.state)
                    .map(|s| s.label())
                    .unwrap_or("?");
                format!("{} {state}", text_of(&s.name))
            })
            .collect();
        eprintln!("[{name}] {}", stages.join(", "));
    })?;
    match end {
        RunEnd::Drained => tracing::info!("pipeline `{name}` drained: every stage finished"),
        RunEnd::Stopped => tracing::info!("pipeline `{name}` stopped cleanly"),
    }
    Ok(())
}
