//! `flotilla demo`: the paper's swarm on simulated boats, over real UDP, with one command.
//!
//! Starts `flotilla-sim` as a child process on loopback (port 0: the simulator prints one line
//! per boat, `boat K sysid S udp HOST:PORT`), runs the bridge against it through the paper's
//! path at a fixed speedup, and writes the same metrics.json keys and plots as
//! `flotilla simulate`, computed from the poses the bridge received in telemetry and the forces
//! it sent (the scenario module's [`crate::scenario::Trajectory`] and plots).

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use tokio::sync::mpsc;

use super::boat::StateRecord;
use super::cli::{settings_from_config, DemoArgs};
use crate::config::{Config, PAPER_TOML};
use crate::scenario::{write_outputs, BoatSample, RunResult, Trajectory};

/// The paper config cut to its first `n` boats (every prefix of the paper's graph still
/// satisfies A1: each boat hears the leader or an earlier boat).
///
/// # Errors
/// `n` is 0 or more than the paper's six boats.
pub fn paper_toml_with_boats(n: usize) -> anyhow::Result<String> {
    let text = PAPER_TOML;
    let starts: Vec<usize> = text.match_indices("\n[[boat]]").map(|(i, _)| i).collect();
    if n == 0 || n > starts.len() {
        bail!(
            "--boats {n}: the paper scenario has 1..={} boats",
            starts.len()
        );
    }
    let bridge = text
        .find("\n[bridge]")
        .context("paper.toml has a [bridge] table")?;
    let end_of_boats = if n == starts.len() { bridge } else { starts[n] };
    Ok(format!("{}{}", &text[..end_of_boats], &text[bridge..]))
}

/// Where the simulator binary is: `FLOTILLA_SIM_BIN`, else next to the current executable.
#[must_use]
pub fn sim_binary() -> PathBuf {
    if let Some(p) = std::env::var_os("FLOTILLA_SIM_BIN") {
        return PathBuf::from(p);
    }
    let exe = std::env::current_exe().unwrap_or_default();
    let dir = exe.parent().map(Path::to_path_buf).unwrap_or_default();
    let name = format!("flotilla-sim{}", std::env::consts::EXE_SUFFIX);
    let here = dir.join(&name);
    if here.exists() {
        return here;
    }
    // Test binaries live in target/<profile>/deps.
    dir.parent().map_or(here, |p| p.join(name))
}

/// A child simulator, killed when dropped.
#[derive(Debug)]
pub struct SimChild {
    child: Child,
    /// Each boat's UDP address, in boat order.
    pub addrs: Vec<std::net::SocketAddr>,
}

impl Drop for SimChild {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Start `flotilla-sim --boats n --listen 127.0.0.1:0 --config FILE [extra]` and read its
/// boat lines (deadline 20 s).
///
/// # Errors
/// The binary is missing, exits, or does not print its boats in time.
pub fn spawn_sim(
    bin: &Path,
    n: usize,
    config: &Path,
    extra: &[String],
) -> anyhow::Result<SimChild> {
    let mut child = Command::new(bin)
        .arg("--boats")
        .arg(n.to_string())
        .arg("--listen")
        .arg("127.0.0.1:0")
        .arg("--config")
        .arg(config)
        .args(extra)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .with_context(|| format!("cannot start the simulator {} (build it: cargo build -p flotilla-sim, or set FLOTILLA_SIM_BIN)", bin.display()))?;
    let stdout = child.stdout.take().context("simulator stdout")?;
    let (tx, rx) = std::sync::mpsc::channel::<String>();
    std::thread::spawn(move || {
        for line in BufReader::new(stdout).lines() {
            let Ok(line) = line else { break };
            if tx.send(line).is_err() {
                // Keep draining so the child never blocks on a full pipe.
                continue;
            }
        }
    });
    let mut sim = SimChild {
        child,
        addrs: Vec::new(),
    };
    let mut addrs = vec![None; n];
    let deadline = Instant::now() + Duration::from_secs(20);
    while addrs.iter().any(Option::is_none) {
        let left = deadline.saturating_duration_since(Instant::now());
        let line = rx.recv_timeout(left).map_err(|_| {
            anyhow::anyhow!("the simulator did not print its {n} boat lines within 20 s")
        })?;
        // `boat K sysid S udp HOST:PORT`
        let w: Vec<&str> = line.split_whitespace().collect();
        if let ["boat", k, "sysid", _s, "udp", addr, ..] = w.as_slice() {
            let k: usize = k
                .parse()
                .with_context(|| format!("simulator line `{line}`"))?;
            let addr = addr
                .parse()
                .with_context(|| format!("simulator line `{line}`"))?;
            if (1..=n).contains(&k) {
                addrs[k - 1] = Some(addr);
            }
        }
    }
    sim.addrs = addrs.into_iter().flatten().collect();
    Ok(sim)
}

/// Rebuild a common-time trajectory from the per-boat records (boat 0's times; every other
/// boat's nearest record).
#[must_use]
pub fn trajectory_from_records(
    cfg: &Config,
    records: &[Vec<StateRecord>],
    step_s: f64,
) -> Trajectory {
    let names = cfg.boats.iter().map(|b| b.name.clone()).collect::<Vec<_>>();
    let offsets = cfg.boats.iter().map(|b| b.offset).collect();
    let tau_limit = cfg
        .boats
        .iter()
        .fold(crate::control::Vec3::repeat(f64::INFINITY), |m, b| {
            m.inf(&b.tau_max)
        });
    let base = records.first().map_or(0, Vec::len);
    let mut traj = Trajectory::with_capacity(
        names,
        offsets,
        cfg.controller.gains.k_b,
        tau_limit,
        cfg.scenario.law.as_str(),
        cfg.scenario.saturated,
        cfg.scenario.network,
        step_s,
        base,
    );
    if records.iter().any(Vec::is_empty) {
        return traj;
    }
    let mut idx = vec![0usize; records.len()];
    let mut row = Vec::with_capacity(records.len());
    for r0 in &records[0] {
        row.clear();
        for (i, recs) in records.iter().enumerate() {
            while idx[i] + 1 < recs.len()
                && (recs[idx[i] + 1].t_s - r0.t_s).abs() <= (recs[idx[i]].t_s - r0.t_s).abs()
            {
                idx[i] += 1;
            }
            let r = &recs[idx[i]];
            row.push(BoatSample {
                eta: r.eta,
                nu: None,
                nu_hat: r.out.nu_hat,
                tau: r.out.tau,
                tau_cmd: Some(r.out.tau_cmd),
                z1: r.out.z1,
                f: None,
                f_hat: r.out.f_hat,
            });
        }
        traj.push(r0.t_s, r0.eta_d, &row);
    }
    traj
}

/// The whole demo.
///
/// # Errors
/// See [`super::cli::demo`].
pub fn run_demo(args: &DemoArgs) -> anyhow::Result<()> {
    if let Some(k) = args.speedup {
        if !(k.is_finite() && k > 0.0) {
            bail!("--speedup {k}: must be > 0");
        }
    }
    let lockstep = args.speedup.is_none();
    let period_ms = 1000.0 / args.telemetry_hz;
    // Lockstep advances the simulator by whole milliseconds per setpoint (one per pose).
    if !(args.telemetry_hz > 0.0
        && period_ms >= 1.0
        && (!lockstep || (period_ms - period_ms.round()).abs() < 1e-9))
    {
        bail!(
            "--telemetry-hz {}: need 0 < rate <= 1000 Hz, and in lockstep 1000 / rate whole milliseconds",
            args.telemetry_hz
        );
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}", args.out.display()))?;
    let toml = paper_toml_with_boats(args.boats)?;
    let sim_cfg_path = args.out.join("demo-config.toml");
    std::fs::write(&sim_cfg_path, &toml).with_context(|| format!("{}", sim_cfg_path.display()))?;
    let mut cfg = Config::from_toml_str(&toml, "config/paper.toml (embedded)")
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    let duration_s = args.duration_s.unwrap_or(cfg.scenario.duration_s);

    let step_ms = period_ms.round() as u64;
    // One key for the simulator and the bridge; a bad file stops the demo before it starts.
    let signing_key = match &args.signing_key {
        Some(p) => Some(super::signing::SigningKey::load(p)?),
        None => None,
    };
    let mut sim_args: Vec<String> = match args.speedup {
        Some(k) => vec!["--speedup".into(), k.to_string()],
        None => vec![
            "--lockstep".into(),
            "--lockstep-step-ms".into(),
            step_ms.to_string(),
        ],
    };
    if let Some(p) = &args.signing_key {
        sim_args.push("--signing-key".into());
        sim_args.push(p.display().to_string());
    }
    let sim = spawn_sim(&sim_binary(), args.boats, &sim_cfg_path, &sim_args)?;
    for (b, a) in cfg.boats.iter_mut().zip(&sim.addrs) {
        b.endpoint = Some(format!("udpout:{a}"));
    }
    if let Some(br) = &mut cfg.bridge {
        br.telemetry_rate_hz = args.telemetry_hz;
        br.gcs.clone_from(&args.gcs);
    }
    let mut settings = settings_from_config(&cfg).map_err(|e| anyhow::anyhow!("{e}"))?;
    settings.arm = true;
    settings.lockstep = lockstep;
    // The demo is the operator of its simulated boats: it prepares them as docs/operations.md
    // says to prepare real ones (throttle slew limit off).
    settings.set_params = vec![("MOT_SLEWRATE".to_owned(), 0.0)];
    settings.stop_after_s = Some(duration_s);
    settings.tlog = Some(args.out.join("demo.tlog"));
    settings.signing_key = signing_key;
    // trajectory.csv (written below) holds the same states; `flotilla run --states-csv` is
    // the live equivalent.
    let step_s = 1.0 / settings.telemetry_rate_hz;
    let n = settings.boats.len();

    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    let started = Instant::now();
    let (records, stop_reason) = rt.block_on(async {
        let (tx, mut rx) = mpsc::unbounded_channel::<StateRecord>();
        let mut bridge = super::bridge::start(settings, Some(tx)).await?;
        let bar = indicatif::ProgressBar::with_draw_target(
            Some(duration_s.ceil() as u64),
            indicatif::ProgressDrawTarget::stderr(),
        );
        if let Ok(style) = indicatif::ProgressStyle::with_template("demo {bar:40} {pos:>3}/{len} s vehicle time, {msg}") {
            bar.set_style(style);
        }
        let mut per_boat: Vec<Vec<StateRecord>> = (0..n).map(|_| Vec::with_capacity((duration_s / step_s) as usize + 16)).collect();
        // Deadline: generous against a loaded machine, never unbounded.
        let deadline = tokio::time::Instant::now() + Duration::from_secs_f64(60.0 + 4.0 * duration_s / args.speedup.unwrap_or(10.0));
        let mut tick = tokio::time::interval(Duration::from_millis(100));
        let mut stop_reason = None;
        let stop = bridge.take_stop();
        loop {
            tokio::select! {
                r = rx.recv() => match r {
                    Some(r) => per_boat[r.boat].push(r),
                    None => break,
                },
                _ = tick.tick() => {
                    let snaps: Vec<_> = bridge.snapshots.iter().map(|s| s.borrow().clone()).collect();
                    let t = snaps.iter().filter_map(|s| s.leader_t_s).fold(f64::INFINITY, f64::min);
                    if t.is_finite() { bar.set_position(t as u64); }
                    let phases: Vec<String> = snaps.iter().map(|s| format!("{:?}", s.phase).chars().take(9).collect()).collect();
                    bar.set_message(phases.join(" "));
                    // At the end the bridge holds every boat by itself: that is no failure.
                    let finishing = t.is_finite() && t >= duration_s - 0.05;
                    if let Some(held) = snaps.iter().position(|s| matches!(s.phase, super::boat::Phase::Held(_) | super::boat::Phase::Refused(_))).filter(|_| !finishing) {
                        if stop_reason.is_none() {
                            stop_reason = Some(format!("boat {}: {:?}", held + 1, snaps[held].phase));
                        }
                    }
                    if tokio::time::Instant::now() > deadline && stop_reason.is_none() {
                        stop_reason = Some(format!("wall-clock deadline passed at vehicle time {t:.1} s"));
                        break;
                    }
                    if stop_reason.is_some() { break; }
                }
            }
        }
        bar.finish_and_clear();
        if let Some(s) = stop {
            let _ = s.send(());
        }
        bridge.wait().await?;
        if let Some(r) = bridge.signing_rejections() {
            println!("demo: signing on; frames dropped by the bridge's check: {r}");
        }
        while let Ok(r) = rx.try_recv() {
            per_boat[r.boat].push(r);
        }
        anyhow::Ok((per_boat, stop_reason))
    })?;
    let wall_time_s = started.elapsed().as_secs_f64();
    drop(sim);

    let trajectory = trajectory_from_records(&cfg, &records, step_s);
    let mut metrics = trajectory.metrics();
    metrics.wall_time_s = wall_time_s;
    let reached = trajectory.time_s.last().copied().unwrap_or(0.0);
    metrics.completed = stop_reason.is_none() && reached >= duration_s - 2.0 * step_s;
    metrics.stop_reason = stop_reason.clone();
    let result = RunResult {
        metrics,
        trajectory,
    };
    let written = write_outputs(&result, &args.out).map_err(|e| anyhow::anyhow!("{e}"))?;
    println!("{}", result.metrics.summary_table(None));
    println!(
        "demo: {n} boats over UDP, {reached:.1} s of vehicle time in {wall_time_s:.1} s wall ({})",
        args.speedup.map_or_else(
            || format!("lockstep, poses and forces at {} Hz", args.telemetry_hz),
            |k| format!("speedup {k}")
        )
    );
    for w in written.iter().chain([&args.out.join("demo.tlog")]) {
        println!("wrote {}", w.display());
    }
    if let Some(r) = stop_reason {
        bail!("demo stopped early: {r}");
    }
    Ok(())
}
