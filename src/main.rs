//! The `portplan` binary: parse arguments, run, report errors as `{:#}` of the chain, exit by error class.

use clap::Parser;

fn main() {
    let cli = portplan::cli::Cli::parse();
    if let Err(err) = portplan::cli::run(cli) {
        eprintln!("error: {err:#}");
        std::process::exit(portplan::error::exit_code(&err));
    }
}
