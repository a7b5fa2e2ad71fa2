//! `calflow list`: running pipelines, their stages (pid, state, restarts), streams and rates,
//! and the links of a split pipeline's host to the others.

use std::fmt::Write as _;

use std::time::Instant;

use super::discover::{self, Stream};
use crate::pipeline::BRIDGE;
use crate::runtime::checkpoint::RunDir;
use crate::runtime::driver::STATS_PERIOD;
use crate::runtime::links;
use crate::runtime::port::{Flavour, Input};
use crate::runtime::status::{
    rate_text, text_of, unix_time, wait_for_latest, StageState, StageStats, STATS_PORT,
};

#[derive(clap::Args, Debug)]
pub struct ListArgs {
    /// Only this pipeline.
    #[arg(long)]
    pub pipeline: Option<String>,
    /// List split pipelines on other machines through the Zenoh endpoint of one of their
    /// hosts (`tcp/HOST:PORT`, a `listen` of its `[hosts.NAME]`; docs/hosts.md).
    #[arg(long, value_name = "ENDPOINT")]
    pub zenoh: Option<String>,
}

pub fn run(args: &ListArgs) -> anyhow::Result<()> {
    if let Some(endpoint) = &args.zenoh {
        return super::remote_list::run(endpoint, args.pipeline.as_deref());
    }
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
        // Each stage publishes its counters once per period, and a new reader gets the last
        // one with the next: subscribed before the launcher's status is awaited, the two waits
        // overlap.
        let counters: Vec<(String, Input<StageStats>)> = streams
            .iter()
            .filter(|s| s.pipeline == pipeline && s.port == STATS_PORT)
            .filter_map(|s| {
                let input = Input::open_existing(&node, &s.service, Flavour::Public).ok()?;
                Some((s.stage.clone(), input))
            })
            .collect();
        let counters_due = Instant::now() + STATS_PERIOD + STATS_PERIOD / 4;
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
        let inputs: Vec<_> = counters.iter().map(|(_, input)| Some(input)).collect();
        let latest = wait_for_latest(
            &inputs,
            counters_due.saturating_duration_since(Instant::now()),
        );
        for stage in status.stages() {
            let name = text_of(&stage.name);
            let stats = counters
                .iter()
                .zip(&latest)
                .find(|((of, _), _)| *of == name)
                .and_then(|(_, stats)| *stats);
            let state = StageState::from_u32(stage.state)
                .map(|s| s.label())
                .unwrap_or("?");
            let stats = stats.unwrap_or_default();
            let _ = writeln!(
                out,
                "  {:<12} {:<10} {:>7} {:<10} {:>8} {:>10} {:>10} {:>6} {:>6} {:>6}",
                name,
                text_of(&stage.kind),
                stage.pid,
                state,
                stage.restarts,
                rate_text(stats.rate_in),
                rate_text(stats.rate_out),
                stats.gaps,
                stats.lost,
                stats.bad_input
            );
        }
        // A split pipeline's host: its bridge's report on the links to the others.
        if let Some(bridge) = status.stages().iter().find(|s| text_of(&s.name) == BRIDGE) {
            let run_dir = RunDir::path_of(&pipeline, status.launcher_pid);
            match links::load(&run_dir) {
                Some(report) => {
                    let age = unix_time() - report.written_at;
                    if report.bridge_pid != bridge.pid || age > 3.0 * links::REWRITE {
                        let _ = writeln!(
                            out,
                            "  links, as the bridge (pid {}) last said {age:.0} s ago:",
                            report.bridge_pid
                        );
                    }
                    out.push_str(&links::table(&report.links, "  "));
                }
                None => out.push_str("  links: not reported yet\n"),
            }
        }
        let _ = writeln!(out, "  streams");
        // Listed after the status, so that streams of stages that just started are there.
        for s in discover::streams()?
            .iter()
            .filter(|s: &&Stream| s.pipeline == pipeline && !discover::is_bookkeeping(s))
        {
            let _ = writeln!(
                out,
                "    {:<44} {:<22} taps {}",
                s.service,
                s.type_name,
                s.taps(&node, status.launcher_pid)
            );
        }
    }
    Ok(out)
}
