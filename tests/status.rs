//! The live status of `calflow run` with stderr not a terminal: plain lines, each prefixed
//! with the pipeline's name, and one line when the estimate reaches its target precision.

mod common;

use std::path::Path;

use common::{assert_clean, calflow, unique_name};

fn demo() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("pipelines/demo.toml")
        .display()
        .to_string()
}

/// Runs the demo in a fresh directory; returns its stderr.
fn run_demo(name: &str, extra: &[&str]) -> String {
    let dir = tempfile::tempdir().unwrap();
    let demo = demo();
    let mut args = vec![
        "run",
        demo.as_str(),
        "--name",
        name,
        "--status-every",
        "0.5",
    ];
    args.extend(extra);
    let out = calflow(dir.path(), &args);
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{stderr}");
    stderr
}

#[test]
fn plain_status_lines_and_the_converged_line() {
    let name = unique_name("status");
    let stderr = run_demo(&name, &[]);
    let prefix = format!("[{name}] ");
    let status: Vec<&str> = stderr
        .lines()
        .filter_map(|l| l.strip_prefix(prefix.as_str()))
        .collect();
    assert!(
        !stderr.contains('\x1b'),
        "no ANSI codes when stderr is not a terminal"
    );

    let headers = status.iter().filter(|l| l.starts_with("stage ")).count();
    assert!(
        headers >= 3,
        "periodic updates at the demo's ~5 s: {headers}\n{stderr}"
    );
    for stage in ["source", "segment", "integrate", "rls", "correct"] {
        assert!(
            status
                .iter()
                .any(|l| l.starts_with(stage) && l.contains(" running ")),
            "{stage} running\n{stderr}"
        );
    }
    // The last update is after the run: every stage finished, the final estimate shown.
    let last_header = status
        .iter()
        .rposition(|l| l.starts_with("stage "))
        .unwrap();
    let last = &status[last_header..];
    for stage in ["source", "segment", "integrate", "rls", "correct"] {
        let line = last.iter().find(|l| l.starts_with(stage)).unwrap();
        let fields: Vec<&str> = line.split_whitespace().collect();
        assert_eq!(fields[1], "finished", "{line}");
        assert_eq!(
            &fields[4..],
            ["0", "0", "0"],
            "no loss, bad input or restart: {line}"
        );
    }
    assert!(
        last.contains(
            &"motions 18 seen, 0 without a reference; references 18; equations 129 (0 rejected)"
        ),
        "{last:#?}"
    );
    for row in ["T ", "S diag ", "b "] {
        assert!(
            last.iter().any(|l| l.starts_with(row) && l.contains(" ± ")),
            "{row}"
        );
    }
    assert!(
        last.iter().any(|l| l.starts_with("precision: worst ")),
        "{last:#?}"
    );
    // Before the tumble the quadratic terms are open: the view says what to do next.
    assert!(
        status.iter().any(|l| l.starts_with("next: ")),
        "a hint while parameters are open\n{stderr}"
    );
    let converged: Vec<&&str> = status
        .iter()
        .filter(|l| l.starts_with("CONVERGED: every parameter below 1.0e-3 m/s^2 at 1 g"))
        .collect();
    assert_eq!(converged.len(), 1, "said once\n{stderr}");
}

#[test]
fn an_unreachable_target_never_converges() {
    let name = unique_name("status_t");
    let stderr = run_demo(&name, &["--target-std", "1e-9"]);
    assert!(!stderr.contains("CONVERGED"), "{stderr}");
    assert!(stderr.contains("(target 1.0e-9)"), "{stderr}");

    let out = calflow(Path::new("."), &["run", &demo(), "--target-std", "0"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(
        stderr.trim(),
        "error: --target-std must be a positive number of m/s^2, not 0"
    );
}

/// A run shorter than one status period (speed 0) ends before the estimate reaches the view:
/// the final block then reads the estimate back from the calibration file this run wrote.
#[test]
fn a_run_faster_than_the_view_still_ends_with_its_estimate() {
    let name = unique_name("fast");
    let stderr = run_demo(&name, &["--set", "source.speed=0"]);
    let prefix = format!("[{name}] ");
    let last_block: Vec<&str> = stderr
        .lines()
        .filter_map(|l| l.strip_prefix(prefix.as_str()))
        .rev()
        .take_while(|l| !l.starts_with("stage "))
        .collect();
    let text = last_block.join("\n");
    assert!(
        text.contains("references 18; equations 129 (0 rejected)"),
        "the final block has the estimate:\n{text}"
    );
    assert!(!text.contains("waiting for the first equation"), "{text}");
    assert_eq!(stderr.matches("CONVERGED").count(), 1, "{stderr}");
    assert_clean(&name);
}
