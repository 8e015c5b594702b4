//! Closed loop of the control core with the Cybership II model, no sockets, no config module:
//! the paper's Section 5 scenario as the spec restores it (six boats, the paper's graph,
//! offsets, initial poses with heading pi/20, gains, dt = 1 ms, reference Eq. 69), checked
//! against the figures of the spec's independent simulation; and the same scenario as sampled
//! data (the controller called every 20, 50 or 100 ms with the pose sampled then, its force held,
//! the plant still at 1 ms RK4), as the bridge runs it at telemetry rates.
//!
//! Metrics (spec, "What an independent simulation ... gave"): the barrier ratio
//! max |z1_l| / k_b_l, the position error |p_i - p_d - mu_i| after 50 s (mean and max over boats
//! and samples), the time after which every boat stays within 5 cm, the RMS of nu_hat - nu after
//! 20 s per axis, and the applied forces.

use flotilla::control::{
    BoatSpec, ControlOutput, ControllerParams, Graph, Law, ReferencePath, Swarm, SwarmParams, Vec3,
};
use flotilla_sim::physics::{Disturbance, Vessel, VesselParams, VesselState};
use std::f64::consts::PI;

#[derive(Debug, Clone, Copy)]
struct Options {
    law: Law,
    saturated: bool,
    network: bool,
    disturbance: Disturbance,
    normalised: bool,
    /// The controller runs every `ctrl_every` plant steps (telemetry slower than the plant),
    /// its force held in between.
    ctrl_every: usize,
    duration_s: f64,
    dt_s: f64,
}

impl Options {
    fn paper(duration_s: f64) -> Self {
        Self {
            law: Law::Proposed,
            saturated: true,
            network: true,
            disturbance: Disturbance::default(),
            normalised: true,
            ctrl_every: 1,
            duration_s,
            dt_s: 0.001,
        }
    }
}

#[derive(Debug, Clone, Copy, Default)]
struct Metrics {
    blf_ratio_max: f64,
    blf_ratio_t0: f64,
    err_after_50_mean_m: f64,
    err_after_50_max_m: f64,
    /// Last time any boat was outside 5 cm (s); the run's end if never settled.
    settle_s: f64,
    vel_rms_after_20: [f64; 3],
    tau_abs_max: [f64; 3],
    /// RMS, after 20 s, of the change of each boat's applied force from one controller output
    /// to the next (a chattering loop flips between the limits) [N, N, N m].
    tau_step_rms_after_20: [f64; 3],
    /// Largest |tau_c| (before saturation) on any axis.
    tau_cmd_abs_max: f64,
    min_distance_m: f64,
}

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

fn run(opt: Options) -> Metrics {
    let mut vp = VesselParams::paper();
    vp.saturated = opt.saturated;
    vp.disturbance = opt.disturbance;
    let mut params = ControllerParams::paper(vp.mass_matrix());
    params.internal_step_s = params.internal_step_s.min(opt.dt_s);
    params.law = opt.law;
    params.saturated = opt.saturated;
    params.network = opt.network;
    params.rbf.normalised = opt.normalised;
    let graph = Graph::paper();
    let boats = MU
        .iter()
        .map(|m| BoatSpec {
            params,
            mu: Vec3::from(*m),
        })
        .collect();
    let swarm = Swarm::new(SwarmParams { graph, boats }).expect("paper swarm");
    let mut vessels: Vec<Vessel> = P0
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let mut v = vp;
            v.disturbance.seed = opt.disturbance.seed + i as u64;
            Vessel::new(
                v,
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
    let steps = (opt.duration_s / opt.dt_s).round() as usize;
    let mut m = Metrics {
        min_distance_m: f64::INFINITY,
        ..Metrics::default()
    };
    let (mut err_sum, mut err_n) = (0.0, 0usize);
    let mut vel_sq = [0.0; 3];
    let mut vel_n = 0usize;
    let mut tau_step_sq = [0.0; 3];
    let mut tau_step_n = 0usize;
    let trace = std::env::var("FLOTILLA_CORE_TRACE").is_ok();
    let mut held = vec![ControlOutput::default(); MU.len()];
    for k in 0..=steps {
        let t = k as f64 * opt.dt_s;
        for (e, v) in etas.iter_mut().zip(&vessels) {
            *e = v.state().eta;
        }
        let reference = path.sample(t);
        if k % opt.ctrl_every == 0 {
            let dt = if k == 0 {
                0.0
            } else {
                opt.dt_s * opt.ctrl_every as f64
            };
            let fresh = running
                .step(&etas, &reference, dt)
                .unwrap_or_else(|e| panic!("t = {t}: {e}"));
            if t >= 20.0 {
                for (old, new) in held.iter().zip(fresh) {
                    let d = new.tau - old.tau;
                    for l in 0..3 {
                        tau_step_sq[l] += d[l] * d[l];
                    }
                    tau_step_n += 1;
                }
            }
            held.copy_from_slice(fresh);
        }
        let outs = &held;
        if trace && k % 500 == 0 {
            let mut worst = (
                0.0,
                0,
                Vec3::zeros(),
                Vec3::zeros(),
                Vec3::zeros(),
                Vec3::zeros(),
            );
            for (i, out) in outs.iter().enumerate() {
                let s = vessels[i].state();
                let e = (s.eta.xy() - reference.eta_d.xy() - Vec3::from(MU[i]).xy()).norm();
                if e >= worst.0 {
                    worst = (
                        e,
                        i + 1,
                        out.tau,
                        out.f_hat,
                        vessels[i].lumped_force(),
                        out.nu_hat - s.nu,
                    );
                }
            }
            eprintln!(
                "t {t:7.2} err {:.4} boat {} tau {:.3?} f_hat {:.3?} f {:.3?} nu_err {:.4?}",
                worst.0,
                worst.1,
                worst.2.as_slice(),
                worst.3.as_slice(),
                worst.4.as_slice(),
                worst.5.as_slice()
            );
        }
        for (i, out) in outs.iter().enumerate() {
            assert!(
                out.tau.iter().all(|x| x.is_finite()),
                "t = {t}: boat {}: {:?}",
                i + 1,
                out
            );
            m.blf_ratio_max = m.blf_ratio_max.max(out.blf_ratio);
            m.tau_cmd_abs_max = m.tau_cmd_abs_max.max(out.tau_cmd.amax());
            if k == 0 {
                m.blf_ratio_t0 = m.blf_ratio_t0.max(out.blf_ratio);
            }
            let s = vessels[i].state();
            let err = (s.eta.xy() - reference.eta_d.xy() - Vec3::from(MU[i]).xy()).norm();
            if err >= 0.05 {
                m.settle_s = t;
            }
            if t >= 50.0 {
                err_sum += err;
                err_n += 1;
                m.err_after_50_max_m = m.err_after_50_max_m.max(err);
            }
            // The estimate is compared with the true velocity when it is made (the output is
            // held between controller steps).
            if t >= 20.0 && k % opt.ctrl_every == 0 {
                let d = out.nu_hat - s.nu;
                for l in 0..3 {
                    vel_sq[l] += d[l] * d[l];
                }
                vel_n += 1;
            }
            for other in &vessels[..i] {
                let dist = (s.eta.xy() - other.state().eta.xy()).norm();
                m.min_distance_m = m.min_distance_m.min(dist);
            }
        }
        if k == steps {
            break;
        }
        for (v, out) in vessels.iter_mut().zip(outs) {
            let applied = v.step(&out.tau, opt.dt_s);
            for l in 0..3 {
                m.tau_abs_max[l] = m.tau_abs_max[l].max(applied[l].abs());
            }
        }
    }
    m.err_after_50_mean_m = err_sum / err_n.max(1) as f64;
    for (rms, sq) in m.tau_step_rms_after_20.iter_mut().zip(tau_step_sq) {
        *rms = (sq / tau_step_n.max(1) as f64).sqrt();
    }
    for (rms, sq) in m.vel_rms_after_20.iter_mut().zip(vel_sq) {
        *rms = (sq / vel_n.max(1) as f64).sqrt();
    }
    m
}

fn duration_s() -> f64 {
    std::env::var("FLOTILLA_CORE_DURATION_S")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(400.0)
}

#[test]
fn paper_proposed_law_meets_the_spec_figures() {
    let m = run(Options::paper(duration_s()));
    eprintln!("proposed: {m:#?}");
    assert!(
        (m.blf_ratio_t0 - 0.8333).abs() < 1e-3,
        "barrier ratio at t = 0: {}",
        m.blf_ratio_t0
    );
    assert!(m.blf_ratio_max < 0.84, "barrier ratio {}", m.blf_ratio_max);
    assert!(m.tau_abs_max[0] <= 2.0 && m.tau_abs_max[1] <= 2.0 && m.tau_abs_max[2] <= 1.5);
    assert!(
        m.err_after_50_max_m < 0.002,
        "max error after 50 s {} m",
        m.err_after_50_max_m
    );
    assert!(m.settle_s < 6.5, "settled at {} s", m.settle_s);
    for (l, v) in m.vel_rms_after_20.iter().enumerate() {
        assert!(*v < 0.003, "velocity-estimate RMS axis {l}: {v}");
    }
}

/// NADSC saturated (Eq. 70 with nu_r_dot the filter's mean rate over the last interval):
/// measured 0.8333, 7.33 / 130.2 mm, settle 84.88 s at 1 ms, the same to 0.01 s at 0.25 ms
/// (spec: 7.3 / 130 mm, 84.9 s); 14x the proposed law's 6.05 s.
#[test]
fn paper_nadsc_saturated_settles_at_least_ten_times_slower() {
    let prop = run(Options::paper(duration_s()));
    let nadsc = run(Options {
        law: Law::Nadsc,
        ..Options::paper(duration_s())
    });
    eprintln!("nadsc saturated: {nadsc:#?}");
    assert!(
        nadsc.blf_ratio_max < 0.84,
        "barrier ratio {}",
        nadsc.blf_ratio_max
    );
    assert!(
        nadsc.settle_s >= 10.0 * prop.settle_s,
        "nadsc {} s vs proposed {} s",
        nadsc.settle_s,
        prop.settle_s
    );
    assert!(
        (nadsc.settle_s - 84.9).abs() < 0.5,
        "spec 84.9 s: {}",
        nadsc.settle_s
    );
    assert!(
        (nadsc.err_after_50_max_m - 0.130).abs() < 0.005,
        "spec 130 mm: {}",
        nadsc.err_after_50_max_m
    );
}

/// The NADSC figures do not depend on the step (they did with the point value
/// (alpha - nu_r) / iota: 50.9 s at 1 ms, 65.4 s at 0.5 ms, 74.7 s at 0.25 ms).
#[test]
#[ignore = "slow: a run at 0.25 ms; cargo test -p flotilla --test core_closed_loop -- --ignored"]
fn paper_nadsc_saturated_does_not_depend_on_the_step() {
    let nadsc = |dt_s| {
        run(Options {
            law: Law::Nadsc,
            dt_s,
            ..Options::paper(duration_s())
        })
    };
    let (coarse, fine) = (nadsc(0.001), nadsc(0.00025));
    eprintln!("nadsc saturated at 0.25 ms: {fine:#?}");
    assert!(
        (coarse.settle_s - fine.settle_s).abs() < 0.1,
        "{} s at 1 ms vs {} s at 0.25 ms",
        coarse.settle_s,
        fine.settle_s
    );
}

#[test]
#[ignore = "slow: a second full run; cargo test -p flotilla --test core_closed_loop -- --ignored"]
fn paper_network_off_gives_at_least_five_times_worse_velocity_estimate() {
    let on = run(Options::paper(duration_s()));
    let off = run(Options {
        network: false,
        ..Options::paper(duration_s())
    });
    eprintln!("network off: {off:#?}");
    for l in 0..3 {
        assert!(
            off.vel_rms_after_20[l] >= 5.0 * on.vel_rms_after_20[l],
            "axis {l}: off {} vs on {}",
            off.vel_rms_after_20[l],
            on.vel_rms_after_20[l]
        );
    }
}

#[test]
#[ignore = "slow; figures for the docs"]
fn paper_other_variants_report() {
    let un = run(Options {
        law: Law::Nadsc,
        saturated: false,
        ..Options::paper(duration_s())
    });
    eprintln!("nadsc unsaturated: {un:#?}");
    // Spec: 0.833, 0.9 / 1.2 mm, 1.3 s; measured 0.8333, 0.91 / 1.15 mm, 1.20 s.
    assert!(
        un.blf_ratio_max < 0.84,
        "barrier ratio {}",
        un.blf_ratio_max
    );
    assert!(
        un.err_after_50_max_m < 0.0012,
        "max error {}",
        un.err_after_50_max_m
    );
    assert!(un.settle_s < 1.3, "settled at {} s", un.settle_s);
    let strong = run(Options {
        disturbance: Disturbance::strong(),
        ..Options::paper(duration_s())
    });
    eprintln!("strong disturbance: {strong:#?}");
    assert!(strong.blf_ratio_max < 0.84);
}

/// Sampled data: the bridge sees telemetry at 10-50 Hz, not 1 kHz. The plant runs at 1 ms
/// (RK4); the controller is called every `period_ms` with the pose sampled then, and its force
/// is held until the next call (zero-order hold). Between calls the controller interpolates
/// the sampled inputs and recomputes the ADS command every internal step
/// (docs/control-law.md, "Sampled measurements").
fn sampled(period_ms: usize) -> Metrics {
    let m = run(Options {
        ctrl_every: period_ms,
        ..Options::paper(duration_s())
    });
    eprintln!("controller every {period_ms} ms: {m:#?}");
    assert!(
        m.tau_abs_max[0] <= 2.0 && m.tau_abs_max[1] <= 2.0 && m.tau_abs_max[2] <= 1.5,
        "{period_ms} ms: forces {:?}",
        m.tau_abs_max
    );
    m
}

/// 50 Hz (the bridge's telemetry rate) performs like the 1 kHz loop: measured 0.8333 (t = 0),
/// 0.93 / 1.76 mm, settle 6.12 s (1 kHz: 0.93 / 1.45 mm, 6.05 s). The settle bound is the
/// 1 kHz test's (6.5 s); the error bound is the 1 kHz one (2 mm), ten times below the bridge
/// issue's 2 cm.
#[test]
fn paper_sampled_50hz_performs_like_the_continuous_loop() {
    let m = sampled(20);
    assert!(m.blf_ratio_max < 0.84, "barrier ratio {}", m.blf_ratio_max);
    assert!(
        m.err_after_50_max_m < 0.002,
        "max error {}",
        m.err_after_50_max_m
    );
    assert!(
        m.err_after_50_mean_m < 0.001,
        "mean error {}",
        m.err_after_50_mean_m
    );
    assert!(m.settle_s < 6.5, "settled at {} s", m.settle_s);
    for (l, v) in m.vel_rms_after_20.iter().enumerate() {
        assert!(*v < 0.003, "velocity-estimate RMS axis {l}: {v}");
    }
}

/// 20 Hz: measured 0.8333, 2.6 / 11-14 mm, settle 6.22 s. The yaw loop of the law is faster
/// than the hold allows (docs: d alpha_r / d psi = 50.6 1/s for a_id = 1 > 2 / T = 40 1/s), so
/// yaw chatters between the torque limits; it shows in the error, not in the settling. The
/// chatter is chaotic: a 1e-13 change in rounding moved the max error from 11.3 to 14.1 mm,
/// so the max is checked against the bridge issue's 2 cm and the mean against its figure.
#[test]
fn paper_sampled_20hz_settles_like_the_continuous_loop() {
    let m = sampled(50);
    assert!(m.blf_ratio_max < 0.84, "barrier ratio {}", m.blf_ratio_max);
    assert!(
        m.err_after_50_max_m < 0.02,
        "max error {}",
        m.err_after_50_max_m
    );
    assert!(
        m.err_after_50_mean_m < 0.003,
        "mean error {}",
        m.err_after_50_mean_m
    );
    assert!(m.settle_s < 6.5, "settled at {} s", m.settle_s);
}

/// 10 Hz degrades gracefully: measured 0.8333, 5.0 / 31.5 mm, settle 9.42 s. 5 Hz breaks the
/// heading barrier at t = 8 s (boat 6).
#[test]
fn regress_sampled_10hz_degrades_gracefully() {
    let m = sampled(100);
    assert!(m.blf_ratio_max < 0.84, "barrier ratio {}", m.blf_ratio_max);
    assert!(
        m.err_after_50_max_m < 0.04,
        "max error {}",
        m.err_after_50_max_m
    );
    assert!(
        m.err_after_50_mean_m < 0.006,
        "mean error {}",
        m.err_after_50_mean_m
    );
    assert!(m.settle_s < 10.0, "settled at {} s", m.settle_s);
}

/// Exploration: `FLOTILLA_CORE_LAW=nadsc FLOTILLA_CORE_SAT=0 FLOTILLA_CORE_DT_S=0.0005`.
#[test]
#[ignore = "exploration with environment variables"]
fn explore() {
    let env = |k: &str| std::env::var(k).ok();
    let mut o = Options::paper(duration_s());
    if env("FLOTILLA_CORE_LAW").as_deref() == Some("nadsc") {
        o.law = Law::Nadsc;
    }
    if env("FLOTILLA_CORE_SAT").as_deref() == Some("0") {
        o.saturated = false;
    }
    if env("FLOTILLA_CORE_UNNORM").is_some() {
        o.normalised = false;
    }
    if let Some(n) = env("FLOTILLA_CORE_CTRL_EVERY").and_then(|s| s.parse().ok()) {
        o.ctrl_every = n;
    }
    if let Some(dt) = env("FLOTILLA_CORE_DT_S").and_then(|s| s.parse().ok()) {
        o.dt_s = dt;
    }
    eprintln!("{o:?}: {:#?}", run(o));
}
