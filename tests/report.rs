//! `calflow report` from a simulator session, through the real binary: the page has every
//! section and figure, the figures are written as files, and its numbers are the library's.

mod common;

use std::path::Path;

use calflow::io::calibration_file::CalibrationFile;
use calflow::io::csv::{read_samples, Units};
use calflow::nn::metrics::Metrics;
use calflow::sim::Truth;
use common::calflow;

fn ok(dir: &Path, args: &[&str]) -> String {
    let out = calflow(dir, args);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "calflow {args:?} failed: {stderr}");
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A rail session with the sensor's truth, and its offline calibration.
fn session(dir: &Path) {
    ok(
        dir,
        &[
            "sim",
            "rail",
            "--seed",
            "3",
            "--out",
            "r.csv",
            "--truth",
            "t.json",
            "--refs",
            "refs.toml",
        ],
    );
    ok(
        dir,
        &[
            "calibrate",
            "--input",
            "r.csv",
            "--references",
            "refs.toml",
            "--output",
            "c.json",
        ],
    );
}

#[test]
fn report_has_every_figure_and_the_library_numbers() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    session(d);
    let stdout = ok(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--recording",
            "r.csv",
            "--references",
            "refs.toml",
            "--verify",
            "r.csv",
            "--truth",
            "t.json",
            "--output",
            "report.html",
            "--figures",
            "figs",
            "--format",
            "png",
        ],
    );
    assert!(stdout.contains("wrote report.html (4 figures)"), "{stdout}");
    let html = std::fs::read_to_string(d.join("report.html")).unwrap();
    for id in [
        "summary",
        "table1",
        "convergence",
        "residuals",
        "segments",
        "verify",
    ] {
        assert!(
            html.contains(&format!("<section id=\"{id}\"")),
            "no section {id}"
        );
    }
    assert_eq!(html.matches("<svg").count(), 4, "four inline figures");
    assert!(!html.contains("src=\"http"), "self-contained");
    // One convergence panel per parameter of the quadratic model.
    for name in ["T_xx", "T_zy", "S_yy", "b_z"] {
        assert!(html.contains(&format!(">{name}<")), "no panel {name}");
    }
    for figure in ["convergence", "residuals", "segments", "verify"] {
        let png = std::fs::read(d.join("figs").join(format!("{figure}.png"))).unwrap();
        assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n", "{figure}.png is a PNG");
        assert!(png.len() > 10_000, "{figure}.png has content");
    }

    // The replay reproduces the file's estimate: both come from the same equations.
    let replay = html
        .split("differs from the file's by at most ")
        .nth(1)
        .unwrap();
    let disagreement: f64 = replay.split('<').next().unwrap().parse().unwrap();
    assert!(disagreement < 1e-9, "{disagreement}");
    // 19 rests and 18 slides: 36 slide, 36 velocity and 57 pose rows.
    assert!(
        html.contains("replayed from r.csv: 129 equations"),
        "{replay}"
    );

    // Table 1: the MSE the library computes, and the calibration beats the raw readings.
    let readings = read_samples(&d.join("r.csv"), Units::default()).unwrap();
    let truth = Truth::load(&d.join("t.json")).unwrap();
    let model = CalibrationFile::load(&d.join("c.json")).unwrap().model();
    let reference: Vec<[f64; 3]> = readings
        .iter()
        .map(|r| truth.model.apply(&r.a).into())
        .collect();
    let raw: Vec<[f64; 3]> = readings.iter().map(|r| r.a.into()).collect();
    let corrected: Vec<[f64; 3]> = readings.iter().map(|r| model.apply(&r.a).into()).collect();
    let (raw, corrected) = (
        Metrics::of(&raw, &reference),
        Metrics::of(&corrected, &reference),
    );
    let row = |label: &str, m: &Metrics| {
        format!(
            "<td class=\"name\">{label}</td><td>{:.4e}</td><td>{:.4e}</td><td>{:.4e}</td>",
            m.mse[0], m.mse[1], m.mse[2]
        )
    };
    assert!(html.contains(&row("raw", &raw)), "raw row");
    assert!(
        html.contains(&row("calibrated", &corrected)),
        "calibrated row"
    );
    for axis in 0..3 {
        assert!(corrected.mse[axis] < 1e-3 * raw.mse[axis], "axis {axis}");
    }
}

#[test]
fn report_of_a_calibration_alone_and_its_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    session(d);
    ok(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--output",
            "alone.html",
        ],
    );
    let html = std::fs::read_to_string(d.join("alone.html")).unwrap();
    assert!(html.contains("<section id=\"summary\""));
    assert_eq!(html.matches("<svg").count(), 0);

    // A verify file without reference columns and no truth: one line naming the file.
    let out = calflow(
        d,
        &[
            "report",
            "--calibration",
            "c.json",
            "--verify",
            "r.csv",
            "--output",
            "x.html",
        ],
    );
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    let error: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(error.len(), 1, "{stderr}");
    assert!(error[0].contains("r.csv"), "{stderr}");
    assert!(!d.join("x.html").exists());

    let out = calflow(
        d,
        &[
            "report",
            "--calibration",
            "missing.json",
            "--output",
            "x.html",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.starts_with("error: missing.json: cannot read"),
        "{stderr}"
    );
}
