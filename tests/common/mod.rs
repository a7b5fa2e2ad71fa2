//! Helpers shared by the integration tests: unique pipeline names, running the real binary,
//! and checking that nothing is left behind.
#![allow(dead_code)]

pub mod demo;
#[path = "../support/procs.rs"]
mod procs;
#[allow(unused_imports)] // each test crate uses some
pub use procs::{alive, children_of, cpu_ticks};
pub mod pty;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;

pub const CALFLOW: &str = env!("CARGO_BIN_EXE_calflow");

/// A pipeline name no other test (or test run) uses, so tests run in parallel.
pub fn unique_name(tag: &str) -> String {
    static COUNTER: AtomicU32 = AtomicU32::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let tag: String = tag.chars().take(12).collect();
    format!("{tag}_{}_{n}", std::process::id())
}

/// The examples cargo built beside the binary (cargo test builds them).
pub fn example(name: &str) -> PathBuf {
    let bin = Path::new(CALFLOW);
    bin.parent()
        .expect("target dir")
        .join("examples")
        .join(name)
}

/// `calflow ARGS` run to completion in `dir`.
pub fn calflow(dir: &Path, args: &[&str]) -> Output {
    Command::new(CALFLOW)
        .args(args)
        .current_dir(dir)
        .output()
        .expect("run calflow")
}

/// A `calflow run` (or another command) in the background; stopped (and waited for) when
/// dropped.
pub struct Running {
    pub child: Child,
    pub name: String,
}

impl Running {
    pub fn start(dir: &Path, pipeline: &Path, name: &str, extra: &[&str]) -> Self {
        Self::start_with(dir, pipeline, name, extra, |_| {})
    }

    /// Like [`Running::start`], with `setup` applied to the command first (its environment).
    pub fn start_with(
        dir: &Path,
        pipeline: &Path,
        name: &str,
        extra: &[&str],
        setup: impl FnOnce(&mut Command),
    ) -> Self {
        let mut args: Vec<String> = vec![
            "run".into(),
            pipeline.display().to_string(),
            "--name".into(),
            name.into(),
            "--status-every".into(),
            "0".into(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        Self::spawn_with(dir, &args, name, setup)
    }

    /// `calflow ARGS` in the background: a `run` of pipeline `name`, or a tool reading it.
    pub fn spawn(dir: &Path, args: &[impl AsRef<std::ffi::OsStr>], name: &str) -> Self {
        Self::spawn_with(dir, args, name, |_| {})
    }

    fn spawn_with(
        dir: &Path,
        args: &[impl AsRef<std::ffi::OsStr>],
        name: &str,
        setup: impl FnOnce(&mut Command),
    ) -> Self {
        let mut command = Command::new(CALFLOW);
        command
            .args(args)
            .current_dir(dir)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        setup(&mut command);
        let child = command.spawn().expect("start calflow");
        Self {
            child,
            name: name.to_string(),
        }
    }

    pub fn pid(&self) -> i32 {
        self.child.id() as i32
    }

    pub fn signal(&self, signal: i32) {
        unsafe { libc::kill(self.pid(), signal) };
    }

    /// Waits for the launcher to exit; `None` on timeout.
    pub fn wait_timeout(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        while Instant::now() < deadline {
            if let Ok(Some(status)) = self.child.try_wait() {
                return Some(status);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    /// Everything the launcher wrote on stderr (after it has exited).
    pub fn stderr(&mut self) -> String {
        let mut text = String::new();
        if let Some(mut err) = self.child.stderr.take() {
            use std::io::Read;
            let _ = err.read_to_string(&mut text);
        }
        text
    }

    /// Waits up to `timeout` for a run that must fail: its stderr, and the one `error:` line
    /// among it.
    pub fn fails_with_one_error(&mut self, timeout: Duration) -> (String, String) {
        let status = self.wait_timeout(timeout).expect("the run ends");
        let log = self.stderr();
        assert!(!status.success(), "{log}");
        let errors: Vec<&str> = log.lines().filter(|l| l.starts_with("error:")).collect();
        assert_eq!(errors.len(), 1, "{log}");
        let error = errors[0].to_string();
        (log, error)
    }
}

impl Drop for Running {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            self.signal(libc::SIGTERM);
            if self.wait_timeout(Duration::from_secs(8)).is_none() {
                let _ = self.child.kill();
                let _ = self.child.wait();
            }
        }
    }
}

/// Polls `condition` until it holds or `timeout` passes.
pub fn eventually(timeout: Duration, mut condition: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if condition() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(25));
    }
    condition()
}

/// Polls `calflow list --pipeline NAME` until `condition` holds of the listing, which it
/// returns; fails after 10 s saying `what` was awaited.
pub fn wait_listing(
    dir: &Path,
    name: &str,
    what: &str,
    condition: impl Fn(&str) -> bool,
) -> String {
    let mut listing = String::new();
    let ok = eventually(Duration::from_secs(10), || {
        let out = calflow(dir, &["list", "--pipeline", name]);
        listing = String::from_utf8_lossy(&out.stdout).into_owned();
        condition(&listing)
    });
    assert!(ok, "{what}, in:\n{listing}");
    listing
}

/// The columns of `stage`'s row in a `calflow list` (stage kind pid state restarts in/s out/s
/// gaps lost bad).
pub fn stage_row<'a>(listing: &'a str, stage: &str) -> Option<Vec<&'a str>> {
    listing
        .lines()
        .map(|line| line.split_whitespace().collect::<Vec<_>>())
        .find(|fields| fields.first() == Some(&stage))
}

/// Whether `stage` is running, by a `calflow list`.
pub fn is_running(listing: &str, stage: &str) -> bool {
    stage_row(listing, stage).is_some_and(|row| row.get(3) == Some(&"running"))
}

/// Where a recording of `path` is while it is being made: the temporary beside it
/// (`.NAME.XXXXXX.tmp`, renamed over `path` once the stream ends), else `path` itself.
pub fn recording_so_far(path: &Path) -> PathBuf {
    let name = path.file_name().unwrap_or_default().to_string_lossy();
    let prefix = format!(".{name}.");
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .map(|entry| entry.path())
        .find(|p| {
            let file = p.file_name().unwrap_or_default().to_string_lossy();
            file.starts_with(&prefix) && file.ends_with(".tmp")
        })
        .unwrap_or_else(|| path.to_path_buf())
}

/// Polls a recording being made until it has at least `n` rows, which it returns.
pub fn wait_rows(path: &Path, n: usize) -> Vec<Vec<f64>> {
    let mut rows = Vec::new();
    let ok = eventually(Duration::from_secs(10), || {
        let so_far = recording_so_far(path);
        // Renamed between the look and the read: it is at `path` the next time.
        if let Ok(text) = std::fs::read_to_string(so_far) {
            rows = recording_rows(&text);
        }
        rows.len() >= n
    });
    assert!(ok, "{}: {} of {n} rows", path.display(), rows.len());
    rows
}

/// iceoryx2 services of a pipeline that still exist.
pub fn services_of(pipeline: &str) -> Vec<String> {
    let prefix = format!("calflow/{pipeline}/");
    let mut names = Vec::new();
    let _ = ipc::Service::list(iceoryx2::config::Config::global_config(), |s| {
        let name = s.static_details.name().to_string();
        if name.starts_with(&prefix) {
            names.push(name);
        }
        CallbackProgression::Continue
    });
    names
}

/// iceoryx2 nodes of a pipeline, alive or dead.
pub fn nodes_of(pipeline: &str) -> Vec<String> {
    let prefix = format!("calflow/{pipeline}/");
    let mut names = Vec::new();
    let _ = Node::<ipc::Service>::list(iceoryx2::config::Config::global_config(), |state| {
        let details = match &state {
            NodeState::Alive(v) => v.details().clone(),
            NodeState::Dead(v) => v.details().clone(),
            _ => None,
        };
        if let Some(d) = details {
            let name = d.name().to_string();
            if name.starts_with(&prefix) {
                names.push(name);
            }
        }
        CallbackProgression::Continue
    });
    names
}

use iceoryx2::node::NodeView;

/// Asserts that a pipeline left no shared memory behind (services or nodes).
pub fn assert_clean(pipeline: &str) {
    assert!(
        eventually(Duration::from_secs(5), || services_of(pipeline).is_empty()
            && nodes_of(pipeline).is_empty()),
        "pipeline {pipeline} left iceoryx2 resources behind: services {:?}, nodes {:?}",
        services_of(pipeline),
        nodes_of(pipeline)
    );
}

/// Pid of the stage called `stage` among the launcher's children.
pub fn stage_pid(launcher: i32, stage: &str) -> Option<i32> {
    children_of(launcher).into_iter().find(|pid| {
        std::fs::read_to_string(format!("/proc/{pid}/cmdline"))
            .is_ok_and(|c| c.split('\0').collect::<Vec<_>>() == [CALFLOW, "stage", stage, ""])
    })
}

/// SIGKILL to `stage`; returns once the supervisor has started its successor.
pub fn kill_stage(run: &Running, stage: &str) {
    kill_child(run, stage, |launcher| stage_pid(launcher, stage));
}

/// SIGKILL to the child of the launcher that `find` finds (`what` names it); returns once
/// the supervisor has started its successor.
pub fn kill_child(run: &Running, what: &str, find: impl Fn(i32) -> Option<i32>) {
    // It may be between a crash and its restart.
    let mut pid = None;
    eventually(Duration::from_secs(10), || {
        pid = find(run.pid());
        pid.is_some()
    });
    let pid = pid.unwrap_or_else(|| {
        let children: Vec<String> = children_of(run.pid())
            .iter()
            .map(|p| std::fs::read_to_string(format!("/proc/{p}/cmdline")).unwrap_or_default())
            .collect();
        panic!("{what} does not run; the launcher's children: {children:?}")
    });
    unsafe { libc::kill(pid, libc::SIGKILL) };
    assert!(
        eventually(Duration::from_secs(10), || find(run.pid())
            .is_some_and(|p| p != pid)),
        "{what} was not restarted"
    );
}

/// Writes a sample CSV: `n` samples at `rate` Hz of `f(t)`.
pub fn write_csv(path: &Path, n: usize, rate: f64, f: impl Fn(f64) -> [f64; 3]) {
    let mut text = String::from("t,ax,ay,az\n");
    for i in 0..n {
        let t = i as f64 / rate;
        let a = f(t);
        text.push_str(&format!("{t:.6},{:.9},{:.9},{:.9}\n", a[0], a[1], a[2]));
    }
    std::fs::write(path, text).expect("write csv");
}

/// Reads a recording (`t,ax,ay,az,temp,seq,flags,segment,ref_ax,ref_ay,ref_az`) as rows of numbers.
pub fn read_recording(path: &Path) -> Vec<Vec<f64>> {
    recording_rows(&std::fs::read_to_string(path).expect("read recording"))
}

fn recording_rows(text: &str) -> Vec<Vec<f64>> {
    text.lines()
        .skip(1)
        .map(|l| {
            l.split(',')
                .map(|v| v.parse::<f64>().unwrap_or(f64::NAN))
                .collect()
        })
        .collect()
}

pub fn input_signal(t: f64) -> [f64; 3] {
    [
        0.5 * (3.0 * t).sin(),
        0.2 * (5.0 * t).cos(),
        9.81 + 0.05 * t,
    ]
}

/// A Python with the iceoryx2 package: `$CALFLOW_PYTHON`, else `<manifest>/.venv/bin/python`;
/// panics with the set-up steps if there is none (the tests that need it must not pass silently).
pub fn python() -> PathBuf {
    python_with("iceoryx2", "iceoryx2==0.10.0")
}

/// Like [`python`], for a Python that can import `module`, which `pip install {package}` gives.
pub fn python_with(module: &str, package: &str) -> PathBuf {
    let candidate = std::env::var_os("CALFLOW_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join(".venv/bin/python"));
    let setup = format!(
        "set up a Python with {module} for this test: `python3 -m venv {dir}/.venv && \
         {dir}/.venv/bin/pip install {package}` (scripts/test.sh does), or point CALFLOW_PYTHON \
         at a Python that has it",
        dir = env!("CARGO_MANIFEST_DIR")
    );
    let probe = Command::new(&candidate)
        .args(["-c", &format!("import {module}")])
        .output();
    match probe {
        Ok(out) if out.status.success() => candidate,
        Ok(out) => panic!(
            "{} cannot import {module} ({}): {setup}",
            candidate.display(),
            String::from_utf8_lossy(&out.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ),
        Err(e) => panic!("no Python at {} ({e}): {setup}", candidate.display()),
    }
}

/// The Python package of this work tree (`python/`): `command` gets it on `PYTHONPATH`, and
/// [`python`]'s directory first on `PATH`, so that a stage's `#!/usr/bin/env python3` is the
/// Python with iceoryx2 and numpy. The tests so run the package as it is in the tree, not a
/// copy installed earlier.
pub fn with_python_package(command: &mut Command) {
    let python = python();
    let bin = python.parent().expect("python's directory");
    let path = std::env::var_os("PATH").unwrap_or_default();
    let mut dirs = vec![bin.to_path_buf()];
    dirs.extend(std::env::split_paths(&path));
    command
        .env("PATH", std::env::join_paths(dirs).expect("PATH"))
        .env(
            "PYTHONPATH",
            Path::new(env!("CARGO_MANIFEST_DIR")).join("python"),
        );
}

/// A child process that is stopped (SIGTERM, then SIGKILL of its whole process group) when the
/// guard is dropped, so a failing assertion never leaves a pipeline or a tap behind.
pub struct Guard {
    child: Option<Child>,
    what: &'static str,
}

impl Guard {
    pub fn spawn(what: &'static str, command: &mut Command) -> Self {
        use std::os::unix::process::CommandExt;
        // Its own process group: the drop can reach the stages the launcher spawned.
        command.process_group(0);
        let child = command
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {what}: {e}"));
        Self {
            child: Some(child),
            what,
        }
    }

    /// Asks the process to stop (SIGTERM).
    pub fn terminate(&self) {
        let pid = self.child.as_ref().expect("child").id() as i32;
        unsafe { libc::kill(pid, libc::SIGTERM) };
    }

    pub fn running(&mut self) -> bool {
        let child = self.child.as_mut().expect("child");
        child.try_wait().expect("try_wait").is_none()
    }

    /// Waits up to `limit` for the process to exit; `None` if it is still running.
    pub fn wait_timeout(&mut self, limit: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + limit;
        let child = self.child.as_mut().expect("child");
        loop {
            if let Some(status) = child.try_wait().expect("try_wait") {
                return Some(status);
            }
            if Instant::now() >= deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Waits for the exit and returns the status with everything written on stdout and stderr
    /// (both must be piped). Panics if the process outlives `limit`.
    pub fn finish(mut self, limit: Duration) -> (ExitStatus, String, String) {
        use std::io::Read;
        let mut child = self.child.take().expect("child");
        let mut stdout = child.stdout.take();
        let mut stderr = child.stderr.take();
        // Read both pipes while waiting, so a full pipe cannot stall the child.
        let out = std::thread::spawn(move || {
            let mut s = String::new();
            if let Some(p) = stdout.as_mut() {
                let _ = p.read_to_string(&mut s);
            }
            s
        });
        let err = std::thread::spawn(move || {
            let mut s = String::new();
            if let Some(p) = stderr.as_mut() {
                let _ = p.read_to_string(&mut s);
            }
            s
        });
        self.child = Some(child);
        let status = self.wait_timeout(limit);
        let Some(status) = status else {
            let what = self.what;
            drop(self); // kills it, which closes the pipes
            let (o, e) = (out.join().unwrap(), err.join().unwrap());
            panic!("{what} still running after {limit:?}\nstdout:\n{o}\nstderr:\n{e}");
        };
        self.child = None;
        (status, out.join().unwrap(), err.join().unwrap())
    }
}

impl Drop for Guard {
    fn drop(&mut self) {
        let Some(mut child) = self.child.take() else {
            return;
        };
        let pid = child.id() as i32;
        if child.try_wait().ok().flatten().is_none() {
            // A clean stop first: a pipeline then removes its services.
            unsafe { libc::kill(pid, libc::SIGTERM) };
            let deadline = Instant::now() + Duration::from_secs(5);
            while child.try_wait().ok().flatten().is_none() && Instant::now() < deadline {
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        // Whatever is left of its group (stages of a launcher that did not stop).
        unsafe { libc::kill(-pid, libc::SIGKILL) };
        let _ = child.kill();
        let _ = child.wait();
    }
}

/// T, S and b of a calibration JSON, flattened.
pub fn parameters(path: &Path) -> Vec<f64> {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    let mut values = Vec::new();
    for key in ["T", "S"] {
        for row in json[key].as_array().unwrap() {
            values.extend(row.as_array().unwrap().iter().map(|v| v.as_f64().unwrap()));
        }
    }
    values.extend(
        json["b"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap()),
    );
    values
}

pub fn equations(path: &Path) -> serde_json::Value {
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap();
    json["equations"].clone()
}

/// The names of the files in `dir`, sorted, hidden temporaries included.
pub fn files_in(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}

/// Where a test fills the disk: a 64 KiB tmpfs mounted in a directory of its own (as root),
/// unmounted when dropped even if the test fails; else `/dev/full`, which fails every write.
pub enum FullDisk {
    Tmpfs(PathBuf),
    DevFull,
}

impl FullDisk {
    /// A tmpfs at `dir` (made here) if this process may mount one, else `/dev/full`. Says
    /// on stderr which the test runs on.
    pub fn at(dir: &Path) -> Self {
        let mounted = unsafe { libc::geteuid() } == 0
            && std::fs::create_dir(dir).is_ok()
            && Command::new("mount")
                .args(["-t", "tmpfs", "-o", "size=64k", "tmpfs"])
                .arg(dir)
                .stderr(Stdio::null())
                .status()
                .is_ok_and(|s| s.success());
        let disk = match mounted {
            true => FullDisk::Tmpfs(dir.to_path_buf()),
            false => FullDisk::DevFull,
        };
        match &disk {
            FullDisk::Tmpfs(dir) => eprintln!("full disk: a 64 KiB tmpfs at {}", dir.display()),
            FullDisk::DevFull => eprintln!("full disk: /dev/full (no tmpfs could be mounted)"),
        }
        disk
    }

    /// The path to write `name` to on this disk.
    pub fn file(&self, name: &str) -> PathBuf {
        match self {
            FullDisk::Tmpfs(dir) => dir.join(name),
            FullDisk::DevFull => PathBuf::from("/dev/full"),
        }
    }
}

impl Drop for FullDisk {
    fn drop(&mut self) {
        if let FullDisk::Tmpfs(dir) = self {
            // Lazily: a process of the test may still hold a file open on it.
            let _ = Command::new("umount").arg("-l").arg(&*dir).status();
        }
    }
}

/// What a run that met a full disk must leave: the previous file at `path` as it was, its
/// rows so far in `partial` (whole lines, the header first), no temporary. On `/dev/full`,
/// the device still a device.
pub fn assert_full_disk_kept_the_previous(disk: &FullDisk, path: &Path, previous: &str) {
    use std::os::unix::fs::FileTypeExt;
    match disk {
        FullDisk::Tmpfs(dir) => {
            assert_eq!(std::fs::read_to_string(path).unwrap(), previous);
            let partial = std::fs::read_to_string(path.with_file_name(format!(
                "{}.partial.csv",
                path.file_stem().unwrap().to_string_lossy()
            )))
            .expect("the rows recorded kept");
            assert!(partial.starts_with("t,ax,ay,az,"), "{partial:.100}");
            assert!(partial.ends_with('\n') && partial.lines().count() > 1);
            let names: Vec<_> = std::fs::read_dir(dir)
                .unwrap()
                .flatten()
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect();
            assert_eq!(names.len(), 2, "no temporary left: {names:?}");
        }
        FullDisk::DevFull => {
            let kind = std::fs::metadata("/dev/full").unwrap().file_type();
            assert!(kind.is_char_device(), "/dev/full is still a device");
        }
    }
}
