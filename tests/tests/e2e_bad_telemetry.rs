//! Bad telemetry end to end (issue 5, "Bad input"): flotilla-sim (lockstep) + `flotilla run`,
//! every boat behind a [`FaultRelay`] whose tamper hook corrupts one boat's telemetry on its way
//! to the bridge. Per case: the boat goes to HOLD with a STATUSTEXT naming what was wrong, the
//! `.tlog` shows no out-of-range override for it (and only neutral after the hold), the bridge
//! keeps running, and the other boats keep formation (their neighbours use the held boat's
//! slot: docs/control-law.md, "A held neighbour"). Two swarms of three and two cases.

use std::path::{Path, PathBuf};
use std::time::Duration;

use flotilla_tests::{
    config_for, heartbeat_mode, read_tlog, repo_root, scratch_dir, start_bridge, start_sim,
    statustext, Bridge, FaultRelay, Faults, Gcs, MavMessage, Rx, Sim,
};

const HOLD: u32 = 4;
/// Vehicle time of the first boat's named values after which the tampering starts, ms.
const TAMPER_AT_MS: u32 = 10_000;
/// Vehicle time the swarm runs on, ms (the formation error is judged after 50 s).
const RUN_MS: u32 = 62_000;
/// Formation error bound for the boats that are not tampered with, after 50 s, m.
const FORMATION_ERROR_M: f64 = 0.02;
/// The boats' offsets mu (config/sim-swarm.toml).
const MU: [[f64; 2]; 6] = [
    [1.2, 0.0],
    [0.6, 1.2],
    [-0.6, 1.2],
    [-1.2, 0.0],
    [-0.6, -1.2],
    [0.6, -1.2],
];

struct Swarm {
    _sim: Sim,
    bridge: Bridge,
    gcs: Gcs,
    tlog: PathBuf,
    states: PathBuf,
    relays: Vec<FaultRelay>,
}

/// Sim (lockstep, 5 ms per setpoint) + `flotilla run --arm --lockstep` on six boats, each
/// behind its own relay, and a GCS on the bridge's ground-station port.
fn swarm(name: &str) -> Swarm {
    let dir = scratch_dir(name);
    let text = std::fs::read_to_string(repo_root().join("config/sim-swarm.toml")).unwrap();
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
    let relays: Vec<FaultRelay> = sim
        .boats
        .iter()
        .zip(1..)
        .map(|(b, k)| FaultRelay::new(*b, Faults::default(), Faults::default(), k))
        .collect();
    let endpoints: Vec<_> = relays.iter().map(|r| r.addr).collect();
    let tlog = dir.join("run.tlog");
    let states = dir.join("states.csv");
    let cfg = dir.join("run.toml");
    std::fs::write(
        &cfg,
        config_for(&text, &endpoints, &["udpin:127.0.0.1:0"], Some(&tlog)),
    )
    .unwrap();
    let bridge = start_bridge(
        &cfg,
        1,
        &[
            "--arm",
            "--lockstep",
            "--set-param",
            "MOT_SLEWRATE=0",
            "--states-csv",
            states.to_str().unwrap(),
        ],
    );
    let gcs = Gcs::new(bridge.gcs[0], 255);
    Swarm {
        _sim: sim,
        bridge,
        gcs,
        tlog,
        states,
        relays,
    }
}

/// Boat 1's vehicle time in the bridge's named values (`b1_err`), ms.
fn b1_time(rx: &Rx) -> Option<u32> {
    match &rx.msg {
        Some(MavMessage::NAMED_VALUE_FLOAT(v)) if v.name.to_str().unwrap_or("") == "b1_err" => {
            Some(v.time_boot_ms)
        }
        _ => None,
    }
}

/// A case: the boat tampered with, the tamper, and the two STATUSTEXTs it must produce.
struct Case {
    boat: u8,
    tamper: flotilla_tests::faults::Tamper,
    held: &'static str,
    detail: &'static str,
}

/// Run the swarm to `TAMPER_AT_MS`, start every case's tamper, run on to `RUN_MS`, and check.
fn run_cases(name: &str, cases: Vec<Case>) {
    let mut s = swarm(name);
    let t0 = s
        .gcs
        .recv_until(Duration::from_secs(60), |rx| b1_time(rx).is_some())
        .and_then(|rx| b1_time(&rx))
        .expect("the bridge drives boat 1 within 60 s");
    s.gcs
        .recv_until(Duration::from_secs(60), |rx| {
            b1_time(rx).is_some_and(|t| t >= t0 + TAMPER_AT_MS)
        })
        .expect("boat 1's vehicle time reaches the tamper time");
    let mut expected = Vec::new();
    for c in cases {
        s.relays[usize::from(c.boat) - 1].tamper_from_boat(Some(c.tamper));
        expected.push((c.boat, c.held, c.detail));
    }
    let mut seen: Vec<(bool, bool, bool)> = vec![(false, false, false); expected.len()];
    let mut wrong = Vec::new();
    s.gcs
        .recv_until(Duration::from_secs(90), |rx| {
            let text = statustext(rx);
            for (k, (boat, held, detail)) in expected.iter().enumerate() {
                let prefix = format!("boat{boat}: ");
                if let Some(t) = &text {
                    if t.starts_with(&prefix) && t.contains("held") {
                        if t.contains(held) {
                            seen[k].0 = true;
                        } else if !t.contains("shutting down") {
                            wrong.push(t.clone());
                        }
                    }
                    if t.starts_with(&prefix) && t.contains(detail) {
                        seen[k].1 = true;
                    }
                }
                if seen[k].0 && heartbeat_mode(rx, *boat) == Some(HOLD) {
                    seen[k].2 = true;
                }
            }
            // Every other boat's hold is a failure too.
            if let Some(t) = &text {
                if t.contains(": held")
                    && !expected
                        .iter()
                        .any(|(b, _, _)| t.starts_with(&format!("boat{b}: ")))
                {
                    wrong.push(t.clone());
                }
            }
            seen.iter().all(|(a, b, c)| *a && *b && *c)
        })
        .unwrap_or_else(|| panic!("held + detail + HOLD heartbeat per case: {seen:?}"));
    // The bridge keeps running and driving the others.
    s.gcs
        .recv_until(Duration::from_secs(120), |rx| {
            if let Some(t) = statustext(rx) {
                if t.contains(": held") {
                    wrong.push(t);
                }
            }
            b1_time(rx).is_some_and(|t| t >= t0 + RUN_MS)
        })
        .expect("the bridge keeps driving boat 1 after the bad telemetry");
    assert!(wrong.is_empty(), "unexpected holds: {wrong:?}");
    assert!(
        s.bridge.proc.wait_timeout(Duration::ZERO).is_none(),
        "the bridge is still running"
    );
    s.bridge.proc.interrupt();
    s.bridge.proc.wait_timeout(Duration::from_secs(5));
    let bad: Vec<u8> = expected.iter().map(|(b, _, _)| *b).collect();
    for (boat, held, _) in &expected {
        check_overrides(&s.tlog, *boat, &format!("boat{boat}: held: bad telemetry"));
        eprintln!("boat{boat}: held ({held}), overrides in range, neutral after the hold");
    }
    let (blf_max, errors) = formation(&s.states);
    eprintln!("blf_ratio max {blf_max:.4}; error after 50 s, max per boat: {errors:?}");
    assert!(blf_max < 1.0, "a barrier broke: blf_ratio max {blf_max}");
    for (k, e) in errors.iter().enumerate() {
        let boat = u8::try_from(k + 1).unwrap();
        if !bad.contains(&boat) {
            let e = e.unwrap_or_else(|| panic!("boat {boat} has rows after 50 s"));
            assert!(
                e < FORMATION_ERROR_M,
                "boat {boat} keeps formation: error after 50 s {e:.4} m"
            );
        }
    }
}

/// Every override the bridge sent to `sysid` is in the PWM range, and after the STATUSTEXT
/// `marker` every one is neutral.
fn check_overrides(tlog: &Path, sysid: u8, marker: &str) {
    let log = read_tlog(tlog);
    let start = log
        .iter()
        .position(|(_, _, _, m)| matches!(m, Some(MavMessage::STATUSTEXT(s)) if s.text.to_str().unwrap_or("").contains(marker)))
        .unwrap_or_else(|| panic!("no STATUSTEXT with `{marker}` in the tlog"));
    let mut n_after = 0;
    for (i, (_, _, _, m)) in log.iter().enumerate() {
        if let Some(MavMessage::RC_CHANNELS_OVERRIDE(rc)) = m {
            if rc.target_system != sysid {
                continue;
            }
            let ch = [rc.chan1_raw, rc.chan3_raw, rc.chan4_raw];
            assert!(
                ch.iter().all(|c| (1100..=1900).contains(c)),
                "boat {sysid}: override out of range: {ch:?}"
            );
            if i > start {
                n_after += 1;
                assert_eq!(
                    ch,
                    [1500, 1500, 1500],
                    "boat {sysid}: non-neutral after the hold"
                );
            }
        }
    }
    assert!(
        n_after > 0,
        "boat {sysid}: neutral overrides after the hold"
    );
}

/// Max blf_ratio over every row, and per boat the max position error from leader time 50 s on.
fn formation(path: &Path) -> (f64, Vec<Option<f64>>) {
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
    let mut errors = vec![None::<f64>; 6];
    for rec in r.records() {
        let rec = rec.unwrap();
        let f = |c: usize| rec[c].parse::<f64>().unwrap();
        blf_max = blf_max.max(f(cblf));
        let k = rec[cb].parse::<usize>().unwrap() - 1;
        if f(ct) >= 50.0 {
            let e = (f(cx) - f(cxd) - MU[k][0]).hypot(f(cy) - f(cyd) - MU[k][1]);
            errors[k] = Some(errors[k].map_or(e, |m: f64| m.max(e)));
        }
    }
    (blf_max, errors)
}

#[test]
fn bad_telemetry_nan_position_lat_95_and_heading_4_rad_hold_the_boat() {
    run_cases(
        "bad-telemetry-a",
        vec![
            Case {
                boat: 2,
                tamper: Box::new(|m: &mut MavMessage| {
                    if let MavMessage::LOCAL_POSITION_NED(p) = m {
                        p.x = f32::NAN;
                    }
                    true
                }),
                held: "held: bad telemetry: non-finite",
                detail: "local x not finite",
            },
            Case {
                boat: 4,
                tamper: Box::new(|m: &mut MavMessage| {
                    if let MavMessage::GLOBAL_POSITION_INT(p) = m {
                        p.lat = 950_000_000;
                    }
                    true
                }),
                held: "held: bad telemetry: latitude",
                detail: "lat 95.00 deg outside [-90, 90]",
            },
            Case {
                boat: 6,
                tamper: Box::new(|m: &mut MavMessage| {
                    if let MavMessage::ATTITUDE(a) = m {
                        a.yaw = 4.0;
                    }
                    true
                }),
                held: "held: bad telemetry: heading",
                detail: "heading 4.00 rad outside (-pi, pi]",
            },
        ],
    );
}

#[test]
fn bad_telemetry_100_m_jump_and_time_backwards_hold_the_boat() {
    let mut jumped = false;
    run_cases(
        "bad-telemetry-b",
        vec![
            Case {
                boat: 3,
                // One sample 100 m north, then the true positions again.
                tamper: Box::new(move |m: &mut MavMessage| {
                    if let MavMessage::LOCAL_POSITION_NED(p) = m {
                        if !jumped {
                            jumped = true;
                            p.x += 100.0;
                        }
                    }
                    true
                }),
                held: "held: bad telemetry: GPS jump",
                detail: "> 5.0 m from prediction",
            },
            Case {
                boat: 5,
                // The boat's clock steps back 500 ms (under the 1 s that counts as a reboot).
                tamper: Box::new(|m: &mut MavMessage| {
                    match m {
                        MavMessage::LOCAL_POSITION_NED(p) => p.time_boot_ms -= 500,
                        MavMessage::GLOBAL_POSITION_INT(p) => p.time_boot_ms -= 500,
                        MavMessage::ATTITUDE(a) => a.time_boot_ms -= 500,
                        _ => {}
                    }
                    true
                }),
                held: "held: bad telemetry: time backwards",
                detail: "ms before",
            },
        ],
    );
}
