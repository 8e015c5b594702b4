//! Distributed mode (docs/distributed.md): six `flotilla run --boat K` processes, one per boat,
//! and one `flotilla-sim` of six boats in real time (`--speedup 1`, no lockstep), on loopback.
//! The instances share one MAVLink link: a hub in this file that forwards every datagram to
//! every other instance (mavlink-router's role), dropping a given fraction of the copies.
//!
//! - `distributed_matches_central_run`: the formation is reached, and each boat's trajectory
//!   stays within a stated distance of a central `flotilla run` of the same config file. Boat
//!   2's instance runs with its clock 5 s off: the TIMESYNC offset estimate must absorb it.
//! - `distributed_instance_killed_*`: boat 2's instance is SIGKILLed; its autopilot's GCS
//!   failsafe puts it in HOLD; its neighbour (boat 3) extrapolates it or holds, as configured;
//!   no boat breaks its barrier.
//! - `distributed_loss_20_percent`: 20% of the hub's copies dropped: the formation holds.
//!
//! The runs take vehicle (= wall) time; the tests are serialised by a lock so they never load
//! the machine together.

use std::collections::HashMap;
use std::net::{SocketAddr, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use flotilla_tests::{
    config_for, flotilla_bin, parse_frames, repo_root, scratch_dir, start_sim, Gcs, MavMessage,
    Proc, Sim,
};
use mavlink::dialects::ardupilotmega::MavModeFlag;

/// One run at a time: each is seven processes in real time on a 2-core machine.
static SERIAL: Mutex<()> = Mutex::new(());

const N: usize = 6;
const HOLD: u32 = 4;
const MANUAL: u32 = 0;
/// config/sim-swarm.toml's offsets mu_i (x, y).
const MU: [[f64; 2]; N] = [
    [1.2, 0.0],
    [0.6, 1.2],
    [-0.6, 1.2],
    [-1.2, 0.0],
    [-0.6, -1.2],
    [0.6, -1.2],
];
/// After this leader time the transient is over: a central real-time run at 50 Hz is within
/// 1 cm of its slot from here on (measured 8.2 mm, 30-40 s; at 20 s it still has 38 mm).
const SETTLED_S: f64 = 30.0;
/// Formation reached: tracking error after [`SETTLED_S`] below this (2.5x the central run's
/// 8.2 mm in the same conditions: more would mean distribution costs accuracy).
const FORMATION_M: f64 = 0.02;
/// Distributed vs central trajectory after [`SETTLED_S`]: two central real-time runs differ
/// there by up to 9.5 mm ([`central_run_to_run_spread`], docs/distributed.md); 2x that. Over
/// the whole run the transient amplifies timing differences (central vs central 31 mm,
/// distributed vs central 40 and 54 mm): printed, not asserted.
const MATCH_M: f64 = 0.02;

/// The shared link: forwards each datagram to every other peer heard in the last 5 s,
/// dropping each copy with probability `loss` (xorshift, fixed seed).
struct Hub {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    forwarded: Arc<AtomicU64>,
    dropped: Arc<AtomicU64>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Hub {
    fn new(loss: f64, seed: u64) -> Self {
        let sock = UdpSocket::bind("127.0.0.1:0").expect("bind hub");
        sock.set_read_timeout(Some(Duration::from_millis(20)))
            .expect("timeout");
        let addr = sock.local_addr().expect("addr");
        let stop = Arc::new(AtomicBool::new(false));
        let forwarded = Arc::new(AtomicU64::new(0));
        let dropped = Arc::new(AtomicU64::new(0));
        let (s, f, d) = (stop.clone(), forwarded.clone(), dropped.clone());
        let thread = std::thread::spawn(move || {
            let mut peers: HashMap<SocketAddr, Instant> = HashMap::new();
            let mut rng = seed | 1;
            let mut buf = [0u8; 65536];
            while !s.load(Ordering::Relaxed) {
                let Ok((n, from)) = sock.recv_from(&mut buf) else {
                    continue;
                };
                let now = Instant::now();
                peers.insert(from, now);
                peers.retain(|_, t| now.duration_since(*t) < Duration::from_secs(5));
                for p in peers.keys().filter(|p| **p != from) {
                    rng ^= rng << 13;
                    rng ^= rng >> 7;
                    rng ^= rng << 17;
                    if (rng >> 11) as f64 / (1u64 << 53) as f64 <= loss {
                        d.fetch_add(1, Ordering::Relaxed);
                    } else {
                        f.fetch_add(1, Ordering::Relaxed);
                        let _ = sock.send_to(&buf[..n], p);
                    }
                }
            }
        });
        Self {
            addr,
            stop,
            forwarded,
            dropped,
            thread: Some(thread),
        }
    }

    fn loss(&self) -> f64 {
        let d = self.dropped.load(Ordering::Relaxed) as f64;
        d / (d + self.forwarded.load(Ordering::Relaxed) as f64).max(1.0)
    }
}

impl Drop for Hub {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Watches every simulated boat's mode (HEARTBEAT custom_mode) from its own socket, as system
/// 254 (not the bridge's 200: the boats' GCS failsafe does not count it).
/// Each boat's mode changes: (when seen, HEARTBEAT custom_mode).
type ModeLog = Arc<Mutex<Vec<Vec<(Instant, u32)>>>>;

struct Observer {
    modes: ModeLog,
    /// Each boat's latest armed bit (HEARTBEAT base_mode).
    armed: Arc<Mutex<Vec<bool>>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Observer {
    fn new(boats: &[SocketAddr]) -> Self {
        let socks: Vec<UdpSocket> = boats
            .iter()
            .map(|_| {
                let s = UdpSocket::bind("127.0.0.1:0").expect("bind");
                s.set_nonblocking(true).expect("nonblocking");
                s
            })
            .collect();
        let boats = boats.to_vec();
        let modes = Arc::new(Mutex::new(vec![Vec::new(); boats.len()]));
        let armed = Arc::new(Mutex::new(vec![false; boats.len()]));
        let stop = Arc::new(AtomicBool::new(false));
        let (m, s, a) = (modes.clone(), stop.clone(), armed.clone());
        let thread = std::thread::spawn(move || {
            let hb = heartbeat_bytes();
            let mut last_hb = Instant::now() - Duration::from_secs(2);
            let mut buf = [0u8; 65536];
            while !s.load(Ordering::Relaxed) {
                if last_hb.elapsed() > Duration::from_secs(1) {
                    last_hb = Instant::now();
                    for (sock, b) in socks.iter().zip(&boats) {
                        let _ = sock.send_to(&hb, b);
                    }
                }
                for (k, sock) in socks.iter().enumerate() {
                    while let Ok(n) = sock.recv(&mut buf) {
                        for (sysid, compid, msg) in parse_frames(&buf[..n]) {
                            if let (true, 1, Some(MavMessage::HEARTBEAT(h))) =
                                (usize::from(sysid) == k + 1, compid, msg)
                            {
                                a.lock().unwrap()[k] = h
                                    .base_mode
                                    .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                                let mut m = m.lock().unwrap();
                                if m[k].last().is_none_or(|(_, c)| *c != h.custom_mode) {
                                    m[k].push((Instant::now(), h.custom_mode));
                                }
                            }
                        }
                    }
                }
                std::thread::sleep(Duration::from_millis(5));
            }
        });
        Self {
            modes,
            armed,
            stop,
            thread: Some(thread),
        }
    }

    /// Boat k's (0-based) mode changes so far.
    fn modes(&self, k: usize) -> Vec<(Instant, u32)> {
        self.modes.lock().unwrap()[k].clone()
    }

    fn mode(&self, k: usize) -> Option<u32> {
        self.modes(k).last().map(|m| m.1)
    }

    /// Boat k in MANUAL and armed: driven by its instance (a Rover boots in MANUAL, disarmed,
    /// so MANUAL alone says nothing).
    fn driving(&self, k: usize) -> bool {
        self.mode(k) == Some(MANUAL) && self.armed.lock().unwrap()[k]
    }
}

impl Drop for Observer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// COMMAND_LONG ARM_DISARM 1 to the bridge's system id (200 in config/sim-swarm.toml).
fn arm_command() -> MavMessage {
    use mavlink::dialects::ardupilotmega::{MavCmd, COMMAND_LONG_DATA};
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: 1.0,
        param2: 0.0,
        param3: 0.0,
        param4: 0.0,
        param5: 0.0,
        param6: 0.0,
        param7: 0.0,
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        target_system: 200,
        target_component: 0,
        confirmation: 0,
    })
}

fn heartbeat_bytes() -> Vec<u8> {
    use mavlink::dialects::ardupilotmega::{MavAutopilot, MavState, MavType, HEARTBEAT_DATA};
    let mut raw = mavlink::MAVLinkV2MessageRaw::new();
    raw.serialize_message(
        mavlink::MavHeader {
            system_id: 254,
            component_id: 190,
            sequence: 0,
        },
        &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: 0,
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        }),
    );
    raw.raw_bytes().to_vec()
}

/// One controller step of the states CSV.
#[derive(Debug, Clone, Copy)]
struct Row {
    t_s: f64,
    x: f64,
    y: f64,
    x_d: f64,
    y_d: f64,
    blf: f64,
}

/// Rows of boat k (0-based) from a states CSV.
fn read_states(path: &Path, k: usize) -> Vec<Row> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).expect(name);
    let (cb, ct, cx, cy, cxd, cyd, cblf) = (
        col("boat"),
        col("t_s"),
        col("x_m"),
        col("y_m"),
        col("x_d_m"),
        col("y_d_m"),
        col("blf_ratio"),
    );
    lines
        .map(|l| l.split(',').collect::<Vec<_>>())
        .filter(|f| f[cb].parse::<usize>().ok() == Some(k + 1))
        .map(|f| {
            let v = |c: usize| f[c].parse::<f64>().expect("number");
            Row {
                t_s: v(ct),
                x: v(cx),
                y: v(cy),
                x_d: v(cxd),
                y_d: v(cyd),
                blf: v(cblf),
            }
        })
        .collect()
}

/// |(x, y) - (x_d, y_d) - mu| of boat k.
fn tracking_error(r: &Row, k: usize) -> f64 {
    (r.x - r.x_d - MU[k][0]).hypot(r.y - r.y_d - MU[k][1])
}

/// (x, y) of a trajectory at leader time t, linearly interpolated.
fn at(rows: &[Row], t: f64) -> Option<[f64; 2]> {
    let i = rows.partition_point(|r| r.t_s < t);
    if i == 0 || i >= rows.len() {
        return None;
    }
    let (a, b) = (rows[i - 1], rows[i]);
    let w = if b.t_s > a.t_s {
        (t - a.t_s) / (b.t_s - a.t_s)
    } else {
        0.0
    };
    Some([a.x + w * (b.x - a.x), a.y + w * (b.y - a.y)])
}

/// The test config: config/sim-swarm.toml at 50 Hz, with a `[distributed]` table.
fn config_text(hub: SocketAddr, stale_neighbour: &str) -> String {
    let text = std::fs::read_to_string(repo_root().join("config/sim-swarm.toml")).unwrap();
    let from = "telemetry_rate_hz = 200.0";
    assert!(text.contains(from), "config/sim-swarm.toml has `{from}`");
    let mut text = text.replace(from, "telemetry_rate_hz = 50.0");
    text.push_str(&format!(
        "\n[distributed]\nlink = \"udpout:{hub}\"\nneighbour_max_age_s = 0.5\n\
         stale_neighbour = \"{stale_neighbour}\"\nstart_lead_s = 1.0\n"
    ));
    text
}

/// A fresh real-time simulator and the run config pointing at it.
fn sim_and_config(dir: &Path, text: &str, gcs: &[&str]) -> (Sim, PathBuf) {
    let sim_cfg = dir.join("sim.toml");
    std::fs::write(&sim_cfg, text).unwrap();
    let sim = start_sim(
        N,
        &["--speedup", "1", "--config", sim_cfg.to_str().unwrap()],
    );
    let cfg = dir.join("run.toml");
    std::fs::write(&cfg, config_for(text, &sim.boats, gcs, None)).unwrap();
    (sim, cfg)
}

/// `flotilla run --config cfg --arm --stop-after-s D --states-csv csv [extra]`.
fn run_cmd(cfg: &Path, duration_s: f64, csv: &Path, extra: &[String]) -> Command {
    let mut cmd = Command::new(flotilla_bin());
    cmd.arg("run")
        .arg("--config")
        .arg(cfg)
        .args(["--stop-after-s", &duration_s.to_string()])
        .arg("--states-csv")
        .arg(csv)
        .args([
            "--set-param",
            "MOT_SLEWRATE=0",
            "--set-param",
            "FS_GCS_ENABLE=1",
            "--set-param",
            "FS_GCS_TIMEOUT=2",
        ])
        .args(extra);
    cmd
}

/// Wait for a process to stop by itself (its --stop-after-s), at most `timeout`.
fn wait_exit(p: &mut Proc, what: &str, timeout: Duration) {
    let status = p
        .wait_timeout(timeout)
        .unwrap_or_else(|| panic!("{what} did not stop by itself within {timeout:?}"));
    assert!(status.success(), "{what} exited with {status}");
}

/// The central run of the same config: one `flotilla run` for all six boats.
fn central_run(name: &str, duration_s: f64) -> Vec<Vec<Row>> {
    let dir = scratch_dir(name);
    let hub = Hub::new(0.0, 1); // only for the config text: a central run ignores [distributed]
    let (_sim, cfg) = sim_and_config(&dir, &config_text(hub.addr, "extrapolate"), &[]);
    let csv = dir.join("central.csv");
    let mut p = Proc::spawn(run_cmd(&cfg, duration_s, &csv, &["--arm".to_owned()]));
    wait_exit(&mut p, "central flotilla run", secs(duration_s + 60.0));
    (0..N).map(|k| read_states(&csv, k)).collect()
}

fn secs(s: f64) -> Duration {
    Duration::from_secs_f64(s)
}

/// What a distributed run did.
struct Outcome {
    rows: Vec<Vec<Row>>,
    observer: Observer,
    killed_at: Option<Instant>,
    loss: f64,
    /// Instances (0-based) that did not stop by themselves (their boat was held).
    interrupted: Vec<usize>,
}

/// Six instances on a hub; optionally boat `kill`'s instance is SIGKILLed `kill_after_s` wall
/// seconds after every boat is in MANUAL (driving).
fn distributed_run(
    name: &str,
    duration_s: f64,
    loss: f64,
    stale_neighbour: &str,
    kill: Option<(usize, f64)>,
    clock_offsets_ms: &[(usize, i64)],
    arm_via: Option<usize>,
) -> Outcome {
    let dir = scratch_dir(name);
    let hub = Hub::new(loss, 0x9e37_79b9_7f4a_7c15);
    // Without --arm every instance has a ground-station port, and the test, as the operator,
    // sends ARM to one of them only.
    let gcs: &[&str] = if arm_via.is_some() {
        &["udpin:127.0.0.1:0"]
    } else {
        &[]
    };
    let (sim, cfg) = sim_and_config(&dir, &config_text(hub.addr, stale_neighbour), gcs);
    let observer = Observer::new(&sim.boats);
    let csv = |k: usize| dir.join(format!("boat{}.csv", k + 1));
    let mut procs: Vec<Option<Proc>> = (0..N)
        .map(|k| {
            let mut extra = vec!["--boat".to_owned(), (k + 1).to_string()];
            if arm_via.is_none() {
                extra.push("--arm".to_owned());
            }
            // Experiments: more flags for every instance.
            if let Ok(more) = std::env::var("FLOTILLA_DIST_EXTRA") {
                extra.extend(more.split_whitespace().map(str::to_owned));
            }
            if let Some((_, ms)) = clock_offsets_ms.iter().find(|(b, _)| *b == k) {
                extra.push(format!("--clock-offset-ms={ms}"));
            }
            extra.push("-v".to_owned());
            let log = dir.join(format!("boat{}.log", k + 1));
            Some(Proc::spawn_logged(
                run_cmd(&cfg, duration_s, &csv(k), &extra),
                &log,
            ))
        })
        .collect();
    if let Some(k) = arm_via {
        let p = procs[k].as_ref().expect("running");
        let line = p
            .line_matching(Duration::from_secs(20), |l| l.starts_with("gcs udp "))
            .expect("instance prints its gcs port");
        let mut gcs = Gcs::new(line[8..].trim().parse().expect("address"), 255);
        let deadline = Instant::now() + Duration::from_secs(60);
        // As an operator would: ARM until the boats drive (the first may come before the
        // instances have read their boats' parameters).
        while !(0..N).all(|b| observer.driving(b)) {
            assert!(
                Instant::now() < deadline,
                "not every boat in MANUAL and armed within 60 s of ARM to instance {}",
                k + 1
            );
            gcs.heartbeat();
            gcs.send(&arm_command());
            std::thread::sleep(Duration::from_secs(2));
        }
    }
    let mut killed_at = None;
    if let Some((k, after_s)) = kill {
        let deadline = Instant::now() + Duration::from_secs(60);
        while !(0..N).all(|b| observer.driving(b)) {
            assert!(
                Instant::now() < deadline,
                "not every boat in MANUAL and armed within 60 s"
            );
            std::thread::sleep(Duration::from_millis(50));
        }
        std::thread::sleep(secs(after_s));
        let mut p = procs[k].take().expect("running");
        p.child.kill().expect("SIGKILL");
        let _ = p.child.wait();
        killed_at = Some(Instant::now());
    }
    // A driving boat's instance stops by itself at --stop-after-s; a held boat's leader time
    // stands still, so it never does: once the first has stopped, the rest get 10 s, then
    // SIGINT (a clean stop: neutral and HOLD).
    let deadline = Instant::now() + secs(duration_s + 60.0);
    while !procs
        .iter_mut()
        .flatten()
        .any(|p| p.child.try_wait().ok().flatten().is_some())
    {
        assert!(
            Instant::now() < deadline,
            "no instance stopped by itself; the instances' last lines on the start:\n{}",
            log_tails(&dir)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let mut interrupted = Vec::new();
    for (k, p) in procs.iter_mut().enumerate() {
        let Some(p) = p else { continue };
        if p.wait_timeout(Duration::from_secs(10)).is_none() {
            interrupted.push(k);
            p.interrupt();
        }
        wait_exit(p, &format!("instance {}", k + 1), Duration::from_secs(5));
    }
    let loss = hub.loss();
    let rows = (0..N)
        .map(|k| {
            if kill.is_some_and(|(b, _)| b == k) {
                Vec::new() // killed: its CSV was never flushed
            } else {
                read_states(&csv(k), k)
            }
        })
        .collect();
    Outcome {
        rows,
        observer,
        killed_at,
        loss,
        interrupted,
    }
}

/// Max |(x, y) distance| of two runs of one boat at equal leader times (every 0.1 s): over the
/// whole run and after the transient.
fn deviation(a: &[Row], b: &[Row], d: f64) -> (f64, f64) {
    let (mut all, mut late): (f64, f64) = (0.0, 0.0);
    let mut t = 0.0;
    while t <= d - 0.5 {
        if let (Some(p), Some(q)) = (at(a, t), at(b, t)) {
            let e = (p[0] - q[0]).hypot(p[1] - q[1]);
            all = all.max(e);
            if t >= SETTLED_S {
                late = late.max(e);
            }
        }
        t += 0.1;
    }
    (all, late)
}

/// Max tracking error after the transient, and max barrier ratio, of one boat.
fn figures(rows: &[Row], k: usize) -> (f64, f64) {
    let err = rows
        .iter()
        .filter(|r| r.t_s >= SETTLED_S)
        .map(|r| tracking_error(r, k))
        .fold(0.0, f64::max);
    let blf = rows.iter().map(|r| r.blf).fold(0.0, f64::max);
    (err, blf)
}

#[test]
fn distributed_matches_central_run() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let d = 40.0;
    let central = central_run("dist-central", d);
    let dist = distributed_run("dist-six", d, 0.0, "extrapolate", None, &[(1, 5000)], None);
    assert_eq!(dist.interrupted, Vec::<usize>::new(), "held boats");
    let mut report = Vec::new();
    let mut worst_err: f64 = 0.0;
    let mut worst_dev: f64 = 0.0;
    for (k, (c, r)) in central.iter().zip(&dist.rows).enumerate() {
        assert!(
            r.last().is_some_and(|r| r.t_s >= d - 0.5),
            "boat {}: distributed run reached t = {:?}",
            k + 1,
            r.last().map(|r| r.t_s)
        );
        let (err, blf) = figures(r, k);
        let (c_err, c_blf) = figures(c, k);
        let (dev, dev_late) = deviation(c, r, d);
        report.push(format!(
            "boat {}: distributed err>{SETTLED_S}s {:.2} mm blf {:.4} | central err {:.2} mm blf {:.4} | max |dxy| {:.2} mm (after {SETTLED_S} s {:.2} mm)",
            k + 1,
            err * 1e3,
            blf,
            c_err * 1e3,
            c_blf,
            dev * 1e3,
            dev_late * 1e3
        ));
        worst_err = worst_err.max(err);
        worst_dev = worst_dev.max(dev_late);
        assert!(blf < 1.0, "boat {}: barrier ratio {blf}", k + 1);
    }
    eprintln!("{}", report.join("\n"));
    // Bounds: see docs/distributed.md, "Tests".
    assert!(
        worst_err < FORMATION_M,
        "formation error after {SETTLED_S} s: {:.2} mm\n{}",
        worst_err * 1e3,
        report.join("\n")
    );
    assert!(
        worst_dev < MATCH_M,
        "distributed vs central after {SETTLED_S} s: {:.2} mm\n{}",
        worst_dev * 1e3,
        report.join("\n")
    );
}

/// The reference for [`MATCH_M`]: two central real-time runs of the same config, compared the
/// same way (`cargo test -p flotilla-tests --test e2e_distributed central_run_to_run_spread
/// -- --ignored --nocapture`).
#[test]
#[ignore = "measurement: two 40 s central runs"]
fn central_run_to_run_spread() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let d = 40.0;
    let a = central_run("dist-central-a", d);
    let b = central_run("dist-central-b", d);
    for k in 0..N {
        let (dev, late) = deviation(&a[k], &b[k], d);
        eprintln!(
            "boat {}: central vs central max |dxy| {:.2} mm (after {SETTLED_S} s {:.2} mm)",
            k + 1,
            dev * 1e3,
            late * 1e3
        );
    }
}

/// Boat 2's instance killed at about 15 s: its autopilot holds (GCS failsafe, FS_GCS_TIMEOUT
/// 2 s), the others carry on; boat 3, which hears only boat 2, follows boat 2's extrapolated
/// pose. Returns the outcome for the policy-specific checks.
fn killed(name: &str, stale_neighbour: &str) -> Outcome {
    let d = 40.0;
    let out = distributed_run(name, d, 0.0, stale_neighbour, Some((1, 15.0)), &[], None);
    let killed_at = out.killed_at.expect("killed");
    // The killed instance's boat: HOLD by its own failsafe within 5 s (2 s GCS timeout, the
    // 1 Hz heartbeat, RC_OVERRIDE_TIME 3 s), and never driven again.
    let modes = out.observer.modes(1);
    let hold = modes
        .iter()
        .find(|(t, m)| *t > killed_at && *m == HOLD)
        .map(|(t, _)| t.duration_since(killed_at));
    eprintln!(
        "boat 2: HOLD {hold:?} after the kill; modes {:?}",
        modes.iter().map(|m| m.1).collect::<Vec<_>>()
    );
    assert!(
        hold.is_some_and(|h| h < Duration::from_secs(5)),
        "boat 2 not in HOLD within 5 s of its instance's kill: {hold:?}"
    );
    for k in (0..N).filter(|k| *k != 1) {
        let (err, blf) = figures(&out.rows[k], k);
        eprintln!(
            "boat {}: blf max {blf:.4}, err after {SETTLED_S} s {:.2} mm, last t {:.2} s",
            k + 1,
            err * 1e3,
            out.rows[k].last().map_or(0.0, |r| r.t_s)
        );
        assert!(blf < 1.0, "boat {}: barrier ratio {blf}", k + 1);
    }
    out
}

#[test]
fn distributed_instance_killed_extrapolate() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let out = killed("dist-kill-extra", "extrapolate");
    assert_eq!(out.interrupted, Vec::<usize>::new(), "held boats");
    // Everyone else drove to the end (MANUAL until its own stop), boat 3 included.
    for k in (0..N).filter(|k| *k != 1) {
        let last = out.rows[k].last().map_or(0.0, |r| r.t_s);
        assert!(
            last >= 39.5,
            "boat {} stopped driving at {last:.2} s",
            k + 1
        );
    }
}

#[test]
fn distributed_instance_killed_stop() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let out = killed("dist-kill-stop", "stop");
    assert_eq!(out.interrupted, vec![2], "held boats: boat 3 only");
    let killed_at = out.killed_at.expect("killed");
    // Boat 3 hears boat 2 only: held once boat 2's data is 0.5 s old; the boat's 1 Hz
    // heartbeat shows it up to 1 s later; 0.5 s of scheduling slack.
    let hold = out
        .observer
        .modes(2)
        .iter()
        .find(|(t, m)| *t > killed_at && *m == HOLD)
        .map(|(t, _)| t.duration_since(killed_at));
    eprintln!("boat 3: HOLD {hold:?} after boat 2's kill");
    assert!(
        hold.is_some_and(|h| h < Duration::from_secs(2)),
        "boat 3 not held within 2 s: {hold:?}"
    );
    // The boats that do not hear boat 2 drive on to the end.
    for k in [0, 3, 4, 5] {
        let last = out.rows[k].last().map_or(0.0, |r| r.t_s);
        assert!(
            last >= 39.5,
            "boat {} stopped driving at {last:.2} s",
            k + 1
        );
    }
}

/// 20% of the copies the hub forwards are dropped (each instance loses a fifth of its
/// neighbours' poses, independently): the formation holds.
#[test]
fn distributed_loss_20_percent() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let d = 40.0;
    let out = distributed_run("dist-loss", d, 0.2, "extrapolate", None, &[], None);
    assert_eq!(out.interrupted, Vec::<usize>::new(), "held boats");
    eprintln!("hub loss {:.1}%", out.loss * 100.0);
    assert!((out.loss - 0.2).abs() < 0.01, "hub loss {}", out.loss);
    let mut worst: f64 = 0.0;
    for k in 0..N {
        let (err, blf) = figures(&out.rows[k], k);
        eprintln!(
            "boat {}: blf max {blf:.4}, err after {SETTLED_S} s {:.2} mm",
            k + 1,
            err * 1e3
        );
        assert!(blf < 1.0, "boat {}: barrier ratio {blf}", k + 1);
        worst = worst.max(err);
    }
    assert!(
        worst < FORMATION_M,
        "20% loss: error after {SETTLED_S} s {:.2} mm",
        worst * 1e3
    );
}

/// No `--arm`: the operator sends ARM to boat 3's instance only. It engages its boat and, over
/// the shared link, every other instance's; once all drive it proposes the start, which every
/// instance takes: all six boats drive and every instance stops by itself at 20 s.
#[test]
fn distributed_arm_to_one_instance_starts_all() {
    let _serial = SERIAL
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let d = 20.0;
    let out = distributed_run("dist-arm-one", d, 0.0, "extrapolate", None, &[], Some(2));
    assert_eq!(out.interrupted, Vec::<usize>::new(), "held boats");
    for k in 0..N {
        let (_, blf) = figures(&out.rows[k], k);
        let last = out.rows[k].last().map_or(0.0, |r| r.t_s);
        eprintln!("boat {}: blf max {blf:.4}, last t {last:.2} s", k + 1);
        assert!(last >= d - 0.5, "boat {} drove to {last:.2} s", k + 1);
        assert!(blf < 1.0, "boat {}: barrier ratio {blf}", k + 1);
    }
}

/// Each instance's log lines about engaging, the start and holds (the last 12), for a
/// failure message.
fn log_tails(dir: &Path) -> String {
    let mut out = String::new();
    for k in 0..N {
        let path = dir.join(format!("boat{}.log", k + 1));
        let text = std::fs::read_to_string(&path).unwrap_or_default();
        let lines: Vec<&str> = text
            .lines()
            .filter(|l| {
                [
                    "start",
                    "engag",
                    "held",
                    "refused",
                    "proposing",
                    "clock offset",
                ]
                .iter()
                .any(|w| l.contains(w))
            })
            .collect();
        out.push_str(&format!(
            "--- {} ({} lines)\n",
            path.display(),
            text.lines().count()
        ));
        for l in &lines[lines.len().saturating_sub(12)..] {
            out.push_str(l);
            out.push('\n');
        }
    }
    out
}
