//! Values no stage can run with are refused when the pipeline loads: one line naming the
//! file, the line and the key (or the `--set`), a non-zero exit, and no stage started, so no
//! restart loop ever meets them. Through the real binary.

mod common;

use std::time::{Duration, Instant};

use common::demo::Demo;
use common::*;

/// A small demo; each case changes one line of it.
fn base() -> String {
    Demo::sim(
        r#"scenario = "rail"
        seed = 3
        speed = 0
        rate = 200
        noise = 0.02
        batch = 256"#,
    )
    .rls(
        r#"references = "none"
        model = "quadratic"
        output = "calibration.json""#,
    )
    .text()
}

/// Runs `calflow run` on `text` (with `extra` arguments) and checks the refusal: exit
/// non-zero within seconds, one line on stderr holding every one of `expected`, nothing
/// written.
fn refused(text: &str, extra: &[&str], expected: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = dir.path().join("pipeline.toml");
    std::fs::write(&pipeline, text).unwrap();
    let name = unique_name("bad");
    let mut args = vec![
        "run",
        "pipeline.toml",
        "--name",
        &name,
        "--status-every",
        "0",
    ];
    args.extend(extra);
    let started = Instant::now();
    let out = calflow(dir.path(), &args);
    let elapsed = started.elapsed();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "accepted: {text}");
    assert!(
        elapsed < Duration::from_secs(5),
        "refused only after {elapsed:?} (a restart loop?): {stderr}"
    );
    let lines: Vec<&str> = stderr.lines().collect();
    assert_eq!(lines.len(), 1, "one line, not:\n{stderr}");
    for part in expected {
        assert!(lines[0].contains(part), "`{part}` not in: {}", lines[0]);
    }
    assert!(
        !dir.path().join("calibration.json").exists(),
        "a stage ran: {stderr}"
    );
    assert_clean(&name);
}

/// The line of `base()` (after `replace`) holding `needle`, as `pipeline.toml:N`.
fn at(text: &str, needle: &str) -> String {
    let line = text
        .lines()
        .position(|l| l.contains(needle))
        .unwrap_or_else(|| panic!("no `{needle}`"))
        + 1;
    format!("pipeline.toml:{line}:")
}

fn case(from: &str, to: &str, key: &str) {
    let base = base();
    let text = base.replace(from, to);
    assert_ne!(text, base, "`{from}` is in the demo");
    refused(&text, &[], &[&at(&text, to), &format!("`{key}`")]);
}

#[test]
fn an_unknown_model_is_refused_at_its_line() {
    case(r#"model = "quadratic""#, r#"model = "cubic""#, "model");
}

#[test]
fn rates_out_of_range_are_refused() {
    case("rate = 200", "rate = 0", "rate");
    case("rate = 200", "rate = 1e12", "rate");
    case("rate = 200", "rate = -5", "rate");
}

#[test]
fn speeds_and_batches_out_of_range_are_refused() {
    case("speed = 0", "speed = -1", "speed");
    case("batch = 256", "batch = 0", "batch");
    case("batch = 256", "batch = -5", "batch");
    case("batch = 256", "batch = 1000000000", "batch");
}

#[test]
fn a_negative_seed_or_noise_and_an_unknown_scenario_are_refused() {
    case("seed = 3", "seed = -1", "seed");
    case("noise = 0.02", "noise = -1", "noise");
    case(r#"scenario = "rail""#, r#"scenario = "bogus""#, "scenario");
}

#[test]
fn detector_settings_that_cannot_work_are_refused() {
    let text = base().replace("input = \"source\"\n", "input = \"source\"\nwindow = 0\n");
    refused(&text, &[], &[&at(&text, "window = 0"), "`window`"]);
}

#[test]
fn numbers_that_are_not_finite_are_refused() {
    case("speed = 0", "speed = nan", "speed");
    case("noise = 0.02", "noise = inf", "noise");
    refused(
        &base(),
        &["--set", "source.rate=inf"],
        &["--set source.rate=inf", "`rate`"],
    );
}

#[test]
fn an_output_where_nothing_can_be_written_is_refused_before_any_stage_starts() {
    case(
        r#"output = "calibration.json""#,
        r#"output = "/proc/calflow/calibration.json""#,
        "output",
    );
    case(
        r#"output = "calibration.json""#,
        r#"output = "/proc/calibration.json""#,
        "output",
    );
}

#[test]
fn more_pipeline_readers_of_a_port_than_it_serves_are_refused() {
    let mut text = base();
    for i in 0..8 {
        text.push_str(&format!(
            "\n[stages.rec{i}]\nkind = \"record\"\ninput = \"source\"\npath = \"r{i}.csv\"\n"
        ));
    }
    // The detector and eight recorders: nine readers of source/samples.
    refused(&text, &[], &["more than 8 readers", "source/samples"]);
}

/// A command stage that exits at once never said it was ready, so its ports never existed:
/// the run fails naming it, at once, instead of waiting for ever or losing the stream.
#[test]
fn a_stage_that_exits_before_it_is_ready_ends_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let text = format!(
        "{}\n[stages.quick]\nkind = \"command\"\nexecutable = \"/bin/true\"\ninput = \"source\"\n",
        base()
    );
    std::fs::write(dir.path().join("pipeline.toml"), text).unwrap();
    let name = unique_name("quick");
    let started = Instant::now();
    let out = calflow(
        dir.path(),
        &[
            "run",
            "pipeline.toml",
            "--name",
            &name,
            "--status-every",
            "0",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "{stderr}");
    assert!(started.elapsed() < Duration::from_secs(10), "{stderr}");
    let error = stderr.lines().last().unwrap_or_default();
    assert!(
        error.starts_with("error:")
            && error.contains("`quick`")
            && error.contains("before it was ready"),
        "{stderr}"
    );
    assert_clean(&name);
}

#[test]
fn a_latency_budget_out_of_range_or_not_a_number_is_refused() {
    for bad in [
        "latency_ms = 50",
        "latency_ms = -1",
        "latency_ms = \"soon\"",
    ] {
        let text = base().replace("seed = 3", &format!("seed = 3\n{bad}"));
        refused(&text, &[], &[&at(&text, bad), "`latency_ms`"]);
    }
    refused(
        &base(),
        &["--set", "segment.latency_ms=nan"],
        &["--set segment.latency_ms=nan", "`latency_ms`"],
    );
}
