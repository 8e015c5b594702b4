//! A held boat and its return to the slot, in process (docs/control-law.md, "A held neighbour"
//! and "Return to slot"): the paper's six boats on the Cybership II plant at 1 ms, poses every
//! 20 ms and one law call per pose (as the bridge runs it). Boat 3 is held (zero force) for
//! 40 s from t = 20 s while the leader moves on, and its neighbour (boat 4) uses its slot; it
//! then comes back with a cold-started controller that follows its slot shifted by d(t)
//! ([`flotilla::runtime::rejoin::Rejoin`]), and is a normal member again once d = 0.

use flotilla::config::Config;
use flotilla::control::{BoatLinks, ControlError, Controller, Neighbour, Reference, Vec3};
use flotilla::runtime::rejoin::{slot_neighbour, Rejoin};
use flotilla::runtime::telemetry_check::BoatSafety;
use flotilla_sim::physics::Vessel;

/// Figures of one run.
#[derive(Debug)]
struct Figures {
    /// Max blf ratio over every law call of every boat (the held boat: only while driven).
    blf_max: f64,
    /// The same from the hold on (the initial transient left out).
    blf_from_hold_max: f64,
    /// The un-shifted cold start at the return: the barrier it breaks, if it does.
    unshifted: Option<(usize, f64)>,
    /// |d0| (m) and the length of the return (s).
    d0_m: f64,
    duration_s: f64,
    /// Boat 3's position error 30 s after its return, and its max from then on.
    err_at_30_s: f64,
    err_after_30_s: f64,
    /// Max error of every boat over the last 20 s.
    err_end: f64,
}

const HELD: usize = 2;

/// A boat's pose as its telemetry gives it: heading wrapped into (-pi, pi] and rounded to f32
/// (ATTITUDE.yaw).
fn measured(v: &Vessel) -> Vec3 {
    let e = v.state().eta;
    let psi = (e.z + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    Vec3::new(e.x, e.y, f64::from(psi as f32))
}

/// Boat i's neighbours (`links`) at reference `r`: a stand-in's slot, else its measured pose
/// and observer velocity.
fn neighbours_of(
    links: &BoatLinks,
    r: &Reference,
    mu: &[Vec3],
    stand_in: &[bool],
    meas: &[Vec3],
    nu_hat: &[Vec3],
) -> Vec<Neighbour> {
    links
        .neighbours
        .iter()
        .map(|&(j, w)| {
            if stand_in[j] {
                slot_neighbour(r, mu[j], w)
            } else {
                Neighbour {
                    eta: meas[j],
                    nu_hat: nu_hat[j],
                    mu: mu[j],
                    weight: w,
                }
            }
        })
        .collect()
}

fn run(hold_from_s: f64, hold_s: f64, duration_s: f64) -> Figures {
    let cfg = Config::paper();
    let sp = cfg.swarm_params();
    let n = cfg.boats.len();
    let mut vessels: Vec<Vessel> = (0..n)
        .map(|i| cfg.plant_at_rest(i, cfg.boats[i].initial.unwrap()))
        .collect();
    let mu: Vec<Vec3> = sp.boats.iter().map(|b| b.mu).collect();
    let mut meas: Vec<Vec3> = vessels.iter().map(measured).collect();
    let mut ctrl: Vec<Option<Controller>> = (0..n)
        .map(|i| {
            Some(
                Controller::new(
                    sp.boats[i].params,
                    sp.graph.links(i).clone(),
                    mu[i],
                    meas[i],
                )
                .unwrap(),
            )
        })
        .collect();
    let mut nu_hat = vec![Vec3::zeros(); n];
    let mut stand_in = vec![false; n];
    let mut tau = vec![Vec3::zeros(); n];
    let mut rejoin: Option<Rejoin> = None;
    let safety = BoatSafety::default();
    let mut f = Figures {
        blf_max: 0.0,
        blf_from_hold_max: 0.0,
        unshifted: None,
        d0_m: 0.0,
        duration_s: 0.0,
        err_at_30_s: f64::NAN,
        err_after_30_s: 0.0,
        err_end: 0.0,
    };
    let back_s = hold_from_s + hold_s;
    let pose_ms = 20;
    let steps = (duration_s * 1000.0) as u64;
    for k in 0..steps {
        let t = k as f64 * 1e-3;
        if k % pose_ms == 0 && k > 0 {
            meas = vessels.iter().map(measured).collect();
            let r = cfg.leader.sample(t);
            if (t - hold_from_s).abs() < 1e-9 {
                // Boat 3 held: no force, its neighbours use its slot.
                ctrl[HELD] = None;
                stand_in[HELD] = true;
                tau[HELD] = Vec3::zeros();
                nu_hat[HELD] = Vec3::zeros();
            }
            let neighbours = |i: usize| -> Vec<Neighbour> {
                neighbours_of(sp.graph.links(i), &r, &mu, &stand_in, &meas, &nu_hat)
            };
            if (t - back_s).abs() < 1e-9 {
                let links = sp.graph.links(HELD).clone();
                let c = Controller::new(sp.boats[HELD].params, links.clone(), mu[HELD], meas[HELD])
                    .unwrap();
                let neigh = neighbours(HELD);
                if let Err(ControlError::BarrierBroken { axis, z1, .. }) =
                    c.clone().step(&meas[HELD], &neigh, &r, 0.0)
                {
                    f.unshifted = Some((axis, z1));
                }
                let rj = Rejoin::new(
                    &meas[HELD],
                    &mu[HELD],
                    links.leader_weight,
                    &neigh,
                    &r,
                    t,
                    safety.rejoin_speed_mps,
                    safety.rejoin_yaw_rate_radps,
                )
                .unwrap();
                f.d0_m = rj.d0.xy().norm();
                f.duration_s = rj.duration_s;
                rejoin = Some(rj);
                ctrl[HELD] = Some(c);
                // The first call (dt = 0) below starts it from here.
            }
            let mut new_nu = nu_hat.clone();
            for i in 0..n {
                let Some(c) = ctrl[i].as_mut() else { continue };
                let mut neigh = neighbours(i);
                let (seen, dt) = match (&rejoin, i == HELD) {
                    (Some(rj), true) => {
                        let first = (t - rj.t0_s).abs() < 1e-9;
                        (rj.apply(t, &r, &mut neigh), if first { 0.0 } else { 0.02 })
                    }
                    _ => (r, 0.02),
                };
                let out = c
                    .step(&meas[i], &neigh, &seen, dt)
                    .unwrap_or_else(|e| panic!("boat {} at t = {t:.2} s: {e}", i + 1));
                f.blf_max = f.blf_max.max(out.blf_ratio);
                if t >= hold_from_s {
                    f.blf_from_hold_max = f.blf_from_hold_max.max(out.blf_ratio);
                }
                tau[i] = out.tau;
                new_nu[i] = out.nu_hat;
            }
            nu_hat = new_nu;
            if rejoin.is_some_and(|rj| rj.done(t)) {
                rejoin = None;
                stand_in[HELD] = false;
            }
            let err = |i: usize| (meas[i] - r.eta_d - mu[i]).xy().norm();
            if t >= back_s + 30.0 {
                if f.err_at_30_s.is_nan() {
                    f.err_at_30_s = err(HELD);
                }
                f.err_after_30_s = f.err_after_30_s.max(err(HELD));
            }
            if t >= duration_s - 20.0 {
                for i in 0..n {
                    f.err_end = f.err_end.max(err(i));
                }
            }
        }
        for (v, tau) in vessels.iter_mut().zip(&tau) {
            v.step(tau, 1e-3);
        }
    }
    f
}

/// Held 40 s (the leader moves 4 m on): without the shift the cold start is outside the barrier
/// set; with it the boat is driven back, no barrier breaks on any boat, and 30 s after its
/// return its error is under 2 cm.
#[test]
fn held_boat_returns_to_its_slot_within_30s_inside_the_barrier() {
    let f = run(20.0, 40.0, 130.0);
    eprintln!("{f:?}");
    assert!(
        f.unshifted.is_some(),
        "the un-shifted cold start is outside the barrier set (else this tests nothing)"
    );
    assert!(f.blf_max < 1.0, "a barrier broke: {}", f.blf_max);
    assert!(
        f.err_after_30_s < 0.02,
        "boat 3's error from 30 s after its return: {:.4} m",
        f.err_after_30_s
    );
    assert!(
        f.err_end < 0.02,
        "every boat's error at the end: {:.4} m",
        f.err_end
    );
}

/// Figures of a restart run.
#[derive(Debug)]
struct RestartFigures {
    /// Each boat's max blf ratio from the restart on.
    blf_max: Vec<f64>,
    /// Each boat's |d0| (m), d0_psi (rad) and length of the return (s).
    d0: Vec<(f64, f64, f64)>,
    /// Max error of every boat over the last 10 s.
    err_end: f64,
}

/// A simulator restart, in process: at leader time `restart_s` every boat is put back at its
/// initial pose, at rest (what `flotilla-sim` does when it starts again), and every boat comes
/// back at once, each with a cold-started controller and its own shift, seeing the others at
/// their slots until each has rejoined (the e2e `faults_simulator_restart_is_picked_up_again`).
fn run_restart(restart_s: f64, duration_s: f64) -> RestartFigures {
    let cfg = Config::paper();
    let sp = cfg.swarm_params();
    let n = cfg.boats.len();
    let initial = |i: usize| cfg.boats[i].initial.unwrap();
    let mut vessels: Vec<Vessel> = (0..n).map(|i| cfg.plant_at_rest(i, initial(i))).collect();
    let mu: Vec<Vec3> = sp.boats.iter().map(|b| b.mu).collect();
    let mut meas: Vec<Vec3> = vessels.iter().map(measured).collect();
    let new_ctrl = |i: usize, eta: Vec3| {
        Controller::new(sp.boats[i].params, sp.graph.links(i).clone(), mu[i], eta).unwrap()
    };
    let mut ctrl: Vec<Controller> = (0..n).map(|i| new_ctrl(i, meas[i])).collect();
    let mut nu_hat = vec![Vec3::zeros(); n];
    let mut stand_in = vec![false; n];
    let mut tau = vec![Vec3::zeros(); n];
    let mut rejoin: Vec<Option<Rejoin>> = vec![None; n];
    let mut first = vec![false; n];
    let safety = BoatSafety::default();
    let mut f = RestartFigures {
        blf_max: vec![0.0; n],
        d0: vec![(0.0, 0.0, 0.0); n],
        err_end: 0.0,
    };
    let pose_ms = 20;
    let steps = (duration_s * 1000.0) as u64;
    for k in 0..steps {
        let t = k as f64 * 1e-3;
        if (t - restart_s).abs() < 1e-9 {
            vessels = (0..n).map(|i| cfg.plant_at_rest(i, initial(i))).collect();
            tau = vec![Vec3::zeros(); n];
            nu_hat = vec![Vec3::zeros(); n];
            stand_in = vec![true; n];
        }
        if k % pose_ms == 0 && k > 0 {
            meas = vessels.iter().map(measured).collect();
            let r = cfg.leader.sample(t);
            let neighbours = |i: usize| -> Vec<Neighbour> {
                neighbours_of(sp.graph.links(i), &r, &mu, &stand_in, &meas, &nu_hat)
            };
            if (t - restart_s).abs() < 1e-9 {
                for i in 0..n {
                    ctrl[i] = new_ctrl(i, meas[i]);
                    let rj = Rejoin::new(
                        &meas[i],
                        &mu[i],
                        sp.graph.links(i).leader_weight,
                        &neighbours(i),
                        &r,
                        t,
                        safety.rejoin_speed_mps,
                        safety.rejoin_yaw_rate_radps,
                    )
                    .unwrap();
                    f.d0[i] = (rj.d0.xy().norm(), rj.d0.z, rj.duration_s);
                    rejoin[i] = Some(rj);
                    first[i] = true;
                }
            }
            let mut new_nu = nu_hat.clone();
            for i in 0..n {
                let mut neigh = neighbours(i);
                let seen = match &rejoin[i] {
                    Some(rj) => rj.apply(t, &r, &mut neigh),
                    None => r,
                };
                let dt = if std::mem::take(&mut first[i]) {
                    0.0
                } else {
                    0.02
                };
                let out = ctrl[i]
                    .step(&meas[i], &neigh, &seen, dt)
                    .unwrap_or_else(|e| panic!("boat {} at t = {t:.2} s: {e}", i + 1));
                if t >= restart_s {
                    f.blf_max[i] = f.blf_max[i].max(out.blf_ratio);
                }
                tau[i] = out.tau;
                new_nu[i] = out.nu_hat;
            }
            nu_hat = new_nu;
            for i in 0..n {
                if rejoin[i].is_some_and(|rj| rj.done(t)) {
                    rejoin[i] = None;
                    stand_in[i] = false;
                }
            }
            if t >= duration_s - 10.0 {
                for i in 0..n {
                    f.err_end = f.err_end.max((meas[i] - r.eta_d - mu[i]).xy().norm());
                }
            }
        }
        for (v, tau) in vessels.iter_mut().zip(&tau) {
            v.step(tau, 1e-3);
        }
    }
    f
}

/// A simulator restart at several leader times (the path has turned by then, so the boats
/// come back 6-12 m and up to 2.4 rad off their slots): every boat returns well inside its
/// barrier and ends in its slot. The margin is asserted (blf < 0.1, measured at most 0.026):
/// the earlier return (a smoothstep in every axis over one duration, starting with the path's
/// velocity step) reached 0.87 and 0.91 on boats 4 and 6 for the restart at 240 s, and broke
/// a heading barrier end to end (docs/reliability.md, restart).
#[test]
fn simulator_restart_every_boat_returns_inside_the_barrier() {
    for restart_s in [60.0, 120.0, 180.0, 240.0] {
        let f = run_restart(restart_s, restart_s + 260.0);
        eprintln!("restart at {restart_s} s: {f:?}");
        let worst = f.blf_max.iter().copied().fold(0.0, f64::max);
        assert!(worst < 0.1, "restart at {restart_s} s: blf {:?}", f.blf_max);
        assert!(
            f.err_end < 0.02,
            "restart at {restart_s} s: error at the end {}",
            f.err_end
        );
    }
}
