//! `calflow run [PIPELINE.toml] [--set STAGE.KEY=VALUE ...]`, with a live status view on
//! stderr: every stage's state, rates, drops and restarts; the motions and references; the
//! estimate with its standard deviations; what to do next; and a line when it has converged.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::time::Duration;

use iceoryx2::prelude::*;

use crate::calib::params::{ModelKind, Thermal};
use crate::io::calibration_file::CalibrationFile;
use crate::pipeline::{Override, Pipeline};
use crate::runtime::checkpoint::RunDir;
use crate::runtime::launcher::{Launcher, RunEnd, RunOptions};
use crate::runtime::links;
use crate::runtime::logs;
use crate::runtime::port::{public_name, Flavour, Input};
use crate::runtime::records::{CalibrationRecord, Record, Sample, PARAMETER_NAMES, THERMAL_NAMES};
use crate::runtime::status::{
    rate_text, text_of, wait_for_latest, LauncherStatus, StageState, StageStats, LAUNCHER,
    STATS_PORT,
};

/// Default of `--target-std`, m/s^2: the accuracy the rail method reaches (docs/method.md §7).
const DEFAULT_TARGET_STD: f64 = 1e-3;

#[derive(clap::Args, Debug, Default)]
pub struct RunArgs {
    /// The pipeline file (default: `pipeline` in config.toml).
    pub pipeline: Option<PathBuf>,
    /// Override a stage key: `--set source.seed=7`.
    #[arg(long = "set", value_name = "STAGE.KEY=VALUE")]
    pub overrides: Vec<Override>,
    /// Run under another pipeline name (its streams are `calflow/NAME/...`), e.g. to run two
    /// copies side by side.
    #[arg(long)]
    pub name: Option<String>,
    /// The stream to summarise as it flows, `STAGE[/PORT]` (default: `show` in config.toml,
    /// else the last stage).
    #[arg(long)]
    pub show: Option<String>,
    /// Seconds between status updates; 0 for none [default: 2].
    #[arg(long)]
    pub status_every: Option<f64>,
    /// Converged once every parameter's standard deviation, as an error of a 1 g reading
    /// (T·g, S·g², b), is below this, m/s^2 [default: 0.001].
    #[arg(long)]
    pub target_std: Option<f64>,
    /// Run the stages the pipeline places on `[hosts.NAME]`, bridged to the other hosts over
    /// Zenoh (docs/hosts.md).
    #[arg(long, value_name = "NAME")]
    pub host: Option<String>,
}

pub fn run(args: &RunArgs) -> anyhow::Result<()> {
    let project = super::ProjectConfig::load()?;
    let path = args.pipeline.clone().or(project.pipeline).ok_or_else(|| {
        anyhow::anyhow!("no pipeline given, and config.toml names none (`pipeline = \"...\"`)")
    })?;
    let target_std = args.target_std.unwrap_or(DEFAULT_TARGET_STD);
    if !(target_std.is_finite() && target_std > 0.0) {
        anyhow::bail!("--target-std must be a positive number of m/s^2, not {target_std}");
    }
    let status_every = args.status_every.unwrap_or(2.0);
    if !(status_every.is_finite() && status_every >= 0.0) {
        anyhow::bail!("--status-every must be a number of seconds >= 0, not {status_every}");
    }
    let mut pipeline = Pipeline::load(&path, &args.overrides)?;
    // Renamed whole, before a host takes its part: a file one host writes and another reads
    // (the simulator's references) is renamed alike on both.
    if let Some(name) = &args.name {
        pipeline.rename(name)?;
    }
    match &args.host {
        Some(host) => {
            pipeline = pipeline.for_host(host)?;
            let zenoh = &pipeline.hosts[host];
            crate::runtime::bridge::zenoh_config(zenoh)
                .map_err(|e| anyhow::anyhow!("{}: [hosts.{host}]: {e}", path.display()))?;
        }
        None if !pipeline.hosts.is_empty() => anyhow::bail!(
            "{}: the pipeline places its stages on hosts ({}): run each with --host NAME",
            path.display(),
            pipeline
                .hosts
                .keys()
                .cloned()
                .collect::<Vec<_>>()
                .join(", ")
        ),
        None => {}
    }
    pipeline.check_files()?;
    let options = RunOptions {
        executable: std::env::current_exe()?,
        // With no status wanted, the launcher still needs a period; an hour never comes.
        status_every: Duration::from_secs_f64(if status_every > 0.0 {
            status_every
        } else {
            3600.0
        }),
    };
    let shown = args
        .show
        .clone()
        .or(project.show)
        .or_else(|| {
            let mut own = pipeline
                .stages
                .iter()
                .filter(|s| s.spec.name != crate::pipeline::BRIDGE);
            own.next_back().map(|s| s.spec.name.clone())
        })
        .unwrap_or_default();
    let mut view = (status_every > 0.0).then(|| StatusView::new(&pipeline, &shown, target_std));
    let summaries: Vec<String> = pipeline
        .stages
        .iter()
        .filter(|s| s.spec.kind == "rls")
        .map(|s| s.spec.name.clone())
        .collect();
    let mut launcher = Launcher::new(pipeline, options)?;
    let name = launcher.pipeline().name.clone();
    // On a terminal the view owns the screen: every log goes to the run's log files.
    let log_dir = std::io::stderr()
        .is_terminal()
        .then(|| logs::log_dir(&name));
    if let Some(dir) = &log_dir {
        let failed =
            |e: std::io::Error| anyhow::anyhow!("{}: cannot write logs: {e}", dir.display());
        logs::start_run(dir).map_err(failed)?;
        logs::log_to_file(&logs::stage_log(dir, LAUNCHER)).map_err(failed)?;
        // SAFETY: set before any thread of ours reads the environment (the stages inherit it).
        std::env::set_var(logs::LOG_DIR_ENV, dir);
    }
    let end = launcher.run(|status| {
        if let Some(view) = view.as_mut() {
            view.show(Some(status));
        }
    })?;
    // The last estimate arrives as the stages drain, usually after the last period.
    if let Some(view) = view.as_mut() {
        view.show(None);
    }
    if let Some(dir) = &log_dir {
        // Below the last redraw, whole.
        let mut out = String::new();
        for stage in &summaries {
            if let Ok(text) = std::fs::read_to_string(logs::summary_file(dir, stage)) {
                out.push_str(&text);
            }
        }
        out.push_str(&format!(
            "logs: {} (`calflow logs STAGE --pipeline {name}`)\n",
            dir.display()
        ));
        eprint!("{out}");
    }
    match end {
        RunEnd::Drained => tracing::info!("pipeline `{name}` drained: every stage finished"),
        RunEnd::Stopped => tracing::info!("pipeline `{name}` stopped cleanly"),
    }
    Ok(())
}

/// The latest record of one public stream, opened once it exists.
struct Follow<T: Record> {
    service: String,
    input: Option<Input<T>>,
    latest: Option<T>,
}

impl<T: Record> Follow<T> {
    fn new(service: String) -> Self {
        Self {
            service,
            input: None,
            latest: None,
        }
    }

    /// Takes what arrived since the last poll, without waiting.
    fn poll(&mut self, node: Option<&Node<ipc::Service>>) -> Option<&T> {
        if self.input.is_none() {
            self.input =
                node.and_then(|n| Input::open_existing(n, &self.service, Flavour::Public).ok());
        }
        if let Some(latest) = wait_for_latest(&[self.input.as_ref()], Duration::ZERO).remove(0) {
            self.latest = Some(latest);
        }
        self.latest.as_ref()
    }
}

/// An estimator the view reports on: an `rls` stage of the pipeline.
struct Estimator {
    stage: String,
    record: Follow<CalibrationRecord>,
    /// Its calibration JSON (`rls.output`), read only when the run ended before any record
    /// reached the view.
    file: Option<PathBuf>,
}

/// What the operator sees while a pipeline runs. On a terminal the block is redrawn in
/// place; otherwise each update prints plain lines prefixed with the pipeline's name, so a
/// log stays readable.
struct StatusView {
    pipeline: String,
    node: Option<Node<ipc::Service>>,
    stages: Vec<Follow<StageStats>>,
    shown: (String, Follow<Sample>),
    /// One estimate in full; several (a station's desk) side by side.
    estimators: Vec<Estimator>,
    /// A split pipeline's host: the run directory its bridge reports its links in.
    links: Option<PathBuf>,
    target_std: f64,
    terminal: bool,
    /// Lines of the block last drawn on the terminal, to move back over.
    drawn: usize,
    converged: bool,
    last_status: Option<LauncherStatus>,
    /// When the run started, to tell this run's calibration file from an older one.
    started: std::time::SystemTime,
    /// The run has ended: the final draw.
    finished: bool,
}

impl StatusView {
    fn new(pipeline: &Pipeline, shown: &str, target_std: f64) -> Self {
        let name = &pipeline.name;
        let (stage, port) = shown.split_once('/').unwrap_or((shown, "samples"));
        let estimators = pipeline
            .stages
            .iter()
            .filter(|s| s.spec.kind == "rls")
            .map(|s| Estimator {
                stage: s.spec.name.clone(),
                record: Follow::new(public_name(name, &s.spec.name, "calibration")),
                file: s
                    .spec
                    .config
                    .get("output")
                    .and_then(|v| v.as_str())
                    .map(PathBuf::from),
            })
            .collect();
        Self {
            pipeline: name.clone(),
            node: super::discover::tool_node("run").ok(),
            stages: pipeline
                .stages
                .iter()
                .map(|s| Follow::new(public_name(name, &s.spec.name, STATS_PORT)))
                .collect(),
            shown: (
                format!("{stage}/{port}"),
                Follow::new(public_name(name, stage, port)),
            ),
            estimators,
            links: (pipeline.stages.iter())
                .any(|s| s.spec.name == crate::pipeline::BRIDGE)
                .then(|| RunDir::path_of(name, std::process::id())),
            target_std,
            terminal: std::io::stderr().is_terminal(),
            drawn: 0,
            converged: false,
            last_status: None,
            started: std::time::SystemTime::now(),
            finished: false,
        }
    }

    /// Draws the view. `None`: the run has ended, every stage exited cleanly.
    fn show(&mut self, status: Option<&LauncherStatus>) {
        let status = match status {
            Some(status) => *status,
            None => {
                self.finished = true;
                let mut last = self.last_status.unwrap_or_default();
                let count = last.stages().len();
                for stage in &mut last.stages[..count] {
                    stage.state = StageState::Finished as u32;
                }
                last
            }
        };
        self.last_status = Some(status);
        let mut lines = self.stage_lines(&status);
        lines.extend(self.link_lines());
        lines.extend(self.extrapolated_line());
        lines.extend(self.stream_line());
        let (estimate, converged) = match self.estimators.len() {
            0 | 1 => self.estimate_lines(),
            _ => (self.side_by_side(), None),
        };
        lines.extend(estimate);
        let mut out = String::new();
        if self.terminal && self.drawn > 0 {
            // Back to the top of the previous block, and clear from there down.
            out.push_str(&format!("\x1b[{}F\x1b[J", self.drawn));
        }
        // On a terminal every line fits its row and the block the screen, so that moving
        // back over it reaches its top: a wrapped or scrolled line would leave fragments.
        let (columns, rows) = terminal_size().unwrap_or((usize::MAX, usize::MAX));
        if self.terminal {
            lines.truncate(rows.saturating_sub(2).max(1));
        }
        let terminal = self.terminal;
        let mut emit = |line: &str| {
            if !terminal {
                out.push_str(&format!("[{}] ", self.pipeline));
                out.push_str(line);
            } else {
                out.push_str("\x1b[2K");
                out.extend(line.chars().take(columns.saturating_sub(1).max(1)));
            }
            out.push('\n');
        };
        if let Some(converged) = converged.filter(|_| !self.converged) {
            // Above the block on a terminal, so it stays on screen as the block redraws.
            emit(&converged);
            self.converged = true;
        }
        for line in &lines {
            emit(line);
        }
        self.drawn = lines.len();
        let mut stderr = std::io::stderr().lock();
        let _ = stderr.write_all(out.as_bytes());
        let _ = stderr.flush();
    }

    fn stage_lines(&mut self, status: &LauncherStatus) -> Vec<String> {
        let mut lines = vec![format!(
            "{:<12} {:<10} {:>9} {:>9} {:>6} {:>5} {:>8}",
            "stage", "state", "in/s", "out/s", "lost", "bad", "restarts"
        )];
        for (stage, follow) in status.stages().iter().zip(&mut self.stages) {
            let stats = follow.poll(self.node.as_ref()).copied().unwrap_or_default();
            let state = StageState::from_u32(stage.state)
                .map(|s| s.label())
                .unwrap_or("?");
            lines.push(format!(
                "{:<12} {:<10} {:>9} {:>9} {:>6} {:>5} {:>8}",
                text_of(&stage.name),
                state,
                rate_text(stats.rate_in),
                rate_text(stats.rate_out),
                stats.lost,
                stats.bad_input,
                stage.restarts
            ));
        }
        lines
    }

    /// Each link to another host and its state, as the bridge last reported.
    fn link_lines(&self) -> Vec<String> {
        let Some(report) = self.links.as_deref().and_then(links::load) else {
            return Vec::new();
        };
        (report.links.iter())
            .map(|l| {
                let (stream, peer, state) = (&l.stream, &l.peer, l.state.label());
                let direction = l.direction.label();
                format!(
                    "link {stream} {direction} {peer}: {state}, {} records",
                    l.records
                )
            })
            .collect()
    }

    /// How many samples a thermal calibration corrected outside the temperature range its
    /// data covered (flagged OUTSIDE_TEMPERATURE_RANGE), from the stages' counters.
    fn extrapolated_line(&self) -> Option<String> {
        let extrapolated: u64 = self
            .stages
            .iter()
            .filter_map(|follow| follow.latest.map(|stats| stats.extrapolated))
            .sum();
        (extrapolated > 0).then(|| {
            format!(
                "temperature: {extrapolated} samples corrected outside the calibration's range (extrapolated; flagged)"
            )
        })
    }

    fn stream_line(&mut self) -> Option<String> {
        let (name, follow) = &mut self.shown;
        let s = follow.poll(self.node.as_ref())?;
        Some(format!(
            "{name}: seq {} t {:.2} s a = ({:+.4}, {:+.4}, {:+.4}) m/s^2",
            s.seq, s.t, s.ax, s.ay, s.az
        ))
    }

    /// The estimate's lines, and the converged line if it has converged.
    fn estimate_lines(&mut self) -> (Vec<String>, Option<String>) {
        let Some(estimator) = self.estimators.first_mut() else {
            return (Vec::new(), None);
        };
        let polled = estimator.record.poll(self.node.as_ref()).copied();
        // A run shorter than a status period ends before its estimate reaches the view (its
        // writer is gone); its calibration file, rewritten by this run, then says the same.
        let written_by_this_run = |path: &std::path::Path| {
            std::fs::metadata(path)
                .and_then(|m| m.modified())
                .is_ok_and(|t| t >= self.started)
        };
        let from_file = || {
            let path = estimator.file.as_deref().filter(|_| self.finished)?;
            // Best effort: the file may not exist, or be from an older run.
            let file = CalibrationFile::load(path).ok()?;
            written_by_this_run(path).then(|| record_of(&file))
        };
        let Some(record) = polled.or_else(from_file) else {
            return (
                vec!["estimate: waiting for the first equation".into()],
                None,
            );
        };
        let record = &record;
        let mut lines = vec![progress_line(record)];
        lines.extend(estimate_table(record));
        lines.extend(suspect_line(record));
        // The rests and their faces are in the file alone (too many for the record).
        let this_runs_file = estimator
            .file
            .as_deref()
            .filter(|p| written_by_this_run(p))
            .and_then(|p| CalibrationFile::load(p).ok());
        lines.extend(
            this_runs_file
                .as_ref()
                .map(rest_face_lines)
                .unwrap_or_default(),
        );
        let worst = worst_error(record);
        // The file's hints also name the faces still missing, which the record cannot carry.
        let hints: Vec<String> = this_runs_file
            .as_ref()
            .and_then(|f| f.extra.get("observability"))
            .and_then(|v| serde_json::from_value(v.clone()).ok())
            .unwrap_or_else(|| record.hints());
        let converged =
            record.unobservable == 0 && record.thermal_unobservable == 0 && worst < self.target_std;
        match hints.as_slice() {
            [] if record.unobservable != 0 || record.thermal_unobservable != 0 => {
                lines.push("next: some parameters are still undetermined".into())
            }
            [] => lines.push(format!(
                "precision: worst {worst:.1e} m/s^2 at 1 g (target {:.1e})",
                self.target_std
            )),
            [first] => lines.push(format!("next: {first}")),
            [first, rest @ ..] => lines.push(format!("next: {first} (and {} more)", rest.len())),
        }
        let converged = converged.then(|| {
            format!(
                "CONVERGED: every parameter below {:.1e} m/s^2 at 1 g (worst {worst:.1e}) after \
                 {} equations",
                self.target_std, record.equations
            )
        });
        (lines, converged)
    }
}

impl StatusView {
    /// The estimates of several estimators side by side, a column each: their equations,
    /// the scale factors and biases, the worst standard deviation and whether it is below
    /// the target.
    fn side_by_side(&mut self) -> Vec<String> {
        const WIDTH: usize = 13;
        let node = self.node.as_ref();
        let records: Vec<Option<CalibrationRecord>> = (self.estimators.iter_mut())
            .map(|e| e.record.poll(node).copied())
            .collect();
        let row = |label: &str, cell: &dyn Fn(&CalibrationRecord) -> String| {
            let cells: String = records
                .iter()
                .map(|r| format!("{:>WIDTH$}", r.as_ref().map_or(String::new(), cell)))
                .collect();
            format!("{label:<10}{cells}")
        };
        let names: String = (self.estimators.iter())
            .map(|e| format!("{:>WIDTH$}", e.stage))
            .collect();
        let mut lines = vec![format!("{:<10}{names}", "estimates")];
        lines.push(row("equations", &|r| r.equations.to_string()));
        for (label, i) in [("T xx", 0), ("T yy", 4), ("T zz", 8)] {
            lines.push(row(label, &|r| format!("{:+.6}", r.t_matrix[i])));
        }
        for (label, i) in [("b x", 0), ("b y", 1), ("b z", 2)] {
            lines.push(row(label, &|r| format!("{:+.6}", r.b[i])));
        }
        let target = self.target_std;
        lines.push(row("worst σ", &|r| format!("{:.1e}", worst_error(r))));
        lines.push(row("state", &|r| {
            let undetermined = r.unobservable != 0 || r.thermal_unobservable != 0;
            match (undetermined, worst_error(r) < target) {
                (true, _) => "undetermined".into(),
                (false, true) => "CONVERGED".into(),
                (false, false) => "refining".into(),
            }
        }));
        if records.iter().any(Option::is_none) {
            lines.push("(an empty column: no equation yet)".into());
        }
        lines
    }
}

/// The estimate as the rls stage publishes it, read back from its calibration JSON.
fn record_of(file: &CalibrationFile) -> CalibrationRecord {
    let mut r = CalibrationRecord::from_model(&file.model(), file.g);
    let std = |key: &str, row: usize, col: Option<usize>| {
        let v = &file.std[key][row];
        col.map_or(v, |c| &v[c]).as_f64().unwrap_or(0.0)
    };
    for row in 0..3 {
        for col in 0..3 {
            r.std_t[3 * row + col] = std("T", row, Some(col));
            r.std_s[3 * row + col] = std("S", row, Some(col));
        }
        r.std_b[row] = std("b", row, None);
    }
    let count = |key: &str| file.equations[key].as_u64().unwrap_or(0);
    r.equations = ["slide", "velocity", "pose", "gravity"]
        .map(count)
        .iter()
        .sum();
    r.rejected = file.equations["rejected"]
        .as_array()
        .map_or(0, |a| a.len() as u64);
    r.references = count("references");
    r.motions = count("motions");
    r.model = match file.extra.get("model").and_then(|m| m.as_str()) {
        Some("linear") => 0,
        Some("full") => 2,
        _ => 1,
    };
    // Bits as in the record: by their names' place in the record's lists.
    let names = file.extra.get("unobservable").and_then(|v| v.as_array());
    for name in names.into_iter().flatten().filter_map(|n| n.as_str()) {
        let bit = |names: &[&str]| names.iter().position(|n| *n == name).map(|i| 1 << i);
        r.unobservable |= bit(&PARAMETER_NAMES).unwrap_or(0);
        r.thermal_unobservable |= bit(&THERMAL_NAMES).unwrap_or(0);
    }
    if let Some(thermal) = &file.thermal {
        r.thermal = thermal.model as u32;
        r.temp_range = thermal.range.unwrap_or([f64::NAN; 2]);
        let std = &file.std["thermal"];
        let terms = [
            ("scale", &mut r.std_thermal_scale),
            ("bias", &mut r.std_thermal_bias),
            ("bias2", &mut r.std_thermal_bias2),
        ];
        for (key, out) in terms {
            for (axis, v) in out.iter_mut().enumerate() {
                *v = std[key][axis].as_f64().unwrap_or(0.0);
            }
        }
    }
    r
}

/// The most suspect slide (see `calib::outliers`), named as the operator gave it, with what
/// to do about it.
fn suspect_line(record: &CalibrationRecord) -> Option<String> {
    if record.suspects == 0 {
        return None;
    }
    let reference = crate::io::references::Reference::Slide {
        direction: record.suspect_direction.into(),
        distance: record.suspect_distance,
    };
    let more = match record.suspects {
        1 => String::new(),
        n => format!(" (and {} more)", n - 1),
    };
    Some(format!(
        "suspect: reference {n} ({}; motion {n}, {:.2}-{:.2} s) residual {:.4} m, an outlier \
         among the slides (modified z {:.1}){more}; if misread, make it `ignore` and calibrate again",
        crate::io::references::describe(&reference),
        record.suspect_t0,
        record.suspect_t1,
        record.suspect_residual,
        record.suspect_score,
        n = record.suspect_reference,
    ))
}

/// Rests the view lists one by one; a longer session (a looped or day-long run) is counted by
/// face, with the latest listed, so the view keeps its height.
const RESTS_LISTED: usize = 24;
/// The latest rests a long session's view lists.
const LATEST_LISTED: usize = 12;

/// The rests and their faces, from the estimator's file: every rest while there are few
/// (`rests  1 +z rail 0.6°, 2 +x marked 0.9°, ...`), else their count per face and the
/// latest; the rests still waiting for a reference, and those counted by the magnitude of
/// gravity only, as ranges.
fn rest_face_lines(file: &CalibrationFile) -> Vec<String> {
    let Some(rests) = file.extra.get("rests").and_then(|r| r.as_array()) else {
        return Vec::new();
    };
    let mut undeclared = Vec::new();
    let mut waiting = Vec::new();
    let mut faces: BTreeMap<&str, usize> = BTreeMap::new();
    let mut largest_angle = 0.0f64;
    let mut entries = Vec::new();
    for (i, rest) in rests.iter().enumerate() {
        let number = i + 1;
        let (face, by) = (rest["face"].as_str(), rest["by"].as_str());
        let degrees = rest["angle"].as_f64();
        let angle = degrees.map_or("–".into(), |a| format!("{a:.1}°"));
        match (face, by) {
            (Some(face), Some("undeclared")) => {
                undeclared.push(number);
                entries.push(format!("{number} none ({angle} off {face})"));
            }
            (Some(face), Some(by)) => {
                *faces.entry(face).or_default() += 1;
                largest_angle = largest_angle.max(degrees.unwrap_or(0.0));
                entries.push(format!("{number} {face} {by} {angle}"));
            }
            _ => waiting.push(number),
        }
    }
    let mut lines = if rests.len() <= RESTS_LISTED {
        listed("rests", &entries)
    } else {
        let counts: Vec<String> = faces.iter().map(|(f, n)| format!("{f} {n}")).collect();
        let mut summary = format!(
            "rests  {} with a face ({}), up to {largest_angle:.1}° off it",
            faces.values().sum::<usize>(),
            counts.join(", ")
        );
        if !undeclared.is_empty() {
            summary.push_str(&format!("; {} undeclared", undeclared.len()));
        }
        let mut lines = vec![summary];
        lines.extend(listed(
            "latest",
            &entries[entries.len().saturating_sub(LATEST_LISTED)..],
        ));
        lines
    };
    if !waiting.is_empty() {
        lines.push(format!(
            "waiting for a reference: rest {}",
            ranges(&waiting)
        ));
    }
    if !undeclared.is_empty() {
        lines.push(format!(
            "undeclared (gravity magnitude only): rest {}",
            ranges(&undeclared)
        ));
    }
    lines
}

/// The widest line [`listed`] makes, in characters: a log's line stays readable with its
/// `[pipeline] ` prefix. A terminal narrower than this cuts the view's lines at its width.
const LIST_WIDTH: usize = 100;

/// `entries` joined by commas into lines of at most [`LIST_WIDTH`], the first labelled.
fn listed(label: &str, entries: &[String]) -> Vec<String> {
    let mut lines: Vec<String> = Vec::new();
    for entry in entries {
        match lines.last_mut() {
            Some(line) if line.chars().count() + 2 + entry.chars().count() <= LIST_WIDTH => {
                line.push_str(", ");
                line.push_str(entry);
            }
            _ => {
                let label = if lines.is_empty() { label } else { "" };
                lines.push(format!("{label:<6} {entry}"));
            }
        }
    }
    lines
}

/// Ranges [`ranges`] shows: a day-long run's scattered rests would make the line grow for ever;
/// the latest are the ones to look at.
const RANGES_SHOWN: usize = 12;

/// Increasing numbers as ranges, `3, 5–9, 12`; past [`RANGES_SHOWN`] ranges the latest, after
/// how many were left out.
fn ranges(numbers: &[usize]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut k = 0;
    while k < numbers.len() {
        let start = k;
        while k + 1 < numbers.len() && numbers[k + 1] == numbers[k] + 1 {
            k += 1;
        }
        out.push(match k - start {
            0 => numbers[start].to_string(),
            _ => format!("{}–{}", numbers[start], numbers[k]),
        });
        k += 1;
    }
    match out.len().checked_sub(RANGES_SHOWN) {
        Some(left_out) if left_out > 0 => {
            format!("({left_out} earlier) {}", out[left_out..].join(", "))
        }
        _ => out.join(", "),
    }
}

/// Motions, references and equations so far, as the estimator last published them: it
/// publishes whenever a motion or a reference arrives, so this follows the detector live.
fn progress_line(record: &CalibrationRecord) -> String {
    format!(
        "motions {} seen, {} without a reference; references {}; equations {} ({} rejected)",
        record.motions,
        record.motions_without_reference(),
        record.references,
        record.equations,
        record.rejected
    )
}

/// `T`, `S` (as the model fits it) and `b`, each value with its standard deviation.
fn estimate_table(r: &CalibrationRecord) -> Vec<String> {
    // Scale factors near 1 read best fixed; second-order terms near 1e-4 in exponent form.
    let row = |label: &str, values: &[f64], std: &[f64], exponent: bool| {
        let values: Vec<String> = values
            .iter()
            .map(|v| match exponent {
                // `+1.7773e-4` and `+0.0000e0` in one column.
                true => format!("{:<10}", format!("{v:+.4e}")),
                false => format!("{v:+.6}"),
            })
            .collect();
        let std: Vec<String> = std.iter().map(|v| format!("{v:.1e}")).collect();
        format!("{label:<6} {}  ± {}", values.join(" "), std.join(" "))
    };
    let matrix = |label: &str, values: &[f64; 9], std: &[f64; 9], exponent: bool| {
        (0..3)
            .map(|i| {
                let label = if i == 0 { label } else { "" };
                let span = 3 * i..3 * i + 3;
                row(label, &values[span.clone()], &std[span], exponent)
            })
            .collect::<Vec<_>>()
    };
    let mut lines: Vec<String> = matrix("T", &r.t_matrix, &r.std_t, false);
    let diagonal = |m: &[f64; 9]| [m[0], m[4], m[8]];
    match r.model_kind() {
        ModelKind::Linear => {}
        ModelKind::Quadratic => lines.push(row(
            "S diag",
            &diagonal(&r.s_matrix),
            &diagonal(&r.std_s),
            true,
        )),
        ModelKind::Full => lines.extend(matrix("S", &r.s_matrix, &r.std_s, true)),
    }
    lines.push(row("b", &r.b, &r.std_b, false));
    let thermal = r.thermal_kind();
    if thermal != Thermal::None {
        let range = match r.temperature_range() {
            Some([low, high]) => format!("rests {low:.1}–{high:.1} °C"),
            None => "no rest with a temperature yet".into(),
        };
        lines.push(format!(
            "thermal {thermal}, about T_ref {:.2} °C; {range}",
            r.t_ref
        ));
        lines.push(row("dT/°C", &r.thermal_scale, &r.std_thermal_scale, true));
        lines.push(row("db/°C", &r.thermal_bias, &r.std_thermal_bias, true));
        if thermal == Thermal::Quadratic {
            lines.push(row("d2b", &r.thermal_bias2, &r.std_thermal_bias2, true));
        }
    }
    lines
}

/// The largest standard deviation as an error of a 1 g reading, m/s^2: `T·g`, `S·g²`, `b`,
/// and the thermal terms' at the end of the rests' temperature range farthest from T_ref
/// (`dT·g·ΔT`, `db·ΔT`, `d2b·ΔT²`).
fn worst_error(r: &CalibrationRecord) -> f64 {
    let t = r.std_t.iter().map(|s| s * r.g);
    let s = r.std_s.iter().map(|s| s * r.g * r.g);
    let dt = match (r.thermal_kind(), r.temperature_range()) {
        (Thermal::None, _) | (_, None) => 0.0,
        (_, Some([low, high])) => f64::max((low - r.t_ref).abs(), (high - r.t_ref).abs()),
    };
    let thermal = (r.std_thermal_scale.iter().map(|s| s * r.g * dt))
        .chain(r.std_thermal_bias.iter().map(|s| s * dt))
        .chain(r.std_thermal_bias2.iter().map(|s| s * dt * dt));
    t.chain(s).chain(r.std_b).chain(thermal).fold(0.0, f64::max)
}

/// Columns and rows of the terminal on stderr.
fn terminal_size() -> Option<(usize, usize)> {
    // SAFETY: TIOCGWINSZ fills a winsize, which is plain data.
    let mut size: libc::winsize = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::ioctl(2, libc::TIOCGWINSZ, &mut size) };
    (rc == 0 && size.ws_col > 0 && size.ws_row > 0)
        .then(|| (size.ws_col as usize, size.ws_row as usize))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The thermal terms' σ count at the end of the range farthest from T_ref: a scale slope
    /// known to 1e-5/°C over 10–50 °C about 25 °C is 1e-5·g·25 at 1 g.
    #[test]
    fn the_worst_error_takes_the_thermal_terms_at_the_far_end_of_the_range() {
        let mut model = crate::calib::model::Model::identity();
        model.thermal = Some(crate::calib::model::Drift {
            t_ref: 25.0,
            ..Default::default()
        });
        let mut record = CalibrationRecord::from_model(&model, 9.80665);
        record.std_b = [1e-4; 3];
        record.std_thermal_scale = [0.0, 1e-5, 0.0];
        assert_eq!(
            worst_error(&record),
            1e-4,
            "no range: no temperature to take them at"
        );
        record.temp_range = [10.0, 50.0];
        assert!((worst_error(&record) - 1e-5 * 9.80665 * 25.0).abs() < 1e-15);
        record.thermal = 0;
        assert_eq!(
            worst_error(&record),
            1e-4,
            "a plain estimate has no thermal terms"
        );
    }

    #[test]
    fn ranges_join_consecutive_numbers() {
        assert_eq!(ranges(&[3, 5, 6, 7, 8, 9, 12]), "3, 5–9, 12");
        assert_eq!(ranges(&[1]), "1");
        assert_eq!(ranges(&[]), "");
        let scattered: Vec<usize> = (1..=30).map(|k| 2 * k).collect();
        assert_eq!(
            ranges(&scattered),
            "(18 earlier) 38, 40, 42, 44, 46, 48, 50, 52, 54, 56, 58, 60"
        );
    }

    /// A long session's view keeps its height: faces counted, the latest listed, the rests
    /// waiting for a reference as a range.
    #[test]
    fn a_long_session_counts_its_rests_by_face() {
        let rest = |face: &str| serde_json::json!({"face": face, "by": "marked", "angle": 0.5});
        let mut rests: Vec<serde_json::Value> =
            (0..40).map(|i| rest(["+z", "-x"][i % 2])).collect();
        rests.extend(
            (0..2).map(|_| serde_json::json!({"face": "+x", "by": "undeclared", "angle": 9.0})),
        );
        rests.extend((0..500).map(|_| serde_json::json!({})));
        let mut file = CalibrationFile::from_model(
            &crate::calib::model::Model::identity(),
            crate::calib::model::STANDARD_GRAVITY,
        );
        file.extra.insert("rests".into(), rests.into());
        let lines = rest_face_lines(&file);
        assert_eq!(
            lines[0],
            "rests  40 with a face (+z 20, -x 20), up to 0.5° off it; 2 undeclared"
        );
        assert!(
            lines[1].starts_with("latest 31 +z marked 0.5°, 32 -x marked 0.5°"),
            "{lines:?}"
        );
        assert_eq!(
            lines[lines.len() - 2],
            "waiting for a reference: rest 43–542"
        );
        assert_eq!(
            lines.last().unwrap(),
            "undeclared (gravity magnitude only): rest 41–42"
        );
        assert!(
            lines.iter().all(|l| l.chars().count() <= LIST_WIDTH),
            "{lines:?}"
        );
        assert_eq!(lines.len(), 6, "{lines:?}");
        // A short one lists every rest.
        file.extra
            .insert("rests".into(), serde_json::json!([rest("+z"), {}]));
        assert_eq!(
            rest_face_lines(&file),
            ["rests  1 +z marked 0.5°", "waiting for a reference: rest 2"]
        );
    }
}
