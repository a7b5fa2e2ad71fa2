//! Whether two paths name one file, however they are spelled: relative or absolute, through
//! `..` or a symbolic link, or as two hard links of one inode. A command refuses to read what
//! it writes or to write one file twice, so that no output clobbers an input or another output.

use std::os::unix::fs::MetadataExt;
use std::path::{Component, Path, PathBuf};

/// A file as the file system knows it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FileId {
    /// Absolute, with links and `..` resolved as far as the path exists.
    pub path: PathBuf,
    /// Device and inode of an existing file.
    pub inode: Option<(u64, u64)>,
}

impl FileId {
    pub fn of(path: &Path) -> Self {
        let absolute = match path.is_absolute() {
            true => path.to_path_buf(),
            false => std::env::current_dir().unwrap_or_default().join(path),
        };
        if let Ok(meta) = std::fs::metadata(&absolute) {
            return Self {
                path: std::fs::canonicalize(&absolute).unwrap_or_else(|_| lexical(&absolute)),
                inode: Some((meta.dev(), meta.ino())),
            };
        }
        // Not there (yet): the nearest existing ancestor resolved, the rest taken as written.
        let absolute = lexical(&absolute);
        let mut base = absolute.as_path();
        let mut rest = Vec::new();
        while let (Some(parent), Some(name)) = (base.parent(), base.file_name()) {
            rest.push(name.to_os_string());
            base = parent;
            if let Ok(resolved) = std::fs::canonicalize(base) {
                let mut path = resolved;
                path.extend(rest.iter().rev());
                return Self { path, inode: None };
            }
        }
        Self {
            path: absolute,
            inode: None,
        }
    }

    pub fn same(&self, other: &FileId) -> bool {
        self.path == other.path || (self.inode.is_some() && self.inode == other.inode)
    }
}

/// `.` and `..` taken out of an absolute path without asking the file system.
fn lexical(path: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in path.components() {
        match c {
            Component::CurDir => {}
            Component::ParentDir => {
                out.pop();
            }
            other => out.push(other),
        }
    }
    out
}

/// Refuses a command's files when an output is also an input or another output. `inputs` and
/// `outputs` are (option, path) pairs; `-` (standard output) is never a file here.
pub fn check_distinct(
    inputs: &[(&str, Option<&Path>)],
    outputs: &[(&str, Option<&Path>)],
) -> Result<(), String> {
    let ids = |list: &[(&str, Option<&Path>)]| -> Vec<(String, PathBuf, FileId)> {
        list.iter()
            .filter_map(|(option, path)| path.map(|p| (option.to_string(), p.to_path_buf())))
            .filter(|(_, p)| !crate::io::atomic::is_stdout(p))
            .map(|(option, p)| {
                let id = FileId::of(&p);
                (option, p, id)
            })
            .collect()
    };
    let inputs = ids(inputs);
    let outputs = ids(outputs);
    for (i, (out_option, out_path, out_id)) in outputs.iter().enumerate() {
        if let Some((in_option, _, _)) = inputs.iter().find(|(_, _, id)| id.same(out_id)) {
            return Err(format!(
                "{in_option} and {out_option} name one file `{}`: the output would replace the input",
                out_path.display()
            ));
        }
        if let Some((other, _, _)) = outputs[..i].iter().find(|(_, _, id)| id.same(out_id)) {
            return Err(format!(
                "{other} and {out_option} name one file `{}`: each output needs a file of its own",
                out_path.display()
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spellings_of_one_file_are_one_file() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir(d.join("sub")).unwrap();
        std::fs::write(d.join("a.csv"), "x").unwrap();
        std::fs::hard_link(d.join("a.csv"), d.join("hard.csv")).unwrap();
        std::os::unix::fs::symlink("a.csv", d.join("soft.csv")).unwrap();
        let a = FileId::of(&d.join("a.csv"));
        for other in ["sub/../a.csv", "./a.csv", "hard.csv", "soft.csv"] {
            assert!(a.same(&FileId::of(&d.join(other))), "{other}");
        }
        assert!(!a.same(&FileId::of(&d.join("b.csv"))));
        // Files not there yet compare by their resolved directory.
        let new = FileId::of(&d.join("sub/new.json"));
        assert!(new.same(&FileId::of(&d.join("sub/./../sub/new.json"))));
        assert!(new.same(&FileId::of(&d.join("sub/nowhere/../new.json"))));
    }

    #[test]
    fn an_output_may_not_be_an_input_or_another_output() {
        let p = |s: &'static str| Some(Path::new(s));
        assert_eq!(
            check_distinct(&[("--input", p("x.csv"))], &[("--output", p("./x.csv"))]).unwrap_err(),
            "--input and --output name one file `./x.csv`: the output would replace the input"
        );
        assert!(check_distinct(
            &[],
            &[("--out", p("a")), ("--truth", p("b")), ("--refs", None)]
        )
        .is_ok());
        assert!(
            check_distinct(&[], &[("--out", p("a")), ("--truth", p("a"))])
                .unwrap_err()
                .starts_with("--out and --truth name one file")
        );
        assert!(check_distinct(&[("--input", p("-"))], &[("--output", p("-"))]).is_ok());
    }
}
