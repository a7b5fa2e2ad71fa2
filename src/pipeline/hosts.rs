//! Pipelines split across machines: `[hosts.NAME]` tables, a `host` key per stage, and the
//! part of the pipeline one host runs (`calflow run FILE --host NAME`), with a bridge stage
//! that carries the edges between hosts over Zenoh (docs/hosts.md).
//!
//! ```toml
//! [hosts.sensor]
//! listen = ["tcp/127.0.0.1:7447"]
//!
//! [hosts.desk]
//! connect = ["tcp/127.0.0.1:7447"]
//!
//! [stages.source]
//! kind = "sim"
//! host = "sensor"
//! ```

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};
use toml::Spanned;

use super::{invalid, Locator, Pipeline, PipelineError, Stage};
use crate::runtime::stage::StageSpec;

/// The name and the kind of the stage that bridges a host's edges to the other hosts. The
/// leading `_` keeps it apart from every name a pipeline may give.
pub const BRIDGE: &str = "_bridge";

/// `[hosts.NAME]`: how one host's bridge meets the others over Zenoh.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Host {
    /// Zenoh endpoints this host listens on (`tcp/127.0.0.1:7447`); nothing listens without.
    #[serde(default)]
    pub listen: Vec<String>,
    /// Zenoh endpoints of other hosts this one connects to.
    #[serde(default)]
    pub connect: Vec<String>,
    /// A Zenoh configuration file (JSON5) to start from: TLS, access control. `listen` and
    /// `connect` above replace its endpoints.
    #[serde(default)]
    pub zenoh_config: Option<PathBuf>,
}

/// One stream that crosses between hosts: stage `stage`'s port `port`, of record type
/// `record`, read by `readers` stages on the receiving host; `peer` is the other host (none
/// for a tap, which any machine may read).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BridgeEdge {
    pub stage: String,
    pub port: String,
    pub record: String,
    pub readers: usize,
    pub peer: String,
}

impl BridgeEdge {
    /// The bridge's input port for an exported edge.
    pub fn input_port(&self) -> String {
        format!("{}.{}", self.stage, self.port)
    }

    /// The Zenoh key expression of the stream of `pipeline`.
    pub fn key(&self, pipeline: &str) -> String {
        format!("calflow/{pipeline}/{}/{}", self.stage, self.port)
    }

    /// The Zenoh key expression of its copy for taps.
    pub fn tap_key(&self, pipeline: &str) -> String {
        format!("{}/tap", self.key(pipeline))
    }

    /// The Zenoh key expression on which the importing host asks the exporting one to send
    /// the stream again from a sequence number.
    pub fn replay_key(&self, pipeline: &str) -> String {
        format!("{}/replay", self.key(pipeline))
    }
}

/// What a host's bridge stage is handed (its spec's keys).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Bridge {
    pub host: String,
    pub zenoh: Host,
    /// Streams of this host's stages that stages elsewhere read: sent over Zenoh.
    pub exports: Vec<BridgeEdge>,
    /// Streams of stages elsewhere that this host's stages read: received and published here
    /// under their producer's name, as if it ran here.
    pub imports: Vec<BridgeEdge>,
    /// Every stream of this host's stages, offered to taps on other machines
    /// (`calflow tap --zenoh`) under `calflow/<pipeline>/<stage>/<port>/tap`.
    pub taps: Vec<BridgeEdge>,
    /// The stages here the bridge stays for, serving taps, until they have finished: all but
    /// those it exports from, which in turn wait for it.
    pub stays_for: Vec<String>,
}

/// Checks `[hosts]` and every stage's `host` against it.
pub(super) fn check(
    loc: &Locator,
    hosts: &BTreeMap<Spanned<String>, Host>,
    stages: &[Stage],
) -> Result<BTreeMap<String, Host>, PipelineError> {
    let mut out = BTreeMap::new();
    for (name, host) in hosts {
        let origin = loc.line(name);
        super::check_name(name.get_ref())
            .map_err(|m| loc.at(&origin, format!("[hosts.{}]: {m}", name.get_ref())))?;
        for endpoint in host.listen.iter().chain(&host.connect) {
            check_endpoint(endpoint).map_err(|m| {
                loc.at(
                    &origin,
                    format!("[hosts.{}]: `{endpoint}` {m}", name.get_ref()),
                )
            })?;
        }
        out.insert(name.get_ref().clone(), host.clone());
    }
    for stage in stages {
        let at = |key: &str| {
            stage
                .locations
                .get(key)
                .or_else(|| stage.locations.get(""))
                .cloned()
                .unwrap_or_default()
        };
        match &stage.host {
            None if !out.is_empty() => {
                return Err(invalid(format!(
                    "{}: stage `{}` has no `host` (the pipeline places its stages on hosts: {})",
                    at(""),
                    stage.spec.name,
                    names(&out)
                )))
            }
            Some(host) if !out.contains_key(host) => {
                return Err(invalid(format!(
                    "{}: stage `{}`: `host` `{host}` is not a [hosts.NAME] of the pipeline ({})",
                    at("host"),
                    stage.spec.name,
                    if out.is_empty() {
                        "it has none".to_string()
                    } else {
                        names(&out)
                    }
                )))
            }
            _ => {}
        }
    }
    // An export sends once the other side subscribes, and knows of one other side only.
    let mut reader_hosts: BTreeMap<&str, Vec<&str>> = BTreeMap::new();
    for reader in stages {
        for producer in reader.spec.inputs.values() {
            let stage = producer.split_once('/').map_or(producer.as_str(), |p| p.0);
            let from = stages
                .iter()
                .find(|s| s.spec.name == stage)
                .and_then(|s| s.host.as_deref());
            let Some(to) = reader.host.as_deref().filter(|&to| Some(to) != from) else {
                continue;
            };
            let hosts = reader_hosts.entry(producer).or_default();
            if !hosts.contains(&to) {
                hosts.push(to);
            }
            if let [first, second, ..] = hosts[..] {
                let at = reader.locations.get("").cloned().unwrap_or_default();
                return Err(invalid(format!(
                    "{at}: stage `{}`: `{producer}` is read on hosts `{first}` and `{second}`; a stream crosses to one other host only (read it there and pass it on)",
                    reader.spec.name
                )));
            }
        }
    }
    for name in hosts.keys() {
        let host = name.get_ref();
        if !stages.iter().any(|s| s.host.as_ref() == Some(host)) {
            return Err(loc.at(
                &loc.line(name),
                format!("[hosts.{host}]: no stage is placed on it (`host = \"{host}\"`)"),
            ));
        }
    }
    Ok(out)
}

/// The transports this calflow carries (its Zenoh is built with these alone).
const PROTOCOLS: [&str; 2] = ["tcp", "tls"];

/// `PROTOCOL/ADDRESS:PORT`, of a transport calflow's Zenoh has.
fn check_endpoint(endpoint: &str) -> Result<(), String> {
    let form = "PROTOCOL/ADDRESS:PORT, as `tcp/127.0.0.1:7447`";
    let (protocol, address) = endpoint
        .split_once('/')
        .ok_or(format!("is not a Zenoh endpoint ({form})"))?;
    if !PROTOCOLS.contains(&protocol) {
        return Err(format!(
            "uses `{protocol}`, not a transport of calflow ({})",
            PROTOCOLS.join(", ")
        ));
    }
    let port = address
        .rsplit_once(':')
        .map(|(host, port)| (host, port.parse::<u16>()));
    match port {
        Some((host, Ok(_))) if !host.is_empty() => Ok(()),
        _ => Err(format!("has no ADDRESS:PORT ({form})")),
    }
}

fn names(hosts: &BTreeMap<String, Host>) -> String {
    hosts.keys().cloned().collect::<Vec<_>>().join(", ")
}

impl Pipeline {
    /// The part of the pipeline that runs on `host`: its stages and the bridge that carries
    /// the edges crossing to other hosts and serves taps, started before every other stage.
    pub fn for_host(&self, host: &str) -> Result<Pipeline, PipelineError> {
        if self.hosts.is_empty() {
            return Err(invalid(format!(
                "--host {host}: {} places no stage on a host (it has no [hosts.NAME])",
                self.path.display()
            )));
        }
        let Some(zenoh) = self.hosts.get(host) else {
            return Err(invalid(format!(
                "--host {host}: {} has no [hosts.{host}] (it has {})",
                self.path.display(),
                names(&self.hosts)
            )));
        };
        let here = |stage: &str| {
            self.stage(stage)
                .is_some_and(|s| s.host.as_deref() == Some(host))
        };
        let mut exports: Vec<BridgeEdge> = Vec::new();
        let mut imports: Vec<BridgeEdge> = Vec::new();
        for reader in &self.stages {
            for producer in reader.spec.inputs.values() {
                let (stage, port) = producer.split_once('/').unwrap_or((producer, ""));
                if here(stage) == here(&reader.spec.name) {
                    continue;
                }
                let record = self
                    .stage(stage)
                    .and_then(|s| s.outputs.iter().find(|(p, _)| p == port))
                    .map(|(_, record)| record.clone())
                    .unwrap_or_default();
                let host_of = |name: &str| self.stage(name).and_then(|s| s.host.clone());
                let (edges, peer) = if here(stage) {
                    (&mut exports, host_of(&reader.spec.name))
                } else if here(&reader.spec.name) {
                    (&mut imports, host_of(stage))
                } else {
                    continue;
                };
                match edges
                    .iter_mut()
                    .find(|e| e.stage == stage && e.port == port)
                {
                    Some(edge) => edge.readers += 1,
                    None => edges.push(BridgeEdge {
                        stage: stage.into(),
                        port: port.into(),
                        record,
                        readers: 1,
                        peer: peer.unwrap_or_default(),
                    }),
                }
            }
        }
        let mut part = self.clone();
        part.stages.retain(|s| s.host.as_deref() == Some(host));
        if part.stages.is_empty() {
            return Err(invalid(format!(
                "--host {host}: {} places no stage on `{host}`",
                self.path.display()
            )));
        }
        for stage in &mut part.stages {
            // A reader elsewhere is the bridge's to wait for here.
            let remote = stage.spec.readers.iter().any(|r| !here(r));
            stage.spec.readers.retain(|r| here(r));
            if remote {
                stage.spec.readers.push(BRIDGE.into());
            }
        }
        let taps = part
            .stages
            .iter()
            .flat_map(|s| {
                s.outputs.iter().map(|(port, record)| BridgeEdge {
                    stage: s.spec.name.clone(),
                    port: port.clone(),
                    record: record.clone(),
                    readers: 0,
                    peer: String::new(),
                })
            })
            .collect();
        // A stage exported from waits for the bridge (its reader), and so, through their
        // readers, do the stages upstream of it here: the bridge cannot wait for those.
        let mut waits_for_bridge: Vec<&str> = exports.iter().map(|e| e.stage.as_str()).collect();
        let mut grew = true;
        while grew {
            grew = false;
            for stage in &part.stages {
                if !waits_for_bridge.contains(&stage.spec.name.as_str()) {
                    continue;
                }
                for producer in stage.spec.inputs.values() {
                    let producer = producer.split_once('/').map_or(producer.as_str(), |p| p.0);
                    if here(producer) && !waits_for_bridge.contains(&producer) {
                        waits_for_bridge.push(producer);
                        grew = true;
                    }
                }
            }
        }
        let stays_for = part
            .stages
            .iter()
            .filter(|s| !waits_for_bridge.contains(&s.spec.name.as_str()))
            .map(|s| s.spec.name.clone())
            .collect();
        let bridge = Bridge {
            host: host.into(),
            zenoh: zenoh.clone(),
            exports,
            imports,
            taps,
            stays_for,
        };
        let inputs = bridge
            .exports
            .iter()
            .map(|e| (e.input_port(), format!("{}/{}", e.stage, e.port)))
            .collect();
        let readers = part
            .stages
            .iter()
            .filter(|s| {
                s.spec.inputs.values().any(|p| {
                    let stage = p.split_once('/').map_or(p.as_str(), |p| p.0);
                    !here(stage)
                })
            })
            .map(|s| s.spec.name.clone())
            .collect();
        let config = match toml::Value::try_from(&bridge) {
            Ok(toml::Value::Table(table)) => table,
            _ => unreachable!("a bridge serialises to a table"),
        };
        // Last in start order: the launcher starts stages from the last, consumers first,
        // and the bridge reads this host's exported streams.
        part.stages.push(Stage {
            spec: StageSpec {
                pipeline: self.name.clone(),
                name: BRIDGE.into(),
                kind: BRIDGE.into(),
                inputs,
                config,
                upstream: BTreeMap::new(),
                readers,
                latency_ms: 0.0,
            },
            command: None,
            outputs: bridge
                .imports
                .iter()
                .map(|e| (format!("{}/{}", e.stage, e.port), e.record.clone()))
                .collect(),
            locations: BTreeMap::new(),
            host: Some(host.into()),
        });
        Ok(part)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::records::{Record, Sample};
    use std::path::Path;

    const SPLIT: &str = r#"
        [hosts.sensor]
        listen = ["tcp/127.0.0.1:7447"]
        [hosts.desk]
        connect = ["tcp/127.0.0.1:7447"]
        [stages.source]
        kind = "sim"
        host = "sensor"
        [stages.segment]
        kind = "segment"
        input = "source"
        host = "desk"
        [stages.integrate]
        kind = "integrate"
        inputs = { samples = "segment/samples", segments = "segment/segments" }
        host = "desk"
    "#;

    fn parse(text: &str) -> Result<Pipeline, PipelineError> {
        Pipeline::parse(Path::new("split.toml"), text, &[])
    }

    #[test]
    fn each_host_runs_its_stages_and_a_bridge_for_the_edges_between() {
        let pipeline = parse(SPLIT).unwrap();
        let sensor = pipeline.for_host("sensor").unwrap();
        let names: Vec<&str> = sensor.stages.iter().map(|s| s.spec.name.as_str()).collect();
        assert_eq!(names, ["source", BRIDGE]);
        assert_eq!(sensor.stages[0].spec.readers, [BRIDGE]);
        let bridge: Bridge = sensor.stages[1].spec.config.clone().try_into().unwrap();
        assert_eq!(bridge.imports, []);
        assert_eq!(
            bridge.exports,
            [BridgeEdge {
                stage: "source".into(),
                port: "samples".into(),
                record: Sample::TYPE_NAME.into(),
                readers: 1,
                peer: "desk".into(),
            }]
        );
        assert_eq!(
            sensor.stages[1].spec.inputs["source.samples"],
            "source/samples"
        );

        let desk = pipeline.for_host("desk").unwrap();
        let names: Vec<&str> = desk.stages.iter().map(|s| s.spec.name.as_str()).collect();
        assert_eq!(names, ["segment", "integrate", BRIDGE]);
        let bridge: Bridge = desk.stages[2].spec.config.clone().try_into().unwrap();
        assert_eq!(bridge.exports, []);
        assert_eq!(bridge.imports.len(), 1);
        assert_eq!(bridge.imports[0].stage, "source");
        assert_eq!(bridge.imports[0].peer, "sensor");
        assert_eq!(desk.stages[2].spec.readers, ["segment"]);
        assert_eq!(bridge.stays_for, ["segment", "integrate"]);
        let taps: Vec<String> = bridge.taps.iter().map(|t| t.key("split")).collect();
        assert_eq!(
            taps,
            [
                "calflow/split/segment/samples",
                "calflow/split/segment/segments",
                "calflow/split/integrate/regressors"
            ]
        );
    }

    #[test]
    fn a_stream_crosses_to_one_other_host_only() {
        let text = SPLIT.replace("[hosts.desk]", "[hosts.pi]\n        connect = [\"tcp/127.0.0.1:7447\"]\n        [hosts.desk]")
            + "        [stages.other]\n        kind = \"segment\"\n        input = \"source\"\n        host = \"pi\"\n";
        let e = parse(&text).unwrap_err().to_string();
        assert!(
            e.contains("`source/samples` is read on hosts `pi` and `desk`"),
            "{e}"
        );
    }

    /// A file one host's stage writes and another host's reads would be two files, one of
    /// them missing or stale: refused where the reader names it.
    #[test]
    fn a_file_does_not_cross_between_hosts() {
        let text = SPLIT.replace(
            "kind = \"sim\"",
            "kind = \"sim\"\n        references = \"refs.toml\"",
        ) + "        [stages.rls]\n        kind = \"rls\"\n        input = \"integrate/regressors\"\n        references = \"refs.toml\"\n        host = \"desk\"\n";
        let e = parse(&text).unwrap_err().to_string();
        assert!(
            e.contains("stage `rls`: `references` = `refs.toml`")
                && e.contains("a file does not cross between hosts"),
            "{e}"
        );
    }

    /// A stage exported from waits for the bridge, and through their readers so do those
    /// upstream of it: the bridge stays only for the others, or both would wait for ever.
    #[test]
    fn the_bridge_does_not_stay_for_stages_that_wait_for_it() {
        let text = SPLIT.to_string()
            + "        [stages.rls]\n        kind = \"rls\"\n        input = \"integrate/regressors\"\n        host = \"desk\"\n        [stages.correct]\n        kind = \"correct\"\n        inputs = { samples = \"source\", calibration = \"rls/calibration\" }\n        host = \"sensor\"\n";
        let desk = parse(&text).unwrap().for_host("desk").unwrap();
        let bridge: Bridge = desk
            .stages
            .last()
            .unwrap()
            .spec
            .config
            .clone()
            .try_into()
            .unwrap();
        assert_eq!(bridge.exports.len(), 1);
        assert_eq!(bridge.exports[0].stage, "rls");
        assert_eq!(bridge.stays_for, Vec::<String>::new());
    }

    #[test]
    fn a_bad_placement_is_one_line_naming_its_place() {
        let unplaced = SPLIT.replace("host = \"sensor\"", "");
        let e = parse(&unplaced).unwrap_err().to_string();
        assert!(
            e.starts_with("split.toml:6: stage `source` has no `host`"),
            "{e}"
        );
        let unknown = SPLIT.replace("host = \"sensor\"", "host = \"pi\"");
        let e = parse(&unknown).unwrap_err().to_string();
        assert!(
            e.starts_with("split.toml:8: stage `source`: `host` `pi` is not a [hosts.NAME]"),
            "{e}"
        );
        let endpoint = SPLIT.replace(
            "tcp/127.0.0.1:7447\"]\n        [hosts.desk]",
            "7447\"]\n        [hosts.desk]",
        );
        let e = parse(&endpoint).unwrap_err().to_string();
        assert!(e.contains("`7447` is not a Zenoh endpoint"), "{e}");
        let e = parse(&SPLIT.replace(
            "tcp/127.0.0.1:7447\"]\n        [hosts.desk]",
            "udp/127.0.0.1:7447\"]\n        [hosts.desk]",
        ))
        .unwrap_err()
        .to_string();
        assert!(
            e.contains("uses `udp`, not a transport of calflow (tcp, tls)"),
            "{e}"
        );
        let e = parse(&SPLIT.replace(
            "connect = [\"tcp/127.0.0.1:7447\"]",
            "connect = [\"tcp/127.0.0.1\"]",
        ))
        .unwrap_err()
        .to_string();
        assert!(e.contains("has no ADDRESS:PORT"), "{e}");
        let idle = format!("{SPLIT}\n[hosts.spare]\n");
        let e = parse(&idle).unwrap_err().to_string();
        assert!(e.contains("[hosts.spare]: no stage is placed on it"), "{e}");
        let pipeline = parse(SPLIT).unwrap();
        let e = pipeline.for_host("pi").unwrap_err().to_string();
        assert_eq!(
            e,
            "--host pi: split.toml has no [hosts.pi] (it has desk, sensor)"
        );
        let single = parse("[stages.source]\nkind = \"sim\"\n").unwrap();
        assert!(single.for_host("desk").is_err());
    }
}
