//! A held neighbour's slot, and the return of a held boat to its slot (docs/control-law.md,
//! "A held neighbour" and "Return to slot"). Pure functions over the control core's types.
//!
//! - While boat j is held (or lost, or on its way back), the boats that hear it use its slot
//!   instead of its pose: `eta_j = eta_d(t) + mu_j`, `nu_hat_j = R(psi_j)^T eta_d_dot` (the body
//!   velocity of an ideal boat in the slot), so Eq. 45 and Eq. 47 see a neighbour in formation.
//! - A boat coming back is driven by the same law (Eqs. 45-51) with a cold-started controller
//!   for which everything it follows is shifted by d(t): `eta_d + d`, `eta_d_dot + d_dot`,
//!   `eta_d_ddot + d_ddot`, each neighbour's `eta_j + d` and earth velocity `+ d_dot`. Eq. 45 is
//!   `z1 = a_i0 (eta - eta_d - mu) + sum_j a_ij (eta - eta_j - mu + mu_j)`, so the shift moves
//!   z1 by `-a_id d`: `d(0) = z1_raw / a_id` gives z1(0) = 0. Its velocity at the start, v0,
//!   is minus the a-weighted mean earth velocity of what the boat follows (the reference and
//!   its neighbours), so z1's rate starts at zero too for a boat at rest (its cold observer's
//!   belief): everything it follows stands still with it at first instead of moving off at the
//!   path's speed. d goes to zero per axis along the cubic Hermite curve from (d0, v0) to
//!   (0, 0), `d = d0 h00(x) + v0 T h10(x)`, `x = (t - t0) / T`, `h00 = 1 - 3x^2 + 2x^3`,
//!   `h10 = x - 2x^2 + x^3`; the heading over `T_psi = max(|d0_psi| / w, REJOIN_MIN_S)`, the
//!   position over `T = max(|d0_xy| / v, T_psi)`: the boat turns into its slot's heading first
//!   and then moves along it, mostly in surge. With v0 = 0 that is a smoothstep of mean speed
//!   at most v (peak 1.5 v, peak acceleration `6 |d0| / T^2 <= 6 v / REJOIN_MIN_S`, 0.06
//!   m/s^2 at v = 0.1 m/s); v0 adds at most `|v0|` to the speed and `4 |v0| / T` (0.04 m/s^2
//!   at the paper's 0.1 m/s and T = 10 s) to the acceleration.

use crate::control::{rotation, wrap_angle, Neighbour, Reference, Vec3};

/// Shortest return (s): bounds the shift's acceleration for small offsets.
pub const REJOIN_MIN_S: f64 = 10.0;

/// The neighbour a held boat j stands for: its slot at the hearer's reference.
#[must_use]
pub fn slot_neighbour(reference: &Reference, mu_j: Vec3, weight: f64) -> Neighbour {
    let eta = reference.eta_d + mu_j;
    Neighbour {
        eta,
        // Body velocity of a boat at heading eta.z moving with eta_d_dot (its earth velocity,
        // since mu_j is fixed in the earth frame); the law rotates it back with R(eta.z).
        nu_hat: rotation(eta.z).transpose() * reference.eta_d_dot,
        mu: mu_j,
        weight,
    }
}

/// Eq. 45's z1 for pose `eta` (heading differences wrapped), `leader_weight` = a_i0.
#[must_use]
pub fn z1_raw(
    eta: &Vec3,
    mu: &Vec3,
    leader_weight: f64,
    neighbours: &[Neighbour],
    eta_d: &Vec3,
) -> Vec3 {
    let term = |other: &Vec3, mu_rel: &Vec3| {
        let r = eta - other - mu_rel;
        Vec3::new(r.x, r.y, wrap_angle(r.z))
    };
    let mut z1 = term(eta_d, mu) * leader_weight;
    for n in neighbours {
        z1 += term(&n.eta, &(mu - n.mu)) * n.weight;
    }
    z1
}

/// A return in progress: the shift d(t) from `d0` at leader time `t0_s` to zero at
/// `t0_s + duration_s`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rejoin {
    /// Shift at the start [m, m, rad].
    pub d0: Vec3,
    /// Leader time at the start, s.
    pub t0_s: f64,
    /// Length of the return, s (of its position part; the longer of the two).
    pub duration_s: f64,
    /// Length of its heading part, s (at most `duration_s`): the boat turns into its slot's
    /// heading first and then moves along it, mostly in surge, instead of swaying the whole
    /// way at the path's speed.
    pub yaw_duration_s: f64,
    /// Shift velocity at the start [m/s, m/s, rad/s] (earth frame).
    pub v0: Vec3,
}

impl Rejoin {
    /// The return for a boat at `eta` whose z1 (Eq. 45, against `neighbours` and the
    /// `reference`) and its rate are to start at zero, at leader time `t0_s`, with mean speed
    /// `speed_mps` and heading rate `yaw_rate_radps`. The boat is taken to be at rest, as its
    /// cold-started observer believes (nu_hat = 0): the shift's velocity at the start, v0, is
    /// minus the a-weighted mean earth velocity of what it follows, so that everything it
    /// follows stands still with it at first instead of moving off at the path's speed (a
    /// step in velocity the force limits cannot follow at once). `None` if the boat hears
    /// nothing (a_id = 0) or an input is not finite.
    #[must_use]
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        eta: &Vec3,
        mu: &Vec3,
        leader_weight: f64,
        neighbours: &[Neighbour],
        reference: &Reference,
        t0_s: f64,
        speed_mps: f64,
        yaw_rate_radps: f64,
    ) -> Option<Self> {
        let a_id = leader_weight + neighbours.iter().map(|n| n.weight).sum::<f64>();
        if a_id <= 0.0 {
            return None;
        }
        let d0 = z1_raw(eta, mu, leader_weight, neighbours, &reference.eta_d) / a_id;
        let followed = neighbours
            .iter()
            .fold(reference.eta_d_dot * leader_weight, |acc, n| {
                acc + rotation(n.eta.z) * n.nu_hat * n.weight
            });
        let v0 = -followed / a_id;
        if !d0.iter().chain(v0.iter()).all(|v| v.is_finite()) {
            return None;
        }
        let yaw_duration_s = (d0.z.abs() / yaw_rate_radps).max(REJOIN_MIN_S);
        let duration_s = (d0.xy().norm() / speed_mps).max(yaw_duration_s);
        Some(Self {
            d0,
            t0_s,
            duration_s,
            yaw_duration_s,
            v0,
        })
    }

    /// d, d_dot, d_ddot at leader time `t_s` (zero from `t0_s + duration_s` on): per axis the
    /// cubic Hermite curve from (d0, v0) to (0, 0), `d = d0 h00(x) + v0 T h10(x)`, x = (t - t0)
    /// / T, with T = `duration_s` for x and y and `yaw_duration_s` for the heading.
    #[must_use]
    pub fn shift(&self, t_s: f64) -> (Vec3, Vec3, Vec3) {
        let mut d = Vec3::zeros();
        let mut d_dot = Vec3::zeros();
        let mut d_ddot = Vec3::zeros();
        for k in 0..3 {
            let big_t = if k == 2 {
                self.yaw_duration_s
            } else {
                self.duration_s
            };
            let x = ((t_s - self.t0_s) / big_t).max(0.0);
            if x >= 1.0 {
                continue;
            }
            let (x2, x3) = (x * x, x * x * x);
            let (p, v) = (self.d0[k], self.v0[k]);
            d[k] = p * (1.0 - 3.0 * x2 + 2.0 * x3) + v * big_t * (x - 2.0 * x2 + x3);
            d_dot[k] = p * (6.0 * x2 - 6.0 * x) / big_t + v * (1.0 - 4.0 * x + 3.0 * x2);
            d_ddot[k] = p * (12.0 * x - 6.0) / (big_t * big_t) + v * (6.0 * x - 4.0) / big_t;
        }
        (d, d_dot, d_ddot)
    }

    /// Whether the shift has reached zero.
    #[must_use]
    pub fn done(&self, t_s: f64) -> bool {
        t_s >= self.t0_s + self.duration_s
    }

    /// What the returning boat's controller sees at leader time `t_s`: the reference and the
    /// neighbours shifted by d(t) (neighbour velocities are body-frame: `R(psi_j + d_psi)^T
    /// (R(psi_j) nu_hat_j + d_dot)`).
    #[must_use]
    pub fn apply(
        &self,
        t_s: f64,
        reference: &Reference,
        neighbours: &mut [Neighbour],
    ) -> Reference {
        if self.done(t_s) {
            // Exactly the unshifted inputs: a normal member again.
            return *reference;
        }
        let (d, d_dot, d_ddot) = self.shift(t_s);
        for n in neighbours.iter_mut() {
            let vel = rotation(n.eta.z) * n.nu_hat + d_dot;
            n.eta += d;
            n.nu_hat = rotation(n.eta.z).transpose() * vel;
        }
        Reference {
            eta_d: reference.eta_d + d,
            eta_d_dot: reference.eta_d_dot + d_dot,
            eta_d_ddot: reference.eta_d_ddot + d_ddot,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference() -> Reference {
        Reference {
            eta_d: Vec3::new(3.0, 1.0, 0.5),
            eta_d_dot: Vec3::new(0.1, 0.05, 0.01),
            eta_d_ddot: Vec3::new(0.0, 0.001, 0.0),
        }
    }

    #[test]
    fn slot_neighbour_moves_with_the_reference_in_earth_frame() {
        let r = reference();
        let mu = Vec3::new(-1.0, 2.0, 0.2);
        let n = slot_neighbour(&r, mu, 1.0);
        assert_eq!(n.eta, r.eta_d + mu);
        let earth = rotation(n.eta.z) * n.nu_hat;
        assert!((earth - r.eta_d_dot).norm() < 1e-12);
    }

    #[test]
    fn shift_starts_with_z1_zero_and_ends_at_zero() {
        let r = reference();
        let mu = Vec3::new(0.0, 1.0, 0.0);
        let neigh = vec![
            slot_neighbour(&r, Vec3::new(0.0, -1.0, 0.0), 1.0),
            Neighbour {
                eta: Vec3::new(2.5, 1.3, 0.45),
                nu_hat: Vec3::new(0.1, 0.0, 0.0),
                mu: Vec3::new(-1.0, 0.0, 0.0),
                weight: 1.0,
            },
        ];
        // 2.6 m behind the slot, turned by 0.3 rad.
        let eta = r.eta_d + mu + Vec3::new(-2.6, 0.4, -0.3);
        let rj = Rejoin::new(&eta, &mu, 1.0, &neigh, &r, 7.0, 0.1, 0.1).unwrap();
        let mut shifted = neigh.clone();
        let r0 = rj.apply(7.0, &r, &mut shifted);
        let z1 = z1_raw(&eta, &mu, 1.0, &shifted, &r0.eta_d);
        assert!(z1.norm() < 1e-12, "z1(0) = {z1:?}");
        // The shift's earth velocity is added to each neighbour's.
        let mut mid = neigh.clone();
        let t_mid = 7.0 + 0.5 * rj.duration_s;
        let (_, d_dot, _) = rj.shift(t_mid);
        let _ = rj.apply(t_mid, &r, &mut mid);
        for (a, b) in mid.iter().zip(&neigh) {
            let va = rotation(a.eta.z) * a.nu_hat;
            let vb = rotation(b.eta.z) * b.nu_hat;
            assert!((va - vb - d_dot).norm() < 1e-12);
        }
        // z1's rate starts at zero too: what the boat follows (the reference and the
        // neighbours, a-weighted) stands still at first, as the cold-started boat believes it
        // does itself.
        let mut start = neigh.clone();
        let r0 = rj.apply(7.0, &r, &mut start);
        let followed = start.iter().fold(r0.eta_d_dot, |acc, n| {
            acc + rotation(n.eta.z) * n.nu_hat * n.weight
        });
        assert!(followed.norm() < 1e-12, "{followed:?}");
        assert!(rj.d0.xy().norm() / rj.duration_s <= 0.1 + 1e-12);
        assert!(rj.done(7.0 + rj.duration_s));
        let (d, dd, ddd) = rj.shift(7.0 + rj.duration_s);
        assert_eq!((d, dd, ddd), (Vec3::zeros(), Vec3::zeros(), Vec3::zeros()));
        let mut end = neigh.clone();
        assert_eq!(rj.apply(1e3, &r, &mut end), r);
        assert_eq!(end, neigh);
    }

    #[test]
    fn shift_derivatives_match_finite_differences() {
        let rj = Rejoin {
            d0: Vec3::new(1.0, -2.0, 0.3),
            t0_s: 1.0,
            duration_s: 20.0,
            yaw_duration_s: 12.0,
            v0: Vec3::new(-0.1, 0.05, 0.02),
        };
        let (d, v, _) = rj.shift(1.0);
        assert!((d - rj.d0).norm() < 1e-12 && (v - rj.v0).norm() < 1e-12);
        for t in [
            1.0 + 1e-4,
            2.0,
            5.0,
            11.0,
            13.0 - 1e-4,
            13.0 + 1e-4,
            17.0,
            21.0 - 1e-4,
        ] {
            let h = 1e-5;
            let (a, _, _) = rj.shift(t - h);
            let (b, _, _) = rj.shift(t + h);
            let (_, v, acc) = rj.shift(t);
            assert!(((b - a) / (2.0 * h) - v).norm() < 1e-8);
            let (_, va, _) = rj.shift(t - h);
            let (_, vb, _) = rj.shift(t + h);
            assert!(((vb - va) / (2.0 * h) - acc).norm() < 1e-6);
        }
    }

    #[test]
    fn duration_follows_speed_yaw_rate_and_minimum() {
        let r = reference();
        let z = Vec3::zeros();
        let far = Rejoin::new(
            &(r.eta_d + Vec3::new(3.0, 4.0, 0.0)),
            &z,
            1.0,
            &[],
            &r,
            0.0,
            0.1,
            0.1,
        )
        .unwrap();
        assert!((far.duration_s - 50.0).abs() < 1e-9);
        let turned = Rejoin::new(
            &(r.eta_d + Vec3::new(0.0, 0.0, 2.0)),
            &z,
            1.0,
            &[],
            &r,
            0.0,
            0.1,
            0.1,
        )
        .unwrap();
        assert!((turned.duration_s - 20.0).abs() < 1e-9);
        assert!((turned.yaw_duration_s - 20.0).abs() < 1e-9);
        // The heading part of a long return ends on its own, sooner.
        assert_eq!(far.yaw_duration_s, REJOIN_MIN_S);
        let near = Rejoin::new(
            &(r.eta_d + Vec3::new(0.1, 0.0, 0.0)),
            &z,
            1.0,
            &[],
            &r,
            0.0,
            0.1,
            0.1,
        )
        .unwrap();
        assert_eq!(near.duration_s, REJOIN_MIN_S);
        assert!(Rejoin::new(&r.eta_d, &z, 0.0, &[], &r, 0.0, 0.1, 0.1).is_none());
    }
}
