//! A short soak: `scripts/soak.sh` runs the demo's pipeline at 1 kHz in real time for 20 s and
//! samples every stage's memory and CPU once a second; no stage may grow or spin.

mod common;

use std::collections::BTreeMap;
use std::os::unix::process::CommandExt;
use std::process::{Command, Stdio};
use std::time::Duration;

use common::*;

const SECONDS: u32 = 20;

/// Growth of anonymous memory (heap and stacks, where a leak would be) allowed between the
/// mean of the first and of the last third of the samples. The two means are about 13 s
/// apart: a stage that kept one 80-byte record per sample would grow ~1 MiB in that time, a
/// batch or a chunk per send far more. What is seen without a leak is the heap warming up
/// (the integrator's buffer doubling up to the longest slide, the estimator's first
/// equations): at most ~300 KiB, in steps. The whole RSS is not judged: it also counts the
/// executable's pages, read in as new code first runs (~300 KiB at the estimator's first
/// solve), and with them the integrator's warm-up came within a few KiB of this bound.
const MAX_GROWTH_KIB: f64 = 512.0;

/// Mean CPU of one stage over the run, % of a core. Every stage does microseconds of work per
/// sample and sleeps in between (under 10 % here, on 2 shared cores); a stage that polls
/// instead of blocking takes a whole core.
const MAX_CPU_PCT: f64 = 25.0;

/// One row of the script's table: time_s, stage, pid, rss_kib, anon_kib, cpu_pct.
struct Row {
    stage: String,
    anon_kib: f64,
    cpu_pct: f64,
}

fn parse(table: &str) -> Vec<Row> {
    table
        .lines()
        .filter_map(|line| {
            let f: Vec<&str> = line.split('\t').collect();
            let number = |i: usize| f.get(i)?.parse::<f64>().ok();
            Some(Row {
                stage: f.get(1)?.to_string(),
                anon_kib: number(4)?,
                cpu_pct: number(5)?,
            })
        })
        .collect()
}

fn mean(values: &[f64]) -> f64 {
    values.iter().sum::<f64>() / values.len() as f64
}

/// Runs `command` in its own process group; SIGTERM to the whole group (the script, its
/// launcher, the stages) if it outlives `limit`. Returns the exit code and stdout, stderr.
fn run_bounded(command: &mut Command, limit: Duration) -> (Option<i32>, String, String) {
    use std::io::Read;
    let mut child = command
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .process_group(0)
        .spawn()
        .expect("run scripts/soak.sh");
    let read = |mut pipe: Box<dyn Read + Send>| {
        std::thread::spawn(move || {
            let mut text = String::new();
            let _ = pipe.read_to_string(&mut text);
            text
        })
    };
    let stdout = read(Box::new(child.stdout.take().unwrap()));
    let stderr = read(Box::new(child.stderr.take().unwrap()));
    let pid = child.id() as i32;
    if !eventually(limit, || matches!(child.try_wait(), Ok(Some(_)))) {
        unsafe { libc::kill(-pid, libc::SIGTERM) };
    }
    let status = child.wait().unwrap();
    (
        status.code(),
        stdout.join().unwrap(),
        stderr.join().unwrap(),
    )
}

#[test]
fn a_short_soak_is_flat_in_memory_and_cpu() {
    let name = unique_name("soak");
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/scripts/soak.sh");
    let (code, stdout, stderr) = run_bounded(
        Command::new(script)
            .args([&SECONDS.to_string(), "1", &name])
            .env("CALFLOW", CALFLOW),
        Duration::from_secs(SECONDS as u64 + 20),
    );
    // 0 flat, 1 growing by the script's own looser verdict (10 % or 2 MiB), 2 run failed.
    assert_eq!(code, Some(0), "soak.sh: {stdout}\n{stderr}");
    assert_clean(&name);

    let mut stages: BTreeMap<String, Vec<Row>> = BTreeMap::new();
    for row in parse(&stdout) {
        stages.entry(row.stage.clone()).or_default().push(row);
    }
    let names: Vec<&str> = stages.keys().map(String::as_str).collect();
    assert_eq!(
        names,
        ["correct", "integrate", "rls", "segment", "source"],
        "every stage sampled: {stdout}"
    );
    for (stage, rows) in &stages {
        assert!(rows.len() >= 15, "{stage}: only {} samples", rows.len());
        // The first sample is taken as the stage starts, before its writer has allocated its
        // replay ring (4 MiB, once): growth is judged from the second on.
        let anon: Vec<f64> = rows[1..].iter().map(|r| r.anon_kib).collect();
        let third = anon.len() / 3;
        let growth = mean(&anon[anon.len() - third..]) - mean(&anon[..third]);
        assert!(
            growth < MAX_GROWTH_KIB,
            "{stage}'s anonymous memory grew {growth:.0} KiB: {anon:?}"
        );
        // The first sample has no earlier one to take the CPU time from.
        let cpu: Vec<f64> = rows[1..].iter().map(|r| r.cpu_pct).collect();
        assert!(
            mean(&cpu) < MAX_CPU_PCT,
            "{stage} used {:.1} % of a core: {cpu:?}",
            mean(&cpu)
        );
    }
}
