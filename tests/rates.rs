//! Latency budgets (`latency_ms`) through the real binary: a source faster than its budget is
//! sent in batches and a slower one sample by sample; a stage with a budget takes what came
//! meanwhile in one wake (seen as the batches it sends on); and the budgets change nothing in
//! the calibration. The CPU they save is measured in `benches/rates.rs`, not here.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use calflow::runtime::port::{public_name, Flavour, Input};
use calflow::runtime::records::Sample;
use common::*;
use iceoryx2::prelude::*;

/// Records per batch on `stage`'s public `samples` stream of a running pipeline, over
/// `seconds` once records flow.
fn records_per_batch(name: &str, stage: &str, seconds: f64) -> f64 {
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let service = public_name(name, stage, "samples");
    let mut tap = None;
    assert!(
        eventually(Duration::from_secs(20), || {
            tap = Input::<Sample>::open_existing(&node, &service, Flavour::Public).ok();
            tap.is_some()
        }),
        "no stream {service}"
    );
    let tap = tap.unwrap();
    let (mut records, mut batches) = (0u64, 0u64);
    let mut started: Option<Instant> = None;
    while started.is_none_or(|t| t.elapsed().as_secs_f64() < seconds) {
        let _ = tap.listener().timed_wait(|_| {}, Duration::from_millis(20));
        tap.drain(|batch, _| {
            if started.is_some() {
                records += batch.len() as u64;
                batches += 1;
            }
        })
        .unwrap();
        if started.is_none() && tap.counters().records > 0 {
            started = Some(Instant::now());
        }
    }
    assert!(batches > 0, "nothing on {service}");
    records as f64 / batches as f64
}

/// Records per batch leaving `stage` of a simulated sensor at `rate` Hz in real time read by
/// the detector, with `source` and `segment` lines added to their tables.
fn batching(rate: u32, source: &str, segment: &str, stage: &str) -> f64 {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = dir.path().join("pipeline.toml");
    std::fs::write(
        &pipeline,
        format!(
            "[stages.source]\nkind = \"sim\"\nspeed = 1\nrate = {rate}\n{source}\n\
             [stages.segment]\nkind = \"segment\"\ninput = \"source\"\n{segment}\n"
        ),
    )
    .unwrap();
    let name = unique_name("rates");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    let per_batch = records_per_batch(&name, stage, 1.5);
    run.signal(libc::SIGINT);
    assert!(run.wait_timeout(Duration::from_secs(15)).is_some());
    assert_clean(&name);
    per_batch
}

#[test]
fn a_sensor_faster_than_the_source_budget_is_sent_in_batches_a_slower_one_as_it_comes() {
    // 10 kHz under the source's default budget of 1 ms: about ten samples a batch.
    let budget = batching(10_000, "", "", "source");
    let at_once = batching(10_000, "latency_ms = 0", "", "source");
    assert!(budget >= 5.0, "{budget:.1} samples a batch at 10 kHz");
    assert!(
        at_once < budget / 2.0,
        "at once {at_once:.1} samples a batch, with the budget {budget:.1}"
    );
    // 200 Hz is slower than the budget: no sample waits for another.
    let slow = batching(200, "", "", "source");
    assert!(slow < 1.05, "{slow:.2} samples a batch at 200 Hz");
}

#[test]
fn a_stage_with_a_budget_takes_what_came_meanwhile_in_one_wake() {
    // The detector's default budget is 10 ms: at 1 kHz it wakes for about ten samples, and
    // sends them on in one batch.
    let budget = batching(1000, "", "", "segment");
    assert!(budget >= 5.0, "{budget:.1} samples a batch");
    let at_once = batching(1000, "", "latency_ms = 0", "segment");
    assert!(at_once < 2.0, "at once: {at_once:.1} samples a batch");
}

#[test]
fn the_calibration_does_not_depend_on_the_budgets() {
    let demo = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/demo.toml");
    let calibration = |sets: &[&str]| {
        let dir = tempfile::tempdir().unwrap();
        let name = unique_name("budgets");
        let mut args = vec!["run", demo.to_str().unwrap(), "--name", &name];
        args.extend(["--status-every", "0"]);
        for set in sets {
            args.extend(["--set", set]);
        }
        let out = calflow(dir.path(), &args);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert_clean(&name);
        parameters(&dir.path().join(format!("{name}-calibration.json")))
    };
    let with = calibration(&[]);
    let without = calibration(&[
        "source.latency_ms=0",
        "segment.latency_ms=0",
        "integrate.latency_ms=0",
        "rls.latency_ms=0",
        "correct.latency_ms=0",
    ]);
    assert!(!with.is_empty());
    assert_eq!(with, without, "the budgets changed the calibration");
}

/// With `clock = "monotonic"` a sample carries the host's monotonic clock when it is due, and
/// a source restarted mid-run goes on at once in real time (its clock not shifted by how long
/// the run had lasted).
#[test]
fn a_monotonic_source_restarted_goes_on_in_real_time() {
    let dir = tempfile::tempdir().unwrap();
    let pipeline = dir.path().join("pipeline.toml");
    std::fs::write(
        &pipeline,
        "[stages.source]\nkind = \"sim\"\nspeed = 1\nrate = 200\nclock = \"monotonic\"\n\
         [stages.segment]\nkind = \"segment\"\ninput = \"source\"\n",
    )
    .unwrap();
    let name = unique_name("monotonic");
    let mut run = Running::start(dir.path(), &pipeline, &name, &[]);
    let node = NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let service = public_name(&name, "source", "samples");
    // Late by more than this, a sample is not on the monotonic clock of its due time.
    let late = 0.5;
    let on_time = |seconds: f64| {
        let mut tap = None;
        assert!(eventually(Duration::from_secs(20), || {
            tap = Input::<Sample>::open_existing(&node, &service, Flavour::Public).ok();
            tap.is_some()
        }));
        let tap = tap.unwrap();
        let (mut received, mut off) = (0, 0);
        let start = Instant::now();
        while start.elapsed().as_secs_f64() < seconds {
            let _ = tap.listener().timed_wait(|_| {}, Duration::from_millis(20));
            let now = calflow::stages::source::monotonic_seconds();
            tap.drain(|batch, _| {
                received += batch.len();
                off += batch.iter().filter(|s| (now - s.t).abs() > late).count();
            })
            .unwrap();
        }
        (received, off)
    };
    let (before, off) = on_time(6.0);
    assert!(
        before > 600 && off == 0,
        "{before} samples, {off} off the clock"
    );
    let launcher = run.pid();
    let source = stage_pid(launcher, "source").expect("the source runs");
    unsafe { libc::kill(source, libc::SIGTERM) };
    let restarted = Instant::now();
    assert!(eventually(Duration::from_secs(10), || stage_pid(
        launcher, "source"
    )
    .is_some_and(|pid| pid != source)));
    // Its first samples come as soon as it runs again, not after the six seconds and more
    // the run had lasted.
    let (after, off) = on_time(4.0);
    assert!(
        after > 200 && off == 0,
        "in the 4 s after the restart ({:.1} s after the kill): {after} samples, {off} off the clock",
        restarted.elapsed().as_secs_f64()
    );
    drop(node);
    run.signal(libc::SIGINT);
    assert!(run.wait_timeout(Duration::from_secs(15)).is_some());
    assert_clean(&name);
}
