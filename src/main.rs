//! The command line, nothing else: the grammar is `calflow::cli`, each subcommand's body
//! lives in `calflow::commands`.

use clap::Parser;

use calflow::cli::Cli;

fn main() {
    calflow::runtime::init_logging();
    let cli = Cli::parse();
    if let Err(e) = cli.execute() {
        eprintln!("error: {}", calflow::io::text::error_line(&e));
        std::process::exit(1);
    }
}
