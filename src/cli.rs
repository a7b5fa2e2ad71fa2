//! The command line's grammar, in the library so that tests can parse the commands the docs
//! show against it (`tests/docs.rs`) without running them.

use clap::{Parser, Subcommand};

use crate::commands;

#[derive(Parser, Debug)]
#[command(
    name = "calflow",
    version,
    about = "Online calibration of MEMS accelerometers"
)]
pub struct Cli {
    /// Without a command, `calflow` runs the default pipeline (`calflow run`).
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Run a pipeline (default: the one named in config.toml).
    Run(commands::run::RunArgs),
    /// Show running pipelines: stages (pid, state, restarts), streams and rates.
    List(commands::list::ListArgs),
    /// Print a running stream.
    Tap(commands::tap::TapArgs),
    /// Write a running stream of samples to a replayable CSV, reporting every sample lost.
    Record(commands::record::RecordArgs),
    /// Calibrate from a recording, without processes.
    Calibrate(commands::calibrate::CalibrateArgs),
    /// Correct a sample file with a calibration or a network.
    Apply(commands::apply::ApplyArgs),
    /// Train the paper's network (or a residual one) on a two-axis-table recording.
    Train(commands::train::TrainArgs),
    /// Simulate an experiment: rail slides and tumble, or the two-axis table.
    Sim(commands::sim::SimArgs),
    /// Noise figures of a static recording: Allan deviation, noise density, random walk.
    Allan(commands::allan::AllanArgs),
    /// Write an HTML report of a calibration: convergence, residuals, accuracy, figures.
    Report(commands::report::ReportArgs),
    /// Tell the estimator what the last motion was: a slide, a turn, or neither.
    Mark(commands::mark::MarkArgs),
    /// Print a stage's log from a run on a terminal (kept after the run).
    Logs(commands::logs::LogsArgs),
    /// Run one stage of a pipeline (started by `calflow run`, not by hand).
    #[command(hide = true)]
    Stage(commands::stage::StageArgs),
}

impl Cli {
    /// Runs the parsed command.
    pub fn execute(&self) -> anyhow::Result<()> {
        let default_run = Command::Run(commands::run::RunArgs::default());
        match self.command.as_ref().unwrap_or(&default_run) {
            Command::Run(args) => commands::run::run(args),
            Command::List(args) => commands::list::run(args),
            Command::Tap(args) => commands::tap::run(args),
            Command::Record(args) => commands::record::run(args),
            Command::Sim(args) => commands::sim::run(args),
            Command::Train(args) => commands::train::run(args),
            Command::Apply(args) => commands::apply::run(args),
            Command::Mark(args) => commands::mark::run(args),
            Command::Logs(args) => commands::logs::run(args),
            Command::Calibrate(args) => commands::calibrate::run(args),
            Command::Report(args) => commands::report::run(args),
            Command::Allan(args) => commands::allan::run(args),
            Command::Stage(args) => commands::stage::run(args),
        }
    }
}
