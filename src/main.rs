use clap::Parser;

fn main() -> std::process::ExitCode {
    sim_eval::cli::main(sim_eval::cli::Cli::parse())
}
