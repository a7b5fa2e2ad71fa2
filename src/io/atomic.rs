//! Files that appear complete or not at all: written beside the target, synced, renamed.

use std::fs::{self, File};
use std::io::{BufWriter, Write};
use std::path::Path;

/// Writes `path` through `fill`; on any error the old file (if any) is left untouched.
pub fn write_with(
    path: &Path,
    fill: impl FnOnce(&mut BufWriter<&File>) -> std::io::Result<()>,
) -> std::io::Result<()> {
    replace(path, Durability::Disk, fill)
}

/// Writes a whole byte string atomically.
pub fn write(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_with(path, |w| w.write_all(bytes))
}

/// Writes a whole byte string atomically for readers that live no longer than the machine
/// stays up (a run's checkpoints): no sync, which costs milliseconds on a disk.
pub fn write_unsynced(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    replace(path, Durability::Process, |w| w.write_all(bytes))
}

/// What an atomic replacement must survive.
#[derive(PartialEq)]
enum Durability {
    /// A crash of the writing process.
    Process,
    /// A crash of the machine too.
    Disk,
}

fn replace(
    path: &Path,
    durability: Durability,
    fill: impl FnOnce(&mut BufWriter<&File>) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let result = (|| {
        let file = File::create(&tmp)?;
        let mut w = BufWriter::new(&file);
        fill(&mut w)?;
        w.flush()?;
        drop(w);
        if durability == Durability::Disk {
            file.sync_all()?;
        }
        fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = fs::remove_file(&tmp);
    }
    result
}
