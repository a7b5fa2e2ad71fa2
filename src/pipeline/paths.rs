//! The files a pipeline's stages read and write, checked at load: no two stages write one
//! file, no stage reads a file it writes under another key, and a stage reads a file another
//! stage writes only where that is a handoff (the writer replaces the file whole, atomically,
//! and the reader re-reads it whenever it is replaced: `sim.references` → `rls.references`).
//! A `record` stage and a `replay` stage of one file, say, would have the recorder truncate the
//! session the replay is reading.
//!
//! Each kind declares which of its keys are paths, and how it uses them, in its own file
//! (`KindSpec::paths`). A `command` stage's keys belong to its program and are not checked.

use std::collections::BTreeMap;
use std::os::unix::fs::PermissionsExt;
use std::path::Path;

use super::{Keys, Locator, Origin, PipelineError, Stage};
use crate::io::paths::FileId;
use crate::stages;

/// How a stage uses the file one of its keys names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Access {
    /// Read once, at start.
    Read,
    /// Read, and read again whenever the file is replaced.
    Follow,
    /// Written whole and renamed into place: a reader sees the old file or the new one.
    Replace,
    /// Written as it goes (a recording): cut at start, then appended to.
    Stream,
}

impl Access {
    fn writes(self) -> bool {
        matches!(self, Access::Replace | Access::Stream)
    }

    fn verb(self) -> &'static str {
        match self {
            Access::Read | Access::Follow => "reads",
            Access::Replace | Access::Stream => "writes",
        }
    }
}

/// A key of a stage kind whose value is a path.
#[derive(Debug, Clone, Copy)]
pub struct PathKey {
    pub key: &'static str,
    pub access: Access,
    /// Values of the key that are not paths (`references = "live"`).
    pub not_paths: &'static [&'static str],
}

impl PathKey {
    pub const fn new(key: &'static str, access: Access) -> Self {
        Self {
            key,
            access,
            not_paths: &[],
        }
    }
}

/// One path one stage uses.
struct Use<'a> {
    stage: &'a str,
    host: Option<&'a str>,
    kind: &'a str,
    key: &'static str,
    access: Access,
    value: &'a str,
    origin: Origin,
    id: FileId,
}

/// Refuses the pipeline at the first clash, pointing at the key that comes later in the file.
pub(super) fn check(
    loc: &Locator,
    tables: &BTreeMap<String, (Keys, usize)>,
    stages: &[Stage],
) -> Result<(), PipelineError> {
    let mut uses: Vec<Use> = Vec::new();
    for stage in stages {
        let Some(kind) = stages::kind(&stage.spec.kind) else {
            continue;
        };
        let (keys, header) = &tables[&stage.spec.name];
        for path_key in kind.paths {
            let Some(toml::Value::String(value)) = stage.spec.config.get(path_key.key) else {
                continue;
            };
            if path_key.not_paths.contains(&value.as_str()) {
                continue;
            }
            let origin = match keys.get(path_key.key) {
                Some((_, origin)) => origin.clone(),
                None => Origin::Line(super::line_of(loc.text, *header)),
            };
            uses.push(Use {
                stage: &stage.spec.name,
                host: stage.host.as_deref(),
                kind: kind.kind,
                key: path_key.key,
                access: path_key.access,
                value,
                origin,
                id: FileId::of(Path::new(value)),
            });
        }
    }
    // In the order of the file, `--set`s last, so the error is at the second mention.
    let rank = |o: &Origin| match o {
        Origin::Line(line) => *line,
        Origin::Set(_) => usize::MAX,
    };
    uses.sort_by_key(|u| rank(&u.origin));
    for (j, later) in uses.iter().enumerate() {
        for earlier in uses[..j].iter().filter(|e| e.id.same(&later.id)) {
            if let Some(why) = clash(earlier, later) {
                let at = match &earlier.origin {
                    Origin::Line(line) => format!("line {line}"),
                    Origin::Set(set) => format!("--set {set}"),
                };
                let who = match earlier.stage == later.stage {
                    true => "it".to_string(),
                    false => format!("stage `{}`", earlier.stage),
                };
                return Err(loc.at(
                    &later.origin,
                    format!(
                        "stage `{}`: `{}` = `{}` is the file {who} {} as `{}` ({at}): {why}",
                        later.stage,
                        later.key,
                        crate::io::text::quoted(later.value),
                        earlier.access.verb(),
                        earlier.key,
                    ),
                ));
            }
        }
    }
    Ok(())
}

/// Why two uses of one file cannot both be, if they cannot.
fn clash(a: &Use, b: &Use) -> Option<String> {
    if a.access.writes() && b.access.writes() {
        return Some("two writers of one file would clobber each other".into());
    }
    if !a.access.writes() && !b.access.writes() {
        return None;
    }
    let (writer, reader) = if a.access.writes() { (a, b) } else { (b, a) };
    if writer.stage == reader.stage {
        return Some("a stage may not read what it writes under another key".into());
    }
    if writer.host != reader.host {
        return Some(format!(
            "a file does not cross between hosts: on host `{}` it would be a file of its own, missing or left from another run; give `{}` its own file there",
            reader.host.unwrap_or_default(),
            reader.stage
        ));
    }
    if writer.access == Access::Replace && reader.access == Access::Follow {
        return None;
    }
    Some(match writer.access {
        Access::Stream => format!(
            "`{}` rewrites it from the start while `{}` reads it; record to another file",
            writer.stage, reader.stage
        ),
        _ => format!(
            "`{}` ({}) reads it once at start, before or after `{}` ({}) replaces it, by chance",
            reader.stage, reader.kind, writer.stage, writer.kind
        ),
    })
}

/// A `command` stage's executable, given as a path: there, a file, and executable.
pub(super) fn check_executable(path: &Path) -> Result<(), String> {
    let shown = crate::io::text::quoted(&path.display().to_string());
    match std::fs::metadata(path) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            Err(format!("executable `{shown}` does not exist"))
        }
        Err(e) => Err(format!("executable `{shown}`: {e}")),
        Ok(meta) if meta.is_dir() => Err(format!(
            "executable `{shown}` is a directory, not a program"
        )),
        Ok(meta) if !meta.is_file() => Err(format!("executable `{shown}` is not a regular file")),
        Ok(meta) if meta.permissions().mode() & 0o111 == 0 => Err(format!(
            "executable `{shown}` is not executable (chmod +x it)"
        )),
        Ok(_) => Ok(()),
    }
}
