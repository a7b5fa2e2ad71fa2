//! Outputs written over a whole run (recordings): appended to as the stream comes, and put in
//! place of the user's file only once the stream has ended.
//!
//! What the path names decides how, as in [`super::atomic`]:
//! - nothing, or a regular file (at the end of any links): a temporary beside it,
//!   `.NAME.XXXXXX.tmp`, made exclusively under a random name, is appended to in whole rows.
//!   [`Streamed::commit`] syncs it, gives it the mode of the file it replaces and renames it
//!   over the path; [`Streamed::keep_partial`] renames it to `NAME.partial.EXT` instead, and
//!   the path keeps what it had. A crashed writer goes on in the same temporary from its
//!   [`Progress`].
//! - a character device or a FIFO: written through, in place.
//! - `-`, a directory, a block device or a socket: refused.

use std::fs::{self, File, OpenOptions};
use std::io::{self, Seek, SeekFrom, Write};
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::atomic::{adopt, open_through, parent_dir, refused, target, temporary_beside, Target};

/// How far a stream is written: what a restarted writer needs to go on in the same file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Progress {
    /// The file the stream ends up in (links at the path followed), or the device written.
    target: PathBuf,
    /// The temporary written; `None` for a device or FIFO written through.
    temporary: Option<PathBuf>,
    /// Bytes of whole rows in the temporary.
    bytes: u64,
}

/// A stream being written.
pub struct Streamed {
    file: File,
    progress: Progress,
}

impl Streamed {
    /// Starts the stream of `path`; nothing at `path` changes until [`Streamed::commit`].
    pub fn create(path: &Path) -> io::Result<Self> {
        let (file, target, temporary) = match target(path)? {
            Target::Stdout => {
                return Err(refused(
                    io::ErrorKind::InvalidInput,
                    "is standard output; a stream is written to a file, a device or a FIFO".into(),
                ))
            }
            Target::Through(device) => (open_through(&device)?, device, None),
            Target::Replace { path, existing } => {
                let (file, temporary) = temporary_beside(&path, existing.is_none())?
                    .keep()
                    .map_err(|e| e.error)?;
                (file, path, Some(temporary))
            }
        };
        let progress = Progress {
            target,
            temporary,
            bytes: 0,
        };
        Ok(Self { file, progress })
    }

    /// Goes on with a stream a crashed writer left: its temporary cut back to the whole rows
    /// `progress` counts (a row written after it may be partial), appended to from there.
    pub fn resume(progress: &Progress) -> io::Result<Self> {
        let Some(temporary) = &progress.temporary else {
            return Ok(Self {
                file: open_through(&progress.target)?,
                progress: progress.clone(),
            });
        };
        // Never a link someone put in its place.
        let mut file = OpenOptions::new()
            .write(true)
            .custom_flags(libc::O_NOFOLLOW)
            .open(temporary)?;
        if !file.metadata()?.is_file() {
            return Err(refused(
                io::ErrorKind::InvalidData,
                format!("{} is no longer a regular file", temporary.display()),
            ));
        }
        file.set_len(progress.bytes)?;
        file.seek(SeekFrom::Start(progress.bytes))?;
        Ok(Self {
            file,
            progress: progress.clone(),
        })
    }

    /// Appends `rows` in one write. On an error the temporary is cut back to the rows before
    /// them, so that it stays whole rows to its last line.
    pub fn append(&mut self, rows: &[u8]) -> io::Result<()> {
        match self.file.write_all(rows) {
            Ok(()) => {
                self.progress.bytes += rows.len() as u64;
                Ok(())
            }
            Err(e) => {
                if self.progress.temporary.is_some() {
                    let _ = self.file.set_len(self.progress.bytes);
                    let _ = self.file.seek(SeekFrom::Start(self.progress.bytes));
                }
                Err(e)
            }
        }
    }

    pub fn progress(&self) -> &Progress {
        &self.progress
    }

    /// The temporary being written, if any.
    pub fn temporary(&self) -> Option<&Path> {
        self.progress.temporary.as_deref()
    }

    /// The stream is complete: it replaces the file at its path, which is kept as
    /// `NAME.prev` (replacing an older one; returned), and takes that file's mode.
    pub fn commit(self) -> io::Result<Option<PathBuf>> {
        let Some(temporary) = &self.progress.temporary else {
            return Ok(None);
        };
        let target = &self.progress.target;
        self.file.sync_all()?;
        let mut kept = None;
        if let Ok(old) = fs::symlink_metadata(target) {
            if old.is_file() {
                adopt(&self.file, &old)?;
                // A second name for the old file, so that the path is never without one.
                let previous = previous_name(target);
                match fs::remove_file(&previous) {
                    Err(e) if e.kind() != io::ErrorKind::NotFound => return Err(e),
                    _ => {}
                }
                fs::hard_link(target, &previous)?;
                kept = Some(previous);
            }
        }
        fs::rename(temporary, target)?;
        // The rename itself survives a crash once the directory is on disk.
        File::open(parent_dir(target))?.sync_all()?;
        Ok(kept)
    }

    /// The stream did not end: what it holds is renamed `NAME.partial.EXT` beside its path
    /// (replacing an older one), which is left as it was. Returns that name; `None` for a
    /// device written through.
    pub fn keep_partial(self) -> io::Result<Option<PathBuf>> {
        let Some(temporary) = &self.progress.temporary else {
            return Ok(None);
        };
        let partial = partial_name(&self.progress.target);
        fs::rename(temporary, &partial)?;
        Ok(Some(partial))
    }
}

/// `NAME.prev` beside `path`, as the estimator keeps the files it replaces.
pub fn previous_name(path: &Path) -> PathBuf {
    let mut name = path.file_name().unwrap_or_default().to_os_string();
    name.push(".prev");
    path.with_file_name(name)
}

/// `NAME.partial.EXT` for `NAME.EXT` (`NAME.partial` without an extension), beside it.
pub fn partial_name(path: &Path) -> PathBuf {
    let stem = path.file_stem().unwrap_or_default().to_string_lossy();
    let name = match path.extension() {
        Some(ext) => format!("{stem}.partial.{}", ext.to_string_lossy()),
        None => format!("{stem}.partial"),
    };
    path.with_file_name(name)
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::os::unix::fs::PermissionsExt;

    #[test]
    fn the_file_is_replaced_only_on_commit_keeping_its_mode() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.csv");
        fs::write(&path, "old\n").unwrap();
        fs::set_permissions(&path, fs::Permissions::from_mode(0o640)).unwrap();
        let mut stream = Streamed::create(&path).unwrap();
        stream.append(b"a\n").unwrap();
        assert_eq!(fs::read_to_string(&path).unwrap(), "old\n");
        // A crashed writer's successor cuts back to the whole rows and goes on.
        let progress = stream.progress().clone();
        stream.append(b"half a ro").unwrap();
        drop(stream);
        let mut stream = Streamed::resume(&progress).unwrap();
        stream.append(b"b\n").unwrap();
        let previous = stream.commit().unwrap().unwrap();
        assert_eq!(fs::read_to_string(&path).unwrap(), "a\nb\n");
        assert_eq!(
            fs::metadata(&path).unwrap().permissions().mode() & 0o777,
            0o640
        );
        assert_eq!(fs::read_to_string(&previous).unwrap(), "old\n");
        assert_eq!(previous, dir.path().join("rec.csv.prev"));
        assert_eq!(
            fs::read_dir(dir.path()).unwrap().count(),
            2,
            "no temporary left"
        );
    }

    #[test]
    fn a_stream_that_did_not_end_is_kept_beside_the_untouched_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.csv");
        fs::write(&path, "old\n").unwrap();
        let mut stream = Streamed::create(&path).unwrap();
        stream.append(b"a\n").unwrap();
        let partial = stream.keep_partial().unwrap().unwrap();
        assert_eq!(partial, dir.path().join("rec.partial.csv"));
        assert_eq!(fs::read_to_string(&partial).unwrap(), "a\n");
        assert_eq!(fs::read_to_string(&path).unwrap(), "old\n");
        assert_eq!(
            fs::read_dir(dir.path()).unwrap().count(),
            2,
            "no temporary left"
        );
    }
}
