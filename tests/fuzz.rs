//! Bad input everywhere: the file parsers take arbitrary text (and text that is almost
//! right) without panicking, and refuse it with one line naming the file; commands that
//! fail leave nothing half-written on disk. The line and frame parsers have their own
//! property tests (src/io/line.rs, src/io/frame.rs).

mod common;

use std::path::Path;

use proptest::prelude::*;

use common::files_in;

use calflow::io::calibration_file::CalibrationFile;
use calflow::io::references;
use calflow::nn::file as network_file;
use calflow::pipeline::Pipeline;

const ORIGIN: &str = "fuzzed-input.toml";

/// An error a user sees: one line, naming the file.
fn assert_one_line(message: String) {
    assert!(!message.contains('\n'), "more than one line: {message:?}");
    assert!(
        message.contains(ORIGIN),
        "the file is not named: {message:?}"
    );
}

/// Valid files of each kind, mutated by the strategies below into almost-valid ones.
const PIPELINE: &str = "name = \"p\"\n[stages.source]\nkind = \"sim\"\nspeed = 0\n[stages.segment]\nkind = \"segment\"\ninput = \"source\"\n";
const REFERENCES: &str =
    "[[reference]]\nkind = \"slide\"\naxis = \"x\"\ndistance = 0.25\n[[reference]]\nkind = \"pose\"\nup = \"+y\"\n";
const CALIBRATION: &str = r#"{"T": [[1,0,0],[0,1,0],[0,0,1]], "S": [[0,0,0],[0,0,0],[0,0,0]], "b": [0, 0, 0], "g": 9.80665}"#;

/// Arbitrary text, and a valid file with a slice replaced by arbitrary text.
fn text_like(valid: &'static str) -> impl Strategy<Value = String> {
    prop_oneof![
        any::<String>(),
        "[ -~\n]{0,200}",
        (0..valid.len(), 0..valid.len(), "[ -~\n]{0,12}").prop_map(move |(a, b, insert)| {
            let (a, b) = (a.min(b), a.max(b));
            let (a, b) = (floor(valid, a), floor(valid, b));
            format!("{}{insert}{}", &valid[..a], &valid[b..])
        }),
    ]
}

fn floor(s: &str, mut i: usize) -> usize {
    while !s.is_char_boundary(i) {
        i -= 1;
    }
    i
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(2000))]

    #[test]
    fn pipeline_files(text in text_like(PIPELINE)) {
        if let Err(e) = Pipeline::parse(Path::new(ORIGIN), &text, &[]) {
            assert_one_line(e.to_string());
        }
    }

    #[test]
    fn references_files(text in text_like(REFERENCES)) {
        if let Err(e) = references::parse(Path::new(ORIGIN), &text) {
            assert_one_line(e.to_string());
        }
    }

    #[test]
    fn calibration_files(text in text_like(CALIBRATION)) {
        if let Err(e) = CalibrationFile::parse(Path::new(ORIGIN), &text) {
            assert_one_line(e.to_string());
        }
    }

    #[test]
    fn network_files(text in text_like(CALIBRATION)) {
        if let Err(e) = network_file::parse(Path::new(ORIGIN), &text) {
            assert_one_line(e.to_string());
        }
    }
}

/// Each command that writes a file, made to fail on bad input: exit 1, one line naming the
/// culprit, and no output file nor temporary left behind.
#[test]
fn failing_commands_leave_nothing_half_written() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    std::fs::write(d.join("bad.csv"), "t,ax,ay,az\n0,1,2,3\n0.01,1,oops,3\n").unwrap();
    common::write_csv(&d.join("good.csv"), 100, 100.0, common::input_signal);
    std::fs::write(d.join("bad.json"), "{\"T\": [[1,0,0]]}").unwrap();
    std::fs::write(d.join("bad.toml"), "[[reference]]\nkind = \"slid\"\n").unwrap();
    let before = files_in(d);
    let cases: &[(&[&str], &str)] = &[
        (
            &["calibrate", "--input", "bad.csv", "--output", "out.json"],
            "bad.csv",
        ),
        (
            &[
                "calibrate",
                "--input",
                "good.csv",
                "--references",
                "bad.toml",
                "--output",
                "out.json",
            ],
            "bad.toml",
        ),
        (
            &[
                "apply",
                "--calibration",
                "bad.json",
                "--input",
                "good.csv",
                "--output",
                "out.csv",
            ],
            "bad.json",
        ),
        (
            &["train", "--input", "bad.csv", "--output", "net.json"],
            "bad.csv",
        ),
        (
            &["sim", "rail", "--seed", "1", "--out", "no/such/dir/out.csv"],
            "out.csv",
        ),
    ];
    for (args, culprit) in cases {
        let out = common::calflow(d, args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert_eq!(err.lines().count(), 1, "{args:?}: one line: {err}");
        assert!(err.contains(culprit), "{args:?} names {culprit}: {err}");
        assert_eq!(files_in(d), before, "{args:?} left files behind");
    }
}
