//! Where a split pipeline's links between hosts stand. Each host's bridge keeps a
//! [`HostReport`]: its launcher's stages and every edge it carries with its state. It writes
//! the report into the run directory, for `calflow list` on its machine, and answers Zenoh
//! queries on `calflow/<pipeline>/@host/<host>` with it, for `calflow list --zenoh` on any
//! machine (docs/hosts.md).

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::Path;

use serde::{Deserialize, Serialize};

use super::status::{text_of, LauncherStatus, StageState};

/// The report's file in the run directory.
const FILE: &str = "links.json";

/// An edge between this host and another.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Link {
    /// `stage/port`: the stream's producer.
    pub stream: String,
    pub direction: Direction,
    /// The other host.
    pub peer: String,
    pub state: LinkState,
    /// Records put on Zenoh (`to`), or received and published here (`from`).
    pub records: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    To,
    From,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LinkState {
    /// The other host has not subscribed (`to`), or has sent nothing yet (`from`).
    Waiting,
    Up,
    /// The other host's run started again and its stream has not caught up.
    Restarted,
    /// This host asked the other to send again what it missed (it restarted, or records were
    /// lost on the way), and has not had all of it yet.
    Replaying,
    /// The stream ended.
    Ended,
}

impl Direction {
    pub fn label(self) -> &'static str {
        match self {
            Direction::To => "to",
            Direction::From => "from",
        }
    }
}

impl LinkState {
    pub fn label(self) -> &'static str {
        match self {
            LinkState::Waiting => "waiting",
            LinkState::Up => "up",
            LinkState::Restarted => "restarted",
            LinkState::Replaying => "replaying",
            LinkState::Ended => "ended",
        }
    }
}

/// One stage as its launcher last said.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageLine {
    pub name: String,
    pub kind: String,
    pub pid: u32,
    pub state: String,
    pub restarts: u32,
}

/// What a host's bridge says of its host.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HostReport {
    pub pipeline: String,
    pub host: String,
    /// 0 while the launcher has not been heard from.
    pub launcher_pid: u32,
    /// The bridge that wrote it, and when (seconds since the Unix epoch): a report of a
    /// bridge that has died stays in its file until the next one writes.
    pub bridge_pid: u32,
    pub written_at: f64,
    pub stages: Vec<StageLine>,
    pub links: Vec<Link>,
}

impl HostReport {
    pub fn stages_of(status: &LauncherStatus) -> Vec<StageLine> {
        status
            .stages()
            .iter()
            .map(|s| StageLine {
                name: text_of(&s.name),
                kind: text_of(&s.kind),
                pid: s.pid,
                state: StageState::from_u32(s.state)
                    .map_or("?", |s| s.label())
                    .to_string(),
                restarts: s.restarts,
            })
            .collect()
    }
}

/// The Zenoh key on which the bridge of `host` answers with its report; `*` for any. The
/// `@host` chunk is verbatim: no wildcard of a tap or a subscriber to `calflow/**` matches it.
pub fn key(pipeline: &str, host: &str) -> String {
    format!("calflow/{pipeline}/@host/{host}")
}

/// How often a bridge writes its report though nothing changed, so that a report older
/// than a few of these is known to be stale.
pub const REWRITE: f64 = 1.0;

/// Writes the report into the run directory, replacing the last one by a rename (which
/// replaces whatever is at the name, a link included, and follows none).
pub fn save(run_dir: &Path, json: &[u8]) -> std::io::Result<()> {
    let mut file = tempfile::NamedTempFile::new_in(run_dir)?;
    file.write_all(json)?;
    file.persist(run_dir.join(FILE)).map_err(|e| e.error)?;
    Ok(())
}

/// The report the bridge of the run in `run_dir` last wrote, if there is one.
pub fn load(run_dir: &Path) -> Option<HostReport> {
    let text = std::fs::read(run_dir.join(FILE)).ok()?;
    serde_json::from_slice(&text).ok()
}

/// The links as the rows `calflow list` prints, indented by `indent`.
pub fn table(links: &[Link], indent: &str) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{indent}{:<28} {:<4} {:<12} {:<10} {:>10}",
        "link", "", "host", "state", "records"
    );
    for link in links {
        let _ = writeln!(
            out,
            "{indent}{:<28} {:<4} {:<12} {:<10} {:>10}",
            link.stream,
            link.direction.label(),
            link.peer,
            link.state.label(),
            link.records
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_report_round_trips_through_its_file() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(load(dir.path()), None);
        let report = HostReport {
            pipeline: "split".into(),
            host: "desk".into(),
            launcher_pid: 42,
            bridge_pid: 43,
            written_at: 0.0,
            stages: vec![],
            links: vec![Link {
                stream: "source/samples".into(),
                direction: Direction::From,
                peer: "sensor".into(),
                state: LinkState::Up,
                records: 7,
            }],
        };
        save(dir.path(), &serde_json::to_vec(&report).unwrap()).unwrap();
        assert_eq!(load(dir.path()), Some(report.clone()));
        // A link planted at the name is replaced, not written through.
        let elsewhere = dir.path().join("elsewhere");
        std::fs::write(&elsewhere, "keep").unwrap();
        std::fs::remove_file(dir.path().join(FILE)).unwrap();
        std::os::unix::fs::symlink(&elsewhere, dir.path().join(FILE)).unwrap();
        save(dir.path(), &serde_json::to_vec(&report).unwrap()).unwrap();
        assert_eq!(std::fs::read_to_string(&elsewhere).unwrap(), "keep");
        assert_eq!(load(dir.path()), Some(report.clone()));
        let table = table(&report.links, "  ");
        assert!(
            table.lines().nth(1).unwrap().contains("source/samples"),
            "{table}"
        );
        assert!(table.contains("from") && table.contains("sensor") && table.contains(" up "));
    }
}
