//! `flotilla-sim`: N simulated Cybership II boats speaking MAVLink over UDP like ArduPilot
//! Rover. See `docs/sim-vehicle.md`.

use std::net::{SocketAddr, ToSocketAddrs};
use std::path::PathBuf;
use std::time::Duration;

use anyhow::{bail, Context};
use clap::Parser;
use flotilla_sim::config::SimConfig;
use flotilla_sim::runtime::{run, RunOptions};
use flotilla_sim::signing::SigningKey;
use tracing_subscriber::EnvFilter;

/// Simulated Cybership II boats that a ground station cannot tell from ArduPilot Rover.
///
/// Boat k (system id from the config, k by default; component 1) serves MAVLink 2 on UDP port
/// LISTEN + k - 1 and answers every peer that sends to it. With port 0 every boat binds an
/// ephemeral port. One line per boat, `boat K sysid S udp ADDR`, is printed on stdout at start.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Number of boats (default: as many as the config has; the paper scenario has 6).
    #[arg(long)]
    boats: Option<usize>,
    /// Address of boat 1.
    #[arg(long, default_value = "127.0.0.1:14560")]
    listen: SocketAddr,
    /// Run vehicle time K times faster than wall time.
    #[arg(long, default_value_t = 1.0)]
    speedup: f64,
    /// Advance physics only when SYSID_MYGCS sends a setpoint (docs/mavlink.md, "Lockstep").
    #[arg(long)]
    lockstep: bool,
    /// Vehicle time per setpoint in lockstep (ms).
    #[arg(long, default_value_t = 20)]
    lockstep_step_ms: u64,
    /// Scenario file (TOML; the project's main config format is accepted).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Also push every frame to this address, e.g. udp:127.0.0.1:14550 (repeatable).
    #[arg(long = "out")]
    outs: Vec<String>,
    /// Forget a peer not heard for this many seconds (wall time).
    #[arg(long, default_value_t = 10.0)]
    peer_timeout_s: f64,
    /// Boot the boats one after another over this many seconds (wall time), as a fleet's
    /// boats boot at unrelated moments; 0: every boat at once, telemetry in step.
    #[arg(long, default_value_t = 0.0)]
    boot_spread_s: f64,
    /// MAVLink 2 signing key file: 32 raw bytes or 64 hex digits. Every boat then drops
    /// unsigned, wrongly signed and replayed frames and signs its own (docs/mavlink.md,
    /// "Signing"). The key is never logged.
    #[arg(long, value_name = "FILE")]
    signing_key: Option<PathBuf>,
}

fn parse_out(s: &str) -> anyhow::Result<SocketAddr> {
    let rest = s
        .strip_prefix("udp:")
        .or_else(|| s.strip_prefix("udpout:"))
        .or_else(|| s.strip_prefix("udp://"))
        .unwrap_or(s);
    rest.to_socket_addrs()
        .with_context(|| format!("--out {s}: not HOST:PORT"))?
        .next()
        .with_context(|| format!("--out {s}: no address"))
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let args = Args::parse();
    let config = match &args.config {
        Some(p) => SimConfig::load(p).context("reading --config")?,
        None => SimConfig::paper(),
    };
    if !(args.speedup.is_finite() && args.speedup > 0.0) {
        bail!("--speedup {}: must be a positive number", args.speedup);
    }
    if !(args.boot_spread_s.is_finite() && (0.0..=3600.0).contains(&args.boot_spread_s)) {
        bail!(
            "--boot-spread-s {}: must be between 0 and 3600 seconds",
            args.boot_spread_s
        );
    }
    if args.lockstep_step_ms == 0 {
        bail!("--lockstep-step-ms must be at least 1");
    }
    let boats = args.boats.unwrap_or(config.boats.len());
    if boats == 0 || boats > 10_000 {
        bail!("--boats {boats}: must be 1..=10000");
    }
    let signing_key = args
        .signing_key
        .as_deref()
        .map(SigningKey::load)
        .transpose()
        .context("reading --signing-key")?;
    let outs = args
        .outs
        .iter()
        .map(|s| parse_out(s))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let opts = RunOptions {
        config,
        boats,
        listen: args.listen,
        speedup: args.speedup,
        lockstep: args.lockstep,
        lockstep_step: Duration::from_millis(args.lockstep_step_ms),
        outs,
        peer_timeout: Duration::from_secs_f64(args.peer_timeout_s.max(0.1)),
        boot_spread: Duration::from_secs_f64(args.boot_spread_s),
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .context("starting the tokio runtime")?;
    rt.block_on(async move {
        let (tx, rx) = tokio::sync::watch::channel(false);
        tokio::spawn(async move {
            wait_for_signal().await;
            let _ = tx.send(true);
        });
        run(opts, signing_key, rx).await.context("flotilla-sim")
    })
}

/// Ctrl-C, or SIGTERM on Unix (how test harnesses stop a process).
async fn wait_for_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}
