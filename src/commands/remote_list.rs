//! `calflow list --zenoh ENDPOINT [--pipeline P]`: the hosts of split pipelines on other
//! machines, through the Zenoh endpoint of one of their hosts. Each host's bridge answers
//! with its stages and its links to the other hosts (`runtime::links`); rates and streams
//! are for `calflow list` on that machine.

use std::fmt::Write as _;
use std::time::{Duration, Instant};

use zenoh::Wait;

use crate::pipeline::Host;
use crate::runtime::bridge::session;
use crate::runtime::links::{self, HostReport};

/// How long the hosts have to answer.
const ANSWERS: Duration = Duration::from_secs(3);
/// How soon a query nobody answered is asked again.
const ASK_AGAIN: Duration = Duration::from_millis(100);

pub fn run(endpoint: &str, pipeline: Option<&str>) -> anyhow::Result<()> {
    print!("{}", render(endpoint, pipeline)?);
    Ok(())
}

/// The listing as text (also used by tests).
pub fn render(endpoint: &str, pipeline: Option<&str>) -> anyhow::Result<String> {
    let session = session(&Host {
        connect: vec![endpoint.to_string()],
        ..Host::default()
    })?;
    let key = links::key(pipeline.unwrap_or("*"), "*");
    // A session just opened may not know yet of the hosts' queryables, and a query with no
    // route returns at once with nothing: asked again until some host answers.
    let deadline = Instant::now() + ANSWERS;
    let mut reports: Vec<HostReport> = Vec::new();
    while reports.is_empty() && Instant::now() < deadline {
        let replies = session
            .get(key.clone())
            .timeout(deadline.saturating_duration_since(Instant::now()))
            .wait()
            .map_err(|e| anyhow::anyhow!("{key}: cannot ask: {e}"))?;
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else { continue };
            match serde_json::from_slice(&sample.payload().to_bytes()) {
                Ok(report) => reports.push(report),
                Err(e) => tracing::warn!(key = %sample.key_expr(), "not a host's report: {e}"),
            }
        }
        if reports.is_empty() {
            std::thread::sleep(ASK_AGAIN);
        }
    }
    reports.sort_by(|a, b| (&a.pipeline, &a.host).cmp(&(&b.pipeline, &b.host)));
    let mut out = String::new();
    if reports.is_empty() {
        let _ = writeln!(out, "no host of a pipeline answers through {endpoint}");
    }
    for report in &reports {
        let _ = writeln!(
            out,
            "pipeline {}, host {} (launcher pid {})",
            report.pipeline, report.host, report.launcher_pid
        );
        let _ = writeln!(
            out,
            "  {:<12} {:<10} {:>7} {:<10} {:>8}",
            "stage", "kind", "pid", "state", "restarts"
        );
        for stage in &report.stages {
            let _ = writeln!(
                out,
                "  {:<12} {:<10} {:>7} {:<10} {:>8}",
                stage.name, stage.kind, stage.pid, stage.state, stage.restarts
            );
        }
        out.push_str(&links::table(&report.links, "  "));
    }
    Ok(out)
}
