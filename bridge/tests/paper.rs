//! The paper's claims (Section 5, figures as restored in shared/spec/control-law.md), checked
//! through the same runner `flotilla simulate` uses: `flotilla::scenario::run`.
//!
//! Bounds: max |z1|/k_b < 0.84 (spec 0.833, the value at t = 0); applied |tau| <= [2, 2, 1.5];
//! horizontal position error after 50 s < 2 mm (spec max 2.0 mm); settled within 5 cm by
//! 6.5 s (spec 6.0 s); velocity-estimate RMS after 20 s < 3e-3 in SI on every axis, i.e.
//! 3 mm/s, 3 mm/s and 3 mrad/s (spec 2.1 mm/s, 0.36 mm/s, 1.3 mrad/s); NADSC saturated settles
//! at least ten times later (spec 84.9 s); without the network the velocity estimate is at
//! least five times worse on every axis (spec 89 mm/s, 3.6 mm/s, 34 mrad/s).

use std::path::Path;
use std::sync::OnceLock;

use flotilla::config::Config;
use flotilla::control::Law;
use flotilla::scenario::{self, Metrics, RunOptions};

fn config(name: &str) -> Config {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../config")
        .join(name);
    Config::load(&path).unwrap_or_else(|e| panic!("{e}"))
}

fn simulate(name: &str, options: &RunOptions) -> Metrics {
    let result = scenario::run(&config(name), options).unwrap_or_else(|e| panic!("{e}"));
    let m = result.metrics;
    assert!(m.completed, "{name}: stopped early: {:?}", m.stop_reason);
    assert!(
        (m.sim_time_s - 400.0).abs() < 1e-6,
        "{name}: simulated {} s",
        m.sim_time_s
    );
    m
}

/// The proposed law on config/paper.toml, run once and shared by the tests that judge it.
fn proposed() -> &'static Metrics {
    static RUN: OnceLock<Metrics> = OnceLock::new();
    RUN.get_or_init(|| simulate("paper.toml", &RunOptions::default()))
}

#[test]
fn paper_proposed_keeps_the_barrier_ratio_below_0_84() {
    let m = proposed();
    assert_eq!(m.law, "proposed");
    assert!(m.blf_ratio_max < 0.84, "max |z1|/k_b = {}", m.blf_ratio_max);
    // The maximum is the initial error (boat 6, y: 0.5 m of 0.6 m).
    assert!(
        (m.blf_ratio_at_start - 0.5 / 0.6).abs() < 1e-9,
        "at start {}",
        m.blf_ratio_at_start
    );
}

#[test]
fn paper_proposed_applied_forces_stay_within_their_limits() {
    let m = proposed();
    assert_eq!(m.tau_limit, [2.0, 2.0, 1.5]);
    for l in 0..3 {
        assert!(
            m.tau_abs_max[l] <= m.tau_limit[l],
            "axis {l}: {} > {}",
            m.tau_abs_max[l],
            m.tau_limit[l]
        );
    }
    // The limits are reached: the commanded force spikes far beyond them at start.
    let cmd = m.tau_cmd_abs_max.expect("commanded force logged");
    assert!(cmd[0] > m.tau_limit[0], "commanded {cmd:?}");
}

#[test]
fn paper_proposed_position_error_after_50s_is_below_2mm() {
    let m = proposed();
    let max = m.pos_err_after_50s_max_m.expect("run longer than 50 s");
    let mean = m.pos_err_after_50s_mean_m.expect("run longer than 50 s");
    assert!(max < 2e-3, "max {:.3} mm", max * 1e3);
    assert!(mean <= max);
}

#[test]
fn paper_proposed_settles_within_5cm_by_6_5s() {
    let t = proposed().settle_time_5cm_s.expect("settles");
    assert!(t < 6.5, "settled at {t} s");
}

#[test]
fn paper_proposed_velocity_estimate_rms_after_20s_is_below_3e_3_on_every_axis() {
    let rms = proposed()
        .vel_est_rms_after_20s
        .expect("true velocity known");
    let bound = [3e-3, 3e-3, 3e-3]; // m/s, m/s, rad/s
    for l in 0..3 {
        assert!(
            rms[l] < bound[l],
            "axis {l}: RMS {:.3e} >= {:.1e} (all: {rms:?})",
            rms[l],
            bound[l]
        );
    }
}

/// The comparison law (Eq. 70) on the paper's own 1 ms step: the spec's independent
/// simulation gives 84.9 s against the proposed law's 6.0 s.
#[test]
fn paper_nadsc_saturated_takes_at_least_ten_times_longer_to_settle() {
    let fine = config("paper.toml");
    let run = |law: Law| {
        let options = RunOptions {
            law: Some(law),
            ..RunOptions::default()
        };
        let m = scenario::run(&fine, &options)
            .unwrap_or_else(|e| panic!("{e}"))
            .metrics;
        assert!(m.completed, "{law:?}: stopped early: {:?}", m.stop_reason);
        m
    };
    let proposed = run(Law::Proposed);
    let nadsc = run(Law::Nadsc);
    assert_eq!(nadsc.law, "nadsc");
    assert!(nadsc.saturated);
    assert!(
        nadsc.blf_ratio_max < 0.84,
        "NADSC max |z1|/k_b = {}",
        nadsc.blf_ratio_max
    );
    assert!(nadsc
        .tau_abs_max
        .iter()
        .zip(&nadsc.tau_limit)
        .all(|(a, l)| a <= l));
    let proposed_t = proposed.settle_time_5cm_s.expect("proposed settles");
    // Never settling within the run counts as slower still.
    if let Some(t) = nadsc.settle_time_5cm_s {
        assert!(
            t >= 10.0 * proposed_t,
            "NADSC settles at {t} s, proposed at {proposed_t} s"
        );
    }
}

#[test]
fn paper_network_off_makes_the_velocity_estimate_at_least_five_times_worse() {
    let with = proposed()
        .vel_est_rms_after_20s
        .expect("true velocity known");
    let without = simulate(
        "paper.toml",
        &RunOptions {
            network: Some(false),
            ..RunOptions::default()
        },
    );
    assert!(!without.network);
    let without = without.vel_est_rms_after_20s.expect("true velocity known");
    for l in 0..3 {
        assert!(
            without[l] >= 5.0 * with[l],
            "axis {l}: without {:.3e} vs with {:.3e}",
            without[l],
            with[l]
        );
    }
}

#[test]
fn paper_heading_variant_keeps_its_barrier() {
    let m = simulate("paper-heading.toml", &RunOptions::default());
    assert!(m.barrier_kept, "max |z1|/k_b = {}", m.blf_ratio_max);
    assert!(m.blf_ratio_max < 1.0);
    // Its heading error starts at pi/5 of k_b3 = 0.8 rad; the position ratio 0.833 dominates.
    assert!(m.blf_ratio_at_start >= (std::f64::consts::PI / 5.0) / 0.8 - 1e-9);
}

#[test]
fn simulate_writes_metrics_trajectory_and_plots() {
    let options = RunOptions {
        duration_s: Some(2.0),
        ..RunOptions::default()
    };
    let result = scenario::run(&Config::paper(), &options).unwrap_or_else(|e| panic!("{e}"));
    let dir = std::env::temp_dir().join(format!("flotilla-simulate-{}", std::process::id()));
    let written = scenario::write_outputs(&result, &dir).unwrap_or_else(|e| panic!("{e}"));
    let json: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.join("metrics.json")).expect("metrics.json"),
    )
    .expect("metrics.json is JSON");
    for key in [
        "blf_ratio_max",
        "tau_abs_max",
        "tau_limit",
        "pos_err_after_50s_max_m",
        "pos_err_after_50s_mean_m",
        "settle_time_5cm_s",
        "vel_est_rms_after_20s",
        "min_separation_m",
        "sim_time_s",
        "wall_time_s",
        "law",
        "saturated",
        "network",
        "boats",
        "step_s",
    ] {
        assert!(json.get(key).is_some(), "metrics.json lacks {key}");
    }
    assert_eq!(json["tau_limit"], serde_json::json!([2.0, 2.0, 1.5]));
    assert_eq!(json["boats"], 6);
    // A 2 s run has no window after 50 s: the figure is null, not a made-up number.
    assert!(json["pos_err_after_50s_max_m"].is_null());
    let csv = std::fs::read_to_string(dir.join("trajectory.csv")).expect("trajectory.csv");
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().expect("header").split(',').collect();
    assert_eq!(header.len(), 4 + 6 * 21);
    assert_eq!(header[4], "b1_x_m");
    // Rows every 10 ms from 0 to 2 s.
    assert_eq!(lines.count(), 201);
    for png in [
        "trajectories",
        "tracking_errors",
        "control_inputs",
        "velocity_estimates",
        "lumped_estimates",
    ] {
        let path = dir.join(format!("{png}.png"));
        assert!(written.contains(&path), "{png}.png not reported");
        let bytes = std::fs::read(&path).expect("png");
        assert_eq!(&bytes[1..4], b"PNG");
    }
    let _ = std::fs::remove_dir_all(&dir);
}
