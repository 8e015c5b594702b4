//! The law on a generated lattice (`flotilla scale-config`, bridge/src/scale.rs) with sampled
//! poses, in process: plant at 1 ms, every boat's pose sampled every `FT_POSE_MS` ms, one law
//! call per sample over that interval, its force held until the next (as the bridge runs it).
//! A measurement, not a pass/fail test (docs/performance.md, "At scale": which telemetry rate
//! a deep lattice needs):
//!
//! ```text
//! cargo build --release -p flotilla --bin flotilla
//! target/release/flotilla scale-config --boats 1000 --degree 2 --leader first-row > out/s.toml
//! SS_CONFIG=out/s.toml SS_POSE_MS=50 cargo test --release -p flotilla --test scale_sampling \
//!   -- --ignored --nocapture
//! ```
//!
//! It prints the barrier ratio max per lattice row and where the barrier broke, if it did.
//! Measured 2026-12-14 (1000 boats, D = 2, 40 s): first row hearing the leader, poses every 1
//! or 5 ms: kept (0.41); every 20 ms: broken at 15.7 s (row 29, x); every 50 ms: broken at
//! 12.1 s (row 15, x). Every boat hearing the leader (the default): kept at 20 and 50 ms (0.48).

use flotilla::config::Config;
use flotilla::control::{Swarm, Vec3};
use flotilla_sim::physics::Vessel;

#[test]
#[ignore = "measurement: needs SS_CONFIG (a scale-config file) and SS_POSE_MS"]
fn lattice_with_sampled_poses() {
    let path = std::env::var("SS_CONFIG").expect("SS_CONFIG: a config from flotilla scale-config");
    let pose_ms: u64 = std::env::var("SS_POSE_MS")
        .ok()
        .and_then(|v| v.parse().ok())
        .expect("SS_POSE_MS: pose period in ms");
    let duration_s: f64 = std::env::var("SS_DURATION_S")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(40.0);
    let cfg = Config::load(&path).expect("config");
    let n = cfg.boats.len();
    let mut vessels: Vec<Vessel> = (0..n)
        .map(|i| {
            let eta = cfg.boats[i]
                .initial
                .expect("scale-config writes initial poses");
            cfg.plant_at_rest(i, eta)
        })
        .collect();
    let poses = |v: &[Vessel]| -> Vec<Vec3> { v.iter().map(|v| v.state().eta).collect() };
    let mut swarm = Swarm::new(cfg.swarm_params())
        .expect("swarm")
        .start(&poses(&vessels))
        .expect("initial poses inside the barrier set");
    let mut tau = vec![Vec3::zeros(); n];
    let mut blf = vec![0.0_f64; n];
    let mut broken = None;
    for k in 1..=(duration_s * 1000.0) as u64 {
        if k % pose_ms == 0 {
            let t = k as f64 * 1e-3;
            let reference = cfg.leader.sample(t);
            match swarm.step(&poses(&vessels), &reference, pose_ms as f64 * 1e-3) {
                Ok(out) => {
                    for (i, o) in out.iter().enumerate() {
                        tau[i] = o.tau;
                        blf[i] = blf[i].max(o.blf_ratio);
                    }
                }
                Err(e) => {
                    broken = Some(format!("t = {t:.3} s: {e}"));
                    break;
                }
            }
        }
        for (v, f) in vessels.iter_mut().zip(&tau) {
            v.step(f, 1e-3);
        }
    }
    let width = (n as f64).sqrt().ceil() as usize;
    let rows: Vec<String> = (0..n.div_ceil(width))
        .map(|r| {
            let m = (r * width..((r + 1) * width).min(n))
                .map(|i| blf[i])
                .fold(0.0, f64::max);
            format!("{m:.2}")
        })
        .collect();
    println!(
        "{n} boats, poses every {pose_ms} ms: blf max per row [{}]; {}",
        rows.join(" "),
        broken.as_deref().unwrap_or("barrier kept")
    );
}
