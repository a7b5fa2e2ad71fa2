//! The command line's grammar, in the library so that tests can parse the commands the docs
//! show against it (`tests/docs.rs`) without running them.

use clap::{CommandFactory, Parser, Subcommand};

use crate::commands;

#[derive(Parser, Debug)]
#[command(
    name = "calflow",
    version,
    about = "Online calibration of MEMS accelerometers",
    // `calflow` alone is a usage error that shows what there is to do.
    arg_required_else_help = true
)]
pub struct Cli {
    /// Run in the iceoryx2 domain NAME: shared memory apart from every other domain's, so
    /// that launchers on one machine meet only over Zenoh (docs/hosts.md). Stages inherit it.
    #[arg(long, global = true, value_name = "NAME")]
    pub domain: Option<String>,
    #[command(subcommand)]
    pub command: Command,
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
        if let Some(domain) = &self.domain {
            crate::runtime::domain::enter(domain).map_err(anyhow::Error::msg)?;
        }
        match &self.command {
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

/// A usage error in one line, as every error a user can cause is: clap's message with what
/// it lists under it (missing arguments, possible values) and its tip, and which command's
/// help to see (`error: unexpected argument '--cout' found; tip: a similar argument exists:
/// '--count' (see `calflow tap --help`)`). `args` is the command line that failed.
pub fn usage_error_line(error: &clap::Error, args: &[String]) -> String {
    let text = error.to_string();
    let mut lines = text.lines().map(str::trim).filter(|l| !l.is_empty());
    let mut out = lines
        .next()
        .unwrap_or("error: bad command line")
        .to_string();
    let (mut listed, mut tips) = (Vec::new(), Vec::new());
    for line in lines.take_while(|l| !l.starts_with("Usage:")) {
        if let Some(tip) = line.strip_prefix("tip:") {
            tips.push(tip.trim());
        } else if !line.starts_with("For more information") {
            listed.push(line);
        }
    }
    if !listed.is_empty() {
        out.push_str(&format!(" {}", listed.join(", ")));
    }
    for tip in tips {
        out.push_str(&format!("; tip: {tip}"));
    }
    format!("{out} (see `{} --help`)", command_path(args))
}

/// The (sub)command `args` name, as far as they name one: `calflow mark slide`.
fn command_path(args: &[String]) -> String {
    let mut command = Cli::command();
    let mut path = vec!["calflow".to_string()];
    for arg in args.iter().skip(1).filter(|a| !a.starts_with('-')) {
        match command.find_subcommand(arg) {
            Some(sub) => {
                path.push(sub.get_name().to_string());
                let sub = sub.clone();
                command = sub;
            }
            // An option's value: a subcommand may follow.
            None if command.has_subcommands() => continue,
            None => break,
        }
    }
    path.join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn usage_error(args: &[&str]) -> String {
        let error = Cli::try_parse_from(args).expect_err("a usage error");
        let args: Vec<String> = args.iter().map(|a| a.to_string()).collect();
        usage_error_line(&error, &args)
    }

    #[test]
    fn usage_errors_are_one_line_naming_the_help() {
        assert_eq!(
            usage_error(&["calflow", "tap", "correct", "--cout", "5"]),
            "error: unexpected argument '--cout' found; tip: a similar argument exists: \
             '--count' (see `calflow tap --help`)"
        );
        assert_eq!(
            usage_error(&["calflow", "mark", "slide", "--axis", "x"]),
            "error: the following required arguments were not provided: --distance <DISTANCE> \
             (see `calflow mark slide --help`)"
        );
        assert_eq!(
            usage_error(&["calflow", "sim", "table-train"]),
            "error: the following required arguments were not provided: --seed <SEED>, \
             --out <OUT> (see `calflow sim --help`)"
        );
        assert_eq!(
            usage_error(&["calflow", "tap", "--count", "x", "correct"]),
            "error: invalid value 'x' for '--count <COUNT>': invalid digit found in string \
             (see `calflow tap --help`)"
        );
        assert_eq!(
            usage_error(&["calflow", "--domain", "d", "tap", "--format", "jsn", "correct"]),
            "error: invalid value 'jsn' for '--format <FORMAT>' [possible values: csv, json]; \
             tip: a similar value exists: 'json' (see `calflow tap --help`)"
        );
    }

    #[test]
    fn calflow_alone_shows_the_help() {
        let error = Cli::try_parse_from(["calflow"]).expect_err("no command");
        assert_eq!(
            error.kind(),
            clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
        );
        assert_eq!(error.exit_code(), 2);
        assert!(error.to_string().contains("Commands:"), "{error}");
    }
}
