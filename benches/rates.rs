// Sensor-rate benchmark (`cargo bench --bench rates`): the demo pipeline paced in real time at
// 200 Hz, 1 kHz and 10 kHz, with each stage's CPU, the latency from a sample's due time to a
// tap of the corrected stream, and the calibration; each with calflow's latency budgets (the
// defaults) and with every stage taking and sending each record at once (`latency_ms = 0`,
// the settings before the budgets existed), in the same run. The floor beside them: the
// correction path's shape in raw iceoryx2, a publisher paced like the source (the batches the
// source sends), a relay woken for each that passes it on, and a reader: what the source and
// `correct` cannot do with less on this machine; and a process that only sleeps and wakes at
// the source's pace, what waking alone costs. See `benches/README.md`.
//
// The binary re-executes itself as the floors' processes (`--role floor-pub`, `floor-relay`,
// `floor-sub`, `floor-sleep`); without a role it orchestrates and prints a Markdown table.

mod common;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::Context as _;
use calflow::runtime::port::{public_name, Flavour, Input};
use calflow::runtime::records::Sample;
use common::raw::{iox, raw_node, RawReader, RawWriter};
use common::{arg_value, children_of, cpu_ticks, median, mono, Guard};
use iceoryx2::prelude::*;

/// The real launcher, built by `cargo bench` beside this benchmark.
const CALFLOW: &str = env!("CARGO_BIN_EXE_calflow");
/// The demo's stages, in the order of the table.
const STAGES: [&str; 5] = ["source", "segment", "integrate", "rls", "correct"];
/// Sensor rates, Hz.
const RATES: [f64; 3] = [200.0, 1000.0, 10000.0];
/// The source's default budget: it sends at most one batch per this long.
const SOURCE_BUDGET: f64 = 1e-3;
/// Time after the stages are up before the CPU is measured, s.
const WARMUP: f64 = 2.0;

/// Which latency budgets a run uses.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Budgets {
    /// The stage kinds' defaults.
    Default,
    /// Every stage at once (`latency_ms = 0`): the baseline.
    Immediate,
}

impl Budgets {
    fn label(self) -> &'static str {
        match self {
            Budgets::Default => "budgets",
            Budgets::Immediate => "at once",
        }
    }

    fn sets(self) -> Vec<String> {
        match self {
            Budgets::Default => Vec::new(),
            Budgets::Immediate => STAGES.iter().map(|s| format!("{s}.latency_ms=0")).collect(),
        }
    }
}

/// What one paced run measured.
struct Paced {
    /// Stage → % of one core.
    cpu: BTreeMap<String, f64>,
    /// Due time → tap, µs, of every corrected sample in the window.
    latency: Vec<f64>,
}

impl Paced {
    fn total(&self) -> f64 {
        self.cpu.values().sum()
    }

    fn latency_quantile(&self, q: f64) -> f64 {
        let mut v = self.latency.clone();
        v.sort_by(f64::total_cmp);
        v.get(((v.len() as f64 * q) as usize).min(v.len().saturating_sub(1)))
            .copied()
            .unwrap_or(f64::NAN)
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().collect();
    match arg_value(&args, "--role").as_deref() {
        Some("floor-pub") => role_floor_pub(&args),
        Some("floor-relay") => role_floor_relay(&args),
        Some("floor-sleep") => role_floor_sleep(&args),
        Some("floor-sub") => role_floor_sub(&args),
        Some(other) => anyhow::bail!("unknown role {other}"),
        None => orchestrate(),
    }
}

/// The stage name a stage process was started for, from the spec in its environment.
fn stage_name(pid: i32) -> Option<String> {
    let environ = std::fs::read(format!("/proc/{pid}/environ")).ok()?;
    let spec = environ
        .split(|&b| b == 0)
        .find_map(|v| v.strip_prefix(b"CALFLOW_STAGE_SPEC="))?;
    let spec: serde_json::Value = serde_json::from_slice(spec).ok()?;
    Some(spec.get("name")?.as_str()?.to_string())
}

static RUNS: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);

fn unique_name(what: &str) -> String {
    let n = RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("rates_{what}_{}_{n}", std::process::id())
}

fn demo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/demo.toml")
}

/// Starts the demo in `dir` with `sets`.
fn start_demo(dir: &Path, name: &str, sets: &[String]) -> anyhow::Result<Guard> {
    let log = std::fs::File::create(dir.join(format!("{name}.log")))?;
    let mut command = Command::new(CALFLOW);
    command
        .current_dir(dir)
        .args(["run", demo().to_str().context("path")?, "--name", name])
        .args(["--status-every", "0"]);
    for set in sets {
        command.args(["--set", set]);
    }
    let child = command
        .stdin(Stdio::null())
        .stdout(log.try_clone()?)
        .stderr(log)
        .spawn()
        .context("cannot start calflow")?;
    Ok(Guard(child))
}

/// The demo paced in real time at `rate` for `seconds` after the warm-up.
fn paced(dir: &Path, rate: f64, budgets: Budgets, seconds: f64) -> anyhow::Result<Paced> {
    let name = unique_name("paced");
    let mut sets = vec![
        "source.speed=1".to_string(),
        "source.clock=monotonic".to_string(),
        format!("source.rate={rate}"),
    ];
    sets.extend(budgets.sets());
    let mut launcher = start_demo(dir, &name, &sets)?;
    let node = raw_node()?;
    let service = public_name(&name, "correct", "samples");
    let deadline = Instant::now() + Duration::from_secs(20);
    let tap = loop {
        match Input::<Sample>::open_existing(&node, &service, Flavour::Public) {
            Ok(tap) => break tap,
            Err(_) if Instant::now() < deadline => std::thread::sleep(Duration::from_millis(50)),
            Err(e) => anyhow::bail!("{name}: {e}"),
        }
    };
    let stages: BTreeMap<String, i32> = loop {
        let found: BTreeMap<String, i32> = children_of(launcher.pid())
            .into_iter()
            .filter_map(|pid| Some((stage_name(pid)?, pid)))
            .collect();
        if found.len() == STAGES.len() {
            break found;
        }
        anyhow::ensure!(
            Instant::now() < deadline,
            "{name}: the stages did not start"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut latency = Vec::new();
    let mut take = |keep: bool| -> anyhow::Result<()> {
        tap.listener()
            .timed_wait(|_| {}, Duration::from_millis(50))
            .map_err(iox)?;
        let now = mono();
        tap.drain(|batch, _| {
            if keep {
                latency.extend(batch.iter().map(|s| (now - s.t) * 1e6));
            }
        })?;
        Ok(())
    };
    let warm = mono() + WARMUP;
    while mono() < warm {
        take(false)?;
    }
    let ticks = |pids: &BTreeMap<String, i32>| -> BTreeMap<String, u64> {
        pids.iter()
            .map(|(n, &p)| (n.clone(), cpu_ticks(p)))
            .collect()
    };
    let start = ticks(&stages);
    let t0 = mono();
    while mono() - t0 < seconds {
        take(true)?;
    }
    let end = ticks(&stages);
    let elapsed = mono() - t0;
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    let cpu = end
        .iter()
        .map(|(n, &t1)| {
            let ticks = t1.saturating_sub(start[n]) as f64;
            (n.clone(), 100.0 * ticks / hz / elapsed)
        })
        .collect();
    drop(tap);
    // SAFETY: our child, not yet reaped.
    unsafe { libc::kill(launcher.pid(), libc::SIGINT) };
    launcher.wait_timeout(Duration::from_secs(15));
    Ok(Paced { cpu, latency })
}

/// The calibration file of the demo run at its own speed with `budgets` at `rate`.
fn calibration(dir: &Path, rate: f64, budgets: Budgets) -> anyhow::Result<serde_json::Value> {
    let name = unique_name("calibration");
    let mut sets = vec![format!("source.rate={rate}")];
    sets.extend(budgets.sets());
    let mut launcher = start_demo(dir, &name, &sets)?;
    let status = launcher
        .wait_timeout(Duration::from_secs(300))
        .context("the demo did not end")?;
    anyhow::ensure!(status.success(), "{name}: {status}; see {name}.log");
    let text = std::fs::read_to_string(dir.join(format!("{name}-calibration.json")))?;
    Ok(serde_json::from_str(&text)?)
}

/// Largest difference between the numbers of two calibrations' `T`, `S` and `b`.
fn largest_difference(a: &serde_json::Value, b: &serde_json::Value) -> f64 {
    fn numbers(v: &serde_json::Value, out: &mut Vec<f64>) {
        match v {
            serde_json::Value::Number(n) => out.extend(n.as_f64()),
            serde_json::Value::Array(items) => items.iter().for_each(|i| numbers(i, out)),
            _ => {}
        }
    }
    let mut largest = 0.0f64;
    for key in ["T", "S", "b"] {
        let (mut x, mut y) = (Vec::new(), Vec::new());
        numbers(&a[key], &mut x);
        numbers(&b[key], &mut y);
        if x.len() != y.len() || x.is_empty() {
            return f64::INFINITY;
        }
        for (p, q) in x.iter().zip(&y) {
            largest = largest.max((p - q).abs());
        }
    }
    largest
}

/// The floors at `rate`, % of one core over `seconds`: the correction path in raw iceoryx2
/// (a publisher sending the source's batches at the source's pace, a relay woken for each that
/// sends it on, and a reader; the publisher's and the relay's CPU, the reader standing for
/// the tap), and a process that only sleeps and wakes at that pace.
fn floors(rate: f64, seconds: f64) -> anyhow::Result<(f64, f64)> {
    let first = format!("calflow_bench/{}", unique_name("floor"));
    let second = format!("{first}/relayed");
    let exe = std::env::current_exe()?;
    let spawn = |args: &[&str]| -> anyhow::Result<Guard> {
        Ok(Guard(
            Command::new(&exe)
                .args(args)
                .stdin(Stdio::null())
                .spawn()
                .context("cannot start a floor process")?,
        ))
    };
    let pacing = [
        "--rate".to_string(),
        rate.to_string(),
        "--seconds".to_string(),
        (seconds + WARMUP).to_string(),
    ];
    let paced = |role: &str, service: &[&str]| {
        let mut args = vec!["--role", role];
        args.extend(service);
        args.extend(pacing.iter().map(String::as_str));
        spawn(&args)
    };
    let mut sub = spawn(&["--role", "floor-sub", "--service", &second])?;
    let mut relay = spawn(&[
        "--role",
        "floor-relay",
        "--input",
        &first,
        "--output",
        &second,
    ])?;
    let mut publisher = paced("floor-pub", &["--service", &first])?;
    let mut sleeper = paced("floor-sleep", &[])?;
    std::thread::sleep(Duration::from_secs_f64(WARMUP));
    let chain = [publisher.pid(), relay.pid()];
    let ticks = |pids: &[i32]| -> u64 { pids.iter().map(|&p| cpu_ticks(p)).sum() };
    let start = (ticks(&chain), ticks(&[sleeper.pid()]));
    let t0 = mono();
    std::thread::sleep(Duration::from_secs_f64(seconds * 0.9));
    let end = (ticks(&chain), ticks(&[sleeper.pid()]));
    let elapsed = mono() - t0;
    for process in [&mut publisher, &mut sleeper] {
        process.wait_timeout(Duration::from_secs_f64(seconds + 10.0));
    }
    relay.wait_timeout(Duration::from_secs(10));
    sub.wait_timeout(Duration::from_secs(10));
    // SAFETY: sysconf has no preconditions.
    let hz = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    let percent = |from: u64, to: u64| 100.0 * to.saturating_sub(from) as f64 / hz / elapsed;
    Ok((percent(start.0, end.0), percent(start.1, end.1)))
}

/// Sleeps to the deadlines of the source's sends at `--rate` for `--seconds`, to absolute
/// deadlines on the monotonic clock, and calls `send(first seq, samples, due)` at each.
fn paced_sends(
    args: &[String],
    mut send: impl FnMut(u64, usize, f64) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let rate: f64 = arg_value(args, "--rate").context("--rate")?.parse()?;
    let seconds: f64 = arg_value(args, "--seconds").context("--seconds")?.parse()?;
    let per_send = (rate * SOURCE_BUDGET).ceil().max(1.0) as usize;
    let period = per_send as f64 / rate;
    let start = mono();
    let mut k = 0u64;
    while mono() - start < seconds {
        let due = start + (k + 1) as f64 * period;
        let request = libc::timespec {
            tv_sec: due.trunc() as libc::time_t,
            tv_nsec: (due.fract() * 1e9) as libc::c_long,
        };
        // SAFETY: a valid timespec; an absolute deadline on the monotonic clock.
        unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &request,
                std::ptr::null_mut(),
            )
        };
        send(k * per_send as u64, per_send, due)?;
        k += 1;
    }
    Ok(())
}

/// `--role floor-pub --service S`: the source's batches at its pace (see [`paced_sends`]).
fn role_floor_pub(args: &[String]) -> anyhow::Result<()> {
    let service = arg_value(args, "--service").context("--service")?;
    let node = raw_node()?;
    let writer = RawWriter::open(&node, &service)?;
    writer.wait_for_reader(&node)?;
    paced_sends(args, |seq, len, due| {
        writer.send_with(len, |i| Sample {
            seq: seq + i as u64,
            t: due,
            ..Sample::default()
        })
    })?;
    writer.finish(&node);
    Ok(())
}

/// `--role floor-sleep`: the same pace, and nothing else.
fn role_floor_sleep(args: &[String]) -> anyhow::Result<()> {
    paced_sends(args, |_, _, _| Ok(()))
}

/// Waits on `reader` and hands each batch to `each` until the end of stream.
fn follow(
    reader: &RawReader,
    mut each: impl FnMut(&[Sample]) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    let waitset = WaitSetBuilder::new()
        .create::<ipc::Service>()
        .map_err(iox)?;
    let _guard = waitset.attach_notification(&reader.listener).map_err(iox)?;
    let mut ended = false;
    while !ended {
        waitset
            .wait_and_process_once_with_timeout(
                |_| CallbackProgression::Stop,
                Duration::from_secs(1),
            )
            .map_err(iox)?;
        ended = reader.drain(&mut each)?;
    }
    Ok(())
}

/// `--role floor-relay --input A --output B`: woken by each batch on A, sends it on to B.
/// Subscribes to A only once its own reader is there, so the publisher starts on a whole
/// chain.
fn role_floor_relay(args: &[String]) -> anyhow::Result<()> {
    let input = arg_value(args, "--input").context("--input")?;
    let output = arg_value(args, "--output").context("--output")?;
    let node = raw_node()?;
    let writer = RawWriter::open(&node, &output)?;
    writer.wait_for_reader(&node)?;
    let reader = RawReader::open(&node, &input)?;
    follow(&reader, |batch| writer.send_with(batch.len(), |i| batch[i]))?;
    writer.finish(&node);
    Ok(())
}

/// `--role floor-sub`: woken by each batch, drains it, until the end of stream.
fn role_floor_sub(args: &[String]) -> anyhow::Result<()> {
    let service = arg_value(args, "--service").context("--service")?;
    let node = raw_node()?;
    let reader = RawReader::open(&node, &service)?;
    follow(&reader, |_| Ok(()))
}

fn orchestrate() -> anyhow::Result<()> {
    let quick = std::env::var_os("CALFLOW_BENCH_QUICK").is_some();
    let seconds = if quick { 4.0 } else { 20.0 };
    let started = Instant::now();
    let dir = tempfile::tempdir()?;
    let mut rows = Vec::new();
    for rate in RATES {
        let (floor, sleep) = floors(rate, seconds)?;
        let with = paced(dir.path(), rate, Budgets::Default, seconds)?;
        let without = paced(dir.path(), rate, Budgets::Immediate, seconds)?;
        rows.push(Row {
            rate,
            floor,
            sleep,
            with,
            without,
        });
    }
    let mut differences = Vec::new();
    for rate in [200.0, 1000.0] {
        let with = calibration(dir.path(), rate, Budgets::Default)?;
        let without = calibration(dir.path(), rate, Budgets::Immediate)?;
        differences.push((rate, largest_difference(&with, &without)));
    }
    report(&rows, &differences, seconds, started.elapsed());
    Ok(())
}

/// What one rate measured.
struct Row {
    rate: f64,
    /// The correction path in raw iceoryx2, and a process that only sleeps at its pace (%).
    floor: f64,
    sleep: f64,
    with: Paced,
    without: Paced,
}

fn report(rows: &[Row], differences: &[(f64, f64)], seconds: f64, elapsed: Duration) {
    println!(
        "\nThe demo paced in real time, {seconds} s per run after a {WARMUP} s warm-up ({:.0} s in all). CPU in % of one core.\n",
        elapsed.as_secs_f64()
    );
    print!("| rate | budgets |");
    for stage in STAGES {
        print!(" {stage} |");
    }
    println!(
        " pipeline | floor | sleep only | pipeline ÷ floor | latency p50, µs | p99, µs | goal |"
    );
    print!("|---|---|");
    for _ in STAGES {
        print!("---|");
    }
    println!("---|---|---|---|---|---|---|");
    for row in rows {
        let (with, without) = (&row.with, &row.without);
        for (budgets, paced) in [(Budgets::Default, with), (Budgets::Immediate, without)] {
            print!("| {} Hz | {} |", row.rate, budgets.label());
            for stage in STAGES {
                print!(
                    " {:.2} |",
                    paced.cpu.get(stage).copied().unwrap_or(f64::NAN)
                );
            }
            let met = |ok: bool| if ok { "met" } else { "**not met**" };
            let goal = match (budgets, row.rate as u32) {
                (Budgets::Default, 1000) => format!(
                    "≤ 3 %: {}; p50 no worse than at once: {}",
                    met(with.total() <= 3.0),
                    met(with.latency_quantile(0.5) <= without.latency_quantile(0.5))
                ),
                (Budgets::Default, 10000) => format!("≤ 10 %: {}", met(with.total() <= 10.0)),
                _ => String::new(),
            };
            println!(
                " {:.2} | {:.2} | {:.2} | {:.2} | {:.0} | {:.0} | {goal} |",
                paced.total(),
                row.floor,
                row.sleep,
                paced.total() / row.floor,
                paced.latency_quantile(0.5),
                paced.latency_quantile(0.99),
            );
        }
    }
    println!();
    for (rate, difference) in differences {
        println!(
            "Calibration at {rate} Hz (the demo's own speed), budgets against at once: largest difference in T, S, b {difference:.1e} (goal ≤ 1e-9: {}).",
            if *difference <= 1e-9 { "met" } else { "**not met**" }
        );
    }
    let mut totals: Vec<f64> = rows
        .iter()
        .map(|r| r.with.total() / r.without.total())
        .collect();
    println!(
        "Median over the rates of pipeline CPU with budgets ÷ at once: {:.2}.",
        median(&mut totals)
    );
}
