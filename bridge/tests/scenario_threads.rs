//! `flotilla simulate --threads N --isa I`: the pipelined runner (flotilla::scenario::pipeline)
//! gives bit-for-bit the run of one thread on the portable instruction set, for every thread
//! count and every instruction set this processor runs, on runs that complete and on runs that
//! stop early in either stage.

use flotilla::config::Config;
use flotilla::control::Vec3;
use flotilla::scenario::{self, Isa, RunOptions, RunResult};

fn run(cfg: &Config, duration_s: f64, threads: usize) -> RunResult {
    run_on(cfg, duration_s, threads, Isa::Portable)
}

fn run_on(cfg: &Config, duration_s: f64, threads: usize, isa: Isa) -> RunResult {
    let options = RunOptions {
        duration_s: Some(duration_s),
        threads: Some(threads),
        isa: Some(isa),
        ..RunOptions::default()
    };
    assert_eq!(
        scenario::stepping_threads(cfg, &options).expect("threads >= 1"),
        threads.min(cfg.boats.len()),
        "the paper's graph is acyclic: every thread count up to six is used"
    );
    let r = scenario::run(cfg, &options).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(r.metrics.stepping_isa.as_deref(), Some(isa.name()));
    r
}

/// Runs with 2, 3 and 6 threads, and with one and two threads on every other instruction set
/// this processor runs, equal the portable one-thread run in every metric but the wall time
/// and the instruction set, and in every logged sample.
fn assert_same_for_every_thread_count(cfg: &Config, duration_s: f64) -> RunResult {
    let one = run(cfg, duration_s, 1);
    let mut others: Vec<(usize, Isa)> = [2, 3, 6].map(|t| (t, Isa::Portable)).to_vec();
    for isa in Isa::ALL.into_iter().filter(|i| *i != Isa::Portable) {
        if isa.available() {
            others.extend([(1, isa), (2, isa)]);
        } else {
            eprintln!("{isa} is not available on this processor: not compared");
        }
    }
    for (threads, isa) in others {
        let other = run_on(cfg, duration_s, threads, isa);
        let mut m = other.metrics.clone();
        m.wall_time_s = one.metrics.wall_time_s;
        m.stepping_isa.clone_from(&one.metrics.stepping_isa);
        assert_eq!(m, one.metrics, "{threads} threads on {isa}: metrics differ");
        assert!(
            other.trajectory == one.trajectory,
            "{threads} threads on {isa}: trajectories differ"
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

/// Without `--isa` the run takes the widest instruction set this processor runs; one it does
/// not run is refused by the option's name.
#[test]
fn the_default_instruction_set_is_the_widest_available_and_a_missing_one_is_refused() {
    let options = RunOptions {
        duration_s: Some(0.1),
        ..RunOptions::default()
    };
    let r = scenario::run(&Config::paper(), &options).expect("runs");
    assert_eq!(r.metrics.stepping_isa.as_deref(), Some(Isa::best().name()));
    for isa in Isa::ALL.into_iter().filter(|i| !i.available()) {
        let options = RunOptions {
            isa: Some(isa),
            ..options.clone()
        };
        let err = scenario::run(&Config::paper(), &options).expect_err("refused");
        let text = err.to_string();
        assert!(
            text.contains("--isa") && text.contains(isa.name()),
            "{text}"
        );
    }
}
