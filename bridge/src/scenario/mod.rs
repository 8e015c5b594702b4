//! The paper scenario in process (`flotilla simulate`): metrics, trajectory log and plots.
//!
//! Section 5 of the paper, as restored in `shared/spec/control-law.md`: one simulated
//! Cybership II ([`flotilla_sim::physics::Vessel`], Eq. 12) per follower, the control core's
//! [`Swarm`] (Eqs. 22-51, or NADSC, Eq. 70), the leader's path (Eq. 69), all stepped at one
//! fixed `scenario.step_s` without sockets or clocks. At each step `t_k` every boat's pose is
//! measured (heading wrapped to (-pi, pi] as real telemetry gives it), the swarm computes the
//! forces (its internal states integrated over the `step_s` since the previous call; the first
//! call, at t = 0, integrates nothing), and each plant integrates them over
//! `[t_k, t_k + step_s]` with RK4.
//!
//! This is a sampled-data loop: each force is held over one step, as on a real boat. The
//! proposed law does not care (at 1 ms and at 0.25 ms it gives the spec's figures), but NADSC,
//! whose first-order filter has the time constant iota = 1 ms, does: saturated it settles in
//! about 51 s at 1 ms and 75 s at 0.25 ms (spec, from a continuous-time simulation: 84.9 s);
//! unsaturated its initial kick (tens of kN held for a whole step) overshoots, and it settles in
//! about 60 s at 1 ms and 39 s at 0.25 ms (spec 1.3 s).
//!
//! The boats are stepped on up to one thread per core, as a pipeline of stages that hear only
//! earlier stages ([`pipeline`]); every thread count gives the same run, bit for bit.
//!
//! [`run`] returns the metrics (computed every step, see [`metrics`]) and a [`Trajectory`]
//! logged every `scenario.log_every_s`; [`write_outputs`] writes `metrics.json`,
//! `trajectory.csv` and the PNG plots of the paper's Figures 4-8. Metrics and plots also work
//! on any recorded [`Trajectory`] (`flotilla demo` builds one from telemetry).

pub mod cli;
mod huge_pages;
pub mod isa;
pub mod metrics;
pub mod pipeline;
pub mod plots;
pub mod trajectory;

use std::path::{Path, PathBuf};
use std::time::Instant;

use flotilla_sim::physics::Vessel;
use nalgebra::Vector3;

pub use isa::Isa;
pub use metrics::{BoatMetrics, Metrics, MetricsAccumulator, SpecFigures};
pub use trajectory::{wrap_pi, BoatSample, Trajectory};

use crate::config::Config;
use crate::control::{Law, Swarm, SwarmError};

type Vec3 = Vector3<f64>;

/// Overrides of the config's `[scenario]` for one run (the command-line switches).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RunOptions {
    /// `--law`.
    pub law: Option<Law>,
    /// `--unsaturated` gives `Some(false)`: no actuator limits in plant and controller.
    pub saturated: Option<bool>,
    /// `--no-network` gives `Some(false)`: W_hat = 0.
    pub network: Option<bool>,
    /// `--duration-s`.
    pub duration_s: Option<f64>,
    /// Show a progress bar on stderr (hidden when stderr is not a terminal).
    pub progress: bool,
    /// `--threads`: at most this many threads step the boats (a pipeline of stages, see
    /// [`pipeline`]; same results for any number). `None`: one per available core.
    pub threads: Option<usize>,
    /// `--isa`: the instruction set the stepping runs on ([`isa`]; same results on each).
    /// `None`: the widest this processor runs.
    pub isa: Option<Isa>,
}

/// What a run produced.
#[derive(Debug, Clone)]
pub struct RunResult {
    /// The figures (computed at every step).
    pub metrics: Metrics,
    /// The log (every `log_every_s`).
    pub trajectory: Trajectory,
}

/// Why a scenario cannot run or its outputs cannot be written.
#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    /// A boat has no `initial` pose, which a simulation needs.
    #[error("{origin}: boat[{boat}].initial: required to simulate (m, m, rad)", boat = .boat + 1)]
    MissingInitial {
        /// Config origin.
        origin: String,
        /// 0-based boat.
        boat: usize,
    },
    /// A bad override.
    #[error("{option}: {rule}")]
    BadOption {
        /// The option.
        option: &'static str,
        /// The rule.
        rule: String,
    },
    /// The control core refused the setup.
    #[error("control core: {0}")]
    Swarm(#[from] SwarmError),
    /// Writing an output failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
    /// Drawing a plot failed.
    #[error("{path}: cannot draw plot: {reason}")]
    Plot {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

/// Run the scenario described by `config` with `options` applied.
///
/// The loop does not allocate: the log is sized before the first step. A controller error
/// (the barrier broken, a non-finite state) stops the run early; the result says so in
/// `metrics.completed` and `metrics.stop_reason`, and holds everything up to that step.
///
/// # Errors
/// A boat without `initial`, a bad override, or a setup the control core refuses.
pub fn run(config: &Config, options: &RunOptions) -> Result<RunResult, ScenarioError> {
    let mut cfg = config.clone();
    if let Some(law) = options.law {
        cfg.scenario.law = law;
    }
    if let Some(s) = options.saturated {
        cfg.scenario.saturated = s;
        cfg.vessel.saturated = s;
    }
    if let Some(n) = options.network {
        cfg.scenario.network = n;
    }
    if let Some(d) = options.duration_s {
        if !(d.is_finite() && d > 0.0) {
            return Err(ScenarioError::BadOption {
                option: "--duration-s",
                rule: format!("must be > 0 (got {d})"),
            });
        }
        cfg.scenario.duration_s = d;
    }
    let n = cfg.boats.len();
    let mut etas: Vec<Vec3> = Vec::with_capacity(n);
    for (i, b) in cfg.boats.iter().enumerate() {
        let eta = b.initial.ok_or_else(|| ScenarioError::MissingInitial {
            origin: cfg.origin.clone(),
            boat: i,
        })?;
        etas.push(eta);
    }
    let sc = cfg.scenario;
    let dt_s = sc.step_s;
    let steps = (sc.duration_s / dt_s).round() as usize;
    let log_every = ((sc.log_every_s / dt_s).round() as usize).max(1);
    let rows = steps / log_every + 1;

    let vessels: Vec<Vessel> = (0..n).map(|i| cfg.plant_at_rest(i, etas[i])).collect();
    let mbars: Vec<_> = cfg.boats.iter().map(|b| b.mbar).collect();
    let swarm = Swarm::new(cfg.swarm_params())?;
    for (eta, v) in etas.iter_mut().zip(&vessels) {
        *eta = pipeline::measured(v);
    }

    let names: Vec<String> = cfg.boats.iter().map(|b| b.name.clone()).collect();
    let offsets: Vec<Vec3> = cfg.boats.iter().map(|b| b.offset).collect();
    let tau_limit = cfg
        .boats
        .iter()
        .fold(Vec3::repeat(f64::INFINITY), |m, b| m.inf(&b.tau_max));
    let k_b = cfg.controller.gains.k_b;
    let law = sc.law.as_str();
    let mut trajectory = Trajectory::with_capacity(
        names.clone(),
        offsets.clone(),
        k_b,
        tau_limit,
        law,
        sc.saturated,
        sc.network,
        dt_s,
        rows,
    );
    let mut acc = MetricsAccumulator::new(names, offsets, k_b, tau_limit);
    let threads = threads(options)?;
    let isa = isa(options)?;

    let bar = progress_bar(options.progress, steps as u64);
    let started = Instant::now();
    let ended = pipeline::run(
        pipeline::Plan {
            swarm: &swarm,
            leader: &cfg.leader,
            eta0: &etas,
            vessels,
            mbars,
            steps,
            dt_s,
            isa,
        },
        threads,
        pipeline::Sink {
            acc: &mut acc,
            trajectory: &mut trajectory,
            bar: &bar,
            bar_every: (steps / 400).max(1),
            log_every,
        },
    )?;
    let (stop_reason, k_done) = (ended.stop_reason, ended.k_done);
    let wall_time_s = started.elapsed().as_secs_f64();
    bar.finish_and_clear();
    let completed = stop_reason.is_none() && k_done == steps;
    let mut metrics = acc.finish(
        law,
        sc.saturated,
        sc.network,
        dt_s,
        wall_time_s,
        completed,
        stop_reason,
    );
    metrics.stepping_isa = Some(isa.name().to_owned());
    Ok(RunResult {
        metrics,
        trajectory,
    })
}

/// `options.isa` if this processor runs it, or the widest it runs.
fn isa(options: &RunOptions) -> Result<Isa, ScenarioError> {
    match options.isa {
        Some(isa) if !isa.available() => Err(ScenarioError::BadOption {
            option: "--isa",
            rule: format!(
                "{isa} is not available on this processor (it runs {})",
                Isa::best()
            ),
        }),
        Some(isa) => Ok(isa),
        None => Ok(Isa::best()),
    }
}

/// `options.threads`, or one per available core.
fn threads(options: &RunOptions) -> Result<usize, ScenarioError> {
    match options.threads {
        Some(0) => Err(ScenarioError::BadOption {
            option: "--threads",
            rule: "must be >= 1 (got 0)".to_owned(),
        }),
        Some(t) => Ok(t),
        None => Ok(std::thread::available_parallelism().map_or(1, |p| p.get())),
    }
}

/// How many threads [`run`] steps `config`'s boats on with `options`: at most
/// `options.threads` (default: the available cores), fewer where the graph allows fewer
/// stages ([`pipeline::stages`]).
///
/// # Errors
/// `--threads 0`.
pub fn stepping_threads(config: &Config, options: &RunOptions) -> Result<usize, ScenarioError> {
    Ok(pipeline::stages(&config.graph, threads(options)?).len())
}

fn progress_bar(show: bool, len: u64) -> indicatif::ProgressBar {
    if !show {
        return indicatif::ProgressBar::hidden();
    }
    // ProgressDrawTarget::stderr() draws nothing when stderr is not a terminal.
    let bar = indicatif::ProgressBar::with_draw_target(
        Some(len),
        indicatif::ProgressDrawTarget::stderr(),
    );
    if let Ok(style) =
        indicatif::ProgressStyle::with_template("simulating {bar:40} {percent:>3}% eta {eta}")
    {
        bar.set_style(style);
    }
    bar
}

/// Write `metrics.json`, `trajectory.csv` and the plots into `dir` (created if needed).
/// Returns the files written.
///
/// # Errors
/// The directory or a file cannot be written, or a plot cannot be drawn.
pub fn write_outputs(result: &RunResult, dir: &Path) -> Result<Vec<PathBuf>, ScenarioError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ScenarioError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let mut written = Vec::new();
    let metrics_path = dir.join("metrics.json");
    let json = serde_json::to_string_pretty(&result.metrics).map_err(|e| ScenarioError::Io {
        path: metrics_path.clone(),
        source: std::io::Error::other(e),
    })?;
    std::fs::write(&metrics_path, json + "\n").map_err(io(&metrics_path))?;
    written.push(metrics_path);
    let csv_path = dir.join("trajectory.csv");
    let file = std::fs::File::create(&csv_path).map_err(io(&csv_path))?;
    result.trajectory.write_csv(file).map_err(io(&csv_path))?;
    written.push(csv_path);
    written.extend(plots::write_plots(&result.trajectory, dir)?);
    Ok(written)
}
