//! Criterion benchmarks of the control core: one `Controller::step` of one boat (target < 1 us)
//! and the paper's full 400 s six-boat scenario in process with the Cybership II model at
//! dt = 1 ms (target < 0.5 s in release).
//!
//! `cargo bench -p flotilla --bench control`

use criterion::{criterion_group, criterion_main, Criterion};
use flotilla::control::{
    BoatLinks, BoatSpec, Controller, ControllerParams, Graph, Neighbour, ReferencePath, Swarm,
    SwarmParams, Vec3,
};
use flotilla_sim::physics::{Vessel, VesselParams, VesselState};
use std::f64::consts::PI;
use std::hint::black_box;

const MU: [[f64; 3]; 6] = [
    [1.2, 0.0, 0.0],
    [0.6, 1.2, 0.0],
    [-0.6, 1.2, 0.0],
    [-1.2, 0.0, 0.0],
    [-0.6, -1.2, 0.0],
    [0.6, -1.2, 0.0],
];
const P0: [[f64; 2]; 6] = [
    [1.4, 0.2],
    [0.7, 1.0],
    [-0.7, 1.0],
    [-1.3, -0.2],
    [-0.5, -1.5],
    [0.7, -1.5],
];

fn one_step(c: &mut Criterion) {
    // Boat 6 of the paper: hears boats 5 and 1 (two neighbours).
    let params = ControllerParams::paper(VesselParams::paper().mass_matrix());
    let links = BoatLinks {
        leader_weight: 0.0,
        neighbours: vec![(4, 1.0), (0, 1.0)],
    };
    let mu = Vec3::from(MU[5]);
    let eta = Vec3::new(0.62, -1.19, 0.01);
    let mut ctrl = Controller::new(params, links, mu, eta).expect("controller");
    let nb = [
        Neighbour {
            eta: Vec3::new(-0.6, -1.2, 0.0),
            nu_hat: Vec3::zeros(),
            mu: Vec3::from(MU[4]),
            weight: 1.0,
        },
        Neighbour {
            eta: Vec3::new(1.2, 0.0, 0.0),
            nu_hat: Vec3::zeros(),
            mu: Vec3::from(MU[0]),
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

fn run_paper_scenario() -> f64 {
    let vp = VesselParams::paper();
    let params = ControllerParams::paper(vp.mass_matrix());
    let boats = MU
        .iter()
        .map(|m| BoatSpec {
            params,
            mu: Vec3::from(*m),
        })
        .collect();
    let swarm = Swarm::new(SwarmParams {
        graph: Graph::paper(),
        boats,
    })
    .expect("swarm");
    let mut vessels: Vec<Vessel> = P0
        .iter()
        .map(|p| {
            Vessel::new(
                vp,
                VesselState {
                    eta: Vec3::new(p[0], p[1], PI / 20.0),
                    nu: Vec3::zeros(),
                },
            )
        })
        .collect();
    let mut etas: Vec<Vec3> = vessels.iter().map(|v| v.state().eta).collect();
    let mut running = swarm.start(&etas).expect("start");
    let path = ReferencePath::Paper;
    let dt = 0.001;
    let mut worst: f64 = 0.0;
    for k in 0..=400_000usize {
        let t = k as f64 * dt;
        for (e, v) in etas.iter_mut().zip(&vessels) {
            *e = v.state().eta;
        }
        let outs = running
            .step(&etas, &path.sample(t), if k == 0 { 0.0 } else { dt })
            .expect("in the barrier set");
        for (v, o) in vessels.iter_mut().zip(outs) {
            worst = worst.max(o.blf_ratio);
            v.step(&o.tau, dt);
        }
    }
    worst
}

fn full_scenario(c: &mut Criterion) {
    let mut g = c.benchmark_group("paper_scenario");
    g.sample_size(10);
    g.bench_function("six_boats_400s_dt_1ms", |b| {
        b.iter(|| black_box(run_paper_scenario()))
    });
    g.finish();
}

criterion_group!(benches, one_step, vessel_step, full_scenario);
criterion_main!(benches);
