//! Smoke test of the scale path: `flotilla scale-config` writes a 50-boat lattice swarm,
//! `flotilla-sim --config` serves it, `flotilla run` drives it for a few seconds of vehicle
//! time at 20 Hz, and every boat gets setpoints; `--latency-report` writes its samples.
//! No timing is asserted (docs/performance.md has the figures).

use std::collections::BTreeMap;
use std::process::Command;
use std::time::Duration;

use flotilla_tests::{
    config_for, flotilla_bin, read_tlog, scratch_dir, start_bridge, start_sim, MavMessage,
};

const BOATS: usize = 50;

#[test]
fn scale_fifty_boats_all_get_setpoints() {
    let dir = scratch_dir("scale");
    let gen = Command::new(flotilla_bin())
        .args([
            "scale-config",
            "--boats",
            &BOATS.to_string(),
            "--degree",
            "2",
        ])
        .output()
        .expect("flotilla scale-config runs");
    assert!(
        gen.status.success(),
        "{}",
        String::from_utf8_lossy(&gen.stderr)
    );
    let text = String::from_utf8(gen.stdout).expect("utf-8 config");
    let sim_cfg = dir.join("scale-sim.toml");
    std::fs::write(&sim_cfg, &text).expect("write");
    let sim = start_sim(BOATS, &["--config", sim_cfg.to_str().expect("utf-8 path")]);
    let tlog = dir.join("scale.tlog");
    let cfg = dir.join("scale.toml");
    std::fs::write(&cfg, config_for(&text, &sim.boats, &[], Some(&tlog))).expect("write");
    let report = dir.join("latency.json");
    let mut bridge = start_bridge(
        &cfg,
        0,
        &[
            "--arm",
            "--set-param",
            "MOT_SLEWRATE=0",
            "--stop-after-s",
            "2",
            "--latency-report",
            report.to_str().expect("utf-8 path"),
        ],
    );
    let status = bridge
        .proc
        .wait_timeout(Duration::from_secs(60))
        .expect("flotilla run stops by itself after 2 s of leader time");
    assert!(status.success(), "flotilla run failed: {status}");

    // Every boat got forces addressed to it (RC_CHANNELS_OVERRIDE from the bridge, id 250).
    let mut forces: BTreeMap<u8, usize> = BTreeMap::new();
    for (_, sysid, compid, msg) in read_tlog(&tlog) {
        if let (250, 191, Some(MavMessage::RC_CHANNELS_OVERRIDE(o))) = (sysid, compid, msg) {
            *forces.entry(o.target_system).or_default() += 1;
        }
    }
    for sysid in 1..=BOATS as u8 {
        let n = forces.get(&sysid).copied().unwrap_or(0);
        // 2 s of leader time at 20 Hz is 40 poses, each answered by one force.
        assert!(n >= 40, "boat {sysid}: {n} RC_CHANNELS_OVERRIDE");
    }
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&report).expect("latency report"))
            .expect("JSON");
    let samples = r["summary"]["samples"].as_u64().expect("samples");
    assert!(samples >= (BOATS * 40) as u64, "{samples} latency samples");
    assert!(
        r["summary"]["p99_us"].as_f64().is_some_and(|p| p > 0.0),
        "{r}"
    );
    drop(sim);
}
