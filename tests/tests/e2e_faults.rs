//! Faults on the link (issue 5) against the real `flotilla-sim` and `flotilla run` over
//! loopback: six boats, each reached through its own [`FaultRelay`], the simulator in real time
//! (`--speedup 1`, not lockstep: a wall-clock delay has no meaning in lockstep) and telemetry at
//! 50 Hz, the rate the paper's figures hold at (docs/control-law.md, "Sampled measurements").
//! The simulator-restart test runs in lockstep (20 ms per setpoint) instead: it needs no
//! wall-clock delay. Boats start at rest in their slots unless a test says otherwise.
//!
//! Judged on the bridge's `--states-csv` (barrier ratio, Eq. 45; forces; tracking error
//! `|eta - eta_d - mu|` in x, y), its STATUSTEXTs and heartbeats as a ground station sees them,
//! and the `.tlog`. Figures: docs/reliability.md, "Bridge: faults on the link".

use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use flotilla_tests::{
    config_for, heartbeat_mode, parse_frames, read_tlog, repo_root, scratch_dir, start_bridge,
    start_sim, statustext, Bridge, FaultRelay, Faults, Gcs, MavMessage, Rx, Sim,
};
use mavlink::dialects::ardupilotmega::{
    ATTITUDE_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, NAMED_VALUE_FLOAT_DATA,
    PARAM_REQUEST_READ_DATA,
};
use mavlink::{MAVLinkV2MessageRaw, MavHeader};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const BOATS: usize = 6;
const HOLD: u32 = 4;
const MANUAL: u32 = 0;
/// Telemetry rate asked of each boat (Hz).
const TELEMETRY_HZ: &str = "50.0";
/// The swarm's force limits (config/sim-swarm.toml `tau_max`).
const TAU_MAX: [f64; 3] = [2.0, 2.0, 1.5];

/// A real-time swarm: simulator, one relay per boat, the bridge, a ground station on it.
struct Swarm {
    sim: Option<Sim>,
    relays: Vec<FaultRelay>,
    bridge: Bridge,
    gcs: Gcs,
    csv: PathBuf,
    tlog: PathBuf,
    sim_cfg: PathBuf,
    clock: Clock,
    /// Formation offsets mu_i (x, y) from the config.
    mu: Vec<[f64; 2]>,
}

fn offsets(text: &str) -> Vec<[f64; 2]> {
    pairs(text, "offset")
}

/// The first two numbers of every `key = [..]` line of a config, in boat order.
fn pairs(text: &str, key: &str) -> Vec<[f64; 2]> {
    let prefix = format!("{key} = [");
    text.lines()
        .filter_map(|l| l.trim_start().strip_prefix(prefix.as_str()))
        .map(|r| {
            let v: Vec<f64> = r
                .split(']')
                .next()
                .unwrap()
                .split(',')
                .map(|x| x.trim().parse().unwrap())
                .collect();
            [v[0], v[1]]
        })
        .collect()
}

fn sim_args(cfg: &Path, clock: Clock) -> Vec<String> {
    let mut a: Vec<String> = match clock {
        Clock::RealTime => vec!["--speedup".into(), "1".into()],
        Clock::Lockstep => vec![
            "--lockstep".into(),
            "--lockstep-step-ms".into(),
            "20".into(),
        ],
    };
    a.extend(["--config".into(), cfg.to_str().unwrap().into()]);
    a
}

/// Start it all; the bridge stops by itself at `stop_after_s` of leader time.
fn swarm(name: &str, faults: Faults, stop_after_s: f64, clock: Clock) -> Swarm {
    swarm_with(
        name,
        faults,
        faults,
        stop_after_s,
        &[],
        Start::InSlots,
        clock,
    )
}

/// How vehicle time runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Clock {
    /// `--speedup 1`: wall-clock delays mean something, but so does the machine's load.
    RealTime,
    /// `--lockstep`, 20 ms of vehicle time per setpoint (50 Hz): immune to load; a wall-clock
    /// cut still stops telemetry, the other boats' time runs on meanwhile.
    Lockstep,
}

/// One swarm at a time: two real-time swarms on 2 cores would disturb each other.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// Where the boats start.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Start {
    /// The paper's initial poses (config/sim-swarm.toml `initial`): the start transient runs
    /// at the force limits and near the barrier (blf_ratio 0.83 without faults; the heading
    /// starts at 0.785 of k_b).
    Paper,
    /// At rest in their slots (`initial = offset`), heading 0: the leader's start is the only
    /// transient, so what is measured is the fault's effect.
    InSlots,
}

/// `initial = offset` for every boat.
fn in_slots(text: &str) -> String {
    let mut out = String::new();
    let mut offset = None;
    for line in text.lines() {
        let t = line.trim_start();
        if let Some(r) = t.strip_prefix("offset = [") {
            offset = r.split(']').next().map(str::to_owned);
        }
        if t.starts_with("initial = [") {
            let o = offset.take().expect("offset before initial");
            out.push_str(&format!("initial = [{o}]\n"));
        } else {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

/// [`swarm`] with other faults per direction and config edits (`from`, `to`) on top of the
/// 50 Hz telemetry.
fn swarm_with(
    name: &str,
    to_boat: Faults,
    from_boat: Faults,
    stop_after_s: f64,
    edits: &[(&str, &str)],
    start: Start,
    clock: Clock,
) -> Swarm {
    let dir = scratch_dir(name);
    let text = std::fs::read_to_string(repo_root().join("config/sim-swarm.toml")).unwrap();
    let from = "telemetry_rate_hz = 200.0";
    assert!(text.contains(from), "config/sim-swarm.toml has `{from}`");
    let text = text.replace(from, &format!("telemetry_rate_hz = {TELEMETRY_HZ}"));
    let text = edits.iter().fold(text, |t, (from, to)| {
        assert!(t.contains(from), "config/sim-swarm.toml has `{from}`");
        t.replace(from, to)
    });
    let text = match start {
        Start::Paper => text,
        Start::InSlots => in_slots(&text),
    };
    let sim_cfg = dir.join("sim.toml");
    std::fs::write(&sim_cfg, &text).unwrap();
    let args = sim_args(&sim_cfg, clock);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let sim = start_sim(BOATS, &args);
    let relays: Vec<FaultRelay> = sim
        .boats
        .iter()
        .enumerate()
        .map(|(k, b)| FaultRelay::new(*b, to_boat, from_boat, 1000 + k as u64))
        .collect();
    let endpoints: Vec<SocketAddr> = relays.iter().map(|r| r.addr).collect();
    let tlog = dir.join("run.tlog");
    let cfg = dir.join("run.toml");
    std::fs::write(
        &cfg,
        config_for(&text, &endpoints, &["udpin:127.0.0.1:0"], Some(&tlog)),
    )
    .unwrap();
    let csv = dir.join("states.csv");
    let stop = format!("{stop_after_s}");
    let bridge = start_bridge(
        &cfg,
        1,
        &[
            "--arm",
            "--set-param",
            "MOT_SLEWRATE=0",
            "--stop-after-s",
            &stop,
            "--states-csv",
            csv.to_str().unwrap(),
            "-v",
        ]
        .into_iter()
        .chain((clock == Clock::Lockstep).then_some("--lockstep"))
        .collect::<Vec<_>>(),
    );
    let gcs = Gcs::new(bridge.gcs[0], 255);
    Swarm {
        sim: Some(sim),
        relays,
        bridge,
        gcs,
        csv,
        tlog,
        sim_cfg,
        clock,
        mu: offsets(&text),
    }
}

impl Swarm {
    /// Wait for the bridge to stop by itself (`--stop-after-s`), within `timeout`.
    fn finish(&mut self, timeout: Duration) {
        let deadline = Instant::now() + timeout;
        // Keep reading the ground-station port meanwhile (heartbeats keep us a peer).
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.bridge.proc.child.try_wait() {
                break;
            }
            self.gcs.recv_for(Duration::from_millis(200));
        }
        let status = self
            .bridge
            .proc
            .wait_timeout(Duration::from_secs(5))
            .expect("the bridge stops by itself at --stop-after-s");
        assert!(status.success(), "bridge exit {status}");
    }

    /// Stop the bridge now (SIGINT: every boat held), within 5 s.
    fn stop(&mut self) {
        self.bridge.proc.interrupt();
        let status = self
            .bridge
            .proc
            .wait_timeout(Duration::from_secs(5))
            .expect("the bridge stops within 5 s of SIGINT");
        assert!(status.success(), "bridge exit {status}");
    }

    fn states(&self) -> Vec<Row> {
        read_states(&self.csv, &self.mu)
    }
}

/// One row of `--states-csv`, with the tracking error.
#[derive(Debug, Clone, Copy)]
struct Row {
    boat: usize,
    t_s: f64,
    time_boot_ms: u64,
    tau: [f64; 3],
    blf: f64,
    err_m: f64,
}

fn read_states(path: &Path, mu: &[[f64; 2]]) -> Vec<Row> {
    let mut r = csv::Reader::from_path(path).expect("states csv");
    let h = r.headers().unwrap().clone();
    let col = |name: &str| {
        h.iter()
            .position(|c| c == name)
            .unwrap_or_else(|| panic!("column {name}"))
    };
    let c = [
        "boat",
        "t_s",
        "time_boot_ms",
        "x_m",
        "y_m",
        "x_d_m",
        "y_d_m",
        "tau_u_n",
        "tau_v_n",
        "tau_r_nm",
        "blf_ratio",
    ]
    .map(col);
    r.records()
        .map(|rec| {
            let rec = rec.unwrap();
            let f = |k: usize| -> f64 { rec[c[k]].parse().unwrap() };
            let boat = rec[c[0]].parse::<usize>().unwrap();
            let m = mu[boat - 1];
            Row {
                boat,
                t_s: f(1),
                time_boot_ms: rec[c[2]].parse().unwrap(),
                tau: [f(7), f(8), f(9)],
                blf: f(10),
                err_m: (f(3) - f(5) - m[0]).hypot(f(4) - f(6) - m[1]),
            }
        })
        .collect()
}

/// Worst barrier ratio, worst force per axis, and worst error after `after_s` of leader time.
fn summary(rows: &[Row], after_s: f64) -> (f64, [f64; 3], f64) {
    let blf = rows.iter().map(|r| r.blf).fold(0.0, f64::max);
    let mut tau = [0.0f64; 3];
    for r in rows {
        for (m, v) in tau.iter_mut().zip(r.tau) {
            *m = m.max(v.abs());
        }
    }
    let err = rows
        .iter()
        .filter(|r| r.t_s >= after_s)
        .map(|r| r.err_m)
        .fold(0.0, f64::max);
    (blf, tau, err)
}

fn assert_forces(tau: [f64; 3]) {
    for l in 0..3 {
        assert!(
            tau[l] <= TAU_MAX[l] + 1e-9,
            "axis {l}: |tau| {} > {}",
            tau[l],
            TAU_MAX[l]
        );
    }
}

/// Wait until every boat is driven: the bridge's `bK_...` named values for all six.
fn wait_driving(gcs: &mut Gcs, timeout: Duration) -> bool {
    let mut seen = [false; BOATS];
    gcs.recv_until(timeout, |rx| {
        if let Some(MavMessage::NAMED_VALUE_FLOAT(v)) = &rx.msg {
            if let Some(b) = v
                .name
                .to_str()
                .unwrap_or("")
                .strip_prefix('b')
                .and_then(|r| r.split('_').next())
                .and_then(|n| n.parse::<usize>().ok())
            {
                if (1..=BOATS).contains(&b) {
                    seen[b - 1] = true;
                }
            }
        }
        seen.iter().all(|s| *s)
    })
    .is_some()
}

/// `FT_CLOCK=realtime|lockstep` overrides a test's clock (to compare the two by hand).
fn clock_from_env(default: Clock) -> Clock {
    match std::env::var("FT_CLOCK").as_deref() {
        Ok("realtime") => Clock::RealTime,
        Ok("lockstep") => Clock::Lockstep,
        _ => default,
    }
}

fn print_summary(name: &str, rows: &[Row], after_s: f64) {
    for b in 1..=BOATS {
        let r: Vec<Row> = rows.iter().filter(|r| r.boat == b).copied().collect();
        let (blf, tau, err) = summary(&r, after_s);
        println!(
            "{name}: boat {b}: rows {} blf_max {blf:.3} |tau|max {tau:.3?} err_after_{after_s}s {:.4} m",
            r.len(),
            err
        );
    }
}

/// (a) 20 % loss and 100 ms delay both ways on every boat's link: the figure, with the
/// loop delay compensated (`loop_delay_s = 0.21`, as (a'')). Without the compensation, and
/// with the predictor alone, a heading barrier (boat 4 or 6) broke in a ~1 Hz yaw limit cycle.
/// What holds it (runtime::boat::try_control, docs/reliability.md): a position whose ATTITUDE
/// was lost is not stepped (its stale heading, through the predictor's two-pose velocity, was
/// a yaw rate error times the delay), the neighbours read each boat's predicted pose, and
/// every setpoint is sent twice, and the predictor's yaw rate is taken over the headings' own
/// instants. In process: bridge/tests/runtime_link_faults.rs.
#[test]
fn faults_loss_20pc_delay_100ms_keeps_barrier_and_bounds_error() {
    // Measured 2026-12-18 14:20-14:40 UTC, debug build, 5 runs: blf_ratio max 0.34-0.52, error
    // after 30 s 9.9-13.2 mm (with the heading differenced over the positions' instants
    // 0.55-0.68 and 17-27 mm, and broken in two of three CI runs); the bound leaves room for a
    // loaded machine.
    let edits = [("loop_delay_s = 0.0", "loop_delay_s = 0.21")];
    loss_and_delay("loss-delay", 0.2, 100, &edits, 0.05);
}

/// (a') 20 % loss and 50 ms delay both ways (a 100 ms round trip, a fast telemetry radio):
/// the barrier holds and the error after the transient is bounded.
#[test]
fn faults_loss_20pc_delay_50ms_keeps_barrier_and_bounds_error() {
    // Measured 20.5 mm (blf_ratio 0.470) on 2026-12-14, debug build, 2 shared cores; the
    // bound leaves room for the load of a CI machine, and is still 12 times tighter than the
    // barrier (0.6 m).
    loss_and_delay("loss-delay-50", 0.2, 50, &[], 0.05);
}

/// (a'') 100 ms delay both ways, no loss, with the loop delay compensated
/// (`[bridge] loop_delay_s = 0.21`: the relay's 2 x 100 ms plus about one telemetry period of
/// sampling and processing; docs/control-law.md, "Loop delay"). Measured 01:35 UTC, debug,
/// 40 s from the slots: blf_ratio max 0.199, error after 30 s 6.1 mm; the same run without the
/// compensation 0.555 and 14.3 mm.
#[test]
fn faults_delay_100ms_compensated_keeps_barrier_and_bounds_error() {
    let edits = [("loop_delay_s = 0.0", "loop_delay_s = 0.21")];
    loss_and_delay("delay-compensated", 0.0, 100, &edits, 0.02);
}

fn loss_and_delay(name: &str, loss: f64, delay_ms: u64, edits: &[(&str, &str)], err_bound_m: f64) {
    let faults = Faults {
        loss,
        delay: Duration::from_millis(delay_ms),
        ..Faults::default()
    };
    let _one = serial();
    let mut s = swarm_with(
        name,
        faults,
        faults,
        60.0,
        edits,
        Start::InSlots,
        Clock::RealTime,
    );
    assert!(
        wait_driving(&mut s.gcs, Duration::from_secs(30)),
        "all six boats driven within 30 s"
    );
    // Fail at once on a hold (a broken barrier never lets the run reach --stop-after-s).
    let deadline = Instant::now() + Duration::from_secs(80);
    let mut texts = Vec::new();
    while Instant::now() < deadline {
        if let Ok(Some(_)) = s.bridge.proc.child.try_wait() {
            break;
        }
        let hold = s.gcs.recv_until(Duration::from_millis(500), |rx| {
            statustext(rx).is_some_and(|t| {
                let bad = t.contains("held: controller") || t.contains("held: position lost");
                texts.push(t);
                bad
            })
        });
        if let Some(rx) = hold {
            let held = statustext(&rx).unwrap_or_default();
            s.stop();
            print_summary(name, &s.states(), 30.0);
            panic!("{held} (the barrier's STATUSTEXT is cut at 50 characters; the bridge log has the figures)");
        }
    }
    s.finish(Duration::from_secs(5));
    let rows = s.states();
    print_summary(name, &rows, 30.0);
    for (k, r) in s.relays.iter().enumerate() {
        let st = r.stats();
        println!("{name}: relay {}: {st:?}", k + 1);
        // The faults were really there: the loss asked for, each way.
        for d in [st.to_boat, st.from_boat] {
            let p = d.dropped as f64 / d.received as f64;
            assert!((p - loss).abs() < 0.03, "relay {}: lost {p}", k + 1);
        }
    }
    let (blf, tau, err) = summary(&rows, 30.0);
    let t_end = rows.iter().map(|r| r.t_s).fold(0.0, f64::max);
    assert!(t_end >= 59.0, "the run reached {t_end} s of leader time");
    assert!(blf < 1.0, "barrier broken: blf_ratio {blf}");
    assert_forces(tau);
    assert!(err < err_bound_m, "error after 30 s: {err} m");
}

/// Exploration, not a check: `FT_LOSS`, `FT_DELAY_MS`, `FT_JITTER_MS`, `FT_STOP_S`, `FT_EDITS`
/// (`from=>to;from=>to` on config/sim-swarm.toml) and `FT_AFTER_S`; prints the figures.
#[test]
#[ignore = "exploration: run by hand with FT_* variables"]
fn faults_explore() {
    let env = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.to_owned());
    let faults = Faults {
        loss: env("FT_LOSS", "0.2").parse().unwrap(),
        delay: Duration::from_millis(env("FT_DELAY_MS", "100").parse().unwrap()),
        jitter: Duration::from_millis(env("FT_JITTER_MS", "0").parse().unwrap()),
        ..Faults::default()
    };
    let stop: f64 = env("FT_STOP_S", "40").parse().unwrap();
    let after: f64 = env("FT_AFTER_S", "30").parse().unwrap();
    let edits_text = env("FT_EDITS", "");
    let edits: Vec<(&str, &str)> = edits_text
        .split(';')
        .filter(|e| !e.is_empty())
        .map(|e| e.split_once("=>").expect("from=>to"))
        .collect();
    let start = if env("FT_START", "paper") == "slots" {
        Start::InSlots
    } else {
        Start::Paper
    };
    let _one = serial();
    let mut s = swarm_with(
        "explore",
        faults,
        faults,
        stop,
        &edits,
        start,
        clock_from_env(Clock::RealTime),
    );
    let mut held = None;
    let deadline = Instant::now() + Duration::from_secs_f64(stop + 30.0);
    while Instant::now() < deadline && held.is_none() {
        if let Ok(Some(_)) = s.bridge.proc.child.try_wait() {
            break;
        }
        held = s
            .gcs
            .recv_until(Duration::from_millis(300), |rx| {
                statustext(rx).is_some_and(|t| t.contains("held"))
            })
            .and_then(|rx| statustext(&rx));
    }
    println!("explore: held: {held:?}");
    s.bridge.proc.interrupt();
    s.bridge.proc.wait_timeout(Duration::from_secs(5));
    let rows = s.states();
    print_summary("explore", &rows, after);
    let (blf, tau, err) = summary(&rows, after);
    println!("explore: ALL blf_max {blf:.3} tau {tau:.3?} err_after {err:.4} m");
}

/// The first STATUSTEXT containing `what` within `timeout`, and the frames seen until then.
fn wait_text(gcs: &mut Gcs, timeout: Duration, what: &str, seen: &mut Vec<String>) -> Option<Rx> {
    gcs.recv_until(timeout, |rx| {
        statustext(rx).is_some_and(|t| {
            let hit = t.contains(what);
            seen.push(t);
            hit
        })
    })
}

/// Read the ground-station port for `d`, failing on any controller hold (a broken barrier).
fn run_for_no_barrier_break(gcs: &mut Gcs, d: Duration, texts: &mut Vec<String>) {
    let broke = wait_text(gcs, d, "held: controller", texts);
    assert!(
        broke.is_none(),
        "a barrier broke: {:?} (all texts: {texts:?})",
        broke.as_ref().and_then(statustext)
    );
}

/// Overrides the bridge sent to `sysid` between the first STATUSTEXTs containing `from` and
/// `to` in the .tlog.
fn overrides_between(tlog: &Path, sysid: u8, from: &str, to: &str) -> Vec<[u16; 3]> {
    let log = read_tlog(tlog);
    let text_at = |marker: &str, after: usize| {
        log.iter()
            .skip(after)
            .position(|(_, _, _, m)| {
                matches!(m, Some(MavMessage::STATUSTEXT(s))
                    if s.text.to_str().unwrap_or("").contains(marker))
            })
            .map(|p| p + after)
            .unwrap_or_else(|| panic!("no STATUSTEXT with `{marker}` in the tlog"))
    };
    let a = text_at(from, 0);
    let b = text_at(to, a);
    log[a..b]
        .iter()
        .filter_map(|(_, _, _, m)| match m {
            Some(MavMessage::RC_CHANNELS_OVERRIDE(rc)) if rc.target_system == sysid => {
                Some([rc.chan1_raw, rc.chan3_raw, rc.chan4_raw])
            }
            _ => None,
        })
        .collect()
}

/// (b) A 3 s loss of one boat's telemetry: HOLD within 1 s, then it rejoins its slot.
///
/// Only the boat-to-bridge direction is cut: with both ways cut no HOLD can reach the boat, and
/// only its own GCS failsafe (FS_GCS_TIMEOUT) could stop it.
#[test]
fn faults_3s_cut_holds_within_1s_and_rejoins() {
    let _one = serial();
    let mut s = swarm(
        "cut",
        Faults::default(),
        50.0,
        clock_from_env(Clock::RealTime),
    );
    let mut texts = Vec::new();
    assert!(
        wait_driving(&mut s.gcs, Duration::from_secs(30)),
        "all six boats driven within 30 s"
    );
    // Past the start transient (the error is under 1 cm by 20 s in a fault-free run).
    run_for_no_barrier_break(&mut s.gcs, Duration::from_secs(20), &mut texts);
    let cut_at = Instant::now();
    s.relays[2].cut_from_boat_for(Duration::from_secs(3));
    let held = wait_text(
        &mut s.gcs,
        Duration::from_secs(3),
        "boat3: held: position lost",
        &mut texts,
    )
    .unwrap_or_else(|| panic!("STATUSTEXT `boat3: held: position lost` (seen {texts:?})"));
    let to_held = held.at.duration_since(cut_at);
    println!("cut: held {to_held:?} after the cut");
    assert!(
        to_held < Duration::from_secs(1),
        "held {to_held:?} after the cut"
    );
    let mut peer = Gcs::new(s.sim.as_ref().unwrap().boats[2], 250);
    let hb = peer.recv_until(Duration::from_secs(2), |rx| {
        heartbeat_mode(rx, 3) == Some(HOLD)
    });
    assert!(
        hb.is_some(),
        "boat 3's own heartbeat shows HOLD during the cut"
    );
    println!(
        "cut: boat 3 heartbeat HOLD {:?} after the cut",
        hb.unwrap().at.duration_since(cut_at)
    );
    drop(peer);
    wait_text(
        &mut s.gcs,
        Duration::from_secs(4),
        "boat3: position back: rejoining",
        &mut texts,
    )
    .unwrap_or_else(|| panic!("STATUSTEXT `boat3: position back: rejoining` (seen {texts:?})"));
    let back_at = Instant::now();
    let manual = s.gcs.recv_until(Duration::from_secs(5), |rx| {
        heartbeat_mode(rx, 3) == Some(MANUAL)
    });
    assert!(
        manual.is_some(),
        "boat 3 back in MANUAL after the link returned"
    );
    // Driven again, and no boat is held by its controller or refused a rejoin till the end.
    let mut bad = None;
    s.gcs.recv_until(Duration::from_secs(20), |rx| {
        bad = statustext(rx).filter(|t| t.contains("cannot rejoin") || t.contains("held"));
        bad.is_some()
    });
    assert_eq!(
        bad,
        None,
        "after the rejoin ({:?} after position back)",
        back_at.elapsed()
    );
    s.finish(Duration::from_secs(40));
    let rows = s.states();
    print_summary("cut", &rows, 30.0);
    let (blf, tau, _) = summary(&rows, 0.0);
    assert!(blf < 1.0, "barrier: blf_ratio {blf}");
    assert_forces(tau);
    // Boat 3's rows: the gap of the hold, then the rejoin.
    let b3: Vec<Row> = rows.iter().filter(|r| r.boat == 3).copied().collect();
    let gap = b3
        .windows(2)
        .position(|w| w[1].time_boot_ms > w[0].time_boot_ms + 1000)
        .expect("boat 3's rows have the gap of the hold");
    let rejoin = &b3[gap + 1..];
    let t0 = rejoin[0].time_boot_ms;
    // The last row above 5 cm after the rejoin: the error is under 5 cm from there on.
    let settle_ms = rejoin
        .iter()
        .rev()
        .find(|r| r.err_m >= 0.05)
        .map_or(0, |r| r.time_boot_ms - t0);
    let err_at_rejoin = rejoin[0].err_m;
    println!(
        "cut: boat 3 rejoined at {:.1} s (error {err_at_rejoin:.3} m), under 5 cm {:.1} s later, rows after {}",
        rejoin[0].t_s,
        settle_ms as f64 / 1000.0,
        rejoin.len()
    );
    assert!(
        rejoin.last().unwrap().time_boot_ms - t0 > 15_000,
        "boat 3 driven for 15 s after the rejoin"
    );
    assert!(
        settle_ms < 15_000,
        "boat 3 back under 5 cm {settle_ms} ms after the rejoin"
    );
    let neutral = overrides_between(
        &s.tlog,
        3,
        "boat3: held: position lost",
        "boat3: position back",
    );
    assert!(
        !neutral.is_empty(),
        "overrides sent to boat 3 during the hold"
    );
    assert!(
        neutral.iter().all(|c| *c == [1500, 1500, 1500]),
        "non-neutral during the hold: {:?}",
        neutral.iter().find(|c| **c != [1500, 1500, 1500])
    );
}

/// How far boat 1 has gone from its start when the simulator restarts, m.
const RESTART_AWAY_M: f64 = 11.0;

/// (c) The simulator is killed mid-run and a new one started on other ports: the relays are
/// pointed at it and the bridge sets every boat up again and drives it. Every boat notices the
/// reboot within 2 s (a boat whose first new sample is of the default 1 Hz streams, 50 setpoints
/// away in lockstep, took 3.5-3.9 s before the bridge asked for the streams again on a position
/// timeout), and none is driven before a heartbeat of its new boot shows it armed (driven on the
/// old boot's `armed`, a disarmed boat stood still until its x barrier broke), and every boat
/// returns inside its barrier (the earlier return broke a heading barrier 1 in 13 runs: a
/// velocity step at its start and its heading off the slot's for the whole way; see
/// bridge/tests/runtime_rejoin.rs, `simulator_restart_*`). docs/reliability.md.
#[test]
fn faults_simulator_restart_is_picked_up_again() {
    let _one = serial();
    // Lockstep runs several times faster than wall time: no stop by leader time, SIGINT at
    // the end.
    let mut s = swarm(
        "restart",
        Faults::default(),
        1e6,
        clock_from_env(Clock::Lockstep),
    );
    let mut texts = Vec::new();
    assert!(
        wait_driving(&mut s.gcs, Duration::from_secs(30)),
        "all six boats driven within 30 s"
    );
    // Run until boat 1 is RESTART_AWAY_M from where the simulator starts it (at most 60 s of
    // wall time): the restart then sends every boat back about 11 m, turning about 1.5 rad
    // (measured 11.0-11.1 m; CI once broke a heading barrier on a return of 12.35 m and 2.14
    // rad), however fast lockstep runs on the machine.
    let start = pairs(&std::fs::read_to_string(&s.sim_cfg).unwrap(), "initial")[0];
    let (mut away, mut broke) = (0.0f64, None);
    s.gcs.recv_until(Duration::from_secs(60), |rx| {
        if let Some(t) = statustext(rx) {
            if t.contains("held: controller") {
                broke = Some(t.clone());
            }
            texts.push(t);
        }
        if let (1, Some(MavMessage::LOCAL_POSITION_NED(p))) = (rx.sysid, &rx.msg) {
            away = (f64::from(p.x) - start[0]).hypot(f64::from(p.y) - start[1]);
        }
        broke.is_some() || away >= RESTART_AWAY_M
    });
    assert!(
        broke.is_none(),
        "a barrier broke: {broke:?} (texts {texts:?})"
    );
    assert!(
        away >= RESTART_AWAY_M,
        "boat 1 only {away:.2} m from its start after 60 s"
    );
    // Texts from here on: a stall of the machine can hold every boat (`position lost`) and
    // rejoin it before the restart, and that `rejoined formation` must not count.
    let before_restart = texts.len();
    drop(s.sim.take());
    let args = sim_args(&s.sim_cfg, s.clock);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let sim = start_sim(BOATS, &args);
    let restart_at = Instant::now();
    for (r, b) in s.relays.iter().zip(&sim.boats) {
        r.set_boat(*b);
    }
    s.sim = Some(sim);
    // Every boat: the bridge notices (reboot or link back) and drives it again.
    let mut noticed = [None; BOATS];
    let mut manual = [None; BOATS];
    s.gcs.recv_until(Duration::from_secs(20), |rx| {
        if let Some(t) = statustext(rx) {
            texts.push(t.clone());
            for (k, n) in noticed.iter_mut().enumerate() {
                if t.starts_with(&format!("boat{}: ", k + 1))
                    && (t.contains("rebooted") || t.contains("link back"))
                {
                    n.get_or_insert(rx.at.duration_since(restart_at));
                }
            }
        }
        for k in 0..BOATS {
            if noticed[k].is_some() && heartbeat_mode(rx, k as u8 + 1) == Some(MANUAL) {
                manual[k].get_or_insert(rx.at.duration_since(restart_at));
            }
        }
        manual.iter().all(Option::is_some)
    });
    println!("restart: noticed {noticed:?}, MANUAL again {manual:?}, texts {texts:?}");
    for k in 0..BOATS {
        let n = noticed[k].unwrap_or_else(|| {
            panic!(
                "boat {}: no `rebooted`/`link back` (texts {texts:?})",
                k + 1
            )
        });
        // Position timeout (0.5 s) + asking for the streams again + one setpoint.
        assert!(
            n < Duration::from_secs(2),
            "boat {}: noticed the restart {n:?} after it",
            k + 1
        );
        assert!(manual[k].is_some(), "boat {}: not back in MANUAL", k + 1);
    }
    assert!(
        wait_driving(&mut s.gcs, Duration::from_secs(10)),
        "every boat driven again"
    );
    // Each boat returns to its slot at rejoin_speed_mps (0.1 m/s): 10-20 m away that is
    // 100-200 s of vehicle time, a few seconds of wall time in lockstep. Run until every boat
    // has said `rejoined formation` (at most 60 s of wall time), then 2 s more.
    let deadline = Instant::now() + Duration::from_secs(60);
    let rejoined = |texts: &[String]| {
        (1..=BOATS).all(|b| {
            texts[before_restart..]
                .iter()
                .any(|t| t.contains(&format!("boat{b}: rejoined formation")))
        })
    };
    while !rejoined(&texts) {
        assert!(
            Instant::now() < deadline,
            "not every boat rejoined within 60 s (texts {texts:?})"
        );
        run_for_no_barrier_break(&mut s.gcs, Duration::from_secs(1), &mut texts);
    }
    run_for_no_barrier_break(&mut s.gcs, Duration::from_secs(2), &mut texts);
    s.stop();
    for b in 1..=BOATS {
        let early = driven_before_armed(&s.tlog, b as u8, &format!("boat{b}: rebooted"));
        assert_eq!(
            early, 0,
            "boat {b}: {early} non-neutral overrides after the reboot before a heartbeat showed it armed"
        );
    }
    let rows = s.states();
    print_summary("restart", &rows, 0.0);
    for b in 1..=BOATS {
        let r: Vec<Row> = rows.iter().filter(|r| r.boat == b).copied().collect();
        let reset = r
            .windows(2)
            .position(|w| w[1].time_boot_ms < w[0].time_boot_ms)
            .unwrap_or_else(|| panic!("boat {b}: no rows from the new simulator"));
        let after = &r[reset + 1..];
        let span_ms = after.last().unwrap().time_boot_ms - after[0].time_boot_ms;
        assert!(
            span_ms > 10_000,
            "boat {b}: driven {span_ms} ms after the restart"
        );
        let blf = after.iter().map(|r| r.blf).fold(0.0, f64::max);
        assert!(blf < 1.0, "boat {b}: barrier after the restart {blf}");
        let last = after.last().unwrap();
        println!(
            "restart: boat {b}: error at the end {:.4} m, {span_ms} ms after the restart, blf max after it {blf:.3}",
            last.err_m
        );
        assert!(
            last.err_m < 0.05,
            "boat {b}: error at the end {} m",
            last.err_m
        );
    }
}

/// Non-neutral RC_CHANNELS_OVERRIDEs to `sysid` in the tlog from the STATUSTEXT containing
/// `marker` on, sent while no HEARTBEAT of that boat since the marker showed it armed in MANUAL.
fn driven_before_armed(tlog: &Path, sysid: u8, marker: &str) -> usize {
    let log = read_tlog(tlog);
    let start = log
        .iter()
        .position(|(_, _, _, m)| {
            matches!(m, Some(MavMessage::STATUSTEXT(s))
                if s.text.to_str().unwrap_or("").contains(marker))
        })
        .unwrap_or_else(|| panic!("no STATUSTEXT with `{marker}` in the tlog"));
    let mut armed = false;
    let mut early = 0;
    for (_, from, compid, m) in &log[start..] {
        match m {
            Some(MavMessage::HEARTBEAT(h)) if *from == sysid && *compid == 1 => {
                armed = h.custom_mode == MANUAL
                    && h.base_mode.contains(
                        mavlink::dialects::ardupilotmega::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
                    );
            }
            Some(MavMessage::RC_CHANNELS_OVERRIDE(rc))
                if rc.target_system == sysid
                    && !armed
                    && [rc.chan1_raw, rc.chan3_raw, rc.chan4_raw] != [1500, 1500, 1500] =>
            {
                early += 1;
            }
            _ => {}
        }
    }
    early
}

/// A valid frame of a harmless kind (no command, no parameter, no setpoint) with random fields
/// from system 77, which is neither a boat nor a ground station of the swarm.
fn random_valid_frame(rng: &mut ChaCha8Rng) -> Vec<u8> {
    let f = |rng: &mut ChaCha8Rng| f32::from_bits(rng.random());
    let msg = match rng.random_range(0..5) {
        0 => MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: rng.random(),
            ..HEARTBEAT_DATA::default()
        }),
        1 => MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: rng.random(),
            roll: f(rng),
            pitch: f(rng),
            yaw: f(rng),
            ..ATTITUDE_DATA::default()
        }),
        2 => MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: rng.random(),
            x: f(rng),
            y: f(rng),
            vx: f(rng),
            ..LOCAL_POSITION_NED_DATA::default()
        }),
        3 => MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
            time_boot_ms: rng.random(),
            value: f(rng),
            ..NAMED_VALUE_FLOAT_DATA::default()
        }),
        _ => MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: rng.random(),
            target_system: rng.random(),
            target_component: rng.random(),
            ..PARAM_REQUEST_READ_DATA::default()
        }),
    };
    let mut raw = MAVLinkV2MessageRaw::new();
    raw.serialize_message(
        MavHeader {
            system_id: 77,
            component_id: rng.random(),
            sequence: rng.random(),
        },
        &msg,
    );
    raw.raw_bytes().to_vec()
}

/// One fuzz datagram: random bytes, a truncated or bit-flipped frame of the traffic (never an
/// intact copy: that would be a replay, which only signing stops), or a random valid frame.
fn fuzz_datagram(rng: &mut ChaCha8Rng, traffic: &[Vec<u8>]) -> Vec<u8> {
    let pick = |rng: &mut ChaCha8Rng| traffic[rng.random_range(0..traffic.len())].clone();
    match rng.random_range(0..4) {
        0 => {
            let n = rng.random_range(0..300);
            let mut v: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            if n > 0 && rng.random_bool(0.5) {
                v[0] = 0xfd; // looks like a MAVLink 2 frame start
            }
            v
        }
        1 => {
            let mut v = pick(rng);
            v.truncate(rng.random_range(0..v.len().max(1)));
            v
        }
        2 => {
            let mut v = pick(rng);
            // 1-4 bit flips inside the CRC-covered part (byte 1 .. the checksum), so the
            // checksum fails (CRC-16/MCRF4XX catches every error of up to 3 bits).
            let end = v.len().saturating_sub(2).max(2);
            for _ in 0..rng.random_range(1..=3) {
                let i = rng.random_range(1..end);
                v[i] ^= 1 << rng.random_range(0..8);
            }
            v
        }
        _ => random_valid_frame(rng),
    }
}

fn param_value_from(peer: SocketAddr, target: u8) -> bool {
    let mut g = Gcs::new(peer, 254);
    g.heartbeat();
    let mut id = [0u8; 16];
    id[..11].copy_from_slice(b"SYSID_MYGCS");
    let mut ok = false;
    for _ in 0..5 {
        g.send(&MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
            param_index: -1,
            target_system: target,
            target_component: 1,
            param_id: id.into(),
        }));
        ok = g
            .recv_until(Duration::from_millis(500), |rx| {
                rx.sysid == target && matches!(&rx.msg, Some(MavMessage::PARAM_VALUE(_)))
            })
            .is_some();
        if ok {
            break;
        }
    }
    ok
}

/// (d) 20,000 random and mutated datagrams at a simulator boat port, the bridge's
/// ground-station port and its boat-link socket, during a run: both keep answering and the
/// formation holds.
#[test]
fn faults_random_datagrams_leave_sim_and_bridge_answering() {
    let _one = serial();
    // Real time: in lockstep on a loaded 2-core machine the wall-clock position timeout fired
    // for every boat at once, several times, with or without the fuzzing.
    let mut s = swarm(
        "fuzz",
        Faults::default(),
        45.0,
        clock_from_env(Clock::RealTime),
    );
    let mut texts = Vec::new();
    assert!(
        wait_driving(&mut s.gcs, Duration::from_secs(30)),
        "all six boats driven within 30 s"
    );
    // Traffic to mutate: a second ground station's raw datagrams (boats' telemetry, the
    // bridge's heartbeats and named values).
    let tap = UdpSocket::bind("127.0.0.1:0").unwrap();
    tap.set_read_timeout(Some(Duration::from_millis(50)))
        .unwrap();
    let mut hb = Gcs::new(s.bridge.gcs[0], 253);
    hb.heartbeat();
    let mut traffic: Vec<Vec<u8>> = Vec::new();
    {
        // Announce the tap as a peer of the bridge with a heartbeat from its own socket.
        let mut raw = MAVLinkV2MessageRaw::new();
        raw.serialize_message(
            MavHeader {
                system_id: 252,
                component_id: 190,
                sequence: 0,
            },
            &MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
        );
        tap.send_to(raw.raw_bytes(), s.bridge.gcs[0]).unwrap();
        let deadline = Instant::now() + Duration::from_secs(3);
        let mut buf = [0u8; 2048];
        while Instant::now() < deadline && traffic.len() < 500 {
            if let Ok((n, _)) = tap.recv_from(&mut buf) {
                if !parse_frames(&buf[..n]).is_empty() {
                    traffic.push(buf[..n].to_vec());
                }
            }
        }
    }
    assert!(traffic.len() > 50, "{} frames of traffic", traffic.len());
    let boat_port = s.sim.as_ref().unwrap().boats[0];
    let bridge_link = s.relays[1]
        .bridge_addr()
        .expect("the bridge sent to boat 2");
    let targets = [boat_port, s.bridge.gcs[0], bridge_link];
    let fuzzer = UdpSocket::bind("127.0.0.1:0").unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let n = 20_000;
    let start = Instant::now();
    for k in 0..n {
        let d = fuzz_datagram(&mut rng, &traffic);
        let _ = fuzzer.send_to(&d, targets[k % targets.len()]);
        if k % 100 == 99 {
            // ~2,000 datagrams per wall second: the run goes on meanwhile, and we stay a
            // reader of the ground-station port.
            s.gcs.recv_for(Duration::from_millis(50));
        }
    }
    let fuzz_s = start.elapsed().as_secs_f64();
    println!("fuzz: {n} datagrams in {fuzz_s:.1} s at {targets:?}");
    assert!(fuzz_s < 20.0, "fuzzing took {fuzz_s} s");
    // Both still answer: heartbeats of the bridge and every boat through it, and parameters.
    let mut heard = std::collections::BTreeSet::new();
    s.gcs.recv_until(Duration::from_secs(3), |rx| {
        if matches!(rx.msg, Some(MavMessage::HEARTBEAT(_))) {
            heard.insert(rx.sysid);
        }
        heard.len() == BOATS + 1
    });
    assert_eq!(
        heard.into_iter().collect::<Vec<_>>(),
        vec![1, 2, 3, 4, 5, 6, 200],
        "heartbeats after the fuzzing"
    );
    assert!(
        param_value_from(s.bridge.gcs[0], 1),
        "PARAM_VALUE of boat 1 through the bridge"
    );
    assert!(
        param_value_from(boat_port, 1),
        "PARAM_VALUE straight from boat 1"
    );
    run_for_no_barrier_break(&mut s.gcs, Duration::from_secs(2), &mut texts);
    s.finish(Duration::from_secs(50));
    let rows = s.states();
    print_summary("fuzz", &rows, 30.0);
    let (blf, tau, err) = summary(&rows, 30.0);
    assert!(blf < 1.0, "barrier: blf_ratio {blf}");
    assert_forces(tau);
    let t_end = rows.iter().map(|r| r.t_s).fold(0.0, f64::max);
    assert!(t_end >= 44.0, "the run reached {t_end} s");
    assert!(err < 0.02, "error after 30 s: {err} m");
    assert!(texts.iter().all(|t| !t.contains("held")), "{texts:?}");
}
