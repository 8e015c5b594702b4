//! End to end: `flotilla demo` drives six flotilla-sim boats over loopback UDP (lockstep,
//! telemetry at 50 Hz of vehicle time: one pose and one force every 20 ms) and the formation
//! holds as the paper says, judged on the telemetry the bridge received.

use std::process::Command;
use std::time::Duration;

use flotilla_tests::{flotilla_bin, read_tlog, scratch_dir, MavMessage, Proc};

#[test]
fn paper_demo_six_boats_over_udp_keeps_formation() {
    let out = scratch_dir("demo");
    let mut cmd = Command::new(flotilla_bin());
    cmd.args([
        "demo",
        "--boats",
        "6",
        "--telemetry-hz",
        "50",
        "--duration-s",
        "120",
        "--out",
    ])
    .arg(&out);
    let mut p = Proc::spawn(cmd);
    let status = p
        .wait_timeout(Duration::from_secs(240))
        .expect("the 120 s demo finishes within 240 s of wall time");
    assert!(status.success(), "flotilla demo failed: {status}");

    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let f = |k: &str| {
        m[k].as_f64()
            .unwrap_or_else(|| panic!("metrics.json {k}: {}", m[k]))
    };
    assert_eq!(m["completed"], true, "{m}");
    assert_eq!(m["boats"], 6);
    assert!(f("sim_time_s") >= 119.9, "sim_time_s {}", f("sim_time_s"));
    let blf = f("blf_ratio_max");
    assert!(blf < 1.0, "barrier broken: blf_ratio_max {blf}");
    for l in 0..3 {
        let applied = m["tau_abs_max"][l].as_f64().unwrap();
        let limit = m["tau_limit"][l].as_f64().unwrap();
        assert!(
            applied <= limit + 1e-9,
            "axis {l}: |tau| {applied} > limit {limit}"
        );
    }
    let err = f("pos_err_after_50s_max_m");
    assert!(err < 0.02, "position error after 50 s: {err} m");
    // Every boat ends in formation: its own worst error after 50 s is inside 2 cm too.
    for b in m["per_boat"].as_array().unwrap() {
        let e = b["pos_err_after_50s_max_m"].as_f64().unwrap();
        assert!(e < 0.02, "{}: error after 50 s {e} m", b["name"]);
    }

    // The .tlog holds every boat's positions as received.
    let log = read_tlog(&out.join("demo.tlog"));
    for sysid in 1..=6u8 {
        let n = log
            .iter()
            .filter(|(_, s, c, m)| {
                *s == sysid && *c == 1 && matches!(m, Some(MavMessage::LOCAL_POSITION_NED(_)))
            })
            .count();
        // 120 s at 50 Hz, plus the setup before the start.
        assert!(
            n >= 6_000,
            "boat {sysid}: {n} LOCAL_POSITION_NED in the tlog"
        );
    }
    let forces = log
        .iter()
        .filter(|(_, s, c, m)| {
            *s == 200 && *c == 191 && matches!(m, Some(MavMessage::RC_CHANNELS_OVERRIDE(_)))
        })
        .count();
    assert!(forces >= 6 * 6_000, "{forces} RC_CHANNELS_OVERRIDE sent");
}
