//! `calflow run [PIPELINE.toml] [--set STAGE.KEY=VALUE ...]`.

use std::path::PathBuf;
use std::time::Duration;

use iceoryx2::prelude::*;

use crate::pipeline::{Override, Pipeline};
use crate::runtime::launcher::{Launcher, RunEnd, RunOptions};
use crate::runtime::port::{public_name, Flavour, Input};
use crate::runtime::records::Sample;
use crate::runtime::status::{text_of, LauncherStatus, StageState};

#[derive(clap::Args, Debug, Default)]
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
    /// The stream to summarise as it flows, `STAGE[/PORT]` (default: `show` in config.toml,
    /// else the last stage).
    #[arg(long)]
    pub show: Option<String>,
    /// Seconds between status lines; 0 for none [default: 2].
    #[arg(long)]
    pub status_every: Option<f64>,
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let project = super::ProjectConfig::load()?;
    let path = args.pipeline.clone().or(project.pipeline).ok_or_else(|| {
        anyhow::anyhow!("no pipeline given, and config.toml names none (`pipeline = \"...\"`)")
    })?;
    let mut pipeline = Pipeline::load(&path, &args.overrides)?;
    if let Some(name) = &args.name {
        pipeline.rename(name)?;
    }
    let status_every = args.status_every.unwrap_or(2.0);
    let options = RunOptions {
        executable: std::env::current_exe()?,
        status_every: Duration::from_secs_f64(if status_every > 0.0 {
            status_every
        } else {
            3600.0
        }),
    };
    let shown = args
        .show
        .clone()
        .or(project.show)
        .or_else(|| pipeline.stages.last().map(|s| s.spec.name.clone()))
        .unwrap_or_default();
    let mut launcher = Launcher::new(pipeline, options)?;
    let name = launcher.pipeline().name.clone();
    let mut summary = (status_every > 0.0).then(|| StreamSummary::new(&name, &shown));
    let end = launcher.run(|status| {
        if let Some(summary) = summary.as_mut() {
            eprintln!("[{name}] {}", summary.line(status));
        }
    })?;
    match end {
        RunEnd::Drained => tracing::info!("pipeline `{name}` drained: every stage finished"),
        RunEnd::Stopped => tracing::info!("pipeline `{name}` stopped cleanly"),
    }
    Ok(())
}

/// Follows one public stream and says, every status period, how it flows.
struct StreamSummary {
    stream: String,
    node: Option<Node<ipc::Service>>,
    input: Option<Input<Sample>>,
    service: String,
    last: Option<Sample>,
}

impl StreamSummary {
    fn new(pipeline: &str, stream: &str) -> Self {
        let (stage, port) = stream.split_once('/').unwrap_or((stream, "samples"));
        let node = super::discover::tool_node("run").ok();
        Self {
            stream: format!("{stage}/{port}"),
            node,
            input: None,
            service: public_name(pipeline, stage, port),
            last: None,
        }
    }

    fn line(&mut self, status: &LauncherStatus) -> String {
        if self.input.is_none() {
            if let Some(node) = &self.node {
                self.input = Input::open_existing(node, &self.service, Flavour::Public).ok();
            }
        }
        if let Some(input) = &self.input {
            let _ = input.drain(|batch, _| self.last = batch.last().copied());
        }
        let stages: Vec<String> = status
            .stages()
            .iter()
            .filter(|s| s.state != StageState::Running as u32 || s.restarts > 0)
            .map(|s| {
                let state = StageState::from_u32(s.state)
                    .map(|s| s.label())
                    .unwrap_or("?");
                format!("{} {state} (restarts {})", text_of(&s.name), s.restarts)
            })
            .collect();
        let stages = if stages.is_empty() {
            format!("{} stages running", status.stage_count)
        } else {
            stages.join(", ")
        };
        match &self.last {
            Some(s) => format!(
                "{stages}; {}: seq {} t {:.2} s a = ({:+.4}, {:+.4}, {:+.4}) m/s^2",
                self.stream, s.seq, s.t, s.ax, s.ay, s.az
            ),
            None => format!("{stages}; {}: no samples yet", self.stream),
        }
    }
}
