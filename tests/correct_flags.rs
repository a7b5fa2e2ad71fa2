//! The `correct` stage flags CORRECTED only what a calibration changed: before the estimator's
//! first equation the samples pass through as they came, unflagged.

mod common;

use std::time::Duration;

use calflow::runtime::records::flags;
use common::demo::Demo;
use common::*;

#[test]
fn samples_before_the_first_estimate_are_not_flagged_corrected() {
    let dir = tempfile::tempdir().unwrap();
    let dir = dir.path();
    let pipeline = dir.join("flags.toml");
    Demo::sim(
        r#"seed = 2
        speed = 20
        references = "refs.toml""#,
    )
    .name("flags")
    .rls(r#"references = "refs.toml""#)
    .corrected()
    .record("raw", "source", "raw.csv")
    .record("corrected", "correct", "corrected.csv")
    .write(&pipeline);
    let name = unique_name("flags");
    let mut run = Running::start(dir, &pipeline, &name, &[]);
    let status = run.wait_timeout(Duration::from_secs(60)).expect("ends");
    let log = run.stderr();
    assert!(status.success(), "{log}");
    let raw = read_recording(&dir.join("raw.csv"));
    let corrected = read_recording(&dir.join("corrected.csv"));
    assert_eq!(raw.len(), corrected.len());
    // No equation before the first motion ends (6 s in, the rests wait for its reference).
    let early: Vec<_> = raw
        .iter()
        .zip(&corrected)
        .filter(|(r, _)| r[0] < 5.0)
        .collect();
    assert!(early.len() > 900, "{}", early.len());
    for (r, c) in &early {
        assert_eq!(c[6] as u32 & flags::CORRECTED, 0, "t = {}: {c:?}", c[0]);
        assert_eq!(&r[1..4], &c[1..4], "unchanged at t = {}", c[0]);
    }
    let last = corrected.last().unwrap();
    let flagged = corrected
        .iter()
        .filter(|c| c[6] as u32 & flags::CORRECTED != 0)
        .count();
    assert!(
        flagged > 0,
        "the estimate is applied once there is one: {last:?}"
    );
    for (r, c) in raw.iter().zip(&corrected) {
        if c[6] as u32 & flags::CORRECTED != 0 {
            assert_ne!(
                &r[1..4],
                &c[1..4],
                "a flagged sample was changed, t = {}",
                c[0]
            );
        }
    }
    assert_clean(&name);
}
