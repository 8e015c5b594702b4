//! Smoke test of the scale path: `flotilla scale-config` writes a 50-boat lattice swarm,
//! `flotilla-sim --config` serves it, `flotilla run` drives it for a few seconds of vehicle
//! time at 20 Hz, and every boat gets setpoints; `--latency-report` writes its samples.
//! No timing is asserted (docs/performance.md has the figures). The second test runs the
//! path of the scale measurements: no `.tlog` and no ground station, so every boat task reads
//! its own socket and sends on it, with `--coalesce-us`.

use std::collections::BTreeMap;
use std::process::Command;
use std::time::Duration;

use flotilla_tests::{
    config_for, flotilla_bin, read_tlog, scratch_dir, start_bridge, start_sim, MavMessage, Proc,
};

const BOATS: usize = 50;

/// `flotilla scale-config --boats BOATS --degree 2`, written to `dir/scale-sim.toml`.
fn scale_config(dir: &std::path::Path) -> (String, std::path::PathBuf) {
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
    (text, sim_cfg)
}

/// The latency report's sample count, after asserting a positive p99.
fn latency_samples(report: &std::path::Path) -> u64 {
    let r: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(report).expect("latency report"))
            .expect("JSON");
    assert!(
        r["summary"]["p99_us"].as_f64().is_some_and(|p| p > 0.0),
        "{r}"
    );
    r["summary"]["samples"].as_u64().expect("samples")
}

#[test]
fn scale_fifty_boats_all_get_setpoints() {
    let dir = scratch_dir("scale");
    let (text, sim_cfg) = scale_config(&dir);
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
    let samples = latency_samples(&report);
    assert!(samples >= (BOATS * 40) as u64, "{samples} latency samples");
    drop(sim);
}

#[test]
fn scale_boats_reading_their_own_sockets_with_coalescing_all_get_setpoints() {
    let dir = scratch_dir("scale-own");
    let (text, sim_cfg) = scale_config(&dir);
    let sim = start_sim(BOATS, &["--config", sim_cfg.to_str().expect("utf-8 path")]);
    let cfg = dir.join("scale.toml");
    std::fs::write(&cfg, config_for(&text, &sim.boats, &[], None)).expect("write");
    let report = dir.join("latency.json");
    let states = dir.join("states.csv");
    let log = dir.join("bridge.log");
    let mut cmd = Command::new(flotilla_bin());
    cmd.env("RUST_LOG", "flotilla=info")
        .arg("run")
        .arg("--config")
        .arg(&cfg)
        .args([
            "--arm",
            "--set-param",
            "MOT_SLEWRATE=0",
            "--stop-after-s",
            "2",
        ])
        .args(["--coalesce-us", "200", "--latency-report"])
        .arg(&report)
        .arg("--states-csv")
        .arg(&states);
    let mut bridge = Proc::spawn_logged(cmd, &log);
    let status = bridge
        .wait_timeout(Duration::from_secs(60))
        .expect("flotilla run stops by itself after 2 s of leader time");
    let text = std::fs::read_to_string(&log).expect("bridge log");
    assert!(status.success(), "flotilla run failed: {status}\n{text}");
    // The log may be coloured: drop the escape sequences (ESC [ ... m) before matching.
    let plain: String = text
        .split('\x1b')
        .enumerate()
        .map(|(i, part)| {
            if i == 0 {
                part
            } else {
                part.split_once('m').map_or(part, |(_, rest)| rest)
            }
        })
        .collect();
    assert!(
        plain.contains(&format!("boats read their own link sockets boats={BOATS}")),
        "every boat should read its own socket:\n{plain}"
    );

    // Every boat's law ran on the poses its own task read (one states.csv row per law step).
    let mut steps: BTreeMap<usize, usize> = BTreeMap::new();
    let mut rows = csv::Reader::from_path(&states).expect("states.csv");
    for row in rows.records() {
        let row = row.expect("states.csv row");
        *steps.entry(row[0].parse().expect("boat")).or_default() += 1;
    }
    for boat in 1..=BOATS {
        let n = steps.get(&boat).copied().unwrap_or(0);
        // 2 s of leader time at 20 Hz is 40 poses.
        assert!(n >= 40, "boat {boat}: {n} law steps");
    }
    // Each answered pose was timed from its datagram to its setpoint on the same socket.
    let samples = latency_samples(&report);
    assert!(samples >= (BOATS * 40) as u64, "{samples} latency samples");
    drop(sim);
}
