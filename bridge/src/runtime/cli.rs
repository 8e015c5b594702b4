//! `flotilla run` and `flotilla demo`: arguments and entry points.

use std::path::PathBuf;

use anyhow::Context;

use super::geo::Origin;
use super::output::Profile;
use super::settings::{BoatSettings, OnBoatLost, Problem, RunSettings, SettingsError};
use super::wire::Endpoint;
use crate::config::Config;

/// Arguments of `flotilla run`.
#[derive(Debug, Clone, clap::Args)]
pub struct RunArgs {
    /// The swarm's config file (TOML; see config/sim-swarm.toml).
    #[arg(long)]
    pub config: PathBuf,
    /// Engage every boat (set its mode and arm it) and start the leader as soon as all boats
    /// are ready. Without it the bridge waits for a ground station's ARM command addressed to
    /// the bridge's system id.
    #[arg(long)]
    pub arm: bool,
    /// Write the controllers' states to this CSV file.
    #[arg(long)]
    pub states_csv: Option<PathBuf>,
    /// Write the .tlog here (overrides [bridge] tlog).
    #[arg(long)]
    pub tlog: Option<PathBuf>,
    /// Stop by itself once the leader's time reaches this many seconds (vehicle time).
    #[arg(long)]
    pub stop_after_s: Option<f64>,
    /// The boats are `flotilla-sim --lockstep --lockstep-step-ms 1000/telemetry_rate_hz`: the
    /// bridge sends one setpoint per pose, and each advances a boat's clock by one period.
    #[arg(long)]
    pub lockstep: bool,
    /// Set this parameter on every boat at connect (repeatable), e.g. MOT_SLEWRATE=0. The
    /// checks then run on the values the boat reports back.
    #[arg(long, value_parser = parse_param)]
    pub set_param: Vec<(String, f32)>,
    /// MAVLink 2 signing key file (32 raw bytes or 64 hex digits; overrides [bridge]
    /// signing_key_file). With a key every frame the bridge sends is signed, and every frame
    /// from a boat or a ground station must be signed with it and newer than the last of its
    /// stream, else it is dropped and counted (NAMED_VALUE_FLOAT sig_*). Never logged.
    #[arg(long, value_name = "FILE")]
    pub signing_key: Option<PathBuf>,
    /// Distributed mode: drive only this boat (1-based, its `[[boat]]` table) and exchange
    /// state with the other boats' instances over the config's `[distributed] link`
    /// (docs/distributed.md).
    #[arg(long, value_name = "K")]
    pub boat: Option<usize>,
    /// Distributed mode, tests only: shift this instance's clock by this many ms (the TIMESYNC
    /// offset estimate must absorb it).
    #[arg(long, hide = true, default_value_t = 0)]
    pub clock_offset_ms: i64,
    /// At exit, write the pose-to-setpoint latency measured inside the bridge (JSON: p50, p99,
    /// max and the histogram; docs/performance.md). SIGUSR1 clears it (a window starts).
    #[arg(long, value_name = "FILE")]
    pub latency_report: Option<PathBuf>,
    /// Runtime worker threads (default: one per core); 1 runs every task on one thread.
    #[arg(long)]
    pub threads: Option<usize>,
    /// Before a runtime thread goes to sleep for want of work, it waits this many
    /// microseconds, so that the datagrams arriving meanwhile are taken in one wake-up
    /// (coalescing, as a network card does with its interrupts). Adds at most this much to
    /// a setpoint's latency; saves CPU at scale, mostly at real-time priority
    /// (docs/performance.md, "Coalescing wake-ups"). 0: off; at most 10000 (10 ms, half a
    /// 50 Hz telemetry period).
    #[arg(long, value_name = "US", default_value_t = 0,
          value_parser = clap::value_parser!(u64).range(0..=MAX_COALESCE_US))]
    pub coalesce_us: u64,
    /// More log output (-v info per event, -vv debug); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count)]
    pub verbose: u8,
}

/// Longest `--coalesce-us`: half the period of 50 Hz telemetry, the default rate.
const MAX_COALESCE_US: u64 = 10_000;

/// Arguments of `flotilla demo`.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// Number of simulated boats (1..=6, the paper's first n boats).
    #[arg(long, default_value_t = 6)]
    pub boats: usize,
    /// Run the simulator at this fixed speedup instead of in lockstep. Lockstep (the default)
    /// runs as fast as the machine allows; its figures vary slightly with scheduling.
    #[arg(long)]
    pub speedup: Option<f64>,
    /// Scenario length in vehicle seconds (default: the paper's 400 s).
    #[arg(long)]
    pub duration_s: Option<f64>,
    /// Telemetry rate asked of each boat (Hz, vehicle time); the law runs once per pose, so
    /// this is also the force update rate. In lockstep 1000 / rate must be whole milliseconds.
    #[arg(long, default_value_t = 50.0)]
    pub telemetry_hz: f64,
    /// Output directory: metrics.json, trajectory.csv, plots, demo.tlog, states.csv.
    #[arg(long)]
    pub out: PathBuf,
    /// Also open a ground-station port (e.g. udpin:127.0.0.1:14550) to watch it live.
    #[arg(long)]
    pub gcs: Vec<String>,
    /// Sign the whole demo with this MAVLink 2 key file (32 raw bytes or 64 hex digits): the
    /// simulator gets `--signing-key FILE`, the bridge the same key, and both drop what is not
    /// signed with it. A ground station (--gcs) must then sign too.
    #[arg(long, value_name = "FILE")]
    pub signing_key: Option<PathBuf>,
    /// More log output (-v, -vv); RUST_LOG overrides.
    #[arg(short, long, action = clap::ArgAction::Count)]
    pub verbose: u8,
}

fn parse_param(s: &str) -> Result<(String, f32), String> {
    let (n, v) = s
        .split_once('=')
        .ok_or_else(|| format!("`{s}`: expected NAME=VALUE"))?;
    let v: f32 = v
        .trim()
        .parse()
        .map_err(|_| format!("`{s}`: VALUE is not a number"))?;
    if n.is_empty() || n.len() > 16 {
        return Err(format!("`{s}`: NAME must be 1..=16 characters"));
    }
    Ok((n.trim().to_owned(), v))
}

/// Logging to stderr: `RUST_LOG` if set, else warn / info / debug by `-v` count.
pub fn init_tracing(verbose: u8) {
    let default = match verbose {
        0 => "warn",
        1 => "info",
        _ => "debug",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Build the runtime's settings from a validated config, checking the run-only rules: a
/// `[bridge]` table, every boat's `sysid` and `endpoint`, distinct system ids, the bridge's id
/// not a ground station's (245, 255) nor a boat's, known output profiles, endpoints that parse,
/// positive rates and timeout. Every problem is reported at once.
///
/// # Errors
/// [`SettingsError`] with the key and rule of each problem.
pub fn settings_from_config(cfg: &Config) -> Result<RunSettings, SettingsError> {
    let mut problems = Vec::new();
    let mut bad = |key: String, rule: String| problems.push(Problem { key, rule });
    let Some(br) = &cfg.bridge else {
        return Err(SettingsError {
            origin: cfg.origin.clone(),
            problems: vec![Problem {
                key: "bridge".into(),
                rule: "a [bridge] table is required to run (sysid, origin, gcs, ...)".into(),
            }],
        });
    };
    if matches!(br.sysid, 0 | 245 | 255) {
        bad(
            "bridge.sysid".into(),
            format!(
                "{} is reserved (0) or a ground station's (245 MAVSDK, 255 QGC/MAVProxy)",
                br.sysid
            ),
        );
    }
    for (key, v) in [
        ("bridge.telemetry_rate_hz", br.telemetry_rate_hz),
        ("bridge.position_timeout_s", br.position_timeout_s),
    ] {
        if !(v.is_finite() && v > 0.0) {
            bad(key.into(), format!("must be > 0 (got {v})"));
        }
    }
    let on_boat_lost = match br.on_boat_lost.as_str() {
        "continue" => OnBoatLost::Continue,
        "stop" => OnBoatLost::Stop,
        other => {
            bad(
                "bridge.on_boat_lost".into(),
                format!("\"{other}\": expected \"continue\" or \"stop\""),
            );
            OnBoatLost::Continue
        }
    };
    let mut gcs = Vec::new();
    for (k, g) in br.gcs.iter().enumerate() {
        match Endpoint::parse(g) {
            Ok(ep) => gcs.push(ep),
            Err(e) => bad(format!("bridge.gcs[{k}]"), e.to_string()),
        }
    }
    let mut boats = Vec::new();
    let mut seen = std::collections::BTreeMap::new();
    for (i, b) in cfg.boats.iter().enumerate() {
        let key = |k: &str| format!("boat[{}].{k}", i + 1);
        let sysid = match b.sysid {
            Some(s) => {
                // Distinct per endpoint (link): the router keys boats by (link, sysid), so
                // boats on different links may share an id (scale swarms past 8-bit ids).
                if let Some(j) = seen.insert((b.endpoint.clone(), s), i) {
                    bad(key("sysid"), format!("{s} is also boat[{}]'s", j + 1));
                }
                if s == br.sysid {
                    bad(
                        key("sysid"),
                        format!("{s} is the bridge's own id (bridge.sysid)"),
                    );
                }
                s
            }
            None => {
                bad(
                    key("sysid"),
                    "required to run: the boat's MAVLink system id".into(),
                );
                0
            }
        };
        let endpoint = match &b.endpoint {
            Some(e) => match Endpoint::parse(e) {
                Ok(ep) => Some(ep),
                Err(err) => {
                    bad(key("endpoint"), err.to_string());
                    None
                }
            },
            None => {
                bad(
                    key("endpoint"),
                    "required to run: e.g. udpout:127.0.0.1:14560".into(),
                );
                None
            }
        };
        let profile = match b
            .output
            .as_deref()
            .map_or(Some(Profile::RcOverride), Profile::parse)
        {
            Some(p) => p,
            None => {
                bad(
                    key("output"),
                    format!(
                        "\"{}\": expected rc-override, manual-control or guided-velocity",
                        b.output.as_deref().unwrap_or("")
                    ),
                );
                Profile::RcOverride
            }
        };
        if let Some(endpoint) = endpoint {
            boats.push(BoatSettings {
                index: i,
                name: b.name.clone(),
                sysid,
                endpoint,
                profile,
                params: cfg.controller_params(i),
                links: cfg.graph.links(i).clone(),
                mu: b.offset,
            });
        }
    }
    if !problems.is_empty() {
        return Err(SettingsError {
            origin: cfg.origin.clone(),
            problems,
        });
    }
    Ok(RunSettings {
        bridge_sysid: br.sysid,
        origin: Origin {
            lat_deg: br.origin_lat_deg,
            lon_deg: br.origin_lon_deg,
        },
        telemetry_rate_hz: br.telemetry_rate_hz,
        position_timeout_s: br.position_timeout_s,
        loop_delay_s: br.loop_delay_s,
        on_boat_lost,
        gcs,
        tlog: br.tlog.as_ref().map(PathBuf::from),
        states_csv: None,
        leader: cfg.leader.clone(),
        start_delay_s: cfg.leader_start_delay_s,
        boats,
        arm: false,
        named_value_rate_hz: 5.0,
        lockstep: false,
        set_params: Vec::new(),
        stop_after_s: None,
        safety: super::telemetry_check::BoatSafety {
            max_jump_m: br.max_position_jump_m,
            samples_to_hold: br.bad_samples_to_hold,
            rejoin_speed_mps: br.rejoin_speed_mps,
            rejoin_yaw_rate_radps: br.rejoin_yaw_rate_radps,
        },
        distributed: None,
        // Loaded by `run` (flag or `[bridge] signing_key_file`), never from the config text.
        signing_key: None,
    })
}

/// Run `flotilla run`: until Ctrl-C (every boat gets neutral output and HOLD first) or
/// `--stop-after-s`.
///
/// # Errors
/// A bad config, a socket that cannot be bound, a log that cannot be written.
pub fn run(args: RunArgs) -> anyhow::Result<()> {
    init_tracing(args.verbose);
    let cfg = Config::load(&args.config).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut settings = settings_from_config(&cfg).map_err(|e| anyhow::anyhow!("{e}"))?;
    settings.arm = args.arm;
    if let Some(t) = args.tlog {
        settings.tlog = Some(t);
    }
    settings.states_csv = args.states_csv;
    settings.stop_after_s = args.stop_after_s;
    settings.set_params = args.set_param;
    settings.lockstep = args.lockstep;
    let latency_report = args.latency_report;
    if let Some(k) = args.boat {
        settings.distributed = Some(
            super::peer::distributed_settings(&cfg, k)
                .map(|mut d| {
                    d.clock_offset_us = args.clock_offset_ms * 1000;
                    d
                })
                .map_err(|e| anyhow::anyhow!("{e}"))?,
        );
    }
    // The flag wins over the config; a bad key stops here, before any socket is opened.
    let key_file = args.signing_key.or_else(|| {
        cfg.bridge
            .as_ref()
            .and_then(|b| b.signing_key_file.as_ref().map(PathBuf::from))
    });
    if let Some(path) = key_file {
        settings.signing_key = Some(super::signing::SigningKey::load(&path)?);
        tracing::info!("signing: key from {}", path.display());
    }
    // One thread: every task hop (link -> router -> boat -> router -> link) stays on one core
    // without cross-thread wake-ups (docs/performance.md, "At scale").
    let mut builder = match args.threads {
        Some(1) => tokio::runtime::Builder::new_current_thread(),
        Some(n) => {
            let mut b = tokio::runtime::Builder::new_multi_thread();
            b.worker_threads(n.max(1));
            b
        }
        None => tokio::runtime::Builder::new_multi_thread(),
    };
    if args.coalesce_us > 0 {
        let wait = std::time::Duration::from_micros(args.coalesce_us);
        builder.on_thread_park(move || std::thread::sleep(wait));
    }
    let rt = builder.enable_all().build().context("tokio runtime")?;
    rt.block_on(async move {
        let mut bridge = super::bridge::start(settings, None).await?;
        #[cfg(unix)]
        if latency_report.is_some() {
            // SIGUSR1 starts the measurement window (tests/scale/measure.sh).
            let latency = std::sync::Arc::clone(&bridge.latency);
            let mut usr1 =
                tokio::signal::unix::signal(tokio::signal::unix::SignalKind::user_defined1())
                    .context("SIGUSR1 handler")?;
            tokio::spawn(async move {
                while usr1.recv().await.is_some() {
                    latency.reset();
                }
            });
        }
        for (i, a) in bridge.local_addrs.iter().enumerate() {
            tracing::info!("link {i} on {a}");
        }
        // Machine-readable for tests and scripts: the ground-station ports.
        for a in &bridge.gcs_addrs {
            println!("gcs udp {a}");
        }
        let stop = bridge.take_stop();
        tokio::select! {
            r = bridge.wait() => r?,
            _ = tokio::signal::ctrl_c() => {
                eprintln!("flotilla: Ctrl-C: neutral output and HOLD for every boat");
                if let Some(s) = stop { let _ = s.send(()); }
                bridge.wait().await?;
            }
        }
        if let Some(path) = &latency_report {
            std::fs::write(path, bridge.latency.report_json())
                .with_context(|| format!("--latency-report {}", path.display()))?;
        }
        anyhow::Ok(())
    })?;
    Ok(())
}

/// Run `flotilla demo`.
///
/// # Errors
/// The simulator cannot be started, the bridge fails, or outputs cannot be written.
pub fn demo(args: DemoArgs) -> anyhow::Result<()> {
    init_tracing(args.verbose);
    super::demo::run_demo(&args)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::wire::Endpoint;

    /// `--coalesce-us` takes 0 to 10000 microseconds and names its limit otherwise.
    #[test]
    fn coalesce_us_is_bounded() {
        use clap::Parser;
        #[derive(Debug, clap::Parser)]
        struct Cli {
            #[command(flatten)]
            run: RunArgs,
        }
        let parse =
            |v: &str| Cli::try_parse_from(["flotilla", "--config", "c.toml", "--coalesce-us", v]);
        assert_eq!(parse("0").expect("0 is off").run.coalesce_us, 0);
        assert_eq!(parse("150").expect("150 us").run.coalesce_us, 150);
        assert_eq!(parse("10000").expect("the limit").run.coalesce_us, 10_000);
        for bad in ["10001", "fast"] {
            let e = parse(bad).expect_err(bad).to_string();
            assert!(e.contains("--coalesce-us"), "{bad}: {e}");
        }
        let e = parse("10001").expect_err("past the limit").to_string();
        assert!(e.contains("0..=10000"), "{e}");
    }

    /// tcp and serial endpoints, for boats and ground stations, reach the run settings.
    #[test]
    fn tcp_and_serial_endpoints_are_run_settings() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/sim-swarm.toml");
        let text = std::fs::read_to_string(path).expect("config/sim-swarm.toml");
        let text = text
            .replacen(
                "endpoint = \"udpout:127.0.0.1:14560\"",
                "endpoint = \"tcp:127.0.0.1:5760\"",
                1,
            )
            .replacen(
                "endpoint = \"udpout:127.0.0.1:14561\"",
                "endpoint = \"serial:/dev/ttyUSB0:57600\"",
                1,
            )
            .replacen(
                "gcs = [\"udpin:127.0.0.1:14550\"]",
                "gcs = [\"udpin:127.0.0.1:14550\", \"tcp:127.0.0.1:5761\"]",
                1,
            );
        let cfg = Config::from_toml_str(&text, "test").expect("valid config");
        let s = settings_from_config(&cfg).expect("run settings");
        assert_eq!(s.boats[0].endpoint, Endpoint::Tcp("127.0.0.1:5760".into()));
        assert_eq!(
            s.boats[1].endpoint,
            Endpoint::Serial {
                path: "/dev/ttyUSB0".into(),
                baud: 57600
            }
        );
        assert_eq!(s.gcs[1], Endpoint::Tcp("127.0.0.1:5761".into()));
    }
}
