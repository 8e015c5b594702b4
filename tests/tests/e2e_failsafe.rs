//! Each failsafe triggered on purpose against flotilla-sim over loopback UDP (lockstep):
//! stale position (and the boat picked up again when its link returns), broken barrier, SIGINT.
//! Each must give neutral output and HOLD within 1 s. The simulator runs in lockstep.
//! Neutral and HOLD are observed as the boat's COMMAND_ACK to the bridge's DO_SET_MODE(HOLD)
//! (forwarded to the ground station), the boat's heartbeat, and the .tlog's overrides.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use flotilla_tests::{
    config_for, heartbeat_mode, read_tlog, repo_root, scratch_dir, start_bridge, start_sim,
    statustext, Bridge, FaultRelay, Faults, Gcs, MavMessage, Rx, Sim,
};
use mavlink::dialects::ardupilotmega::{MavCmd, MavResult};

const HOLD: u32 = 4;

/// Sim (lockstep, 5 ms per setpoint) + `flotilla run --arm --lockstep` on six boats, a GCS on
/// the bridge's ground-station port, and the config's tlog path.
fn swarm(name: &str, edits: &[(&str, &str)]) -> (Sim, Bridge, Gcs, PathBuf, FaultRelay) {
    let dir = scratch_dir(name);
    let text = std::fs::read_to_string(repo_root().join("config/sim-swarm.toml")).unwrap();
    let text = edits.iter().fold(text, |t, (from, to)| {
        assert!(t.contains(from), "config/sim-swarm.toml has `{from}`");
        t.replace(from, to)
    });
    let sim_cfg = dir.join("sim.toml");
    std::fs::write(&sim_cfg, &text).unwrap();
    let sim = start_sim(
        6,
        &[
            "--lockstep",
            "--lockstep-step-ms",
            "5",
            "--config",
            sim_cfg.to_str().unwrap(),
        ],
    );
    let tlog = dir.join("run.tlog");
    let cfg = dir.join("run.toml");
    // Boat 3 is reached through a relay that a test can cut.
    let relay = FaultRelay::new(sim.boats[2], Faults::default(), Faults::default(), 3);
    let mut endpoints = sim.boats.clone();
    endpoints[2] = relay.addr;
    std::fs::write(
        &cfg,
        config_for(&text, &endpoints, &["udpin:127.0.0.1:0"], Some(&tlog)),
    )
    .unwrap();
    // The controllers' states next to the tlog (`states_csv`).
    let states = dir.join("states.csv");
    let bridge = start_bridge(
        &cfg,
        1,
        &[
            "--arm",
            "--lockstep",
            "--set-param",
            "MOT_SLEWRATE=0",
            "-v",
            "--states-csv",
            states.to_str().unwrap(),
        ],
    );
    let gcs = Gcs::new(bridge.gcs[0], 255);
    (sim, bridge, gcs, tlog, relay)
}

fn hold_ack_from(rx: &Rx, sysid: u8) -> bool {
    rx.sysid == sysid
        && matches!(&rx.msg, Some(MavMessage::COMMAND_ACK(a))
            if a.command == MavCmd::MAV_CMD_DO_SET_MODE && a.result == MavResult::MAV_RESULT_ACCEPTED)
}

/// Wait until the leader runs and every boat is being driven (bridge named values flowing).
fn wait_driving(gcs: &mut Gcs) {
    let mut seen = [false; 6];
    let ok = gcs.recv_until(Duration::from_secs(60), |rx| {
        if let Some(MavMessage::NAMED_VALUE_FLOAT(v)) = &rx.msg {
            let name = v.name.to_str().unwrap_or("");
            if let Some(b) = name
                .strip_prefix('b')
                .and_then(|r| r.split('_').next())
                .and_then(|n| n.parse::<usize>().ok())
            {
                if (1..=6).contains(&b) {
                    seen[b - 1] = true;
                }
            }
        }
        seen.iter().all(|s| *s)
    });
    assert!(
        ok.is_some(),
        "the bridge drives all six boats within 60 s (named values seen: {seen:?})"
    );
}

/// Overrides the bridge sent to `sysid` after the first STATUSTEXT containing `marker`.
fn overrides_after(tlog: &Path, sysid: u8, marker: &str) -> Vec<[u16; 3]> {
    let log = read_tlog(tlog);
    let start = log
        .iter()
        .position(|(_, _, _, m)| matches!(m, Some(MavMessage::STATUSTEXT(s)) if s.text.to_str().unwrap_or("").contains(marker)))
        .unwrap_or_else(|| panic!("no STATUSTEXT with `{marker}` in the tlog"));
    log[start..]
        .iter()
        .filter_map(|(_, _, _, m)| match m {
            Some(MavMessage::RC_CHANNELS_OVERRIDE(rc)) if rc.target_system == sysid => {
                Some([rc.chan1_raw, rc.chan3_raw, rc.chan4_raw])
            }
            _ => None,
        })
        .collect()
}

#[test]
fn failsafe_stale_position_gives_neutral_and_hold_within_1s() {
    let (_sim, bridge, mut gcs, tlog, relay) = swarm("stale", &[]);
    wait_driving(&mut gcs);
    // Boat 3's telemetry stops reaching the bridge (the bridge's frames still reach it).
    let sent = Instant::now();
    relay.cut_from_boat();
    let held = gcs
        .recv_until(Duration::from_secs(3), |rx| {
            statustext(rx).is_some_and(|t| t.contains("boat3: held: position lost"))
        })
        .expect("STATUSTEXT `boat3: held: position lost`");
    let to_held = held.at.duration_since(sent);
    assert!(
        to_held < Duration::from_secs(1),
        "held {to_held:?} after the telemetry stopped"
    );
    // Boat 3 itself is silent to the bridge now: watch it directly as a second peer.
    let mut peer = Gcs::new(_sim.boats[2], 250);
    let hb = peer.recv_until(Duration::from_secs(3), |rx| heartbeat_mode(rx, 3).is_some());
    assert_eq!(
        hb.as_ref().and_then(|h| heartbeat_mode(h, 3)),
        Some(HOLD),
        "boat 3's heartbeat shows HOLD"
    );
    // The link comes back: the boat is picked up again (rejoins, back in MANUAL).
    relay.restore();
    gcs.recv_until(Duration::from_secs(3), |rx| {
        statustext(rx).is_some_and(|t| t.contains("boat3: position back: rejoining"))
    })
    .expect("STATUSTEXT `boat3: position back: rejoining`");
    let manual = gcs.recv_until(Duration::from_secs(5), |rx| {
        heartbeat_mode(rx, 3) == Some(0)
    });
    assert!(
        manual.is_some(),
        "boat 3 back in MANUAL after the link returned"
    );
    // In lockstep the others' vehicle time ran on much faster than wall time while boat 3
    // held: it comes back metres out of its slot (23:03 UTC: |z1_x| = 2.62 m against
    // k_b = 0.6 m). The bridge drives it back with its slot shifted (docs/control-law.md,
    // "Return to slot") instead of refusing, and says when it is a member again.
    let back = gcs
        .recv_until(Duration::from_secs(10), |rx| {
            statustext(rx).is_some_and(|t| {
                t.contains("boat3: returning to slot") || t.contains("boat3: cannot rejoin")
            })
        })
        .expect("STATUSTEXT `boat3: returning to slot`");
    let text = statustext(&back).unwrap();
    assert!(text.contains("returning to slot"), "{text}");
    eprintln!("{text}");
    // Vehicle time of boat 3 at the return, from its named values.
    let b3_time = |rx: &Rx| match &rx.msg {
        Some(MavMessage::NAMED_VALUE_FLOAT(v)) if v.name.to_str().unwrap_or("") == "b3_err" => {
            Some(v.time_boot_ms)
        }
        _ => None,
    };
    let t_back_ms = gcs
        .recv_until(Duration::from_secs(5), |rx| b3_time(rx).is_some())
        .and_then(|rx| b3_time(&rx))
        .expect("boat 3's named values after the return");
    let mut rejoined = false;
    let mut looped = None;
    gcs.recv_until(Duration::from_secs(60), |rx| {
        if let Some(t) = statustext(rx) {
            rejoined |= t.contains("boat3: rejoined formation");
            if t.contains("boat3: held") || t.contains("boat3: cannot rejoin") {
                looped = Some(t);
            }
        }
        looped.is_some() || b3_time(rx).is_some_and(|t| t >= t_back_ms + REJOIN_RUN_MS)
    })
    .expect("boat 3's vehicle time runs on after the return");
    assert_eq!(looped, None, "boat 3 is driven back, not held again");
    assert!(rejoined, "STATUSTEXT `boat3: rejoined formation`");
    // The others carry on (on_boat_lost = continue): boat 1's heartbeat is still MANUAL.
    let hb1 = gcs
        .recv_until(Duration::from_secs(3), |rx| heartbeat_mode(rx, 1).is_some())
        .unwrap();
    assert_eq!(heartbeat_mode(&hb1, 1), Some(0), "boat 1 keeps MANUAL");
    drop(gcs);
    bridge.proc.interrupt();
    let mut bridge = bridge;
    bridge.proc.wait_timeout(Duration::from_secs(5));
    let after = overrides_after(&tlog, 3, "boat3: held");
    assert!(
        !after.is_empty(),
        "neutral overrides sent to boat 3 after the hold"
    );
    let driven = overrides_after(&tlog, 3, "boat3: returning to slot");
    assert!(
        driven.iter().any(|c| *c != [1500, 1500, 1500]),
        "boat 3 driven after the return"
    );
    // The states: no barrier broke on any boat, and boat 3 tracks its slot again.
    let (blf_max, err) = rejoin_figures(&tlog.with_file_name("states.csv"), 3, [-0.6, 1.2]);
    eprintln!(
        "blf_ratio max {blf_max:.4}; boat 3 back at t = {:.2} s with error {:.4} m; \
         max error from +{} s on {:.4} m",
        err.0,
        err.1,
        REJOIN_WITHIN_MS / 1000,
        err.2
    );
    assert!(blf_max < 1.0, "a barrier broke: blf_ratio max {blf_max}");
    assert!(
        err.2 < REJOIN_ERROR_M,
        "boat 3's error {} s after its return: max {:.4} m >= {REJOIN_ERROR_M} m",
        REJOIN_WITHIN_MS / 1000,
        err.2
    );
}

/// Vehicle time after the return within which the returning boat's error is back under
/// [`REJOIN_ERROR_M`].
const REJOIN_WITHIN_MS: u32 = 30_000;
/// Vehicle time the run goes on after the return (rows after `REJOIN_WITHIN_MS`).
const REJOIN_RUN_MS: u32 = 40_000;
/// Position error bound after a rejoin, m.
const REJOIN_ERROR_M: f64 = 0.02;

/// From the states CSV: max blf_ratio over every row of every boat, and for `boat`
/// (offset `mu`) the leader time of its return (the first row after a gap of more than
/// 0.5 s), its error then, and the max error from `REJOIN_WITHIN_MS` after it on.
fn rejoin_figures(path: &Path, boat: usize, mu: [f64; 2]) -> (f64, (f64, f64, f64)) {
    let mut r = csv::Reader::from_path(path).expect("states CSV");
    let h = r.headers().unwrap().clone();
    let col = |name: &str| h.iter().position(|c| c == name).unwrap();
    let (cb, ct, cx, cy, cxd, cyd, cblf) = (
        col("boat"),
        col("t_s"),
        col("x_m"),
        col("y_m"),
        col("x_d_m"),
        col("y_d_m"),
        col("blf_ratio"),
    );
    let mut blf_max: f64 = 0.0;
    let mut rows = Vec::new();
    for rec in r.records() {
        let rec = rec.unwrap();
        let f = |c: usize| rec[c].parse::<f64>().unwrap();
        blf_max = blf_max.max(f(cblf));
        if rec[cb].parse::<usize>().unwrap() == boat {
            let e = (f(cx) - f(cxd) - mu[0]).hypot(f(cy) - f(cyd) - mu[1]);
            rows.push((f(ct), e));
        }
    }
    let back = rows
        .windows(2)
        .find(|w| w[1].0 - w[0].0 > 0.5)
        .map(|w| w[1])
        .expect("a gap in the returning boat's rows (its hold)");
    let t_settled = back.0 + f64::from(REJOIN_WITHIN_MS) * 1e-3;
    let after: Vec<f64> = rows
        .iter()
        .filter(|(t, _)| *t >= t_settled)
        .map(|(_, e)| *e)
        .collect();
    assert!(!after.is_empty(), "rows after t = {t_settled:.1} s");
    let max_after = after.iter().copied().fold(0.0, f64::max);
    (blf_max, (back.0, back.1, max_after))
}

#[test]
fn failsafe_huge_disturbance_breaks_barrier_and_holds_within_1s() {
    // E_b = 5 N per sqrt(s) on every axis: far beyond the 2 N thrust, the boats are pushed out.
    let (_sim, mut bridge, mut gcs, tlog, _relay) =
        swarm("barrier", &[("gain = 1e-5 ", "gain = 5.0 ")]);
    let held = gcs
        .recv_until(Duration::from_secs(90), |rx| {
            statustext(rx).is_some_and(|t| t.contains("held: controller"))
        })
        .expect("a boat is held by the controller failsafe");
    let text = statustext(&held).unwrap();
    assert!(text.contains("barrier"), "{text}");
    let boat: u8 = text
        .strip_prefix("boat")
        .and_then(|r| r.split(':').next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("boat number in `{text}`"));
    let ack = gcs
        .recv_until(Duration::from_secs(2), |rx| hold_ack_from(rx, boat))
        .unwrap_or_else(|| panic!("boat {boat} acknowledges HOLD"));
    let dt = ack.at.duration_since(held.at);
    assert!(
        dt < Duration::from_secs(1),
        "HOLD accepted {dt:?} after the barrier broke"
    );
    assert!(gcs
        .recv_until(Duration::from_secs(3), |rx| heartbeat_mode(rx, boat)
            == Some(HOLD))
        .is_some());
    bridge.proc.interrupt();
    bridge.proc.wait_timeout(Duration::from_secs(5));
    let after = overrides_after(&tlog, boat, &format!("boat{boat}: held"));
    assert!(
        after.iter().all(|c| *c == [1500, 1500, 1500]),
        "non-neutral override after the hold"
    );
}

#[test]
fn failsafe_sigint_holds_every_boat_within_1s() {
    let (sim, mut bridge, mut gcs, _tlog, _relay) = swarm("sigint", &[]);
    wait_driving(&mut gcs);
    // Watch every boat directly, as a second peer of the simulator, each on its own thread so
    // that no socket buffer overflows while another is read.
    let mut peers: Vec<Gcs> = sim.boats.iter().map(|a| Gcs::new(*a, 250)).collect();
    for p in &mut peers {
        p.heartbeat();
    }
    std::thread::sleep(Duration::from_millis(200));
    let sent = Instant::now();
    let watchers: Vec<_> = peers
        .into_iter()
        .enumerate()
        .map(|(k, mut p)| {
            let sysid = u8::try_from(k + 1).unwrap();
            std::thread::spawn(move || {
                let (mut ack, mut hb) = (None, None);
                p.recv_until(Duration::from_secs(4), |rx| {
                    if ack.is_none() && rx.at >= sent && hold_ack_from(rx, sysid) {
                        ack = Some(rx.at.duration_since(sent));
                    }
                    if hb.is_none() && rx.at >= sent && heartbeat_mode(rx, sysid) == Some(HOLD) {
                        hb = Some(rx.at.duration_since(sent));
                    }
                    ack.is_some() && hb.is_some()
                });
                (sysid, ack, hb)
            })
        })
        .collect();
    bridge.proc.interrupt();
    let status = bridge
        .proc
        .wait_timeout(Duration::from_secs(3))
        .expect("bridge exits after SIGINT");
    assert!(status.success(), "bridge exit status {status}");
    for w in watchers {
        let (sysid, ack, hb) = w.join().unwrap();
        let ack = ack.unwrap_or_else(|| panic!("boat {sysid} acknowledges HOLD after SIGINT"));
        assert!(
            ack < Duration::from_secs(1),
            "boat {sysid}: HOLD {ack:?} after SIGINT"
        );
        assert!(hb.is_some(), "boat {sysid}: heartbeat shows HOLD");
    }
}
