//! `calflow list`: running pipelines, their stages (pid, state, restarts), streams and rates.

use std::fmt::Write as _;

use super::discover::{self, Stream};
use crate::runtime::driver::STATS_PERIOD;
use crate::runtime::port::public_name;
use crate::runtime::status::{latest_of_each, text_of, StageState, StageStats, STATS_PORT};

#[derive(clap::Args, Debug)]
pub struct ListArgs {
    /// Only this pipeline.
    #[arg(long)]
    pub pipeline: Option<String>,
}

pub fn run(args: &ListArgs) -> anyhow::Result<()> {
    print!("{}", render(args.pipeline.as_deref())?);
    Ok(())
}

/// The listing as text (also used by tests).
pub fn render(only: Option<&str>) -> anyhow::Result<String> {
    let streams = discover::streams()?;
    let node = discover::tool_node("list")?;
    let mut pipelines = discover::running_pipelines(&node, &streams);
    if let Some(only) = only {
        pipelines.retain(|p| p == only);
    }
    let mut out = String::new();
    if pipelines.is_empty() {
        out.push_str("no pipeline is running\n");
        return Ok(out);
    }
    for pipeline in pipelines {
        let Some(status) = discover::launcher_status(&node, &pipeline)? else {
            continue;
        };
        let _ = writeln!(
            out,
            "pipeline {pipeline} (launcher pid {})",
            status.launcher_pid
        );
        let _ = writeln!(
            out,
            "  {:<12} {:<10} {:>7} {:<10} {:>8} {:>10} {:>10} {:>6} {:>6} {:>6}",
            "stage", "kind", "pid", "state", "restarts", "in/s", "out/s", "gaps", "lost", "bad"
        );
        let names: Vec<String> = status.stages().iter().map(|s| text_of(&s.name)).collect();
        let services: Vec<String> = names
            .iter()
            .map(|n| public_name(&pipeline, n, STATS_PORT))
            .collect();
        // Each stage publishes its counters once per period; wait up to one for all of them.
        let stats = latest_of_each::<StageStats>(&node, &services, STATS_PERIOD + STATS_PERIOD / 4);
        for (stage, stats) in status.stages().iter().zip(stats) {
            let name = text_of(&stage.name);
            let state = StageState::from_u32(stage.state)
                .map(|s| s.label())
                .unwrap_or("?");
            let stats = stats.unwrap_or_default();
            let _ = writeln!(
                out,
                "  {:<12} {:<10} {:>7} {:<10} {:>8} {:>10.0} {:>10.0} {:>6} {:>6} {:>6}",
                name,
                text_of(&stage.kind),
                stage.pid,
                state,
                stage.restarts,
                stats.rate_in,
                stats.rate_out,
                stats.gaps,
                stats.lost,
                stats.bad_input
            );
        }
        let _ = writeln!(out, "  streams");
        // Listed after the status, so that streams of stages that just started are there.
        for s in discover::streams()?
            .iter()
            .filter(|s: &&Stream| s.pipeline == pipeline && !discover::is_bookkeeping(s))
        {
            let readers = s.connections(&node).map(|(_, r)| r).unwrap_or(0);
            let _ = writeln!(
                out,
                "    {:<44} {:<22} taps {readers}",
                s.service, s.type_name
            );
        }
    }
    Ok(out)
}
