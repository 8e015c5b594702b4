//! Loop-delay compensation (a Smith predictor on the bridge side): with a known round trip D
//! (pose measured at vehicle time t, its force applied from t + D), the law is run on the pose
//! predicted at t + D instead of the measured one, so that the force it computes acts on the
//! state it was computed for. The prediction starts from the measured pose, the velocity of the
//! last two poses, and runs the forces already sent (in flight, and applied over [t, t + D])
//! through the nominal model M_bar nu_dot = tau + f_hat (Eq. 12 with the observer's lumped
//! estimate), with eta_dot = R(psi) nu (Eq. 1). docs/control-law.md, "Loop delay".
//!
//! Pure: times are leader times in seconds, passed in.

use std::collections::VecDeque;

use crate::control::math::advance_pose;
use crate::control::{Mat3, Vec3};

/// Forces kept: a few seconds at the highest telemetry rate.
const HISTORY: usize = 512;
/// Sub-step of the prediction (s).
const STEP_S: f64 = 0.005;

/// A pose the law was run on: its position's leader time, and its heading's.
#[derive(Debug, Clone, Copy)]
struct Sample {
    t_s: f64,
    eta: Vec3,
    heading_t_s: f64,
}

/// The forces sent, with the leader time of the pose each was computed on.
#[derive(Debug, Clone)]
pub struct Predictor {
    mbar_inv: Mat3,
    sent: VecDeque<(f64, Vec3)>,
    last_pose: Option<Sample>,
    /// The yaw rate estimated at the last pose's heading instant (rad/s).
    r_last: f64,
    /// Vehicle time (ms) of the ATTITUDE whose heading the last pose stepped on had.
    heading_ms: Option<u32>,
}

impl Predictor {
    /// For a boat of nominal inertia `mbar` (inverted once here, not at every step).
    #[must_use]
    pub fn new(mbar: &Mat3) -> Self {
        Self {
            mbar_inv: mbar.try_inverse().unwrap_or_else(Mat3::zeros),
            sent: VecDeque::with_capacity(HISTORY),
            last_pose: None,
            r_last: 0.0,
            heading_ms: None,
        }
    }

    /// Forget everything (a cold start of the controller).
    pub fn reset(&mut self) {
        self.sent.clear();
        self.last_pose = None;
        self.r_last = 0.0;
        self.heading_ms = None;
    }

    /// The ATTITUDE (its `time_boot_ms`) the heading of the pose just stepped on came from.
    pub fn set_heading_ms(&mut self, t_ms: Option<u32>) {
        self.heading_ms = t_ms;
    }

    /// Whether a pose with the heading of the ATTITUDE of `t_ms` reuses the last stepped
    /// pose's heading (its own ATTITUDE was lost): through the two-pose velocity a heading
    /// that stands still for a period and then jumps is a yaw rate error times the delay.
    #[must_use]
    pub fn heading_reused(&self, t_ms: Option<u32>) -> bool {
        t_ms.is_some() && t_ms == self.heading_ms
    }

    /// A force sent for the pose of leader time `t_s`.
    pub fn sent(&mut self, t_s: f64, tau: Vec3) {
        if self.sent.len() == HISTORY {
            self.sent.pop_front();
        }
        self.sent.push_back((t_s, tau));
    }

    /// The force acting on the boat at leader time `t_s` with a loop delay `delay_s`: the last
    /// one sent for a pose of time <= t_s - delay_s (none yet: zero).
    fn acting(&self, t_s: f64, delay_s: f64) -> Vec3 {
        self.sent
            .iter()
            .rev()
            .find(|(ts, _)| *ts <= t_s - delay_s + 1e-9)
            .map_or_else(Vec3::zeros, |(_, tau)| *tau)
    }

    /// The pose at `t_s + delay_s` predicted from the pose `eta` measured at `t_s` (heading
    /// continuous), with `f_hat` the observer's lumped estimate (body frame). The heading may be
    /// of an earlier instant `heading_t_s` than the position (its own ATTITUDE was lost, or the
    /// two streams are out of phase): the yaw rate is taken over the headings' own instants
    /// and the heading moved on to `t_s` with it. Differenced over the positions' instants
    /// instead, a heading 80 ms old followed by a fresh one read as a yaw rate error of
    /// 0.4 rad/s, 0.09 rad at t + D: the spike that broke a heading barrier with 20 % loss
    /// (docs/reliability.md). Records the sample for the next call's velocity. Without a
    /// previous pose, or with `delay_s <= 0`, the measured pose itself.
    pub fn predict(
        &mut self,
        t_s: f64,
        eta: &Vec3,
        heading_t_s: f64,
        delay_s: f64,
        f_hat: &Vec3,
    ) -> Vec3 {
        let last = self.last_pose.replace(Sample {
            t_s,
            eta: *eta,
            heading_t_s,
        });
        let Some(prev) = last else {
            return *eta;
        };
        let h = t_s - prev.t_s;
        if delay_s <= 0.0 || h <= 0.0 {
            return *eta;
        }
        // Body velocity (u, v) at the middle of the last interval, then moved on to t_s; the
        // yaw rate is set below, from the headings' own instants.
        let psi_mid = 0.5 * (prev.eta.z + eta.z);
        let (s, c) = psi_mid.sin_cos();
        let d = (eta - prev.eta) / h;
        let nu_mid = Vec3::new(c * d.x + s * d.y, -s * d.x + c * d.y, 0.0);
        let mbar_inv = self.mbar_inv;
        let accel = |tau: Vec3| mbar_inv * (tau + f_hat);
        let mut nu = nu_mid + accel(self.acting(t_s - 0.5 * h, delay_s)) * (0.5 * h);
        // The yaw rate at the heading's instant: over the headings' interval, or (the same
        // heading again) the last one.
        let hh = heading_t_s - prev.heading_t_s;
        let r_head = if hh > 0.0 {
            (eta.z - prev.eta.z) / hh
                + accel(self.acting(heading_t_s - 0.5 * hh, delay_s)).z * (0.5 * hh)
        } else {
            self.r_last
        };
        self.r_last = r_head;
        // From the heading's instant to the position's (back, for a heading of a later one).
        let age = t_s - heading_t_s;
        let a_r = accel(self.acting(heading_t_s + 0.5 * age, delay_s)).z;
        let mut pose = *eta;
        pose.z += (r_head + 0.5 * a_r * age) * age;
        nu.z = r_head + a_r * age;
        let n = (delay_s / STEP_S).ceil().max(1.0);
        let hs = delay_s / n;
        for k in 0..n as usize {
            let t_k = t_s + k as f64 * hs;
            let a = accel(self.acting(t_k + 0.5 * hs, delay_s));
            // Constant acceleration over the sub-step: move with its mean velocity.
            pose = advance_pose(&pose, &(nu + a * (0.5 * hs)), hs);
            nu += a * hs;
        }
        pose
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn predictor() -> Predictor {
        Predictor::new(&Mat3::from_diagonal(&Vec3::new(25.8, 33.8, 2.76)))
    }

    #[test]
    fn without_delay_or_history_the_pose_is_the_measurement() {
        let mut p = predictor();
        let eta = Vec3::new(1.0, 2.0, 0.3);
        assert_eq!(p.predict(0.0, &eta, 0.0, 0.2, &Vec3::zeros()), eta);
        assert_eq!(p.predict(0.02, &eta, 0.02, 0.0, &Vec3::zeros()), eta);
    }

    #[test]
    fn constant_velocity_without_force_goes_straight_on() {
        let mut p = predictor();
        // Heading north-east at 0.5 m/s along the heading (body u).
        let psi = std::f64::consts::FRAC_PI_4;
        let v = Vec3::new(0.5 * psi.cos(), 0.5 * psi.sin(), 0.0);
        let e0 = Vec3::new(0.0, 0.0, psi);
        let e1 = e0 + v * 0.02;
        p.predict(0.0, &e0, 0.0, 0.2, &Vec3::zeros());
        let got = p.predict(0.02, &e1, 0.02, 0.2, &Vec3::zeros());
        let want = e1 + v * 0.2;
        assert!((got - want).norm() < 1e-12, "{got} vs {want}");
    }

    #[test]
    fn the_forces_in_flight_are_what_moves_the_prediction() {
        // At rest; a surge force of 2 N was sent for the pose of t = 0.0 and acts from 0.2 s.
        // Predicting from t = 0.1 over 0.2 s: 0.1 s of no force, then 0.1 s of 2 N:
        // x = 0.5 * (2 / 25.8) * 0.1^2.
        let mut p = predictor();
        let e = Vec3::zeros();
        p.sent(0.0, Vec3::new(2.0, 0.0, 0.0));
        p.predict(0.08, &e, 0.08, 0.2, &Vec3::zeros());
        let got = p.predict(0.1, &e, 0.1, 0.2, &Vec3::zeros());
        let want = 0.5 * (2.0 / 25.8) * 0.01;
        assert!((got.x - want).abs() < 1e-6, "{} vs {want}", got.x);
        assert!(got.y.abs() < 1e-15 && got.z.abs() < 1e-15);
    }

    #[test]
    fn an_older_heading_is_moved_on_by_its_own_instants() {
        // Turning in place at 0.1 rad/s, no force. The pose of t = 0.12 s carries the heading
        // of 0.04 s (its ATTITUDE lost), the next one a fresh heading again, then one whose
        // heading is of a later instant (the streams out of phase). Every prediction is the
        // heading at t + 0.2 s. Differenced over the positions' instants instead, the old
        // heading read as 0.02 rad/s and the fresh one after it as 0.5 rad/s.
        let r = 0.1;
        let mut p = predictor();
        let pose = |psi: f64| Vec3::new(3.0, -1.0, psi);
        for (t, t_head) in [
            (0.0, 0.0),
            (0.02, 0.02),
            (0.12, 0.04),
            (0.14, 0.14),
            (0.16, 0.176),
        ] {
            let got = p.predict(t, &pose(r * t_head), t_head, 0.2, &Vec3::zeros());
            let want = pose(r * (t + 0.2));
            if t > 0.0 {
                assert!((got - want).norm() < 1e-12, "t {t}: {got} vs {want}");
            }
        }
        // The same heading again (no newer ATTITUDE): the last yaw rate goes on.
        let got = p.predict(0.18, &pose(r * 0.176), 0.176, 0.2, &Vec3::zeros());
        assert!((got - pose(r * 0.38)).norm() < 1e-12, "{got}");
    }

    #[test]
    fn a_heading_is_reused_only_if_the_last_stepped_pose_had_it() {
        let mut p = predictor();
        assert!(!p.heading_reused(Some(100)));
        p.set_heading_ms(Some(100));
        assert!(p.heading_reused(Some(100)));
        assert!(!p.heading_reused(Some(120)) && !p.heading_reused(None));
        p.reset();
        assert!(!p.heading_reused(Some(100)));
    }
}
