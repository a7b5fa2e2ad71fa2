//! A pipeline split across hosts: each host a launcher in its own iceoryx2 domain on this
//! machine, so that nothing passes between them but Zenoh on loopback.

mod common;
#[path = "support/link.rs"]
mod link;

use std::path::{Path, PathBuf};
use std::time::Duration;

use calflow::io::calibration_file::CalibrationFile;
use calflow::pipeline::BRIDGE;
use common::*;

const MANIFEST: &str = env!("CARGO_MANIFEST_DIR");

/// A loopback port nothing listens on now.
fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// `pipelines/split.toml` with its hosts meeting on `port`, written into `dir`; with
/// `desk_listens`, the desk listens too, for taps on other machines.
fn split_pipeline(dir: &Path, port: u16, desk_listens: Option<u16>) -> PathBuf {
    let text = std::fs::read_to_string(Path::new(MANIFEST).join("pipelines/split.toml")).unwrap();
    assert!(text.contains("connect = [\"tcp/127.0.0.1:7447\"]"));
    let mut text = text.replace("127.0.0.1:7447", &format!("127.0.0.1:{port}"));
    if let Some(tap_port) = desk_listens {
        let desk = format!("connect = [\"tcp/127.0.0.1:{port}\"]");
        let listen = format!("{desk}\nlisten = [\"tcp/127.0.0.1:{tap_port}\"]");
        text = text.replace(&desk, &listen);
    }
    let path = dir.join("split.toml");
    std::fs::write(&path, text).unwrap();
    path
}

/// What a domain left in shared memory, less iceoryx2's one machine-wide file of the domain
/// (`..._global_mgmt`, made by its first node and kept, as the default domain's is), which
/// is removed here once every process of the domain has gone.
fn left_in(domain: &str) -> Vec<String> {
    let prefix = format!("iox2_{domain}_");
    let mut left = Vec::new();
    for entry in std::fs::read_dir("/dev/shm")
        .unwrap()
        .filter_map(|e| e.ok())
    {
        let name = entry.file_name().to_string_lossy().to_string();
        if !name.starts_with(&prefix) {
            continue;
        }
        if name.ends_with("global_mgmt") {
            let _ = std::fs::remove_file(entry.path());
        } else {
            left.push(name);
        }
    }
    left
}

/// A split run of `pipelines/split.toml` in a scratch directory, each host in a domain of its
/// own, with the references of the simulated session written on the desk (files do not cross
/// between hosts), as the operator there would have written them.
struct Split {
    dir: tempfile::TempDir,
    pipeline: PathBuf,
    name: String,
    seed: u32,
    speed: u32,
}

impl Split {
    fn new(tag: &str, seed: u32, speed: u32, desk_listens: Option<u16>) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let pipeline = split_pipeline(dir.path(), free_port(), desk_listens);
        let seed_arg = seed.to_string();
        let out = calflow(
            dir.path(),
            &[
                "sim",
                "rail",
                "--seed",
                &seed_arg,
                "--out",
                "session.csv",
                "--refs",
                "split-references.toml",
            ],
        );
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        Self {
            dir,
            pipeline,
            name: unique_name(tag),
            seed,
            speed,
        }
    }

    fn path(&self) -> &Path {
        self.dir.path()
    }

    /// The desk reaches the sensor through `link` instead of directly.
    fn through(&self, link: &link::Link) {
        let text = std::fs::read_to_string(&self.pipeline).unwrap();
        let connect = text
            .lines()
            .find(|l| l.starts_with("connect = "))
            .expect("the desk connects")
            .to_string();
        let relayed = format!("connect = [\"tcp/127.0.0.1:{}\"]", link.port);
        std::fs::write(&self.pipeline, text.replace(&connect, &relayed)).unwrap();
    }

    /// The port the sensor listens on.
    fn sensor_port(&self) -> u16 {
        let text = std::fs::read_to_string(&self.pipeline).unwrap();
        let listen = text.lines().find(|l| l.starts_with("listen = ")).unwrap();
        let port = listen.rsplit(':').next().unwrap().trim_end_matches("\"]");
        port.parse().unwrap()
    }

    fn domain(&self, host: &str) -> String {
        format!("{}_{host}", self.name)
    }

    /// `calflow run split.toml --host HOST` in its domain.
    fn start(&self, host: &str) -> Running {
        let (domain, speed, seed) = (
            self.domain(host),
            format!("source.speed={}", self.speed),
            format!("source.seed={}", self.seed),
        );
        let extra = [
            "--host", host, "--domain", &domain, "--set", &speed, "--set", &seed,
        ];
        Running::start(self.path(), &self.pipeline, &self.name, &extra)
    }

    /// The same session on one host.
    fn one_host(&self) -> CalibrationFile {
        one_host(self.path(), self.seed)
    }

    fn calibration(&self, desk_log: &str) -> CalibrationFile {
        CalibrationFile::load(&self.path().join(format!("{}-calibration.json", self.name)))
            .unwrap_or_else(|e| panic!("{e}\ndesk: {desk_log}"))
    }

    /// Waits for a host's run to end well; its log.
    fn ends_well(run: &mut Running, what: &str, limit: u64) -> String {
        let status = run
            .wait_timeout(Duration::from_secs(limit))
            .unwrap_or_else(|| panic!("the {what} ends"));
        let log = run.stderr();
        assert!(status.success(), "{what}: {log}");
        log
    }

    /// The desk's calibration is `one_host`'s (largest difference ≤ 1e-6); `what` the run.
    fn assert_one_host(&self, one_host: &CalibrationFile, what: &str, desk: &str, sensor: &str) {
        let difference = largest_difference(&self.calibration(desk), one_host);
        assert!(
            difference <= 1e-6,
            "{what} vs one host: {difference:e}\ndesk: {desk}\nsensor: {sensor}"
        );
    }

    /// Nothing left in either host's domain, nor in the default one.
    fn assert_clean(&self) {
        for host in ["sensor", "desk"] {
            let domain = self.domain(host);
            assert_eq!(left_in(&domain), Vec::<String>::new(), "{domain}");
        }
        assert_clean(&self.name);
    }
}

/// The simulated session of `seed` on one host: the demo, as fast as it goes, in `dir`.
fn one_host(dir: &Path, seed: u32) -> CalibrationFile {
    let single = unique_name("single");
    let seed = format!("source.seed={seed}");
    let mut run = Running::start(
        dir,
        &Path::new(MANIFEST).join("pipelines/demo.toml"),
        &single,
        &["--set", "source.speed=0", "--set", &seed],
    );
    let status = run
        .wait_timeout(Duration::from_secs(60))
        .expect("the demo ends");
    assert!(status.success(), "{}", run.stderr());
    CalibrationFile::load(&dir.join(format!("{single}-calibration.json"))).unwrap()
}

/// kill -9 of a host's launcher (`what`); returns once its stages have died with it.
fn kill_launcher(run: &mut Running, what: &str) {
    let stages = children_of(run.pid());
    assert!(!stages.is_empty(), "the {what}'s stages run");
    run.signal(libc::SIGKILL);
    assert!(run.wait_timeout(Duration::from_secs(5)).is_some());
    assert!(
        eventually(Duration::from_secs(10), || stages
            .iter()
            .all(|&p| !alive(p))),
        "the {what}'s stages die with their launcher"
    );
}

fn largest_difference(a: &CalibrationFile, b: &CalibrationFile) -> f64 {
    let mut d: f64 = 0.0;
    for i in 0..3 {
        d = d.max((a.b[i] - b.b[i]).abs());
        for j in 0..3 {
            d = d.max((a.t[i][j] - b.t[i][j]).abs());
            d = d.max((a.s[i][j] - b.s[i][j]).abs());
        }
    }
    d
}

#[test]
fn the_demo_split_over_zenoh_calibrates_as_on_one_host() {
    let split = Split::new("split", 7, 0, None);
    let one_host = split.one_host();
    let mut sensor = split.start("sensor");
    let mut desk = split.start("desk");
    let desk_log = Split::ends_well(&mut desk, "desk", 90);
    let sensor_log = Split::ends_well(&mut sensor, "sensor", 20);
    split.assert_one_host(&one_host, "split", &desk_log, &sensor_log);
    split.assert_clean();
}

/// A third process, outside both hosts' domains, taps the desk's corrected stream over Zenoh.
#[test]
fn a_tap_on_another_machine_prints_the_corrected_stream() {
    let tap_port = free_port();
    // In real time (the session takes ~5 s): the tap joins while it flows.
    let split = Split::new("remote", 3, 20, Some(tap_port));
    let mut sensor = split.start("sensor");
    let mut desk = split.start("desk");
    let endpoint = format!("tcp/127.0.0.1:{tap_port}");
    let out = calflow(
        split.path(),
        &[
            "tap",
            "--zenoh",
            &endpoint,
            "--pipeline",
            &split.name,
            "correct",
            "--count",
            "50",
            "--timeout",
            "20",
        ],
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "tap: {stderr}");
    let text = String::from_utf8_lossy(&out.stdout);
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), 51, "a header and 50 records: {text}");
    assert!(lines[0].starts_with("t,ax,ay,az,"), "{}", lines[0]);
    let seq_column = lines[0].split(',').position(|c| c == "seq").unwrap();
    let seqs: Vec<u64> = lines[1..]
        .iter()
        .map(|l| l.split(',').nth(seq_column).unwrap().parse().unwrap())
        .collect();
    assert!(seqs.windows(2).all(|w| w[1] > w[0]), "in order: {seqs:?}");
    // Quiet: no Zenoh chatter on the tap's stderr.
    assert!(stderr.trim().is_empty(), "{stderr}");
    Split::ends_well(&mut desk, "desk", 60);
    Split::ends_well(&mut sensor, "sensor", 20);
    split.assert_clean();
}

/// kill -9 of the sensor's launcher mid-run, then the sensor started again: the desk keeps
/// running, says that the sensor's stream started again, and ends with the calibration of
/// the whole session (the simulator, given the same seed, sends the same records again, and
/// the desk takes them from where it had stopped).
#[test]
fn a_sensor_killed_and_started_again_leaves_the_desk_running_to_the_end() {
    let split = Split::new("restart", 4, 20, None);
    let one_host = split.one_host();
    let mut sensor = split.start("sensor");
    let mut desk = split.start("desk");
    // Mid-run: the session takes ~5 s at this speed.
    std::thread::sleep(Duration::from_secs(2));
    kill_launcher(&mut sensor, "sensor");
    assert!(
        desk.child.try_wait().unwrap().is_none(),
        "the desk keeps running"
    );

    let mut sensor = split.start("sensor");
    let desk_log = Split::ends_well(&mut desk, "desk", 60);
    Split::ends_well(&mut sensor, "sensor", 20);
    assert!(
        desk_log.contains("the other host's stream started again (its run restarted"),
        "the desk says the sensor started again: {desk_log}"
    );
    // The simulator sends the same stream again: the desk carries on without a gap.
    assert!(
        desk_log.contains("the same as this host had"),
        "the desk finds the restarted stream the same: {desk_log}"
    );
    split.assert_one_host(&one_host, "split", &desk_log, "");
    split.assert_clean();
}

/// Each host's `calflow list` shows its links to the other, waiting until the other comes,
/// then up; `calflow list --zenoh` from a third process shows the hosts, their stages and
/// links.
#[test]
fn the_links_between_hosts_are_listed_here_and_from_another_machine() {
    let tap_port = free_port();
    let split = Split::new("links", 5, 20, Some(tap_port));
    let list = |host: &str| {
        let domain = split.domain(host);
        let out = calflow(
            split.path(),
            &["--domain", &domain, "list", "--pipeline", &split.name],
        );
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).to_string()
    };
    let link_of = |listing: &str| {
        listing
            .lines()
            .find(|l| l.trim_start().starts_with("source/samples"))
            .map(|l| l.split_whitespace().collect::<Vec<_>>().join(" "))
    };
    let mut desk = split.start("desk");
    let mut seen = String::new();
    assert!(
        eventually(Duration::from_secs(20), || {
            seen = list("desk");
            link_of(&seen).is_some_and(|l| l.starts_with("source/samples from sensor waiting"))
        }),
        "the desk's link waits for the sensor: {seen}"
    );
    let mut sensor = split.start("sensor");
    assert!(
        eventually(Duration::from_secs(20), || {
            seen = list("desk");
            link_of(&seen).is_some_and(|l| l.starts_with("source/samples from sensor up"))
        }),
        "the desk's link is up: {seen}"
    );
    assert!(
        eventually(Duration::from_secs(10), || {
            seen = list("sensor");
            link_of(&seen).is_some_and(|l| l.starts_with("source/samples to desk up"))
        }),
        "the sensor's link is up: {seen}"
    );

    let endpoint = format!("tcp/127.0.0.1:{tap_port}");
    let out = calflow(
        split.path(),
        &["list", "--zenoh", &endpoint, "--pipeline", &split.name],
    );
    let remote = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let header = format!(
        "pipeline {}, host desk (launcher pid {})",
        split.name,
        desk.pid()
    );
    assert!(remote.contains(&header), "{remote}");
    assert!(
        remote.lines().any(|l| l.trim_start().starts_with("rls ")),
        "the desk's stages: {remote}"
    );
    assert!(
        link_of(&remote).is_some_and(|l| l.starts_with("source/samples from sensor")),
        "{remote}"
    );
    Split::ends_well(&mut desk, "desk", 60);
    Split::ends_well(&mut sensor, "sensor", 20);
    split.assert_clean();
}

/// A station (`pipelines/station.toml`): four simulated sensors, each rail a host in its own
/// domain, report to one desk, whose four estimators each give their sensor's one-host
/// calibration and whose status view shows the four estimates side by side.
#[test]
fn a_station_of_four_sensors_reports_to_one_desk() {
    let dir = tempfile::tempdir().unwrap();
    let text = std::fs::read_to_string(Path::new(MANIFEST).join("pipelines/station.toml")).unwrap();
    assert!(text.contains("127.0.0.1:7450"));
    let pipeline = dir.path().join("station.toml");
    let port = free_port().to_string();
    std::fs::write(&pipeline, text.replace("7450", &port)).unwrap();
    for seed in 1..=4 {
        let (seed, out, refs) = (
            seed.to_string(),
            format!("station-{seed}.csv"),
            format!("station-references-{seed}.toml"),
        );
        let args = [
            "sim", "rail", "--seed", &seed, "--out", &out, "--refs", &refs,
        ];
        let made = calflow(dir.path(), &args);
        assert!(
            made.status.success(),
            "{}",
            String::from_utf8_lossy(&made.stderr)
        );
    }
    let name = unique_name("station");
    let domain = |host: &str| format!("{name}_{host}");
    let pipeline_arg = pipeline.display().to_string();
    let desk_domain = domain("desk");
    let desk_args = [
        "run",
        &pipeline_arg,
        "--name",
        &name,
        "--host",
        "desk",
        "--domain",
        &desk_domain,
        "--status-every",
        "0.5",
    ];
    let mut desk = Running::spawn(dir.path(), &desk_args, &name);
    let mut rails: Vec<Running> = (1..=4)
        .map(|i| {
            let (host, domain) = (format!("rail{i}"), domain(&format!("rail{i}")));
            let extra = ["--host", host.as_str(), "--domain", domain.as_str()];
            Running::start(dir.path(), &pipeline, &name, &extra)
        })
        .collect();
    let desk_log = Split::ends_well(&mut desk, "desk", 120);
    for (i, rail) in rails.iter_mut().enumerate() {
        Split::ends_well(rail, &format!("rail{}", i + 1), 20);
    }
    let header = desk_log
        .lines()
        .find(|l| l.contains("estimates") && l.contains("rls1"))
        .unwrap_or_else(|| panic!("the four estimates side by side: {desk_log}"));
    let columns: Vec<&str> = header.split_whitespace().skip(2).collect();
    assert_eq!(columns, ["rls1", "rls2", "rls3", "rls4"], "{header}");
    // And each link to a rail, with its state.
    for i in 1..=4 {
        let link = format!("link source{i}/samples from rail{i}: ");
        assert!(
            desk_log.contains(&link),
            "no `{link}` in the desk's view: {desk_log}"
        );
    }
    for seed in 1..=4 {
        let path = dir.path().join(format!("{name}-calibration-{seed}.json"));
        let station = CalibrationFile::load(&path).unwrap_or_else(|e| panic!("{e}\n{desk_log}"));
        let difference = largest_difference(&station, &one_host(dir.path(), seed));
        assert!(difference <= 1e-6, "sensor {seed}: {difference:e}");
    }
    for host in ["desk", "rail1", "rail2", "rail3", "rail4"] {
        assert_eq!(left_in(&domain(host)), Vec::<String>::new(), "{host}");
    }
    assert_clean(&name);
}

/// The sensor's run started long before the desk's: its bridge keeps what it reads while the
/// desk is away, without spending a core on waiting, and once the desk comes and asks for it
/// the whole session reaches it: the one-host calibration.
#[test]
fn a_sensor_waiting_for_its_desk_waits_idle_and_loses_nothing() {
    let split = Split::new("early", 6, 20, None);
    let one_host = split.one_host();
    let mut sensor = split.start("sensor");
    let mut bridge = None;
    assert!(
        eventually(Duration::from_secs(10), || {
            bridge = stage_pid(sensor.pid(), BRIDGE);
            bridge.is_some()
        }),
        "the sensor's bridge runs"
    );
    let bridge = bridge.unwrap();
    // It keeps what it reads while the desk is away (4 MiB: the whole session), and the
    // desk asks for it when it comes.
    std::thread::sleep(Duration::from_millis(500));
    let before = cpu_ticks(bridge);
    std::thread::sleep(Duration::from_millis(1500));
    let spent = cpu_ticks(bridge) - before;
    let fifth_of_a_core = 3 * unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as u64 / 10;
    assert!(
        spent < fifth_of_a_core,
        "the waiting bridge spent {spent} ticks of CPU in 1.5 s (a fifth of a core: {fifth_of_a_core})"
    );
    let mut desk = split.start("desk");
    let desk_log = Split::ends_well(&mut desk, "desk", 90);
    Split::ends_well(&mut sensor, "sensor", 20);
    split.assert_one_host(&one_host, "a sensor before its desk", &desk_log, "");
    split.assert_clean();
}

/// kill -9 of the desk's bridge mid-run: its successor asks the sensor for the stream again
/// from its checkpoint, and the run goes on to the one-host calibration.
#[test]
fn a_desk_bridge_killed_mid_run_asks_for_what_it_missed_and_the_run_goes_on() {
    let split = Split::new("deskbridge", 8, 20, None);
    let one_host = split.one_host();
    let mut sensor = split.start("sensor");
    let mut desk = split.start("desk");
    // Mid-run: the session takes ~5 s at this speed.
    std::thread::sleep(Duration::from_secs(2));
    kill_stage(&desk, BRIDGE);
    let desk_log = Split::ends_well(&mut desk, "desk", 60);
    let sensor_log = Split::ends_well(&mut sensor, "sensor", 20);
    assert!(
        desk_log.contains("the other host sends the stream again from seq")
            && sensor_log.contains("the other host asked for the stream again from seq"),
        "the restarted bridge asks for the rest, the sensor sends it: {desk_log}\nsensor: {sensor_log}"
    );
    split.assert_one_host(&one_host, "split", &desk_log, &sensor_log);
    split.assert_clean();
}

/// The desk's whole run killed mid-run and started again: the new run asks the sensor for
/// the stream from its start, which the sensor still keeps (the whole session at this
/// rate), and ends with the one-host calibration; the sensor's run, which waited meanwhile,
/// ends well too.
#[test]
fn a_desk_run_killed_and_started_again_gets_the_whole_stream_again() {
    let split = Split::new("deskrun", 9, 20, None);
    let one_host = split.one_host();
    let mut sensor = split.start("sensor");
    let mut desk = split.start("desk");
    std::thread::sleep(Duration::from_secs(2));
    kill_launcher(&mut desk, "desk");
    let mut desk = split.start("desk");
    let desk_log = Split::ends_well(&mut desk, "desk", 60);
    let sensor_log = Split::ends_well(&mut sensor, "sensor", 20);
    assert!(
        sensor_log.contains("the other host asked for the stream again from seq 0"),
        "the new desk asks for all of it: {sensor_log}"
    );
    split.assert_one_host(&one_host, "split", &desk_log, &sensor_log);
    split.assert_clean();
}

/// The link between the hosts broken three times mid-run (a relay between them drops its
/// connections, and with them what was in flight): Zenoh connects again, the desk asks for
/// what did not arrive, and the run ends with the one-host calibration.
#[test]
fn a_link_broken_mid_run_is_reconnected_and_nothing_is_lost() {
    // A quarter of real speed: the session takes ~20 s, the link is cut while it flows.
    let split = Split::new("cut", 10, 5, None);
    let link = link::Link::to(split.sensor_port());
    split.through(&link);
    let one_host = split.one_host();
    let mut sensor = split.start("sensor");
    let mut desk = split.start("desk");
    let mut cut = 0;
    for _ in 0..3 {
        std::thread::sleep(Duration::from_secs(3));
        cut += link.cut();
    }
    assert!(cut >= 3, "the link was cut three times ({cut} connections)");
    let desk_log = Split::ends_well(&mut desk, "desk", 60);
    let sensor_log = Split::ends_well(&mut sensor, "sensor", 20);
    // Each cut loses what was in flight (a record or a few, here, every time it was tried).
    assert!(
        desk_log.contains("did not arrive: asking the other host for them again")
            && sensor_log.contains("the other host asked for the stream again from seq"),
        "the desk asks for what the cuts lost, the sensor sends it: {desk_log}\nsensor: {sensor_log}"
    );
    split.assert_one_host(&one_host, "through a broken link", &desk_log, &sensor_log);
    split.assert_clean();
}

/// Ctrl-C on the sensor's run mid-session: its bridge tells the desk that the stream ends
/// there, and the desk's stages finish with what they had (as a run on one host does when it
/// is stopped): both runs end by themselves, exit 0, and the desk writes its calibration.
#[test]
fn a_sensor_stopped_with_ctrl_c_ends_the_desks_stream_there() {
    let split = Split::new("stopped", 11, 5, None);
    let mut sensor = split.start("sensor");
    let mut desk = split.start("desk");
    std::thread::sleep(Duration::from_secs(4));
    sensor.signal(libc::SIGINT);
    let sensor_log = Split::ends_well(&mut sensor, "sensor", 20);
    let desk_log = Split::ends_well(&mut desk, "desk", 20);
    assert!(
        desk_log.contains("the other host's run was stopped: the stream ends here"),
        "the desk is told: {desk_log}\nsensor: {sensor_log}"
    );
    // Written from part of the session (the simulated one lasts ~20 s at this speed).
    let calibration = split.calibration(&desk_log);
    assert!(calibration.t[0][0].is_finite(), "{desk_log}");
    split.assert_clean();
}

/// `openssl` in `dir`: fails the test with its stderr.
fn openssl(dir: &Path, args: &[&str]) {
    let out = std::process::Command::new("openssl")
        .args(args)
        .current_dir(dir)
        .output()
        .expect("openssl (scripts/test.sh installs it)");
    assert!(
        out.status.success(),
        "openssl {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// A certificate authority `ca` in `dir` (`ca.pem`, `ca-key.pem`), made once per name.
fn certificate_authority(dir: &Path, ca: &str) {
    if dir.join(format!("{ca}.pem")).exists() {
        return;
    }
    openssl(
        dir,
        &[
            "req",
            "-x509",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:P-256",
            "-nodes",
            "-keyout",
            &format!("{ca}-key.pem"),
            "-out",
            &format!("{ca}.pem"),
            "-days",
            "2",
            "-subj",
            &format!("/CN={ca}"),
        ],
    );
}

/// A key and certificate for `host` (`HOST-key.pem`, `HOST-cert.pem`) signed by `ca`, for
/// 127.0.0.1, and the Zenoh configuration (`HOST.json5`) of mutual TLS trusting `ca`.
fn tls_host(dir: &Path, host: &str, ca: &str) {
    certificate_authority(dir, ca);
    let (key, cert) = (format!("{host}-key.pem"), format!("{host}-cert.pem"));
    let request = format!("{host}.csr");
    openssl(
        dir,
        &[
            "req",
            "-newkey",
            "ec",
            "-pkeyopt",
            "ec_paramgen_curve:P-256",
            "-nodes",
            "-keyout",
            &key,
            "-out",
            &request,
            "-subj",
            &format!("/CN={host}"),
        ],
    );
    let extensions = format!("{host}.ext");
    std::fs::write(
        dir.join(&extensions),
        "subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth,clientAuth\n",
    )
    .unwrap();
    openssl(
        dir,
        &[
            "x509",
            "-req",
            "-in",
            &request,
            "-CA",
            &format!("{ca}.pem"),
            "-CAkey",
            &format!("{ca}-key.pem"),
            "-CAcreateserial",
            "-out",
            &cert,
            "-days",
            "2",
            "-extfile",
            &extensions,
        ],
    );
    let path = |name: &str| dir.join(name).display().to_string();
    let config = format!(
        "{{ transport: {{ link: {{ tls: {{ root_ca_certificate: {:?}, listen_private_key: {:?}, listen_certificate: {:?}, connect_private_key: {:?}, connect_certificate: {:?}, enable_mtls: true }} }} }} }}\n",
        path(&format!("{ca}.pem")),
        path(&key),
        path(&cert),
        path(&key),
        path(&cert),
    );
    std::fs::write(dir.join(format!("{host}.json5")), config).unwrap();
}

impl Split {
    /// Both hosts meet over mutual TLS instead of TCP, the sensor's certificate signed by
    /// the authority `sensor_ca` and the desk's by `desk_ca`, each trusting its own.
    fn over_tls(&self, sensor_ca: &str, desk_ca: &str) {
        tls_host(self.path(), "sensor", sensor_ca);
        tls_host(self.path(), "desk", desk_ca);
        let port = self.sensor_port();
        let text = std::fs::read_to_string(&self.pipeline).unwrap();
        let tcp = format!("\"tcp/127.0.0.1:{port}\"]");
        assert_eq!(text.matches(&tcp).count(), 2, "{text}");
        let text = text
            .replacen(
                &tcp,
                &format!("\"tls/127.0.0.1:{port}\"]\nzenoh_config = \"sensor.json5\""),
                1,
            )
            .replacen(
                &tcp,
                &format!("\"tls/127.0.0.1:{port}\"]\nzenoh_config = \"desk.json5\""),
                1,
            );
        std::fs::write(&self.pipeline, text).unwrap();
    }
}

/// The demo split over mutual TLS (docs/hosts.md's configuration, certificates made here):
/// the one-host calibration.
#[test]
fn over_mutual_tls_the_split_calibrates_as_on_one_host() {
    let split = Split::new("tls", 12, 0, None);
    split.over_tls("ca", "ca");
    let one_host = split.one_host();
    let mut sensor = split.start("sensor");
    let mut desk = split.start("desk");
    let desk_log = Split::ends_well(&mut desk, "desk", 90);
    let sensor_log = Split::ends_well(&mut sensor, "sensor", 20);
    split.assert_one_host(&one_host, "over TLS", &desk_log, &sensor_log);
    split.assert_clean();
}

/// A desk whose certificate an authority the sensor does not trust signed gets nothing: the
/// sensor waits for a desk, and says so; Ctrl-C then stops both.
#[test]
fn over_tls_a_desk_the_sensor_does_not_trust_gets_nothing() {
    let split = Split::new("tlsrogue", 13, 20, None);
    split.over_tls("ca", "other-ca");
    let mut sensor = split.start("sensor");
    let mut desk = split.start("desk");
    std::thread::sleep(Duration::from_secs(7));
    sensor.signal(libc::SIGINT);
    desk.signal(libc::SIGINT);
    let sensor_log = Split::ends_well(&mut sensor, "sensor", 20);
    let desk_log = Split::ends_well(&mut desk, "desk", 20);
    assert!(
        sensor_log.contains("waiting for the other host to subscribe"),
        "the sensor waits: {sensor_log}\ndesk: {desk_log}"
    );
    assert!(
        !desk_log.contains("the stream ended on the other host")
            && !desk_log.contains("the other host's run was stopped"),
        "nothing reached the desk: {desk_log}"
    );
    split.assert_clean();
}

/// kill -9 of the sensor's bridge mid-run: its successor reads the samples again from a
/// little before its checkpoint (what was in flight is sent again), and the desk ends with
/// the one-host calibration.
#[test]
fn a_sensor_bridge_killed_mid_run_loses_nothing() {
    let split = Split::new("sensorbridge", 14, 20, None);
    let one_host = split.one_host();
    let mut sensor = split.start("sensor");
    let mut desk = split.start("desk");
    std::thread::sleep(Duration::from_secs(2));
    kill_stage(&sensor, BRIDGE);
    let desk_log = Split::ends_well(&mut desk, "desk", 60);
    let sensor_log = Split::ends_well(&mut sensor, "sensor", 20);
    assert!(
        sensor_log.contains("resuming from the checkpoint"),
        "the sensor's bridge was restarted: {sensor_log}"
    );
    split.assert_one_host(&one_host, "split", &desk_log, &sensor_log);
    split.assert_clean();
}
