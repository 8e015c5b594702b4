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
    /// Drive real (or simulated) autopilot boats in formation over MAVLink.
    Run(flotilla::runtime::cli::RunArgs),
    /// The paper's swarm on simulated boats over loopback UDP, with metrics and plots.
    Demo(flotilla::runtime::cli::DemoArgs),
    /// Print a lattice swarm of N boats (bounded in-degree) as a config, for scale runs.
    ScaleConfig(flotilla::scale::ScaleConfigArgs),
    /// Plot tests/scale/measure.sh results: bridge cost and latency against N and D.
    ScalePlot(flotilla::scale::ScalePlotArgs),
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Simulate(args) => flotilla::scenario::cli::run(args),
        Command::Run(args) => flotilla::runtime::cli::run(args),
        Command::Demo(args) => flotilla::runtime::cli::demo(args),
        Command::ScaleConfig(args) => flotilla::scale::run_scale_config(args),
        Command::ScalePlot(args) => flotilla::scale::run_scale_plot(args),
    }
}
