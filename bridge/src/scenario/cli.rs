//! `flotilla simulate` arguments and entry point.

use std::path::PathBuf;

use anyhow::Context;

use super::{Isa, RunOptions, SpecFigures};
use crate::config::Config;
use crate::control::{Law, ReferencePath};

/// Which law to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LawArg {
    /// The proposed law with the auxiliary dynamic system (Eq. 51).
    Proposed,
    /// The comparison law without it (Eq. 70).
    Nadsc,
}

/// Arguments of `flotilla simulate`.
#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// The scenario config (TOML); default: the embedded paper scenario (config/paper.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Output directory for metrics.json, trajectory.csv and the PNG plots.
    #[arg(long, default_value = "out/simulate")]
    pub out: PathBuf,
    /// Control law (default: the config's scenario.law).
    #[arg(long, value_enum)]
    pub law: Option<LawArg>,
    /// Remove the actuator limits, in the plant and the controller.
    #[arg(long)]
    pub unsaturated: bool,
    /// Switch the RBF network off (W_hat = 0).
    #[arg(long)]
    pub no_network: bool,
    /// Simulated time in seconds (default: the config's scenario.duration_s).
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Do not write the PNG plots (metrics.json and trajectory.csv only).
    #[arg(long)]
    pub no_plots: bool,
    /// Step the boats on at most this many threads, as a pipeline of stages that hear only
    /// earlier stages (default: one per available core; a graph with cycles may use fewer).
    /// The results are the same for any number.
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..=1024))]
    pub threads: Option<u64>,
    /// The instruction set the boats are stepped on: `portable` (plain x86-64) or `x86-64-v3`
    /// (AVX2 and FMA; refused where the processor lacks them). Default: the widest this
    /// processor runs. The results are the same on each; the chosen one is `stepping_isa` in
    /// metrics.json.
    #[arg(long, value_parser = parse_isa)]
    pub isa: Option<Isa>,
}

fn parse_isa(s: &str) -> Result<Isa, String> {
    Isa::from_name(s).ok_or_else(|| {
        let names: Vec<&str> = Isa::ALL.iter().map(|i| i.name()).collect();
        format!("must be one of {}", names.join(", "))
    })
}

/// Run `flotilla simulate`: validate, simulate, write outputs, print a summary table.
///
/// # Errors
/// A refused config, a failed run, or outputs that cannot be written.
pub fn run(args: SimulateArgs) -> anyhow::Result<()> {
    let config = match &args.config {
        Some(path) => Config::load(path)?,
        None => Config::paper(),
    };
    let options = RunOptions {
        law: args.law.map(|l| match l {
            LawArg::Proposed => Law::Proposed,
            LawArg::Nadsc => Law::Nadsc,
        }),
        saturated: args.unsaturated.then_some(false),
        network: args.no_network.then_some(false),
        duration_s: args.duration_s,
        progress: true,
        threads: args.threads.and_then(|t| usize::try_from(t).ok()),
        isa: args.isa,
    };
    let threads = super::stepping_threads(&config, &options)?;
    let result =
        super::run(&config, &options).with_context(|| format!("simulating {}", config.origin))?;
    let written = if args.no_plots {
        std::fs::create_dir_all(&args.out)
            .with_context(|| format!("creating {}", args.out.display()))?;
        write_data_only(&result, &args.out)?
    } else {
        super::write_outputs(&result, &args.out)?
    };
    let m = &result.metrics;
    // The spec's figures are for the paper scenario at 1 ms: show them only beside such a run.
    let paper_like = matches!(config.leader, ReferencePath::Paper)
        && config.boats.len() == 6
        && (m.step_s - 0.001).abs() < 1e-12
        && (m.sim_time_s - 400.0).abs() < 1e-6;
    let spec = paper_like
        .then(|| SpecFigures::for_run(&m.law, m.saturated, m.network))
        .flatten();
    println!("{}", m.summary_table(spec.as_ref()));
    println!(
        "stepped {:.1} s of simulated time in {:.3} s wall on {threads} thread{} ({})",
        m.sim_time_s,
        m.wall_time_s,
        if threads == 1 { "" } else { "s" },
        m.stepping_isa.as_deref().unwrap_or("?")
    );
    for f in written {
        println!("wrote {}", f.display());
    }
    if !m.completed {
        anyhow::bail!(
            "the run stopped early: {}",
            m.stop_reason.as_deref().unwrap_or("unknown reason")
        );
    }
    Ok(())
}

fn write_data_only(
    result: &super::RunResult,
    dir: &std::path::Path,
) -> anyhow::Result<Vec<PathBuf>> {
    let metrics = dir.join("metrics.json");
    std::fs::write(
        &metrics,
        serde_json::to_string_pretty(&result.metrics)? + "\n",
    )
    .with_context(|| format!("writing {}", metrics.display()))?;
    let csv = dir.join("trajectory.csv");
    let file = std::fs::File::create(&csv).with_context(|| format!("writing {}", csv.display()))?;
    result
        .trajectory
        .write_csv(file)
        .with_context(|| format!("writing {}", csv.display()))?;
    Ok(vec![metrics, csv])
}
