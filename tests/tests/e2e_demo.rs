//! End to end: `flotilla demo` drives six flotilla-sim boats over loopback UDP (telemetry at
//! 50 Hz of vehicle time: one pose and one force every 20 ms) and the formation holds as the
//! paper says, judged on the telemetry the bridge received: in lockstep, and in real time at
//! a fixed speedup (no lockstep: poses and forces cross on the wire as they would on water).

use std::process::Command;
use std::time::Duration;

use flotilla_tests::{flotilla_bin, read_tlog, scratch_dir, MavMessage, Proc};

/// The two demos run one after the other: the real-time one must not share the two cores
/// with the lockstep one (a starved bridge answers late, which is another test's subject).
static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

#[test]
fn paper_demo_six_boats_over_udp_keeps_formation() {
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let out = run_demo("demo", &[], 120.0, Duration::from_secs(240));
    check_formation(&out, 119.9);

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

/// `flotilla demo --boats 6 --telemetry-hz 50 --duration-s D [extra] --out DIR`, which must
/// finish successfully within `timeout`; returns DIR.
fn run_demo(name: &str, extra: &[&str], duration_s: f64, timeout: Duration) -> std::path::PathBuf {
    let out = scratch_dir(name);
    let mut cmd = Command::new(flotilla_bin());
    cmd.args([
        "demo",
        "--boats",
        "6",
        "--telemetry-hz",
        "50",
        "--duration-s",
    ])
    .arg(duration_s.to_string())
    .args(extra)
    .arg("--out")
    .arg(&out);
    let mut p = Proc::spawn(cmd);
    let status = p.wait_timeout(timeout).unwrap_or_else(|| {
        panic!("the {duration_s} s demo {extra:?} did not finish within {timeout:?}")
    });
    assert!(status.success(), "flotilla demo {extra:?} failed: {status}");
    out
}

/// metrics.json of a demo run: completed, six boats, at least `min_sim_s` of vehicle time,
/// barrier never broken, forces inside the limits, and every boat inside 2 cm after 50 s.
fn check_formation(out: &std::path::Path, min_sim_s: f64) -> serde_json::Value {
    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let f = |k: &str| {
        m[k].as_f64()
            .unwrap_or_else(|| panic!("metrics.json {k}: {}", m[k]))
    };
    assert_eq!(m["completed"], true, "{m}");
    assert_eq!(m["boats"], 6);
    assert!(
        f("sim_time_s") >= min_sim_s,
        "sim_time_s {}",
        f("sim_time_s")
    );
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
    eprintln!(
        "demo: blf_ratio_max {blf:.4}, error after 50 s mean {:.4} / max {err:.4} m, settle {} s, wall {:.1} s",
        f("pos_err_after_50s_mean_m"),
        m["settle_time_5cm_s"],
        f("wall_time_s")
    );
    assert!(err < 0.02, "position error after 50 s: {err} m");
    // Every boat ends in formation: its own worst error after 50 s is inside 2 cm too.
    for b in m["per_boat"].as_array().unwrap() {
        let e = b["pos_err_after_50s_max_m"].as_f64().unwrap();
        assert!(e < 0.02, "{}: error after 50 s {e} m", b["name"]);
    }

    m
}

#[test]
fn paper_demo_in_real_time_at_speedup_2_keeps_formation() {
    let _one = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    // 70 s of vehicle time at 2x: 35 s of wall time. The bridge is not in lockstep: a pose is
    // used when it arrives, the neighbours' poses are of other instants (advanced to its own,
    // docs/control-law.md), and the force reaches the boat a few milliseconds later.
    let out = run_demo(
        "demo-realtime",
        &["--speedup", "2"],
        70.0,
        Duration::from_secs(120),
    );
    let m = check_formation(&out, 69.9);
    let wall = m["wall_time_s"].as_f64().unwrap_or(f64::NAN);
    // Real time at 2x: the run cannot be faster than 35 s (it would not be real time).
    assert!(wall >= 34.0, "70 s at 2x took {wall} s of wall time");
}
