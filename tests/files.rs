//! What calflow does to the files it is given: outputs written only where it was told, never
//! through a planted link, never by replacing a device, a FIFO or a link; files that name one
//! file refused before anything is written; and every mistake in a file said in one line that
//! names it. See docs/reliability.md, "Files".

mod common;

use std::os::unix::fs::{FileTypeExt, MetadataExt, PermissionsExt};
use std::path::Path;
use std::process::{Command, Output};
use std::time::Duration;

use common::*;

const IDENTITY: &str =
    r#"{"T": [[1,0,0],[0,1,0],[0,0,1]], "S": [[0,0,0],[0,0,0],[0,0,0]], "b": [0,0,0]}"#;

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The command failed with exactly one line on stderr, `error: ...`, which it returns.
fn one_error_line(out: &Output) -> String {
    let err = stderr(out);
    assert!(
        !out.status.success(),
        "expected a failure, got success: {err}"
    );
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "one line: {err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    lines[0].to_string()
}

/// `in.csv` (200 samples at rest) and `cal.json` (identity) in `dir`, for `calflow apply`.
fn apply_inputs(dir: &Path) {
    write_csv(&dir.join("in.csv"), 200, 100.0, |_| [0.0, 0.0, 9.81]);
    std::fs::write(dir.join("cal.json"), IDENTITY).unwrap();
}

fn apply_to(dir: &Path, output: &str) -> Output {
    calflow(
        dir,
        &[
            "apply",
            "--calibration",
            "cal.json",
            "--input",
            "in.csv",
            "--output",
            output,
        ],
    )
}

fn assert_corrected_csv(text: &str) {
    assert!(
        text.starts_with("t,ax,ay,az\n"),
        "{}",
        &text[..text.len().min(80)]
    );
    assert_eq!(text.lines().count(), 201, "header and 200 samples");
}

/// Nothing in `dir` but `names`.
fn assert_only(dir: &Path, names: &[&str]) {
    let mut found: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    found.sort();
    let mut expected: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    expected.sort();
    assert_eq!(found, expected, "files in {}", dir.display());
}

// Item 3: the temporary of an atomic write.

#[test]
fn a_link_planted_at_the_old_temporary_name_is_not_followed() {
    let top = tempfile::tempdir().unwrap();
    let victim = top.path().join("victim.txt");
    std::fs::write(&victim, "precious\n").unwrap();
    let dir = top.path().join("work");
    std::fs::create_dir(&dir).unwrap();
    apply_inputs(&dir);
    // The writer's pid is bash's: `exec` keeps it.
    let out = Command::new("bash")
        .arg("-c")
        .arg(format!(
            "ln -s ../victim.txt .out.csv.tmp$$ && exec {CALFLOW} apply --calibration cal.json --input in.csv --output out.csv"
        ))
        .current_dir(&dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", stderr(&out));
    assert_eq!(std::fs::read_to_string(&victim).unwrap(), "precious\n");
    let meta = std::fs::symlink_metadata(dir.join("out.csv")).unwrap();
    assert!(meta.file_type().is_file(), "out.csv is a file of its own");
    assert_corrected_csv(&std::fs::read_to_string(dir.join("out.csv")).unwrap());
    // The planted link is still there, untouched; no temporary of calflow's is.
    let planted: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".out.csv"))
        .collect();
    assert_eq!(planted.len(), 1, "{planted:?}");
    assert!(std::fs::symlink_metadata(dir.join(&planted[0]))
        .unwrap()
        .file_type()
        .is_symlink());
}

// Item 4: outputs that are not plain files.

#[test]
fn dev_full_fails_in_one_line_and_stays_a_device() {
    let dir = tempfile::tempdir().unwrap();
    apply_inputs(dir.path());
    let out = apply_to(dir.path(), "/dev/full");
    let line = one_error_line(&out);
    assert!(
        line.contains("/dev/full") && line.contains("No space left on device"),
        "{line}"
    );
    let meta = std::fs::symlink_metadata("/dev/full").unwrap();
    assert!(
        meta.file_type().is_char_device(),
        "/dev/full is still a device"
    );
}

#[test]
fn dev_null_is_written_through_not_replaced() {
    let dir = tempfile::tempdir().unwrap();
    apply_inputs(dir.path());
    let out = apply_to(dir.path(), "/dev/null");
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(std::fs::symlink_metadata("/dev/null")
        .unwrap()
        .file_type()
        .is_char_device());
    assert_only(dir.path(), &["in.csv", "cal.json"]);
}

#[test]
fn a_fifo_output_is_written_through_to_its_reader() {
    let dir = tempfile::tempdir().unwrap();
    apply_inputs(dir.path());
    let fifo = dir.path().join("pipe");
    let c = std::ffi::CString::new(fifo.as_os_str().as_encoded_bytes()).unwrap();
    assert_eq!(unsafe { libc::mkfifo(c.as_ptr(), 0o600) }, 0);
    // The reader reports through a channel: a FIFO replaced by a file would leave it blocked.
    let (tx, rx) = std::sync::mpsc::channel();
    {
        let fifo = fifo.clone();
        std::thread::spawn(move || tx.send(std::fs::read_to_string(fifo).unwrap()));
    }
    let out = apply_to(dir.path(), "pipe");
    assert!(out.status.success(), "{}", stderr(&out));
    let read = rx
        .recv_timeout(Duration::from_secs(20))
        .expect("the FIFO's reader got the samples");
    assert_corrected_csv(&read);
    assert!(std::fs::symlink_metadata(&fifo)
        .unwrap()
        .file_type()
        .is_fifo());
}

#[test]
fn a_replaced_file_keeps_its_mode() {
    let dir = tempfile::tempdir().unwrap();
    apply_inputs(dir.path());
    let path = dir.path().join("out.csv");
    std::fs::write(&path, "old\n").unwrap();
    std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).unwrap();
    let out = apply_to(dir.path(), "out.csv");
    assert!(out.status.success(), "{}", stderr(&out));
    assert_corrected_csv(&std::fs::read_to_string(&path).unwrap());
    assert_eq!(std::fs::metadata(&path).unwrap().mode() & 0o7777, 0o600);
}

#[test]
fn a_link_output_stays_a_link_and_its_target_is_replaced() {
    let dir = tempfile::tempdir().unwrap();
    apply_inputs(dir.path());
    std::fs::create_dir(dir.path().join("store")).unwrap();
    let target = dir.path().join("store/out.csv");
    std::fs::write(&target, "old\n").unwrap();
    std::os::unix::fs::symlink("store/out.csv", dir.path().join("out.csv")).unwrap();
    let out = apply_to(dir.path(), "out.csv");
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(std::fs::symlink_metadata(dir.path().join("out.csv"))
        .unwrap()
        .file_type()
        .is_symlink());
    assert_corrected_csv(&std::fs::read_to_string(&target).unwrap());
    assert_only(&dir.path().join("store"), &["out.csv"]);
    // A link to nothing is refused, and nothing is made where it points.
    std::os::unix::fs::symlink("store/none.csv", dir.path().join("dangling.csv")).unwrap();
    let line = one_error_line(&apply_to(dir.path(), "dangling.csv"));
    assert!(
        line.contains("dangling.csv") && line.contains("does not exist"),
        "{line}"
    );
    assert!(!dir.path().join("store/none.csv").exists());
}

#[test]
fn dash_is_standard_output() {
    let dir = tempfile::tempdir().unwrap();
    apply_inputs(dir.path());
    let out = apply_to(dir.path(), "-");
    assert!(out.status.success(), "{}", stderr(&out));
    assert_corrected_csv(&String::from_utf8(out.stdout).unwrap());
    assert_only(dir.path(), &["in.csv", "cal.json"]);
}

// Item 6: one file named twice.

fn run_pipeline(dir: &Path, text: &str) -> Output {
    std::fs::write(dir.join("p.toml"), text).unwrap();
    let name = unique_name("files");
    calflow(
        dir,
        &["run", "p.toml", "--name", &name, "--status-every", "0"],
    )
}

#[test]
fn record_and_replay_of_one_file_are_refused_at_load() {
    let dir = tempfile::tempdir().unwrap();
    write_csv(&dir.path().join("session.csv"), 300, 100.0, input_signal);
    let before = std::fs::read(dir.path().join("session.csv")).unwrap();
    let out = run_pipeline(
        dir.path(),
        "[stages.source]\nkind = \"replay\"\npath = \"session.csv\"\n\n[stages.sink]\nkind = \"record\"\ninput = \"source\"\npath = \"./sub/../session.csv\"\n",
    );
    let line = one_error_line(&out);
    assert!(
        line.starts_with("error: p.toml:8: stage `sink`: `path` = `./sub/../session.csv` is the file stage `source` reads as `path` (line 3)"),
        "{line}"
    );
    assert_eq!(
        std::fs::read(dir.path().join("session.csv")).unwrap(),
        before
    );
}

#[test]
fn two_writers_or_a_stage_reading_its_own_output_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let base = "[stages.source]\nkind = \"sim\"\nscenario = \"rail\"\n\n[stages.segment]\nkind = \"segment\"\ninput = \"source\"\n\n[stages.integrate]\nkind = \"integrate\"\ninputs = { samples = \"segment/samples\", segments = \"segment/segments\" }\n\n[stages.rls]\nkind = \"rls\"\ninput = \"integrate/regressors\"\n";
    // Line 16 is rls's first key after `input`.
    let cases = [
        (
            "output = \"cal.json\"\nstate = \"cal.json\"\n",
            "error: p.toml:17: stage `rls`: `state` = `cal.json` is the file it writes as `output` (line 16): two writers",
        ),
        (
            "references = \"cal.json\"\noutput = \"cal.json\"\n",
            "error: p.toml:17: stage `rls`: `output` = `cal.json` is the file it reads as `references` (line 16): a stage may not read what it writes",
        ),
        (
            "output = \"x.json\"\n[stages.sink]\nkind = \"record\"\ninput = \"source\"\npath = \"x.json\"\n",
            "error: p.toml:20: stage `sink`: `path` = `x.json` is the file stage `rls` writes as `output` (line 16): two writers",
        ),
    ];
    for (tail, expected) in cases {
        let line = one_error_line(&run_pipeline(dir.path(), &format!("{base}{tail}")));
        assert!(
            line.starts_with(expected),
            "expected {expected}\ngot {line}"
        );
    }
    // A --set is named when it makes the clash.
    std::fs::write(
        dir.path().join("q.toml"),
        "[stages.source]\nkind = \"replay\"\npath = \"in.csv\"\n[stages.sink]\nkind = \"record\"\ninput = \"source\"\npath = \"out.csv\"\n",
    )
    .unwrap();
    let name = unique_name("files");
    let out = calflow(
        dir.path(),
        &[
            "run",
            "q.toml",
            "--name",
            &name,
            "--set",
            "sink.path=in.csv",
        ],
    );
    let line = one_error_line(&out);
    assert!(
        line.starts_with("error: --set sink.path=in.csv: stage `sink`: `path` = `in.csv` is the file stage `source` reads"),
        "{line}"
    );
    assert_only(dir.path(), &["p.toml", "q.toml"]);
}

#[test]
fn an_atomic_handoff_between_stages_is_accepted() {
    // The demo's sim writes the references its rls re-reads; correct reading rls's output
    // once at start is a race and refused.
    let parse = |text: &str| {
        calflow::pipeline::Pipeline::parse(Path::new("p.toml"), text, &[])
            .map_err(|e| e.to_string())
    };
    let demo =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/demo.toml"))
            .unwrap();
    parse(&demo).unwrap();
    let err = parse(&format!("{demo}calibration = \"demo-calibration.json\"\n")).unwrap_err();
    assert!(
        err.contains("stage `correct`: `calibration` = `demo-calibration.json` is the file stage `rls` writes as `output`"),
        "{err}"
    );
    // `live` and `none` are not files.
    parse("[stages.a]\nkind = \"replay\"\npath = \"live\"\n[stages.b]\nkind = \"segment\"\ninput = \"a\"\n[stages.i]\nkind = \"integrate\"\ninputs = { samples = \"b/samples\", segments = \"b/segments\" }\n[stages.r]\nkind = \"rls\"\ninput = \"i/regressors\"\nreferences = \"live\"\n").unwrap();
}

#[test]
fn calibrate_refuses_to_replace_its_input() {
    let dir = tempfile::tempdir().unwrap();
    write_csv(&dir.path().join("run.csv"), 600, 100.0, |_| {
        [0.0, 0.0, 9.81]
    });
    std::fs::create_dir(dir.path().join("sub")).unwrap();
    std::fs::hard_link(dir.path().join("run.csv"), dir.path().join("link.csv")).unwrap();
    let before = std::fs::read(dir.path().join("run.csv")).unwrap();
    for output in ["run.csv", "sub/../run.csv", "link.csv"] {
        let out = calflow(
            dir.path(),
            &["calibrate", "--input", "run.csv", "--output", output],
        );
        let line = one_error_line(&out);
        assert!(
            line.starts_with(&format!(
                "error: calflow calibrate: --input and --output name one file `{output}`"
            )),
            "{line}"
        );
    }
    assert_eq!(std::fs::read(dir.path().join("run.csv")).unwrap(), before);
    assert_only(dir.path(), &["run.csv", "link.csv", "sub"]);
}

#[test]
fn sim_refuses_one_file_for_two_outputs() {
    let dir = tempfile::tempdir().unwrap();
    for (a, b) in [
        ("--truth", "--refs"),
        ("--out", "--refs"),
        ("--out", "--truth"),
    ] {
        let mut args = vec!["sim", "rail", "--seed", "1"];
        let mut files = vec![
            ("--out", "out.csv"),
            ("--truth", "truth.json"),
            ("--refs", "refs.toml"),
        ];
        for f in files.iter_mut() {
            if f.0 == a || f.0 == b {
                f.1 = "same.file";
            }
        }
        for (option, file) in &files {
            args.extend([*option, *file]);
        }
        let line = one_error_line(&calflow(dir.path(), &args));
        assert!(
            line.starts_with(&format!(
                "error: calflow sim: {a} and {b} name one file `same.file`"
            )),
            "{line}"
        );
        assert_only(dir.path(), &[]);
    }
}

// Item 8: the smaller ones.

/// A rail session and its references, simulated into `dir`.
fn rail_session(dir: &Path) {
    let out = calflow(
        dir,
        &[
            "sim",
            "rail",
            "--seed",
            "5",
            "--out",
            "run.csv",
            "--refs",
            "refs.toml",
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
}

#[test]
fn a_byte_order_mark_is_not_part_of_the_header() {
    let dir = tempfile::tempdir().unwrap();
    rail_session(dir.path());
    let text = std::fs::read(dir.path().join("run.csv")).unwrap();
    let mut bom = b"\xef\xbb\xbf".to_vec();
    bom.extend_from_slice(&text);
    std::fs::write(dir.path().join("bom.csv"), bom).unwrap();
    let out = calflow(
        dir.path(),
        &[
            "calibrate",
            "--input",
            "bom.csv",
            "--references",
            "refs.toml",
            "--output",
            "cal.json",
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(dir.path().join("cal.json").exists());
}

#[test]
fn a_huge_value_is_refused_at_its_line() {
    let dir = tempfile::tempdir().unwrap();
    write_csv(&dir.path().join("run.csv"), 600, 100.0, |_| {
        [0.0, 0.0, 9.81]
    });
    let text = std::fs::read_to_string(dir.path().join("run.csv")).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    lines[100] = "0.990000,1e300,0,9.81".into();
    std::fs::write(dir.path().join("run.csv"), lines.join("\n")).unwrap();
    let out = calflow(
        dir.path(),
        &["calibrate", "--input", "run.csv", "--output", "cal.json"],
    );
    let line = one_error_line(&out);
    assert!(
        line.starts_with("error: run.csv:101: field 2 `1e300` is out of range"),
        "{line}"
    );
    assert!(!line.contains("NaN"));
    assert!(!dir.path().join("cal.json").exists());
}

#[test]
fn a_huge_field_is_quoted_short() {
    let dir = tempfile::tempdir().unwrap();
    let mut text = String::from("t,ax,ay,az\n0,");
    text.push_str(&"9".repeat(50 << 20));
    text.push_str("x,0,9.81\n");
    std::fs::write(dir.path().join("run.csv"), text).unwrap();
    let out = calflow(
        dir.path(),
        &["calibrate", "--input", "run.csv", "--output", "cal.json"],
    );
    let line = one_error_line(&out);
    assert!(line.len() < 200, "{} bytes", line.len());
    assert!(
        line.starts_with("error: run.csv:2: field 2 `9999"),
        "{line}"
    );
    assert!(line.contains("…` is not a number"), "{line}");
}

#[test]
fn references_errors_point_at_the_key() {
    let dir = tempfile::tempdir().unwrap();
    rail_session(dir.path());
    std::fs::write(
        dir.path().join("bad.toml"),
        "[[reference]]\nkind = \"slide\"\naxis = \"x\"\ndistance = 0.2\n\n[[reference]]\nkind = \"slide\"\ndistance = 0.1\naxis = \"w\"\n",
    )
    .unwrap();
    let out = calflow(
        dir.path(),
        &[
            "calibrate",
            "--input",
            "run.csv",
            "--references",
            "bad.toml",
            "--output",
            "cal.json",
        ],
    );
    let line = one_error_line(&out);
    assert!(
        line.starts_with("error: bad.toml:9: `w` is not an axis"),
        "{line}"
    );
}

#[test]
fn a_negative_gravity_is_not_called_infinite() {
    let dir = tempfile::tempdir().unwrap();
    apply_inputs(dir.path());
    std::fs::write(
        dir.path().join("cal.json"),
        IDENTITY.replace("}", ", \"g\": -1}"),
    )
    .unwrap();
    let line = one_error_line(&apply_to(dir.path(), "out.csv"));
    assert_eq!(
        line,
        "error: cal.json: `g` must be a positive number of m/s^2, not -1"
    );
}

#[test]
fn each_reason_is_printed_once() {
    let dir = tempfile::tempdir().unwrap();
    let out = calflow(
        dir.path(),
        &["calibrate", "--input", "nope.csv", "--output", "cal.json"],
    );
    assert_eq!(
        one_error_line(&out),
        "error: nope.csv: cannot open: No such file or directory (os error 2)"
    );
}

#[test]
fn no_usable_rest_writes_no_calibration() {
    let dir = tempfile::tempdir().unwrap();
    type Signal = fn(f64) -> [f64; 3];
    let recordings: [(&str, usize, Signal); 3] = [
        ("one.csv", 1, |_| [0.0, 0.0, 9.81]),
        ("half.csv", 100, |_| [0.0, 0.0, 9.81]),
        ("moving.csv", 4000, |t| {
            [
                3.0 * (6.0 * t).sin(),
                2.0 * (5.0 * t).cos(),
                9.81 + 3.0 * (7.0 * t).sin(),
            ]
        }),
    ];
    for (name, n, f) in recordings {
        write_csv(&dir.path().join(name), n, 200.0, f);
        let out = calflow(
            dir.path(),
            &["calibrate", "--input", name, "--output", "cal.json"],
        );
        let line = one_error_line(&out);
        assert!(
            line.starts_with(&format!("error: {name}: no usable rest")),
            "{line}"
        );
        assert!(!dir.path().join("cal.json").exists(), "{name}");
    }
}

#[test]
fn more_references_than_motions_are_warned_of() {
    let dir = tempfile::tempdir().unwrap();
    rail_session(dir.path());
    let refs = std::fs::read_to_string(dir.path().join("refs.toml")).unwrap();
    std::fs::write(dir.path().join("twice.toml"), format!("{refs}\n{refs}")).unwrap();
    let out = calflow(
        dir.path(),
        &[
            "calibrate",
            "--input",
            "run.csv",
            "--references",
            "twice.toml",
            "--output",
            "cal.json",
        ],
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let warning = "36 references for 18 motions: the last 18 matched no motion";
    let err = stderr(&out);
    let warned: Vec<&str> = err.lines().filter(|l| l.contains(warning)).collect();
    assert_eq!(warned.len(), 1, "{err}");
    assert!(
        warned[0].contains("WARN") && warned[0].contains("twice.toml"),
        "{err}"
    );
    assert!(
        String::from_utf8_lossy(&out.stdout).contains(warning),
        "in the summary"
    );
}

#[test]
fn a_command_executable_that_is_no_program_says_what_it_is() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("prog"), "#!/bin/sh\n").unwrap();
    std::fs::set_permissions(
        dir.path().join("prog"),
        std::fs::Permissions::from_mode(0o644),
    )
    .unwrap();
    for (exe, said) in [
        ("/tmp", "executable `/tmp` is a directory, not a program"),
        ("./prog", "is not executable"),
        ("./none", "does not exist"),
    ] {
        let out = run_pipeline(
            dir.path(),
            &format!("[stages.f]\nkind = \"command\"\nexecutable = \"{exe}\"\n"),
        );
        let line = one_error_line(&out);
        assert!(
            line.starts_with("error: p.toml:3: stage `f`: ") && line.contains(said),
            "{line}"
        );
    }
}

#[test]
fn an_integer_beyond_64_bits_is_called_too_large() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("p.toml"),
        "[stages.a]\nkind = \"replay\"\npath = \"in.csv\"\n",
    )
    .unwrap();
    let name = unique_name("files");
    let out = calflow(
        dir.path(),
        &[
            "run",
            "p.toml",
            "--name",
            &name,
            "--set",
            "a.batch=99999999999999999999",
        ],
    );
    let err = stderr(&out);
    assert!(!out.status.success());
    assert!(err.contains("is too large for an integer"), "{err}");
    assert!(!err.contains("not a string"), "{err}");
}

#[test]
fn a_stage_error_gives_each_reason_once() {
    // A serial stage on a file that is no terminal: its error is logged by the stage, not
    // by `main`, and said once ("Not a typewriter: Not a typewriter" before).
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("not-a-tty"), "").unwrap();
    let name = unique_name("filestty");
    std::fs::write(
        dir.path().join("p.toml"),
        "[supervisor]\nmax_restarts = 0\n[stages.source]\nkind = \"serial\"\nport = \"not-a-tty\"\nrate = 100\n",
    )
    .unwrap();
    let out = calflow(
        dir.path(),
        &["run", "p.toml", "--name", &name, "--status-every", "0"],
    );
    assert!(!out.status.success());
    let err = stderr(&out);
    let line = err
        .lines()
        .find(|l| l.contains("not-a-tty: cannot open"))
        .unwrap_or_else(|| panic!("no open error in:\n{err}"));
    assert_eq!(line.matches("Not a typewriter").count(), 1, "{line}");
    assert_clean(&name);
}

/// A full disk under a `record` stage ends the run: exit non-zero, one error line naming the
/// stage and the disk's error, no restart, and the previous recording as it was (the rows
/// recorded in `session.partial.csv`). Before, five restarts, exit 0 and a header-only file.
#[test]
fn a_full_disk_under_a_record_stage_fails_the_run_and_keeps_the_previous_recording() {
    let dir = tempfile::tempdir().unwrap();
    let disk = FullDisk::at(&dir.path().join("disk"));
    let path = disk.file("session.csv");
    let previous = "t,ax,ay,az\n0,0,0,9.81\n";
    if let FullDisk::Tmpfs(_) = disk {
        std::fs::write(&path, previous).unwrap();
    }
    let pipeline = dir.path().join("full.toml");
    std::fs::write(
        &pipeline,
        format!(
            "[stages.source]\nkind = \"sim\"\nscenario = \"rail\"\nspeed = 0\n\n[stages.sink]\nkind = \"record\"\ninput = \"source\"\npath = {:?}\n",
            path.display().to_string()
        ),
    )
    .unwrap();
    let name = unique_name("fulldisk");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    // The run's error names the stage, the stage's own line says why, once.
    let (log, error) = run.fails_with_one_error(Duration::from_secs(60));
    assert!(error.contains("`sink`"), "{log}");
    let why: Vec<&str> = log
        .lines()
        .filter(|l| l.contains("No space left on device"))
        .collect();
    assert_eq!(why.len(), 1, "{log}");
    assert!(
        !log.contains("restarting"),
        "a full disk is no crash: {log}"
    );
    if let FullDisk::Tmpfs(_) = disk {
        assert!(why[0].contains("session.partial.csv"), "{log}");
    }
    assert_full_disk_kept_the_previous(&disk, &path, previous);
    assert_clean(&name);
}
