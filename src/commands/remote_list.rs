//! `calflow list --zenoh ENDPOINT [--pipeline P]`: the hosts of split pipelines on other
//! machines, through the Zenoh endpoint of one of their hosts. Each host's bridge answers
//! with its stages and its links to the other hosts (`runtime::links`); rates and streams
//! are for `calflow list` on that machine.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::time::{Duration, Instant};

use zenoh::Wait;

use crate::pipeline::Host;
use crate::runtime::bridge::session;
use crate::runtime::links::{self, HostReport};

/// How long the hosts have to answer.
const ANSWERS: Duration = Duration::from_secs(3);
/// How soon a query is asked again.
const ASK_AGAIN: Duration = Duration::from_millis(100);
/// How long after the first answers the hosts are asked a last time.
const ASK_AGAIN_AFTER_ANSWERS: Duration = Duration::from_millis(500);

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
    if let Some(name) = pipeline {
        crate::pipeline::check_name(name).map_err(|m| anyhow::anyhow!("--pipeline {name}: {m}"))?;
    }
    let key = links::key(pipeline.unwrap_or("*"), "*");
    // A session just opened learns of the hosts' queryables one by one (those it reaches
    // through another host last), and a query no queryable is known for returns at once
    // with nothing: asked until some host answers, then once more a little later, so that
    // the hosts found meanwhile answer too.
    let deadline = Instant::now() + ANSWERS;
    let mut reports: BTreeMap<(String, String), HostReport> = BTreeMap::new();
    let mut again = None;
    while Instant::now() < deadline && again.is_none_or(|at| Instant::now() < at) {
        let replies = session
            .get(key.clone())
            .timeout(deadline.saturating_duration_since(Instant::now()))
            .wait()
            .map_err(|e| anyhow::anyhow!("{key}: cannot ask: {e}"))?;
        while let Ok(reply) = replies.recv() {
            let Ok(sample) = reply.result() else { continue };
            match serde_json::from_slice::<HostReport>(&sample.payload().to_bytes()) {
                Ok(report) => {
                    reports.insert((report.pipeline.clone(), report.host.clone()), report);
                }
                Err(e) => tracing::warn!(key = %sample.key_expr(), "not a host's report: {e}"),
            }
        }
        if !reports.is_empty() && again.is_none() {
            again = Some(Instant::now() + ASK_AGAIN_AFTER_ANSWERS);
        }
        std::thread::sleep(ASK_AGAIN);
    }
    let reports: Vec<HostReport> = reports.into_values().collect();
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
