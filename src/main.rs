//! The command line, nothing else: the grammar is `calflow::cli`, each subcommand's body
//! lives in `calflow::commands`.

use clap::error::ErrorKind;
use clap::Parser;

use calflow::cli::Cli;

fn main() {
    calflow::runtime::init_logging();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        // Help and version as clap prints them (`calflow` alone: the help, exit 2).
        Err(e)
            if !e.use_stderr()
                || e.kind() == ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand =>
        {
            e.exit()
        }
        Err(e) => {
            let args: Vec<String> = std::env::args().collect();
            eprintln!("{}", calflow::cli::usage_error_line(&e, &args));
            std::process::exit(2);
        }
    };
    if let Err(e) = cli.execute() {
        eprintln!("error: {}", calflow::io::text::error_line(&e));
        std::process::exit(1);
    }
}
