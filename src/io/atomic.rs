//! Outputs that appear complete or not at all.
//!
//! What a path names decides how it is written:
//! - nothing, or a regular file: a temporary beside it, created exclusively (`O_EXCL`, so no
//!   link planted at its name is followed) under an unpredictable name, filled, synced, given
//!   the mode (and, where allowed, the owner) of the file it replaces, renamed over it, and
//!   the directory synced. A new file gets `0666` less the umask, as `>` would give it.
//! - a symbolic link: the file it finally points to is replaced as above, in that file's
//!   directory, so the link stays a link; a link to nothing is refused.
//! - a character device or a FIFO (`/dev/null`, `/dev/stdout`, a named pipe): opened and
//!   written through, never replaced; a write error (`/dev/full`) is reported.
//! - `-`: standard output.
//! - a directory, a block device or a socket: refused.

use std::fs::{self, File, Metadata, OpenOptions, Permissions};
use std::io::{self, BufWriter, Write};
use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// Writes `path` through `fill`; on any error a file it would replace is left untouched.
pub fn write_with(
    path: &Path,
    fill: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    write_to(path, Durability::Disk, fill)
}

/// Writes a whole byte string atomically.
pub fn write(path: &Path, bytes: &[u8]) -> io::Result<()> {
    write_with(path, |w| w.write_all(bytes))
}

/// Writes `path` through `fill` atomically for readers that live no longer than the machine
/// stays up (a run's checkpoints): no sync, which costs milliseconds on a disk.
pub fn write_unsynced_with(
    path: &Path,
    fill: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    write_to(path, Durability::Process, fill)
}

/// Whether `path` means standard output.
pub fn is_stdout(path: &Path) -> bool {
    path.as_os_str() == "-"
}

/// What an atomic replacement must survive.
#[derive(PartialEq, Clone, Copy)]
enum Durability {
    /// A crash of the writing process.
    Process,
    /// A crash of the machine too.
    Disk,
}

/// How an output path is written.
#[derive(Debug)]
pub(super) enum Target {
    Stdout,
    /// Written through, in place.
    Through(PathBuf),
    /// Replaced by a rename; `existing` is the file replaced, if any.
    Replace {
        path: PathBuf,
        existing: Option<Metadata>,
    },
}

pub(super) fn refused(kind: io::ErrorKind, message: String) -> io::Error {
    io::Error::new(kind, message)
}

pub(super) fn target(path: &Path) -> io::Result<Target> {
    if is_stdout(path) {
        return Ok(Target::Stdout);
    }
    let meta = match fs::symlink_metadata(path) {
        Ok(meta) => meta,
        Err(e) if e.kind() == io::ErrorKind::NotFound => {
            return Ok(Target::Replace {
                path: path.to_path_buf(),
                existing: None,
            })
        }
        Err(e) => return Err(e),
    };
    if !meta.file_type().is_symlink() {
        return classify(path.to_path_buf(), meta);
    }
    // A link: the file it ends at is the output, replaced in its own directory. A device or
    // FIFO is written through the link (`/dev/stdout` is a pipe's magic link, which
    // canonicalising would not resolve).
    match fs::metadata(path) {
        Ok(followed) if followed.is_file() => classify(fs::canonicalize(path)?, followed),
        Ok(followed) => classify(path.to_path_buf(), followed),
        Err(e) if e.kind() == io::ErrorKind::NotFound => Err(refused(
            io::ErrorKind::NotFound,
            format!(
                "is a symbolic link to `{}`, which does not exist",
                fs::read_link(path).unwrap_or_default().display()
            ),
        )),
        Err(e) => Err(e),
    }
}

fn classify(path: PathBuf, meta: Metadata) -> io::Result<Target> {
    let kind = meta.file_type();
    if kind.is_file() {
        Ok(Target::Replace {
            path,
            existing: Some(meta),
        })
    } else if kind.is_char_device() || kind.is_fifo() {
        Ok(Target::Through(path))
    } else if kind.is_dir() {
        Err(refused(
            io::ErrorKind::IsADirectory,
            "is a directory".into(),
        ))
    } else {
        let what = match kind.is_block_device() {
            true => "a block device",
            false => "a socket",
        };
        Err(refused(
            io::ErrorKind::InvalidInput,
            format!("is {what}; calflow writes files, character devices and FIFOs only"),
        ))
    }
}

fn write_to(
    path: &Path,
    durability: Durability,
    fill: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    match target(path)? {
        Target::Stdout => {
            let stdout = io::stdout();
            let mut w = BufWriter::new(stdout.lock());
            fill(&mut w)?;
            w.flush()
        }
        Target::Through(path) => write_through(&path, fill),
        Target::Replace { path, existing } => replace(&path, existing, durability, fill),
    }
}

/// A device or FIFO: written in place, no temporary, no rename, no sync.
fn write_through(
    path: &Path,
    fill: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    let file = open_through(path)?;
    let mut w = BufWriter::new(&file);
    fill(&mut w)?;
    w.flush()
}

/// A device or FIFO opened for writing in place.
pub(super) fn open_through(path: &Path) -> io::Result<File> {
    let file = OpenOptions::new().write(true).open(path)?;
    // Made between the look and the open? Then it is not the device looked at: write nothing.
    let kind = file.metadata()?.file_type();
    if !(kind.is_char_device() || kind.is_fifo()) {
        return Err(refused(
            io::ErrorKind::Other,
            "was replaced while being opened".into(),
        ));
    }
    Ok(file)
}

fn replace(
    path: &Path,
    existing: Option<Metadata>,
    durability: Durability,
    fill: impl FnOnce(&mut dyn Write) -> io::Result<()>,
) -> io::Result<()> {
    let dir = parent_dir(path);
    // Removed when dropped, so an error anywhere below leaves no temporary.
    let tmp = temporary_beside(path, existing.is_none())?;
    {
        let mut w = BufWriter::new(tmp.as_file());
        fill(&mut w)?;
        w.flush()?;
    }
    if let Some(old) = &existing {
        adopt(tmp.as_file(), old)?;
    }
    if durability == Durability::Disk {
        tmp.as_file().sync_all()?;
    }
    tmp.persist(path).map_err(|e| e.error)?;
    if durability == Durability::Disk {
        // The rename itself survives a crash once the directory is on disk.
        File::open(dir)?.sync_all()?;
    }
    Ok(())
}

/// The directory `path` is in (`.` for a bare name).
pub(super) fn parent_dir(path: &Path) -> &Path {
    path.parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."))
}

/// A temporary `.NAME.XXXXXX.tmp` beside `path`, made exclusively (no link at its name is
/// followed) under a random name; `new` (nothing to replace) gives it `0666` less the umask.
pub(super) fn temporary_beside(path: &Path, new: bool) -> io::Result<tempfile::NamedTempFile> {
    let Some(name) = path.file_name() else {
        return Err(refused(
            io::ErrorKind::InvalidInput,
            "does not name a file".into(),
        ));
    };
    // The name cut so the temporary's stays within NAME_MAX.
    let name: String = name.to_string_lossy().chars().take(64).collect();
    let prefix = format!(".{name}.");
    let mut builder = tempfile::Builder::new();
    builder.prefix(&prefix).suffix(".tmp");
    if new {
        // The kernel applies the umask to the mode given at creation.
        builder.permissions(Permissions::from_mode(0o666));
    }
    builder.tempfile_in(parent_dir(path))
}

/// Gives `file` the owner where the law allows (root, or a group the user is in), then the
/// mode of `old`, the file it is to replace (a change of owner clears set-id bits).
pub(super) fn adopt(file: &File, old: &Metadata) -> io::Result<()> {
    let _ = std::os::unix::fs::fchown(file, Some(old.uid()), Some(old.gid()));
    file.set_permissions(Permissions::from_mode(old.mode() & 0o7777))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replaces_keeping_mode_and_leaves_no_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.txt");
        fs::write(&path, "old").unwrap();
        fs::set_permissions(&path, Permissions::from_mode(0o600)).unwrap();
        write(&path, b"new").unwrap();
        assert_eq!(fs::read_to_string(&path).unwrap(), "new");
        assert_eq!(fs::metadata(&path).unwrap().mode() & 0o777, 0o600);
        let err = write_with(&path, |w| {
            w.write_all(b"partial")?;
            Err(io::Error::other("failed half way"))
        })
        .unwrap_err();
        assert_eq!(err.to_string(), "failed half way");
        assert_eq!(fs::read_to_string(&path).unwrap(), "new");
        let names: Vec<_> = fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1, "no temporary left: {names:?}");
    }

    #[test]
    fn a_link_is_kept_and_its_target_replaced() {
        let dir = tempfile::tempdir().unwrap();
        fs::create_dir(dir.path().join("real")).unwrap();
        let real = dir.path().join("real/file.txt");
        fs::write(&real, "old").unwrap();
        let link = dir.path().join("link.txt");
        std::os::unix::fs::symlink("real/file.txt", &link).unwrap();
        write(&link, b"new").unwrap();
        assert!(fs::symlink_metadata(&link)
            .unwrap()
            .file_type()
            .is_symlink());
        assert_eq!(fs::read_to_string(&real).unwrap(), "new");
        let dangling = dir.path().join("dangling.txt");
        std::os::unix::fs::symlink("nowhere.txt", &dangling).unwrap();
        let err = write(&dangling, b"x").unwrap_err().to_string();
        assert_eq!(
            err,
            "is a symbolic link to `nowhere.txt`, which does not exist"
        );
        assert!(!dir.path().join("nowhere.txt").exists());
    }
}
