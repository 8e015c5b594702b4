//! `Vessel::step` against the step as first written (`ReferenceVessel`, copied here), in one
//! run so that the ratio is measured under the same machine load.
//!
//! `cargo bench -p flotilla-sim --bench physics`

use std::hint::black_box;

use criterion::{criterion_group, Criterion};
use flotilla_sim::physics::{rotation, Disturbance, Vessel, VesselParams, VesselState};
use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

/// The step before the scalar rewrite: full matrices for R, R^T, D(nu) and M^-1, two
/// `rotation` calls (two `sin_cos`) per RK4 stage, disturbance factors recomputed every step.
#[derive(Debug)]
struct ReferenceVessel {
    p: VesselParams,
    mass_inv: Matrix3<f64>,
    state: VesselState,
    disturbance_n: Vector3<f64>,
    rng: ChaCha8Rng,
}

impl ReferenceVessel {
    fn new(p: VesselParams, state: VesselState) -> Self {
        Self {
            p,
            mass_inv: p
                .mass_matrix()
                .try_inverse()
                .expect("invertible mass matrix"),
            state,
            disturbance_n: Vector3::zeros(),
            rng: ChaCha8Rng::seed_from_u64(p.disturbance.seed),
        }
    }

    fn derivative(&self, s: &VesselState, tau: &Vector3<f64>) -> VesselState {
        let rhs = tau + rotation(s.eta.z).transpose() * self.disturbance_n
            - self.p.coriolis_force(&s.nu)
            - self.p.damping_matrix(&s.nu) * s.nu;
        VesselState {
            eta: rotation(s.eta.z) * s.nu,
            nu: self.mass_inv * rhs,
        }
    }

    fn reference_step(&mut self, tau_cmd: &Vector3<f64>, dt_s: f64) -> Vector3<f64> {
        let tau = self.p.saturate(tau_cmd);
        let s = self.state;
        let add = |a: &VesselState, k: &VesselState, h: f64| VesselState {
            eta: a.eta + k.eta * h,
            nu: a.nu + k.nu * h,
        };
        let k1 = self.derivative(&s, &tau);
        let k2 = self.derivative(&add(&s, &k1, dt_s / 2.0), &tau);
        let k3 = self.derivative(&add(&s, &k2, dt_s / 2.0), &tau);
        let k4 = self.derivative(&add(&s, &k3, dt_s), &tau);
        self.state = VesselState {
            eta: s.eta + (k1.eta + 2.0 * k2.eta + 2.0 * k3.eta + k4.eta) * (dt_s / 6.0),
            nu: s.nu + (k1.nu + 2.0 * k2.nu + 2.0 * k3.nu + k4.nu) * (dt_s / 6.0),
        };
        let d = self.p.disturbance;
        if d.gain == 0.0 {
            self.disturbance_n *= 1.0 - dt_s / d.time_constant_s;
        } else {
            let sigma = d.gain * (d.noise_power * dt_s).sqrt();
            let w: [f64; 3] = [
                StandardNormal.sample(&mut self.rng),
                StandardNormal.sample(&mut self.rng),
                StandardNormal.sample(&mut self.rng),
            ];
            self.disturbance_n =
                self.disturbance_n * (1.0 - dt_s / d.time_constant_s) + Vector3::from(w) * sigma;
        }
        tau
    }
}

fn bench_step(c: &mut Criterion) {
    let cases = [
        // The paper scenario's boat: Coriolis off, E_b = 1e-5 (noise drawn every step).
        ("paper", VesselParams::paper()),
        // Coriolis on, same disturbance.
        ("coriolis", VesselParams::default()),
        // Coriolis on, no disturbance (b stays zero, no noise drawn).
        (
            "no_disturbance",
            VesselParams {
                disturbance: Disturbance {
                    gain: 0.0,
                    ..Disturbance::default()
                },
                ..VesselParams::default()
            },
        ),
    ];
    let start = VesselState {
        eta: Vector3::new(0.0, 0.0, 0.3),
        nu: Vector3::new(0.3, 0.05, 0.1),
    };
    // A steady turn: the state stays bounded however many steps criterion takes.
    let tau = Vector3::new(1.0, 0.3, 0.2);
    let dt_s = 1e-3;
    for (name, p) in cases {
        let mut group = c.benchmark_group(format!("vessel_step/{name}"));
        let mut reference = ReferenceVessel::new(p, start);
        group.bench_function("reference", |b| {
            b.iter(|| reference.reference_step(black_box(&tau), black_box(dt_s)))
        });
        let mut vessel = Vessel::new(p, start);
        group.bench_function("new", |b| {
            b.iter(|| vessel.step(black_box(&tau), black_box(dt_s)))
        });
        group.finish();
    }
}

/// What is left inside the new step: the one `sin_cos` per step and the three normal draws
/// (with the step's generator, ChaCha8, and with rand's `SmallRng` for comparison).
fn bench_parts(c: &mut Criterion) {
    let mut group = c.benchmark_group("vessel_step_parts");
    let mut psi = 0.3_f64;
    group.bench_function("sin_cos", |b| {
        b.iter(|| {
            psi += 1e-4;
            black_box(psi).sin_cos()
        })
    });
    let mut chacha = ChaCha8Rng::seed_from_u64(1);
    group.bench_function("three_normals_chacha8", |b| {
        b.iter(|| {
            let w: [f64; 3] = [
                StandardNormal.sample(&mut chacha),
                StandardNormal.sample(&mut chacha),
                StandardNormal.sample(&mut chacha),
            ];
            w
        })
    });
    let mut small = rand::rngs::SmallRng::seed_from_u64(1);
    group.bench_function("three_normals_small_rng", |b| {
        b.iter(|| {
            let w: [f64; 3] = [
                StandardNormal.sample(&mut small),
                StandardNormal.sample(&mut small),
                StandardNormal.sample(&mut small),
            ];
            w
        })
    });
    group.finish();
}

criterion_group!(benches, bench_step, bench_parts);

/// Median ns per step of the reference and the new step, timed in alternating blocks so that
/// both see the same load: on a shared machine criterion's benches, run one after the other,
/// can see different loads, and their ratio with them.
fn interleaved(p: VesselParams) -> (f64, f64) {
    const BLOCK: u32 = 2_000;
    const ROUNDS: usize = 301;
    let start = VesselState {
        eta: Vector3::new(0.0, 0.0, 0.3),
        nu: Vector3::new(0.3, 0.05, 0.1),
    };
    let tau = Vector3::new(1.0, 0.3, 0.2);
    let dt_s = 1e-3;
    let mut reference = ReferenceVessel::new(p, start);
    let mut vessel = Vessel::new(p, start);
    let (mut ref_ns, mut new_ns) = (Vec::new(), Vec::new());
    for _ in 0..ROUNDS {
        let t = std::time::Instant::now();
        for _ in 0..BLOCK {
            black_box(reference.reference_step(black_box(&tau), black_box(dt_s)));
        }
        ref_ns.push(t.elapsed().as_secs_f64() * 1e9 / f64::from(BLOCK));
        let t = std::time::Instant::now();
        for _ in 0..BLOCK {
            black_box(vessel.step(black_box(&tau), black_box(dt_s)));
        }
        new_ns.push(t.elapsed().as_secs_f64() * 1e9 / f64::from(BLOCK));
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    (median(&mut ref_ns), median(&mut new_ns))
}

fn main() {
    benches();
    Criterion::default().configure_from_args().final_summary();
    let cases = [
        ("paper", VesselParams::paper()),
        ("coriolis", VesselParams::default()),
    ];
    for (name, p) in cases {
        let (r, n) = interleaved(p);
        println!(
            "interleaved vessel_step/{name}: reference {r:.1} ns, new {n:.1} ns, ratio {:.2}",
            r / n
        );
    }
}
