//! Issue 5 in process: the six-boat swarm of config/sim-swarm.toml (boats starting at rest in
//! their slots) on a lossy, slow link, without sockets. The plant runs at 1 ms; every 20 ms
//! each boat sends a LOCAL_POSITION_NED and an ATTITUDE of the same instant (50 Hz), each lost
//! on its own with probability `loss` (seeded) and delayed `one_way_ms`; the bridge side does
//! what `runtime::boat` does with them (a pose needs both, a position whose attitude is lost
//! takes the latest attitude when the next position comes; one law call per pose over the whole
//! interval since the last; neighbours advanced to the sample's instant; the Smith predictor of
//! `runtime::predict` with `loop_delay_s`); each force goes back as PWM (1 us steps), lost and
//! delayed the same way, and the boat holds the last one it received (RC override).
//! docs/reliability.md, "Bridge: faults on the link".

use std::collections::VecDeque;

use flotilla::config::Config;
use flotilla::control::{Controller, Neighbour, Reference, Vec3};
use flotilla::runtime::predict::Predictor;
use flotilla_sim::physics::Vessel;

/// `runtime::boat::MAX_ALIGN_S`: the longest a neighbour's pose is moved on (plus the loop delay).
const MAX_ALIGN_S: f64 = 0.25;
const TEL_PERIOD_MS: u64 = 20;
/// `runtime::boat::MAX_SKIP_S`: stale-heading poses are left out only this long after a step.
const MAX_SKIP_S: f64 = 0.1;

/// splitmix64: a seeded, dependency-free source of the losses.
struct Rng(u64);

impl Rng {
    fn uniform(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }
}

#[derive(Debug, Clone, Copy)]
struct Link {
    loss: f64,
    one_way_ms: u64,
    loop_delay_s: f64,
    seed: u64,
    duration_s: f64,
    variant: Variant,
    /// Per boat: the ATTITUDE stream's phase after LOCAL_POSITION_NED's (ms, < 20). The
    /// simulator sets each stream's phase when its SET_MESSAGE_INTERVAL is handled: seen 16
    /// and 1 ms on two boats of an e2e run.
    att_offset_ms: [u64; 6],
}

/// What the bridge does with a loop delay (`Variant::RUNTIME`, runtime::boat::try_control) and
/// the candidates measured on the way (docs/reliability.md, "Bridge: faults on the link").
#[derive(Debug, Clone, Copy, Default)]
struct Variant {
    /// A position whose attitude was lost (heading half a period or more older) is not
    /// stepped.
    stale_skip: bool,
    /// The same, before the neighbours see the pose (not what the runtime does).
    stale_skip_early: bool,
    /// A skipped pose's heading moved on by the yaw rate nu_hat_r for the neighbours.
    snap_fix: bool,
    /// The neighbours read the predicted pose (at t + D), not the measured one.
    neigh_pred: bool,
    /// Every setpoint sent twice (each copy lost on its own).
    duplicate: bool,
    /// Largest change of the yaw torque per second (0: none), told to the controller.
    yaw_rate_limit: f64,
}

impl Variant {
    /// The runtime before issue 5's fix: the predictor alone.
    const BASELINE: Self = Self {
        stale_skip: false,
        stale_skip_early: false,
        snap_fix: false,
        neigh_pred: false,
        duplicate: false,
        yaw_rate_limit: 0.0,
    };
    /// The runtime now (each part only with `loop_delay_s > 0`).
    const RUNTIME: Self = Self {
        stale_skip: true,
        stale_skip_early: false,
        snap_fix: true,
        neigh_pred: true,
        duplicate: true,
        yaw_rate_limit: 0.0,
    };
}

#[derive(Debug, Clone)]
struct Outcome {
    blf_max: f64,
    /// Max |eta - eta_d - mu| (x, y) after 30 s, over boats.
    err_after_30s_m: f64,
    /// (boat 1-based, leader time, error) of the first refused step.
    broken: Option<(usize, f64, String)>,
}

enum Tel {
    Pos(u32, [f64; 2]),
    Att(u32, f64),
}

/// What the other boats read of this one (`BoatSnapshot`).
#[derive(Clone, Copy, Default)]
struct Snap {
    eta: Option<Vec3>,
    nu_hat: Vec3,
    eta_leader_t_s: Option<f64>,
}

struct Side {
    controller: Option<Controller>,
    predictor: Predictor,
    f_hat: Vec3,
    last_step_ms: Option<u32>,
    leader_t_s: f64,
    att: Option<(u32, f64)>,
    pos_waiting: Option<(u32, [f64; 2])>,
    last_meas_ms: Option<u32>,
    psi_last: Option<f64>,
}

fn wrap_pi(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

fn config() -> Config {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../config/sim-swarm.toml");
    let mut cfg = Config::load(path).expect("config/sim-swarm.toml");
    for b in &mut cfg.boats {
        b.initial = Some(b.offset);
    }
    cfg
}

struct Run {
    cfg: Config,
    link: Link,
    sides: Vec<Side>,
    snaps: Vec<Snap>,
    out: Outcome,
}

impl Run {
    /// One pose of boat `i`: the law, and the force to send (None: nothing sent).
    fn control(&mut self, i: usize, t_ms: u32, eta: Vec3, heading_ms: u32) -> Option<Vec3> {
        let heading_age_s = (f64::from(t_ms) - f64::from(heading_ms)) * 1e-3;
        let delay_cfg = self.link.loop_delay_s;
        let variant = self.link.variant;
        let side = &self.sides[i];
        let cold = side.controller.is_none();
        let stale = heading_age_s >= 0.01 || side.predictor.heading_reused(Some(heading_ms));
        let since_step_s = side
            .last_step_ms
            .map_or(0.0, |l| f64::from(t_ms.saturating_sub(l)) * 1e-3);
        if !cold && delay_cfg > 0.0 && stale && variant.stale_skip && since_step_s < MAX_SKIP_S {
            // The neighbours read the stale pose's heading moved on with the yaw rate.
            let r = self.snaps[i].nu_hat.z;
            if let Some(e) = self.snaps[i].eta.as_mut() {
                if variant.snap_fix {
                    e.z += r * heading_age_s;
                }
            }
            return None;
        }
        let dt_s = if cold {
            0.0
        } else {
            let last = side.last_step_ms.unwrap_or(t_ms);
            if t_ms <= last {
                return None;
            }
            f64::from(t_ms - last) * 1e-3
        };
        let leader_t_s = side.leader_t_s + dt_s;
        let delay_s = if cold { 0.0 } else { delay_cfg };
        let reference_now: Reference = self.cfg.leader.sample(leader_t_s);
        let reference: Reference = self.cfg.leader.sample(leader_t_s + delay_s);
        let mut neighbours = Vec::new();
        for (j, w) in &self.cfg.graph.links(i).neighbours {
            let s = self.snaps[*j];
            let n = Neighbour {
                eta: s.eta?,
                nu_hat: s.nu_hat,
                mu: self.cfg.boats[*j].offset,
                weight: *w,
            };
            let age_s = s.eta_leader_t_s.map_or(0.0, |t| {
                let max = MAX_ALIGN_S + delay_cfg;
                (leader_t_s + delay_s - t).clamp(-max, max)
            });
            neighbours.push(n.advanced(age_s));
        }
        let side = &mut self.sides[i];
        side.leader_t_s = leader_t_s;
        side.last_step_ms = Some(t_ms);
        let Some(controller) = side.controller.as_mut() else {
            let c = Controller::new(
                self.cfg.controller_params(i),
                self.cfg.graph.links(i).clone(),
                self.cfg.boats[i].offset,
                eta,
            )
            .expect("controller");
            side.controller = Some(c);
            return Some(Vec3::zeros());
        };
        let eta_law = if delay_s > 0.0 {
            side.predictor.predict(
                leader_t_s,
                &eta,
                leader_t_s - heading_age_s,
                delay_s,
                &side.f_hat,
            )
        } else {
            eta
        };
        match controller.step(&eta_law, &neighbours, &reference, dt_s) {
            Ok(mut out) => {
                if variant.yaw_rate_limit > 0.0 {
                    let prev = controller.applied();
                    let m = variant.yaw_rate_limit * dt_s;
                    out.tau.z = prev.z + (out.tau.z - prev.z).clamp(-m, m);
                    controller.set_applied(out.tau);
                }
                side.predictor.sent(leader_t_s, out.tau);
                if variant.stale_skip {
                    side.predictor.set_heading_ms(Some(heading_ms));
                }
                if variant.neigh_pred && delay_s > 0.0 {
                    // The neighbours read the pose the law was run on, at its instant.
                    self.snaps[i].eta = Some(eta_law);
                    self.snaps[i].eta_leader_t_s = Some(leader_t_s + delay_s);
                }
                side.f_hat = out.f_hat;
                self.snaps[i].nu_hat = out.nu_hat;
                self.out.blf_max = self.out.blf_max.max(out.blf_ratio);
                if leader_t_s >= 30.0 {
                    let e = (eta - reference_now.eta_d - self.cfg.boats[i].offset)
                        .xy()
                        .norm();
                    self.out.err_after_30s_m = self.out.err_after_30s_m.max(e);
                }
                Some(out.tau)
            }
            Err(e) => {
                if self.out.broken.is_none() {
                    self.out.broken = Some((i + 1, leader_t_s, e.to_string()));
                }
                None
            }
        }
    }

    fn measurement(&mut self, i: usize, t_ms: u32, ned: [f64; 2]) -> Option<Vec3> {
        let variant = self.link.variant;
        let side = &mut self.sides[i];
        let (ta, yaw) = side.att?;
        let psi = match side.psi_last {
            None => wrap_pi(yaw),
            Some(p) => p + wrap_pi(yaw - p),
        };
        side.psi_last = Some(psi);
        if side.last_meas_ms.is_some_and(|l| t_ms <= l) {
            return None;
        }
        let stale_s = f64::from(t_ms.saturating_sub(ta)) * 1e-3;
        if stale_s > 0.0 && variant.stale_skip_early {
            return None;
        }
        side.last_meas_ms = Some(t_ms);
        let eta = Vec3::new(ned[0], ned[1], psi);
        self.snaps[i].eta = Some(eta);
        self.snaps[i].eta_leader_t_s = match side.last_step_ms {
            Some(last) if side.controller.is_some() => {
                Some(side.leader_t_s + (f64::from(t_ms) - f64::from(last)) * 1e-3)
            }
            _ => None,
        };
        self.control(i, t_ms, eta, ta)
    }

    /// `runtime::boat` position() / attitude(): the setpoints they cause.
    fn telemetry(&mut self, i: usize, tel: Tel) -> Vec<Vec3> {
        let mut sent = Vec::new();
        match tel {
            Tel::Pos(t_ms, ned) => {
                if self.sides[i].last_meas_ms.is_some_and(|l| t_ms <= l) {
                    return sent;
                }
                if let Some((tp, p)) = self.sides[i].pos_waiting.take() {
                    if tp < t_ms {
                        sent.extend(self.measurement(i, tp, p));
                    }
                }
                if self.sides[i].att.is_some_and(|(ta, _)| ta == t_ms) {
                    sent.extend(self.measurement(i, t_ms, ned));
                } else {
                    self.sides[i].pos_waiting = Some((t_ms, ned));
                }
            }
            Tel::Att(t_ms, yaw) => {
                self.sides[i].att = Some((t_ms, yaw));
                if let Some((tp, p)) = self.sides[i].pos_waiting {
                    if tp <= t_ms {
                        self.sides[i].pos_waiting = None;
                        sent.extend(self.measurement(i, tp, p));
                    }
                }
            }
        }
        sent
    }
}

fn run(link: Link) -> Outcome {
    let cfg = config();
    let n = cfg.boats.len();
    let mut vessels: Vec<Vessel> = (0..n)
        .map(|i| cfg.plant_at_rest(i, cfg.boats[i].initial.unwrap()))
        .collect();
    let tau_max: Vec<Vec3> = cfg.boats.iter().map(|b| b.tau_max).collect();
    let sides = (0..n)
        .map(|i| Side {
            controller: None,
            predictor: Predictor::new(&cfg.boats[i].mbar),
            f_hat: Vec3::zeros(),
            last_step_ms: None,
            leader_t_s: 0.0,
            att: None,
            pos_waiting: None,
            last_meas_ms: None,
            psi_last: None,
        })
        .collect();
    let mut r = Run {
        cfg,
        link,
        sides,
        snaps: vec![Snap::default(); n],
        out: Outcome {
            blf_max: 0.0,
            err_after_30s_m: 0.0,
            broken: None,
        },
    };
    let mut rng = Rng(link.seed);
    let mut up: VecDeque<(u64, usize, Tel)> = VecDeque::new();
    let mut down: VecDeque<(u64, usize, Vec3)> = VecDeque::new();
    let mut applied = vec![Vec3::zeros(); n];
    let steps = (link.duration_s * 1000.0) as u64 + link.one_way_ms;
    for k in 0..steps {
        for (i, v) in vessels.iter().enumerate() {
            let e = v.state().eta;
            let t_ms = k as u32;
            let mut due = Vec::new();
            if k % TEL_PERIOD_MS == 0 {
                due.push(Tel::Pos(
                    t_ms,
                    [f64::from(e.x as f32), f64::from(e.y as f32)],
                ));
            }
            if k % TEL_PERIOD_MS == link.att_offset_ms[i] {
                due.push(Tel::Att(t_ms, f64::from(wrap_pi(e.z) as f32)));
            }
            for tel in due {
                if rng.uniform() >= link.loss {
                    up.push_back((k + link.one_way_ms, i, tel));
                }
            }
        }
        while up.front().is_some_and(|(t, _, _)| *t <= k) {
            let (_, i, tel) = up.pop_front().unwrap();
            for tau in r.telemetry(i, tel) {
                // Each copy is lost on its own (the relay draws per datagram).
                let copies = if link.variant.duplicate && link.loop_delay_s > 0.0 {
                    2
                } else {
                    1
                };
                let mut arrived = false;
                for _ in 0..copies {
                    arrived |= rng.uniform() >= link.loss;
                }
                if arrived {
                    down.push_back((k + link.one_way_ms, i, tau));
                }
            }
            if r.out.broken.is_some() {
                return r.out;
            }
        }
        while down.front().is_some_and(|(t, _, _)| *t <= k) {
            let (_, i, tau) = down.pop_front().unwrap();
            // PWM: 1 us steps of 500 per side of trim.
            let q = |x: f64, m: f64| ((x / m).clamp(-1.0, 1.0) * 500.0).round() / 500.0 * m;
            applied[i] = Vec3::new(
                q(tau.x, tau_max[i].x),
                q(tau.y, tau_max[i].y),
                q(tau.z, tau_max[i].z),
            );
        }
        for (v, f) in vessels.iter_mut().zip(&applied) {
            v.step(f, 1e-3);
        }
    }
    r.out
}

fn env_f64(k: &str, d: f64) -> f64 {
    std::env::var(k)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(d)
}

/// Exploration: `LF_LOSS`, `LF_ONE_WAY_MS`, `LF_LOOP_DELAY_S`, `LF_DURATION_S`, `LF_SEEDS`.
#[test]
#[ignore = "exploration: cargo test -p flotilla --test runtime_link_faults explore -- --ignored --nocapture"]
fn explore() {
    let seeds = env_f64("LF_SEEDS", 3.0) as u64;
    let seed0 = env_f64("LF_SEED0", 1.0) as u64;
    for seed in seed0..seed0 + seeds {
        let link = Link {
            loss: env_f64("LF_LOSS", 0.2),
            one_way_ms: env_f64("LF_ONE_WAY_MS", 100.0) as u64,
            loop_delay_s: env_f64("LF_LOOP_DELAY_S", 0.2),
            seed,
            duration_s: env_f64("LF_DURATION_S", 60.0),
            att_offset_ms: {
                let text = std::env::var("LF_ATT_OFFSETS").unwrap_or_default();
                let mut o = [0u64; 6];
                for (k, v) in text.split(',').filter(|v| !v.is_empty()).enumerate() {
                    o[k] = v.parse().expect("LF_ATT_OFFSETS: six ms values");
                }
                o
            },
            variant: {
                let base = if env_f64("LF_BASELINE", 0.0) > 0.0 {
                    Variant::BASELINE
                } else {
                    Variant::RUNTIME
                };
                let flag = |k: &str, d: bool| env_f64(k, f64::from(u8::from(d))) > 0.0;
                Variant {
                    stale_skip: flag("LF_STALE_SKIP", base.stale_skip),
                    stale_skip_early: flag("LF_STALE_SKIP_EARLY", base.stale_skip_early),
                    snap_fix: flag("LF_SNAP_FIX", base.snap_fix),
                    neigh_pred: flag("LF_NEIGH_PRED", base.neigh_pred),
                    duplicate: flag("LF_DUP", base.duplicate),
                    yaw_rate_limit: env_f64("LF_YAW_SLEW", 0.0),
                }
            },
        };
        let o = run(link);
        println!(
            "{link:?}: blf_max {:.3} err_after_30s {:.4} m broken {:?}",
            o.blf_max, o.err_after_30s_m, o.broken
        );
    }
}

fn issue5(seed: u64, loop_delay_s: f64, variant: Variant, att_offset_ms: [u64; 6]) -> Link {
    Link {
        loss: 0.2,
        one_way_ms: 100,
        loop_delay_s,
        seed,
        duration_s: 60.0,
        variant,
        att_offset_ms,
    }
}

/// The reproduction: without the loop-delay compensation (`loop_delay_s = 0`) 20 % loss and
/// 100 ms each way break a heading barrier, as in tests/tests/e2e_faults.rs (boat 4 or 6):
/// 51 of 100 seeds. (The predictor alone, before its yaw rate was taken over the headings' own
/// instants, broke 3 of 3; after, 3 of 100: docs/reliability.md.)
#[test]
fn without_compensation_loss_and_delay_break_the_heading_barrier() {
    let broken: Vec<_> = (1..=3)
        .filter_map(|seed| run(issue5(seed, 0.0, Variant::BASELINE, [0; 6])).broken)
        .collect();
    assert!(broken.len() >= 2, "broken in {broken:?}");
    assert!(
        broken.iter().all(|(_, _, e)| e.contains("axis 2")),
        "{broken:?}"
    );
}

/// Issue 5's figure in process, what the runtime does now (the predictor's yaw rate over the
/// headings' own instants, stale-heading poses not stepped, the neighbours reading the
/// predicted pose, every setpoint sent twice; `loop_delay_s = 0.2`, the model's round trip):
/// 60 seeds of 60 s, a third each with the streams in phase, with two boats' ATTITUDE out of
/// phase (as seen in an e2e run) and with every boat's out of phase. The barrier holds with a
/// fifth of it to spare (blf_ratio < 0.8: the real-time runs add jitter on top), and the error
/// after 30 s stays under 2 cm. Measured over 300 such runs: blf_ratio max 0.50-0.62, mean
/// 0.31-0.36 per phase set; with the yaw rate differenced over the positions' instants 0.85-0.98
/// (9 of 300 over 0.8, one broken), mean 0.49-0.52 (docs/reliability.md).
#[test]
fn loss_20pc_delay_100ms_keeps_the_barrier_and_bounds_the_error() {
    const PHASES: [[u64; 6]; 3] = [[0; 6], [0, 0, 0, 16, 1, 0], [5, 10, 15, 3, 8, 12]];
    for seed in 1..=60 {
        let offsets = PHASES[(seed % 3) as usize];
        let o = run(issue5(seed, 0.2, Variant::RUNTIME, offsets));
        assert!(o.broken.is_none() && o.blf_max < 0.8, "seed {seed}: {o:?}");
        assert!(o.err_after_30s_m < 0.02, "seed {seed}: {o:?}");
    }
}
