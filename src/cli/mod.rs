//! The command line: [`args`] parses (clap derive), [`commands`] runs, and [`main`] maps the
//! outcome to the process exit status. `main.rs` only parses and calls [`main`].
//!
//! Exit status: 0 on success; 1 when a command fails (`run`, `train`, `eval`, `compare`, …)
//! or when `check` finds a regression; 2 when `check` itself cannot run (a bad baseline, a
//! missing data root, …) and for command-line usage errors (clap).

pub mod args;
pub mod commands;

use std::process::ExitCode;

pub use args::Cli;
use args::Command;

/// Exit status of a failed command, and of a `check` regression.
pub const EXIT_FAILURE: u8 = 1;
/// Exit status of a `check` that could not run.
pub const EXIT_CHECK_ERROR: u8 = 2;

/// Print an error chain on stderr.
fn report(e: &anyhow::Error) {
    eprintln!("error: {e:#}");
}

/// Run a parsed command line and return the process exit status.
pub fn main(cli: Cli) -> ExitCode {
    let py = cli.python_env;
    let result = match cli.command {
        Command::Check(a) => {
            return match commands::check(a, py) {
                Ok(true) => ExitCode::SUCCESS,
                Ok(false) => ExitCode::from(EXIT_FAILURE),
                Err(e) => {
                    report(&e);
                    ExitCode::from(EXIT_CHECK_ERROR)
                }
            };
        }
        Command::Train(a) => commands::train(a, py),
        Command::Eval(a) => commands::eval(a),
        Command::Compare(a) => commands::compare(a),
        Command::Run(a) => commands::run(a, py),
        Command::Calibrate(a) => commands::calibrate(a, py),
        Command::Merge(a) => commands::merge(a),
        Command::List => commands::list(),
        Command::RecordArtifacts(a) => commands::record_artifacts(a, py),
        Command::Bench(a) => commands::bench(a, py),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            report(&e);
            ExitCode::from(EXIT_FAILURE)
        }
    }
}
