//! Sampled-data check of the law as the runtime runs it: plant at 1 ms, positions sampled every
//! `meas_ms` (telemetry), the law stepped every `ctrl_ms` on the latest (held) sample and its
//! force held until the next step (zero-order hold, as RC overrides are). In process, no sockets.

use flotilla::config::Config;
use flotilla::control::{Swarm, Vec3};
use flotilla_sim::physics::Vessel;

/// Returns (max blf ratio, max position error after 50 s or None, stop time if broken).
fn run(
    meas_ms: u64,
    ctrl_ms: u64,
    duration_s: f64,
    quant_m: f64,
) -> (f64, Option<f64>, Option<f64>) {
    let cfg = Config::paper();
    let n = cfg.boats.len();
    let mut vessels: Vec<Vessel> = (0..n)
        .map(|i| cfg.plant_at_rest(i, cfg.boats[i].initial.unwrap()))
        .collect();
    let wrap = |e: Vec3| {
        Vec3::new(
            e.x,
            e.y,
            (e.z + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI,
        )
    };
    let mut meas: Vec<Vec3> = vessels.iter().map(|v| wrap(v.state().eta)).collect();
    let mut swarm = Swarm::new(cfg.swarm_params())
        .unwrap()
        .start(&meas)
        .unwrap();
    let mut tau: Vec<Vec3> = vec![Vec3::zeros(); n];
    let mut blf: f64 = 0.0;
    let mut err: Option<f64> = None;
    let steps = (duration_s * 1000.0) as u64;
    for k in 0..steps {
        let t = k as f64 * 1e-3;
        if k % meas_ms == 0 {
            let q = |x: f64| {
                if quant_m > 0.0 {
                    (x / quant_m).round() * quant_m
                } else {
                    x
                }
            };
            meas = vessels
                .iter()
                .map(|v| {
                    let e = wrap(v.state().eta);
                    Vec3::new(q(e.x), q(e.y), (e.z as f32) as f64)
                })
                .collect();
        }
        if k % ctrl_ms == 0 && k > 0 {
            let r = cfg.leader.sample(t);
            match swarm.step(&meas, &r, ctrl_ms as f64 * 1e-3) {
                Ok(out) => {
                    for i in 0..n {
                        tau[i] = out[i].tau;
                        blf = blf.max(out[i].blf_ratio);
                        if t >= 50.0 {
                            let e = (vessels[i].state().eta - r.eta_d - cfg.boats[i].offset)
                                .xy()
                                .norm();
                            err = Some(err.map_or(e, |m: f64| m.max(e)));
                        }
                    }
                }
                Err(_) => return (blf.max(1.0), err, Some(t)),
            }
        }
        for (v, f) in vessels.iter_mut().zip(&tau) {
            v.step(f, 1e-3);
        }
    }
    (blf, err, None)
}

/// What `flotilla demo` runs: a pose every 20 ms (50 Hz LOCAL_POSITION_NED floats), one force
/// per pose, held: the barrier holds and the error after 50 s stays inside the e2e criterion,
/// 2 cm (120 s run).
#[test]
fn sampled_poses_every_20ms_keep_the_barrier_and_track_within_2cm() {
    let (blf, err, broken) = run(20, 20, 120.0, 1e-6);
    assert!(
        broken.is_none() && blf < 1.0,
        "barrier: {blf}, broken at {broken:?}"
    );
    let err = err.expect("samples after 50 s");
    assert!(
        err < 0.02,
        "position error after 50 s with 20 ms poses: {err} m"
    );
}

/// Why the bridge calls the law once per pose: extra force updates on the held pose (the old
/// workaround, 4 per 20 ms pose) feed the interpolating core a pose that stands still, and
/// track worse than one call per pose (measured 44 mm against 1.8 mm).
#[test]
fn one_law_call_per_pose_beats_updates_on_the_held_pose() {
    let (_, once, b1) = run(20, 20, 60.0, 1e-6);
    let (_, four, b4) = run(20, 5, 60.0, 1e-6);
    assert!(b1.is_none() && b4.is_none(), "broken at {b1:?} / {b4:?}");
    let (once, four) = (once.unwrap(), four.unwrap());
    assert!(
        once < four,
        "one call per pose {once} m, four calls per pose {four} m"
    );
}

/// 200 Hz poses (the previous demo rate) still keep the barrier over the first 30 s.
#[test]
fn sampled_poses_every_5ms_keep_the_barrier() {
    let (blf, _err, broken) = run(5, 5, 30.0, 1e-6);
    assert!(broken.is_none(), "barrier broken at t = {broken:?} s");
    assert!(blf < 1.0, "blf_ratio_max {blf}");
}

/// ... and track within the e2e criterion: 2 cm after 50 s (120 s run).
#[test]
fn sampled_poses_every_5ms_track_within_2cm_after_50s() {
    let (blf, err, broken) = run(5, 5, 120.0, 1e-6);
    assert!(
        broken.is_none() && blf < 1.0,
        "barrier: {blf}, broken at {broken:?}"
    );
    let err = err.expect("samples after 50 s");
    assert!(
        err < 0.02,
        "position error after 50 s with 5 ms samples: {err} m"
    );
}

/// Measured rates (docs/architecture.md, "Rates"): 20 ms poses break the heading barrier even
/// with 5 ms force updates; 10 ms poses with 5 ms updates hold.
#[test]
#[ignore = "exploration: cargo test -p flotilla --test runtime_sampling -- --ignored --nocapture"]
fn sampling_exploration() {
    for (m, c, q) in [
        (5, 5, 0.0),
        (20, 20, 0.0),
        (20, 5, 0.0),
        (10, 5, 0.0),
        (10, 10, 0.0),
        (20, 5, 0.011),
        (1, 1, 0.0),
        (2, 2, 0.0),
        (5, 1, 0.0),
        (20, 10, 0.0),
        (20, 4, 0.0),
        (20, 20, 0.011),
    ] {
        let r = run(m, c, 60.0, q);
        println!("meas {m} ms, ctrl {c} ms, quant {q} m: {r:?}");
    }
}
