//! `flotilla simulate --threads N`: the pipelined runner (flotilla::scenario::pipeline) gives
//! bit-for-bit the run of one thread, for every thread count, on runs that complete and on
//! runs that stop early in either stage.

use flotilla::config::Config;
use flotilla::control::Vec3;
use flotilla::scenario::{self, RunOptions, RunResult};

fn run(cfg: &Config, duration_s: f64, threads: usize) -> RunResult {
    let options = RunOptions {
        duration_s: Some(duration_s),
        threads: Some(threads),
        ..RunOptions::default()
    };
    assert_eq!(
        scenario::stepping_threads(cfg, &options).expect("threads >= 1"),
        threads.min(cfg.boats.len()),
        "the paper's graph is acyclic: every thread count up to six is used"
    );
    scenario::run(cfg, &options).unwrap_or_else(|e| panic!("{e}"))
}

/// Runs with 2, 3 and 6 threads equal the one-thread run in every metric but the wall time,
/// and in every logged sample.
fn assert_same_for_every_thread_count(cfg: &Config, duration_s: f64) -> RunResult {
    let one = run(cfg, duration_s, 1);
    for threads in [2, 3, 6] {
        let other = run(cfg, duration_s, threads);
        let mut m = other.metrics.clone();
        m.wall_time_s = one.metrics.wall_time_s;
        assert_eq!(m, one.metrics, "{threads} threads: metrics differ");
        assert!(
            other.trajectory == one.trajectory,
            "{threads} threads: trajectories differ"
        );
    }
    one
}

#[test]
fn every_thread_count_steps_the_paper_scenario_bit_for_bit_alike() {
    let one = assert_same_for_every_thread_count(&Config::paper(), 30.0);
    assert!(one.metrics.completed);
    assert_eq!(one.metrics.samples, 30_001);
}

/// A strong disturbance on every boat breaks boat 1's heading barrier: the first stage stops,
/// and every later stage stops at the same step with its error.
#[test]
fn a_failure_in_the_first_stage_stops_every_thread_count_at_the_same_step() {
    let mut cfg = Config::paper();
    cfg.vessel.disturbance.gain = 2.0;
    let one = assert_same_for_every_thread_count(&cfg, 30.0);
    assert!(!one.metrics.completed);
    let reason = one.metrics.stop_reason.expect("a stop reason");
    assert!(reason.contains("boat 1: barrier broken"), "{reason}");
}

/// Boat 5 with a tenth of the others' forces falls behind its slot: the last stage (boats 4-6
/// on two threads) stops while the first has run ahead.
#[test]
fn a_failure_in_a_later_stage_stops_every_thread_count_at_the_same_step() {
    let mut cfg = Config::paper();
    cfg.boats[4].tau_max = Vec3::new(0.3, 0.3, 0.05);
    let one = assert_same_for_every_thread_count(&cfg, 30.0);
    assert!(!one.metrics.completed);
    let reason = one.metrics.stop_reason.expect("a stop reason");
    assert!(reason.contains("boat 5: barrier broken"), "{reason}");
    assert!(
        one.metrics.sim_time_s > 1.0,
        "stopped at {} s",
        one.metrics.sim_time_s
    );
}

#[test]
fn zero_threads_is_refused_by_name() {
    let options = RunOptions {
        threads: Some(0),
        duration_s: Some(1.0),
        ..RunOptions::default()
    };
    let err = scenario::run(&Config::paper(), &options).expect_err("refused");
    assert!(err.to_string().contains("--threads"), "{err}");
}
