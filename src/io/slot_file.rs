//! A file that holds the newest of a series of byte strings, written in place.
//!
//! For state saved hundreds of times a second (a stage's checkpoint at full rate), where
//! replacing a file by a rename for every save cost about a sixth of the stage's CPU, most of
//! it in ext4's rename. The file has two slots and each save goes into the one not holding the newest,
//! with one positioned write: a writer killed in the middle of a save leaves the slot before
//! it whole, and a reader takes the newest slot that is intact. Nothing is synced: it is for
//! state that need not outlive the machine's uptime.
//!
//! Layout: the file is two slots of `stride` bytes each, so its length is twice the stride. A
//! slot is a header ([`MAGIC`], the save's generation, the length of the bytes, a CRC-32 of
//! the generation, the length and the bytes) followed by the bytes. A save that no longer fits
//! its slot writes a new file with a larger stride, replaced atomically by a rename.

use std::fs::File;
use std::io;
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

/// What a slot starts with; a slot without it was never written.
const MAGIC: [u8; 8] = *b"cflwslt1";
/// Where in the header the generation (u64), the length (u64) and the CRC-32 (u32) are; four
/// bytes unused after them.
const GENERATION_AT: usize = 8;
const LENGTH_AT: usize = 16;
const CRC_AT: usize = 24;
const HEADER: usize = 32;
/// The smallest stride: a small state saved often is one page written in place.
const MIN_STRIDE: usize = 4096;

/// Why a slot file could not be read.
#[derive(Debug, thiserror::Error)]
pub enum SlotReadError {
    #[error(transparent)]
    Io(#[from] io::Error),
    /// Neither slot holds a whole save (the file was not written by [`SlotFile`], or was
    /// changed since).
    #[error("neither of its two copies is whole")]
    NoIntactCopy,
}

/// The writing side: the open file, its layout, and which slot holds the newest save.
pub struct SlotFile {
    path: PathBuf,
    file: File,
    stride: usize,
    /// The slot holding the newest save, and that save's generation.
    newest: usize,
    generation: u64,
    /// One buffer for every save's header and bytes.
    buffer: Vec<u8>,
}

impl SlotFile {
    /// Makes `path` anew (replacing what it held, atomically) holding `bytes`.
    pub fn create(path: &Path, bytes: &[u8]) -> io::Result<Self> {
        Self::write_new(path.to_path_buf(), bytes, Vec::new())
    }

    /// Saves `bytes` as the newest, into the slot that does not hold the newest save: a
    /// crash in the middle of it leaves the newest whole.
    pub fn write(&mut self, bytes: &[u8]) -> io::Result<()> {
        if HEADER + bytes.len() > self.stride {
            // On an error the file and its layout stay as they were, for the next save.
            *self = Self::write_new(self.path.clone(), bytes, std::mem::take(&mut self.buffer))?;
            return Ok(());
        }
        let slot = 1 - self.newest;
        fill(&mut self.buffer, self.generation + 1, bytes);
        self.file
            .write_all_at(&self.buffer, (slot * self.stride) as u64)?;
        self.newest = slot;
        self.generation += 1;
        Ok(())
    }

    /// Writes a new file at `path` whose first slot holds `bytes` (generation 1) and whose
    /// second is empty, with a stride that leaves room to grow, renamed over what `path` held,
    /// and opens it to write in place.
    fn write_new(path: PathBuf, bytes: &[u8], mut buffer: Vec<u8>) -> io::Result<Self> {
        let stride = (2 * (HEADER + bytes.len()))
            .next_power_of_two()
            .max(MIN_STRIDE);
        fill(&mut buffer, 1, bytes);
        buffer.resize(2 * stride, 0);
        crate::io::atomic::write_unsynced_with(&path, |w| w.write_all(&buffer))?;
        // A save writes at most a slot.
        buffer.clear();
        buffer.shrink_to(stride);
        Ok(Self {
            file: File::options().write(true).open(&path)?,
            path,
            stride,
            newest: 0,
            generation: 1,
            buffer,
        })
    }
}

/// `buffer` made the slot of save `generation` holding `bytes`.
fn fill(buffer: &mut Vec<u8>, generation: u64, bytes: &[u8]) {
    buffer.clear();
    buffer.extend_from_slice(&MAGIC);
    buffer.extend_from_slice(&generation.to_le_bytes());
    buffer.extend_from_slice(&(bytes.len() as u64).to_le_bytes());
    buffer.extend_from_slice(&checksum(generation, bytes).to_le_bytes());
    buffer.extend_from_slice(&[0; 4]);
    buffer.extend_from_slice(bytes);
}

/// The bytes of the newest whole save in `path`.
pub fn read_newest(path: &Path) -> Result<Vec<u8>, SlotReadError> {
    let file = std::fs::read(path)?;
    if file.len() % 2 != 0 {
        return Err(SlotReadError::NoIntactCopy);
    }
    let (first, second) = file.split_at(file.len() / 2);
    [first, second]
        .into_iter()
        .filter_map(intact)
        .max_by_key(|(generation, _)| *generation)
        .map(|(_, bytes)| bytes.to_vec())
        .ok_or(SlotReadError::NoIntactCopy)
}

/// The generation of the save `slot` holds, and its bytes, if it is whole.
fn intact(slot: &[u8]) -> Option<(u64, &[u8])> {
    let header = slot.get(..HEADER)?;
    let word = |at: usize| u64::from_le_bytes(header[at..at + 8].try_into().expect("8 bytes"));
    if header[..MAGIC.len()] != MAGIC {
        return None;
    }
    let (generation, len) = (word(GENERATION_AT), word(LENGTH_AT));
    let crc = u32::from_le_bytes(header[CRC_AT..CRC_AT + 4].try_into().expect("4 bytes"));
    let bytes = slot[HEADER..].get(..usize::try_from(len).ok()?)?;
    (checksum(generation, bytes) == crc).then_some((generation, bytes))
}

/// Covers the header's generation and length too: a header cut short is not taken.
fn checksum(generation: u64, bytes: &[u8]) -> u32 {
    let mut crc = crc32fast::Hasher::new();
    crc.update(&generation.to_le_bytes());
    crc.update(&(bytes.len() as u64).to_le_bytes());
    crc.update(bytes);
    crc.finalize()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_the_newest_save_and_grows_when_a_save_does_not_fit() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state");
        // What each slot holds: a save never goes over the newest one.
        let slots = || {
            let file = std::fs::read(&path).unwrap();
            let (first, second) = file.split_at(file.len() / 2);
            [first, second].map(|slot| intact(slot).map(|(g, bytes)| (g, bytes.to_vec())))
        };
        let mut file = SlotFile::create(&path, b"first").unwrap();
        assert_eq!(read_newest(&path).unwrap(), b"first");
        assert_eq!(slots(), [Some((1, b"first".to_vec())), None]);
        file.write(b"second").unwrap();
        assert_eq!(read_newest(&path).unwrap(), b"second");
        file.write(b"third").unwrap();
        assert_eq!(read_newest(&path).unwrap(), b"third");
        assert_eq!(
            slots(),
            [Some((3, b"third".to_vec())), Some((2, b"second".to_vec()))]
        );
        let large = vec![7u8; 3 * MIN_STRIDE];
        file.write(&large).unwrap();
        assert_eq!(read_newest(&path).unwrap(), large);
        file.write(b"small again").unwrap();
        assert_eq!(read_newest(&path).unwrap(), b"small again");
        assert_eq!(std::fs::metadata(&path).unwrap().len() % 2, 0);
    }

    /// A writer killed in the middle of a save leaves the newest slot cut short: the save
    /// before it is read instead.
    #[test]
    fn a_save_cut_short_leaves_the_one_before() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("state");
        let mut file = SlotFile::create(&path, &[1; 100]).unwrap();
        file.write(&[2; 100]).unwrap();
        // The third save goes to the first slot. As a crash leaves it: its header whole, its
        // bytes cut short, the first save's after them.
        let raw = File::options().write(true).open(&path).unwrap();
        let mut torn = Vec::new();
        fill(&mut torn, 3, &[3; 100]);
        raw.write_all_at(&torn[..HEADER + 50], 0).unwrap();
        assert_eq!(read_newest(&path).unwrap(), vec![2; 100]);
        // The second cut too (a file changed by something else): nothing to resume from.
        let stride = std::fs::metadata(&path).unwrap().len() / 2;
        raw.write_all_at(&[3; 50], stride + HEADER as u64).unwrap();
        assert!(matches!(
            read_newest(&path),
            Err(SlotReadError::NoIntactCopy)
        ));
    }

    #[test]
    fn a_file_of_another_kind_has_no_intact_copy() {
        let dir = tempfile::tempdir().unwrap();
        for content in [&b""[..], b"{", &[0; 64], &[0; 8193]] {
            let path = dir.path().join("other");
            std::fs::write(&path, content).unwrap();
            assert!(
                matches!(read_newest(&path), Err(SlotReadError::NoIntactCopy)),
                "{content:?}"
            );
        }
    }
}
