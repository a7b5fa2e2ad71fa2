//! Finding running pipelines and their streams in iceoryx2's service list.

use iceoryx2::identifiers::UniqueNodeId;
use iceoryx2::prelude::*;

use iceoryx2::service::static_config::messaging_pattern::MessagingPattern as StaticPattern;

use crate::runtime::status::{LauncherStatus, LAUNCHER, STATS_PORT, STATUS_PORT};

/// A public stream of a running pipeline.
#[derive(Debug, Clone, PartialEq)]
pub struct Stream {
    pub pipeline: String,
    pub stage: String,
    pub port: String,
    pub service: String,
    pub type_name: String,
}

impl Stream {
    /// Writers now connected and the nodes of the readers, or `None` if the stream is gone
    /// or of a type calflow does not know.
    pub fn connections(&self, node: &Node<ipc::Service>) -> Option<(usize, Vec<UniqueNodeId>)> {
        (super::known::known(&self.type_name)?.connections)(node, &self.service)
    }

    /// Readers outside the process `launcher_pid` (whose status view reads the shown stream
    /// and the estimate): the taps.
    pub fn taps(&self, node: &Node<ipc::Service>, launcher_pid: u32) -> usize {
        let of_launcher = |reader: &UniqueNodeId| {
            reader
                .pid::<ipc::Service>()
                .is_ok_and(|pid| pid.value() as u32 == launcher_pid)
        };
        self.connections(node).map_or(0, |(_, readers)| {
            readers.iter().filter(|r| !of_launcher(r)).count()
        })
    }
}

/// Every calflow public stream (not the lossless edges, not the bookkeeping services).
pub fn streams() -> anyhow::Result<Vec<Stream>> {
    let mut out = Vec::new();
    ipc::Service::list(crate::runtime::domain::config(), |service| {
        let config = &service.static_details;
        let StaticPattern::PublishSubscribe(pubsub) = config.messaging_pattern() else {
            return CallbackProgression::Continue;
        };
        let name = config.name().to_string();
        let parts: Vec<&str> = name.split('/').collect();
        if let ["calflow", pipeline, stage, port] = parts[..] {
            out.push(Stream {
                pipeline: pipeline.to_string(),
                stage: stage.to_string(),
                port: port.to_string(),
                service: name.clone(),
                type_name: pubsub
                    .message_type_details()
                    .payload
                    .type_name()
                    .to_string(),
            });
        }
        CallbackProgression::Continue
    })
    .map_err(|e| anyhow::anyhow!("cannot list iceoryx2 services: {e:?}"))?;
    out.sort_by(|a, b| a.service.cmp(&b.service));
    Ok(out)
}

/// Whether a stream is bookkeeping (stage counters, launcher status) rather than data.
pub fn is_bookkeeping(stream: &Stream) -> bool {
    stream.stage == LAUNCHER || stream.port == STATS_PORT
}

/// Names of the pipelines whose launcher is alive.
pub fn running_pipelines(node: &Node<ipc::Service>, streams: &[Stream]) -> Vec<String> {
    streams
        .iter()
        .filter(|s| s.stage == LAUNCHER && s.port == STATUS_PORT)
        .filter(|s| s.connections(node).is_some_and(|(writers, _)| writers > 0))
        .map(|s| s.pipeline.clone())
        .collect()
}

/// The pipeline a command means: the one given, or the only one running.
pub fn choose_pipeline(
    node: &Node<ipc::Service>,
    given: Option<&str>,
    streams: &[Stream],
) -> anyhow::Result<String> {
    let running = running_pipelines(node, streams);
    match given {
        Some(name) if running.iter().any(|r| r == name) => Ok(name.to_string()),
        Some(name) => anyhow::bail!(
            "pipeline `{name}` is not running (running: {})",
            if running.is_empty() {
                "none".into()
            } else {
                running.join(", ")
            }
        ),
        None => match running.as_slice() {
            [one] => Ok(one.clone()),
            [] => anyhow::bail!("no pipeline is running (start one with `calflow run`)"),
            many => anyhow::bail!(
                "several pipelines are running ({}); name one with --pipeline",
                many.join(", ")
            ),
        },
    }
}

/// The stream a command names, `STAGE` (its `samples` port) or `STAGE/PORT`, of the pipeline
/// given or the only one running.
pub fn stream(
    node: &Node<ipc::Service>,
    pipeline: Option<&str>,
    name: &str,
) -> anyhow::Result<Stream> {
    let streams = streams()?;
    let (stage, port) = name.split_once('/').unwrap_or((name, "samples"));
    let has_it = |p: &str| {
        streams
            .iter()
            .any(|s| s.pipeline == p && s.stage == stage && s.port == port)
    };
    let pipeline = match pipeline.map(String::from) {
        None => match only_one_with(&running_pipelines(node, &streams), has_it) {
            Some(only) => only,
            None => choose_pipeline(node, None, &streams)?,
        },
        given => choose_pipeline(node, given.as_deref(), &streams)?,
    };
    if let Some(found) = streams
        .iter()
        .find(|s| s.pipeline == pipeline && s.stage == stage && s.port == port)
    {
        return Ok(found.clone());
    }
    let known: Vec<String> = streams
        .iter()
        .filter(|s| s.pipeline == pipeline && !is_bookkeeping(s))
        .map(|s| format!("{}/{}", s.stage, s.port))
        .collect();
    anyhow::bail!(
        "pipeline `{pipeline}` has no stream `{stage}/{port}` (streams: {})",
        known.join(", ")
    )
}

/// Of several pipelines running, the only one that has a stream is the one meant.
fn only_one_with(running: &[String], has_it: impl Fn(&str) -> bool) -> Option<String> {
    match &running.iter().filter(|p| has_it(p)).collect::<Vec<_>>()[..] {
        [only] => Some(only.to_string()),
        _ => None,
    }
}

/// A short-lived node for a command-line tool.
pub fn tool_node(tool: &str) -> anyhow::Result<Node<ipc::Service>> {
    let name = NodeName::new(&format!("calflow/_{tool}/{}", std::process::id()))
        .map_err(|e| anyhow::anyhow!("{e:?}"))?;
    NodeBuilder::new()
        .config(crate::runtime::domain::config())
        .name(&name)
        .create::<ipc::Service>()
        .map_err(|e| anyhow::anyhow!("cannot create an iceoryx2 node: {e:?}"))
}

/// The launcher status of a running pipeline.
pub fn launcher_status(
    node: &Node<ipc::Service>,
    pipeline: &str,
) -> anyhow::Result<Option<LauncherStatus>> {
    let service = crate::runtime::port::public_name(pipeline, LAUNCHER, STATUS_PORT);
    Ok(crate::runtime::status::latest::<LauncherStatus>(
        node,
        &service,
        std::time::Duration::from_millis(1500),
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_only_pipeline_with_the_stream_is_meant() {
        let running = ["demo".to_string(), "p_r0".to_string()];
        let with_correct = |p: &str| p == "demo";
        assert_eq!(
            only_one_with(&running, with_correct).as_deref(),
            Some("demo")
        );
        // Both or neither have it: the caller asks for --pipeline.
        assert_eq!(only_one_with(&running, |_| true), None);
        assert_eq!(only_one_with(&running, |_| false), None);
    }
}
