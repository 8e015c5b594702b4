//! Criterion benchmarks of the control core: one `Controller::step` of one boat (target < 1 us)
//! and the paper's full 400 s six-boat scenario in process with the Cybership II model at
//! dt = 1 ms (target < 0.5 s in release), on one thread and on two.
//!
//! `cargo bench -p flotilla --bench control`

use criterion::{criterion_group, criterion_main, Criterion};
use flotilla::config::Config;
use flotilla::control::{Controller, Neighbour, ReferencePath, Vec3};
use flotilla::scenario::{self, Isa, RunOptions};
use flotilla_sim::physics::{Vessel, VesselParams, VesselState};
use std::f64::consts::PI;
use std::hint::black_box;

fn one_step(c: &mut Criterion) {
    // Boat 6 of the paper (config/paper.toml): hears boats 5 and 1 (two neighbours).
    let cfg = Config::paper();
    let mu_of = |i: usize| cfg.boats[i].offset;
    let eta = Vec3::new(0.62, -1.19, 0.01);
    let mut ctrl = Controller::new(
        cfg.controller_params(5),
        cfg.graph.links(5).clone(),
        mu_of(5),
        eta,
    )
    .expect("controller");
    let nb = [
        Neighbour {
            eta: Vec3::new(-0.6, -1.2, 0.0),
            nu_hat: Vec3::zeros(),
            mu: mu_of(4),
            weight: 1.0,
        },
        Neighbour {
            eta: Vec3::new(1.2, 0.0, 0.0),
            nu_hat: Vec3::zeros(),
            mu: mu_of(0),
            weight: 1.0,
        },
    ];
    let path = ReferencePath::Paper;
    let mut slow = ctrl.clone();
    let mut t = 0.0;
    c.bench_function("controller_step_one_boat_dt_1ms", |b| {
        b.iter(|| {
            t += 0.001;
            let r = path.sample(t % 40.0);
            let out = ctrl.step(black_box(&eta), black_box(&nb), &r, 0.001);
            black_box(out.ok())
        })
    });
    // One call at 50 Hz telemetry: 20 internal sub-steps with the inputs interpolated and
    // alpha and the ADS command recomputed at each (docs/control-law.md, "Sampled
    // measurements"); the pose moves 2 mm between calls.
    let mut t = 0.0;
    let mut k = 0u64;
    c.bench_function("controller_step_one_boat_dt_20ms", |b| {
        b.iter(|| {
            t += 0.02;
            k += 1;
            let r = path.sample(t % 40.0);
            let e = eta + Vec3::new(0.002 * (k % 2) as f64, 0.0, 0.0);
            let out = slow.step(black_box(&e), black_box(&nb), &r, 0.02);
            black_box(out.ok())
        })
    });
}

/// The simulator's share of the scenario: one Cybership II RK4 step (not the bridge's code).
fn vessel_step(c: &mut Criterion) {
    let mut v = Vessel::new(
        VesselParams::paper(),
        VesselState {
            eta: Vec3::new(1.4, 0.2, PI / 20.0),
            nu: Vec3::new(0.1, 0.01, 0.01),
        },
    );
    let tau = Vec3::new(0.5, 0.1, 0.05);
    c.bench_function("vessel_step_one_boat_dt_1ms", |b| {
        b.iter(|| black_box(v.step(black_box(&tau), 0.001)))
    });
}

/// The paper scenario exactly as `flotilla simulate --config config/paper.toml --threads N`
/// runs it (stepping, metrics and the trajectory log; no file output), on the widest
/// instruction set this processor runs or on `isa`.
fn run_paper_scenario(cfg: &Config, threads: usize, isa: Option<Isa>) -> f64 {
    let options = RunOptions {
        threads: Some(threads),
        isa,
        ..RunOptions::default()
    };
    let r = scenario::run(cfg, &options).expect("paper scenario");
    assert!(r.metrics.completed, "the paper scenario stopped early");
    r.metrics.blf_ratio_max
}

/// One thread and two (the pipeline of docs/performance.md), on the default instruction set
/// and on the portable one (`--isa portable`), one after the other in one run: read their
/// ratios, not the absolute figures, on a shared machine.
fn full_scenario(c: &mut Criterion) {
    let mut g = c.benchmark_group("paper_scenario");
    g.sample_size(10);
    let cfg = Config::paper();
    g.bench_function("six_boats_400s_dt_1ms", |b| {
        b.iter(|| black_box(run_paper_scenario(&cfg, 1, None)))
    });
    g.bench_function("six_boats_400s_dt_1ms_two_threads", |b| {
        b.iter(|| black_box(run_paper_scenario(&cfg, 2, None)))
    });
    g.bench_function("six_boats_400s_dt_1ms_portable", |b| {
        b.iter(|| black_box(run_paper_scenario(&cfg, 1, Some(Isa::Portable))))
    });
    g.bench_function("six_boats_400s_dt_1ms_two_threads_portable", |b| {
        b.iter(|| black_box(run_paper_scenario(&cfg, 2, Some(Isa::Portable))))
    });
    g.finish();
}

criterion_group!(benches, one_step, vessel_step, full_scenario);
criterion_main!(benches);
