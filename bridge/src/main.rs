//! `flotilla`: the guidance bridge binary. `main` only parses and dispatches.

use clap::{Parser, Subcommand};

/// MAVLink guidance bridge that drives a swarm of autopilot boats in formation.
#[derive(Debug, Parser)]
#[command(name = "flotilla", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run a scenario in process (no sockets): metrics.json, trajectory.csv and plots.
    Simulate(flotilla::scenario::cli::SimulateArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Simulate(args) => flotilla::scenario::cli::run(args),
    }
}
