//! Cybership II 3-DOF surface-vessel model (Skjetne et al.; the paper's Eq. 12, with the
//! Coriolis term it leaves out made switchable).
//!
//! `M nu_dot + C(nu) nu + D(nu) nu = tau + R(psi)^T b`, `eta_dot = R(psi) nu`, with `b` a
//! first-order Markov disturbance in the earth frame and `tau` clipped per axis to the
//! actuator limits. Frames: earth x north, y east, heading psi clockwise from north (NED);
//! body u surge, v sway (starboard), r yaw rate (`docs/frames-and-units.md`).
//!
//! Integration is fixed-step RK4 with the force and the disturbance held over the step.

use nalgebra::{Matrix3, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Rotation from body to earth frame: `eta_dot = R(psi) nu`.
pub fn rotation(heading_rad: f64) -> Matrix3<f64> {
    let (s, c) = heading_rad.sin_cos();
    Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// Hydrodynamic damping coefficients: `d = lin + q1 |x| + ...` as the spec writes them.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Damping {
    /// d11 = `d11[0] + d11[1] |u| + d11[2] u^2`.
    pub d11: [f64; 3],
    /// d22 = `d22[0] + d22[1] |v| + d22[2] |r|`.
    pub d22: [f64; 3],
    /// d23 = `d23[0] + d23[1] |v| + d23[2] |r|`.
    pub d23: [f64; 3],
    /// d32 = `d32[0] + d32[1] |v| + d32[2] |r|`.
    pub d32: [f64; 3],
    /// d33 = `d33[0] + d33[1] |v| + d33[2] |r|`.
    pub d33: [f64; 3],
}

impl Default for Damping {
    fn default() -> Self {
        Self {
            d11: [0.7225, 1.3274, 5.8664],
            d22: [0.8612, 36.2823, 0.805],
            d23: [-0.1079, 0.845, 3.45],
            d32: [-0.1052, -5.0437, -0.13],
            d33: [1.9, -0.08, 0.75],
        }
    }
}

/// First-order Markov disturbance `b_dot = -b / T_b + E_b w` (earth frame, per axis).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Disturbance {
    /// Time constant T_b (s).
    pub time_constant_s: f64,
    /// Gain E_b on the white noise.
    pub gain: f64,
    /// Power of the white noise w per axis.
    pub noise_power: f64,
    /// Seed of the noise generator: the same seed gives the same disturbance.
    pub seed: u64,
}

impl Default for Disturbance {
    /// The paper's values: negligible (about 1e-4 N).
    fn default() -> Self {
        Self {
            time_constant_s: 1000.0,
            gain: 1e-5,
            noise_power: 0.1,
            seed: 1,
        }
    }
}

impl Disturbance {
    /// The spec's "strong" case, E_b = 0.05 (about 0.3 N).
    pub fn strong() -> Self {
        Self {
            gain: 0.05,
            ..Self::default()
        }
    }
}

/// Everything that describes one vessel. Defaults are Cybership II as the spec gives it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VesselParams {
    /// Surge mass m11 (kg).
    pub m11_kg: f64,
    /// Sway mass m22 (kg).
    pub m22_kg: f64,
    /// Sway-yaw coupling m23 = m32 (kg m).
    pub m23_kg_m: f64,
    /// Yaw inertia m33 (kg m^2).
    pub m33_kg_m2: f64,
    /// Damping coefficients.
    pub damping: Damping,
    /// Whether the Coriolis and centripetal term C(nu) nu is on (the paper scenario: off).
    pub coriolis: bool,
    /// Actuator limits [surge N, sway N, yaw N m]; `tau` is clipped to +-these.
    pub tau_max: [f64; 3],
    /// Whether the actuator limits apply at all.
    pub saturated: bool,
    /// Disturbance process.
    pub disturbance: Disturbance,
}

impl Default for VesselParams {
    fn default() -> Self {
        Self {
            m11_kg: 25.8,
            m22_kg: 33.8,
            m23_kg_m: 1.0948,
            m33_kg_m2: 2.76,
            damping: Damping::default(),
            coriolis: true,
            tau_max: [2.0, 2.0, 1.5],
            saturated: true,
            disturbance: Disturbance::default(),
        }
    }
}

impl VesselParams {
    /// The paper scenario's vessel: Coriolis off, paper disturbance.
    pub fn paper() -> Self {
        Self {
            coriolis: false,
            ..Self::default()
        }
    }

    /// Inertia matrix M.
    pub fn mass_matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.m11_kg,
            0.0,
            0.0, //
            0.0,
            self.m22_kg,
            self.m23_kg_m, //
            0.0,
            self.m23_kg_m,
            self.m33_kg_m2,
        )
    }

    /// Damping matrix D(nu).
    pub fn damping_matrix(&self, nu: &Vector3<f64>) -> Matrix3<f64> {
        let d = &self.damping;
        let (u, v, r) = (nu.x.abs(), nu.y.abs(), nu.z.abs());
        let lin = |c: &[f64; 3]| c[0] + c[1] * v + c[2] * r;
        Matrix3::new(
            d.d11[0] + d.d11[1] * u + d.d11[2] * u * u,
            0.0,
            0.0,
            0.0,
            lin(&d.d22),
            lin(&d.d23),
            0.0,
            lin(&d.d32),
            lin(&d.d33),
        )
    }

    /// Coriolis and centripetal force C(nu) nu (zero when switched off).
    pub fn coriolis_force(&self, nu: &Vector3<f64>) -> Vector3<f64> {
        if !self.coriolis {
            return Vector3::zeros();
        }
        let (u, v, r) = (nu.x, nu.y, nu.z);
        let a = self.m22_kg * v + self.m23_kg_m * r;
        Vector3::new(-a * r, self.m11_kg * u * r, a * u - self.m11_kg * u * v)
    }

    /// The actuator limits as a vector.
    pub fn tau_max(&self) -> Vector3<f64> {
        Vector3::from(self.tau_max)
    }

    /// Clip a commanded force to the actuator limits (identity when unsaturated).
    #[inline]
    pub fn saturate(&self, tau_body_n: &Vector3<f64>) -> Vector3<f64> {
        if !self.saturated {
            return *tau_body_n;
        }
        let m = self.tau_max();
        Vector3::new(
            tau_body_n.x.clamp(-m.x, m.x),
            tau_body_n.y.clamp(-m.y, m.y),
            tau_body_n.z.clamp(-m.z, m.z),
        )
    }
}

/// The vessel's state: pose in the earth frame and velocity in the body frame.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct VesselState {
    /// `eta = [x_north_m, y_east_m, heading_rad]`; heading is integrated continuously.
    pub eta: Vector3<f64>,
    /// `nu = [u_mps, v_mps, r_radps]`.
    pub nu: Vector3<f64>,
}

/// One simulated vessel: parameters, state, disturbance and its noise source.
#[derive(Debug, Clone)]
pub struct Vessel {
    params: VesselParams,
    mass_inv: Matrix3<f64>,
    state: VesselState,
    /// `(sin, cos)` of `state.eta.z`, worked out once whenever the heading changes (the next
    /// step and the lumped force both start from it).
    heading_sc: (f64, f64),
    /// Earth-frame disturbance force b (N, N, N m).
    disturbance_n: Vector3<f64>,
    /// Last applied (saturated) force.
    tau_applied: Vector3<f64>,
    rng: ChaCha8Rng,
    time_s: f64,
    /// The step the disturbance factors below were computed for (NaN: none yet).
    disturbance_dt_s: f64,
    /// `1 - dt / T_b` for `disturbance_dt_s`.
    disturbance_decay: f64,
    /// `E_b sqrt(q dt)` for `disturbance_dt_s`.
    disturbance_sigma: f64,
}

impl Vessel {
    /// A vessel at `state`, disturbance at zero, time zero.
    ///
    /// # Panics
    /// If the mass matrix is singular (a vessel description no real boat has).
    pub fn new(params: VesselParams, state: VesselState) -> Self {
        let mass_inv = params
            .mass_matrix()
            .try_inverse()
            .expect("vessel mass matrix must be invertible");
        Self {
            params,
            mass_inv,
            state,
            heading_sc: state.eta.z.sin_cos(),
            disturbance_n: Vector3::zeros(),
            tau_applied: Vector3::zeros(),
            rng: ChaCha8Rng::seed_from_u64(params.disturbance.seed),
            time_s: 0.0,
            disturbance_dt_s: f64::NAN,
            disturbance_decay: 1.0,
            disturbance_sigma: 0.0,
        }
    }

    /// Parameters.
    pub fn params(&self) -> &VesselParams {
        &self.params
    }

    /// Current state.
    pub fn state(&self) -> &VesselState {
        &self.state
    }

    /// `state().eta.z.sin_cos()`, as the vessel keeps it (worked out once per heading).
    pub fn heading_sin_cos(&self) -> (f64, f64) {
        self.heading_sc
    }

    /// Time since start (s).
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// Earth-frame disturbance force now.
    pub fn disturbance_n(&self) -> Vector3<f64> {
        self.disturbance_n
    }

    /// Force applied over the last step (after saturation).
    pub fn tau_applied(&self) -> Vector3<f64> {
        self.tau_applied
    }

    /// Change the actuator limits [surge N, sway N, yaw N m] (a parameter set at run time).
    pub fn set_tau_max(&mut self, tau_max: [f64; 3]) {
        self.params.tau_max = tau_max;
    }

    /// Move the vessel (a reset or a teleport); velocity and disturbance kept.
    pub fn set_state(&mut self, state: VesselState) {
        self.state = state;
        self.heading_sc = state.eta.z.sin_cos();
    }

    /// The lumped function `f` of the controller's model `Mbar nu_dot = tau - f`, for the true
    /// mass (`Mbar = M`): `f = C(nu) nu + D(nu) nu - R^T b`. Used to judge the observer.
    pub fn lumped_force(&self) -> Vector3<f64> {
        let nu = self.state.nu;
        self.params.coriolis_force(&nu) + self.params.damping_matrix(&nu) * nu
            - rotation(self.state.eta.z).transpose() * self.disturbance_n
    }

    /// The lumped function for a nominal inertia `mbar`: `f = tau - Mbar nu_dot` evaluated with
    /// the true dynamics at the current state and the last applied force.
    ///
    /// `nu_dot` is the first stage of [`Vessel::step`] with the last applied force: the same
    /// sums as `M^-1 (tau + R^T b - C(nu) nu - D(nu) nu)` with full matrices (the skipped
    /// structural zeros only add exact zeros), from the heading's cached `(sin, cos)`.
    #[inline(always)]
    pub fn lumped_force_for(&self, mbar: &Matrix3<f64>) -> Vector3<f64> {
        let s = &self.state;
        let tau = [self.tau_applied.x, self.tau_applied.y, self.tau_applied.z];
        let b = [
            self.disturbance_n.x,
            self.disturbance_n.y,
            self.disturbance_n.z,
        ];
        let (_, nu_dot) = self.stage(&[s.nu.x, s.nu.y, s.nu.z], self.heading_sc, &tau, Some(&b));
        self.tau_applied - mbar * Vector3::from(nu_dot)
    }

    /// `(eta_dot, nu_dot)` of one RK4 stage: `R nu` and
    /// `M^-1 (tau + R^T b - C(nu) nu - D(nu) nu)`, on scalars. The structural zeros of R, M^-1
    /// and D(nu) are skipped (they only add exact zeros), D(nu) is applied to nu without
    /// building the matrix, and the heading enters through its `(sin, cos)`, worked out once
    /// per stage by the caller.
    #[inline(always)]
    fn stage(
        &self,
        nu: &[f64; 3],
        (sin_psi, cos_psi): (f64, f64),
        tau: &[f64; 3],
        b: Option<&[f64; 3]>,
    ) -> ([f64; 3], [f64; 3]) {
        let p = &self.params;
        let d = &p.damping;
        let [u, v, r] = *nu;
        let eta_dot = [cos_psi * u - sin_psi * v, sin_psi * u + cos_psi * v, r];
        let mut rhs = *tau;
        if let Some(b) = b {
            // R^T b: the earth-frame disturbance seen in the body frame.
            rhs[0] += cos_psi * b[0] + sin_psi * b[1];
            rhs[1] += -sin_psi * b[0] + cos_psi * b[1];
            rhs[2] += b[2];
        }
        if p.coriolis {
            let a = p.m22_kg * v + p.m23_kg_m * r;
            rhs[0] -= -a * r;
            rhs[1] -= p.m11_kg * u * r;
            rhs[2] -= a * u - p.m11_kg * u * v;
        }
        let (ua, va, ra) = (u.abs(), v.abs(), r.abs());
        let lin = |c: &[f64; 3]| c[0] + c[1] * va + c[2] * ra;
        let d11 = d.d11[0] + d.d11[1] * ua + d.d11[2] * ua * ua;
        rhs[0] -= d11 * u;
        rhs[1] -= lin(&d.d22) * v + lin(&d.d23) * r;
        rhs[2] -= lin(&d.d32) * v + lin(&d.d33) * r;
        // M is block-diagonal (surge apart from sway-yaw), so M^-1 has the same zeros.
        let mi = &self.mass_inv;
        let nu_dot = [
            mi[(0, 0)] * rhs[0],
            mi[(1, 1)] * rhs[1] + mi[(1, 2)] * rhs[2],
            mi[(2, 1)] * rhs[1] + mi[(2, 2)] * rhs[2],
        ];
        (eta_dot, nu_dot)
    }

    /// Advance by `dt_s` with the commanded force `tau_cmd` (body frame), saturated per axis,
    /// held over the step; the disturbance is advanced once per step (Euler-Maruyama).
    /// Returns the applied force.
    pub fn step(&mut self, tau_cmd: &Vector3<f64>, dt_s: f64) -> Vector3<f64> {
        self.step_inline(tau_cmd, dt_s)
    }

    /// [`Vessel::step`] forced inline, for a caller's loop compiled for a wider instruction
    /// set (the bridge's in-process scenario). Same operations, same results.
    #[inline(always)]
    pub fn step_inline(&mut self, tau_cmd: &Vector3<f64>, dt_s: f64) -> Vector3<f64> {
        let tau_v = self.params.saturate(tau_cmd);
        let tau = [tau_v.x, tau_v.y, tau_v.z];
        let b_arr = [
            self.disturbance_n.x,
            self.disturbance_n.y,
            self.disturbance_n.z,
        ];
        // b is held over the step: when it is exactly zero R^T b adds nothing.
        let b = (b_arr != [0.0; 3]).then_some(&b_arr);
        let eta0 = [self.state.eta.x, self.state.eta.y, self.state.eta.z];
        let nu0 = [self.state.nu.x, self.state.nu.y, self.state.nu.z];
        let half = dt_s / 2.0;
        let add = |a: &[f64; 3], k: &[f64; 3], h: f64| {
            [a[0] + k[0] * h, a[1] + k[1] * h, a[2] + k[2] * h]
        };
        // One sin_cos per step (of the new heading, at the end): a stage's heading is
        // psi0 + h r (eta_dot's last entry is r), whose sine and cosine follow from psi0's by
        // the angle-addition formulas.
        let sc0 = self.heading_sc;
        let (e1, n1) = self.stage(&nu0, sc0, &tau, b);
        let (e2, n2) = self.stage(
            &add(&nu0, &n1, half),
            sin_cos_offset(sc0, e1[2] * half),
            &tau,
            b,
        );
        let (e3, n3) = self.stage(
            &add(&nu0, &n2, half),
            sin_cos_offset(sc0, e2[2] * half),
            &tau,
            b,
        );
        let (e4, n4) = self.stage(
            &add(&nu0, &n3, dt_s),
            sin_cos_offset(sc0, e3[2] * dt_s),
            &tau,
            b,
        );
        let sixth = dt_s / 6.0;
        let comb = |x0: &[f64; 3], k1: &[f64; 3], k2: &[f64; 3], k3: &[f64; 3], k4: &[f64; 3]| {
            Vector3::from_fn(|i, _| x0[i] + (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]) * sixth)
        };
        self.state = VesselState {
            eta: comb(&eta0, &e1, &e2, &e3, &e4),
            nu: comb(&nu0, &n1, &n2, &n3, &n4),
        };
        self.heading_sc = self.state.eta.z.sin_cos();
        self.advance_disturbance(dt_s);
        self.tau_applied = tau_v;
        self.time_s += dt_s;
        tau_v
    }

    #[inline(always)]
    fn advance_disturbance(&mut self, dt_s: f64) {
        let d = self.params.disturbance;
        // The decay and the noise scale depend only on dt: work them out when dt changes
        // (same expressions, so the same bits as computing them every step).
        if dt_s.to_bits() != self.disturbance_dt_s.to_bits() {
            self.disturbance_dt_s = dt_s;
            self.disturbance_decay = 1.0 - dt_s / d.time_constant_s;
            self.disturbance_sigma = d.gain * (d.noise_power * dt_s).sqrt();
        }
        if d.gain == 0.0 {
            self.disturbance_n *= self.disturbance_decay;
            return;
        }
        let sigma = self.disturbance_sigma;
        let w: [f64; 3] = [
            StandardNormal.sample(&mut self.rng),
            StandardNormal.sample(&mut self.rng),
            StandardNormal.sample(&mut self.rng),
        ];
        self.disturbance_n = self.disturbance_n * self.disturbance_decay + Vector3::from(w) * sigma;
    }
}

/// `(sin, cos)` of `psi + delta` from `(sin psi, cos psi)`. RK4's stage offsets are tiny
/// (`dt r / 2`, about 1e-4 rad at 1 ms), so `sin delta` and `cos delta` come from their Taylor
/// series, whose first dropped terms (`delta^9 / 9!`, `delta^10 / 10!`) are below 1e-24 for
/// `|delta| <= 0.01`; larger offsets take the library's `sin_cos`.
#[inline(always)]
fn sin_cos_offset((sin_psi, cos_psi): (f64, f64), delta: f64) -> (f64, f64) {
    let (sd, cd) = if delta.abs() <= 0.01 {
        // Horner form with the factorials' reciprocals folded at compile time: no divisions.
        const S3: f64 = -1.0 / 6.0;
        const S5: f64 = 1.0 / 120.0;
        const S7: f64 = -1.0 / 5040.0;
        const C2: f64 = -1.0 / 2.0;
        const C4: f64 = 1.0 / 24.0;
        const C6: f64 = -1.0 / 720.0;
        const C8: f64 = 1.0 / 40320.0;
        let d2 = delta * delta;
        let sd = delta + delta * d2 * (S3 + d2 * (S5 + d2 * S7));
        let cd = 1.0 + d2 * (C2 + d2 * (C4 + d2 * (C6 + d2 * C8)));
        (sd, cd)
    } else {
        delta.sin_cos()
    };
    (sin_psi * cd + cos_psi * sd, cos_psi * cd - sin_psi * sd)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn rotation_maps_surge_to_north_at_zero_heading_and_east_at_ninety() {
        let nu = Vector3::new(1.0, 0.0, 0.0);
        assert!((rotation(0.0) * nu - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        let east = rotation(std::f64::consts::FRAC_PI_2) * nu;
        assert!((east - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
        // starboard sway at heading 0 points east
        let sway = rotation(0.0) * Vector3::new(0.0, 1.0, 0.0);
        assert!((sway - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn damping_matches_hand_values() {
        let p = VesselParams::default();
        let d = p.damping_matrix(&Vector3::new(0.5, -0.2, 0.1));
        assert!((d[(0, 0)] - (0.7225 + 1.3274 * 0.5 + 5.8664 * 0.25)).abs() < 1e-12);
        assert!((d[(1, 1)] - (0.8612 + 36.2823 * 0.2 + 0.805 * 0.1)).abs() < 1e-12);
        assert!((d[(1, 2)] - (-0.1079 + 0.845 * 0.2 + 3.45 * 0.1)).abs() < 1e-12);
        assert!((d[(2, 1)] - (-0.1052 - 5.0437 * 0.2 - 0.13 * 0.1)).abs() < 1e-12);
        assert!((d[(2, 2)] - (1.9 - 0.08 * 0.2 + 0.75 * 0.1)).abs() < 1e-12);
    }

    #[test]
    fn constant_surge_force_reaches_the_damping_balance() {
        // d11(u) u = tau: for tau = 2 N, 5.8664 u^3 + 1.3274 u^2 + 0.7225 u = 2 -> u ~ 0.5 m/s.
        // No disturbance: with it the boat drifts a few cm sideways over 100 m.
        let p = VesselParams {
            disturbance: Disturbance {
                gain: 0.0,
                ..Disturbance::default()
            },
            ..VesselParams::paper()
        };
        let mut v = Vessel::new(p, VesselState::default());
        for _ in 0..200_000 {
            v.step(&Vector3::new(2.0, 0.0, 0.0), 1e-3);
        }
        let u = v.state().nu.x;
        let d = p.damping_matrix(&v.state().nu)[(0, 0)];
        assert!((d * u - 2.0).abs() < 1e-3, "u = {u}, d11 u = {}", d * u);
        assert!(v.state().eta.x > 50.0);
        assert!(v.state().eta.y.abs() < 1e-3);
    }

    #[test]
    fn same_seed_same_disturbance() {
        let p = VesselParams {
            disturbance: Disturbance::strong(),
            ..VesselParams::paper()
        };
        let mut a = Vessel::new(p, VesselState::default());
        let mut b = Vessel::new(p, VesselState::default());
        for _ in 0..1000 {
            a.step(&Vector3::zeros(), 1e-3);
            b.step(&Vector3::zeros(), 1e-3);
        }
        assert_eq!(a.disturbance_n(), b.disturbance_n());
        assert!(a.disturbance_n().norm() > 0.0);
    }

    #[test]
    fn lumped_force_for_true_mass_is_damping_minus_disturbance() {
        let p = VesselParams {
            disturbance: Disturbance::strong(),
            ..VesselParams::default()
        };
        let mut v = Vessel::new(
            p,
            VesselState {
                eta: Vector3::new(0.0, 0.0, 0.3),
                nu: Vector3::new(0.3, 0.1, 0.05),
            },
        );
        v.step(&Vector3::new(1.0, 0.5, 0.2), 1e-3);
        let a = v.lumped_force();
        let b = v.lumped_force_for(&p.mass_matrix());
        assert!((a - b).norm() < 1e-9, "{a} vs {b}");
    }

    /// The heading's `(sin, cos)` is cached: after `set_state` (a teleport to another heading)
    /// the lumped force and the next step are those of a vessel started there.
    #[test]
    fn set_state_renews_the_cached_heading() {
        let p = VesselParams::default();
        let at = VesselState {
            eta: Vector3::new(1.0, -2.0, 2.5),
            nu: Vector3::new(0.2, -0.1, 0.3),
        };
        let mut moved = Vessel::new(p, VesselState::default());
        moved.set_state(at);
        let mut fresh = Vessel::new(p, at);
        let m = p.mass_matrix();
        assert_eq!(moved.lumped_force_for(&m), fresh.lumped_force_for(&m));
        let tau = Vector3::new(1.0, 0.5, 0.2);
        assert_eq!(moved.step(&tau, 1e-3), fresh.step(&tau, 1e-3));
        assert_eq!(moved.state(), fresh.state());
        assert_eq!(moved.lumped_force_for(&m), fresh.lumped_force_for(&m));
        let r = moved.state().eta.z.sin_cos();
        assert_eq!(moved.heading_sc, r);
    }

    /// The step as first written (matrices, two `rotation` calls per stage), kept to check
    /// the scalar `Vessel::step` against.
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
                mass_inv: p.mass_matrix().try_inverse().unwrap(),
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

        fn step(&mut self, tau_cmd: &Vector3<f64>, dt_s: f64) {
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
                return;
            }
            let sigma = d.gain * (d.noise_power * dt_s).sqrt();
            let w: [f64; 3] = [
                StandardNormal.sample(&mut self.rng),
                StandardNormal.sample(&mut self.rng),
                StandardNormal.sample(&mut self.rng),
            ];
            self.disturbance_n =
                self.disturbance_n * (1.0 - dt_s / d.time_constant_s) + Vector3::from(w) * sigma;
        }
    }

    /// Steps both implementations side by side with a force that sweeps through saturation
    /// and turns the boat both ways; returns the largest |difference| in eta, nu and b.
    fn max_difference_from_reference(p: VesselParams, dt_s: f64, steps: usize) -> f64 {
        let start = VesselState {
            eta: Vector3::new(3.0, -2.0, 2.5),
            nu: Vector3::new(0.4, -0.1, 0.3),
        };
        let mut fast = Vessel::new(p, start);
        let mut slow = ReferenceVessel::new(p, start);
        let mut worst = 0.0_f64;
        for i in 0..steps {
            let t = i as f64 * dt_s;
            let tau = Vector3::new(
                2.5 * (0.7 * t).sin(),
                1.0 * (1.3 * t).cos(),
                2.0 * (0.4 * t).sin(),
            );
            fast.step(&tau, dt_s);
            slow.step(&tau, dt_s);
            let d = (fast.state().eta - slow.state.eta)
                .abs()
                .max()
                .max((fast.state().nu - slow.state.nu).abs().max())
                .max((fast.disturbance_n() - slow.disturbance_n).abs().max());
            worst = worst.max(d);
        }
        worst
    }

    fn without_disturbance(p: VesselParams) -> VesselParams {
        VesselParams {
            disturbance: Disturbance {
                gain: 0.0,
                ..Disturbance::default()
            },
            ..p
        }
    }

    #[test]
    fn step_matches_reference_without_disturbance_coriolis_on_and_off() {
        for coriolis in [true, false] {
            let p = without_disturbance(VesselParams {
                coriolis,
                ..VesselParams::default()
            });
            let d = max_difference_from_reference(p, 1e-3, 5000);
            assert!(d < 1e-12, "coriolis {coriolis}: max |diff| {d:e}");
        }
    }

    #[test]
    fn step_matches_reference_with_large_steps_and_fast_turns() {
        // dt 50 ms and |r| up to ~1 rad/s put stage offsets above 0.01 rad: the sin_cos path.
        let p = without_disturbance(VesselParams {
            saturated: false,
            ..VesselParams::default()
        });
        let d = max_difference_from_reference(p, 0.05, 4000);
        assert!(d < 1e-12, "max |diff| {d:e}");
    }

    #[test]
    fn step_matches_reference_with_the_strong_disturbance() {
        // Same seed, same generator: the two draw the same noise, so only rounding differs.
        let p = VesselParams {
            disturbance: Disturbance::strong(),
            ..VesselParams::default()
        };
        let d = max_difference_from_reference(p, 1e-3, 5000);
        assert!(d < 1e-12, "max |diff| {d:e}");
    }

    proptest! {
        #[test]
        fn saturation_never_exceeds_its_limit(x in -1e6f64..1e6, y in -1e6f64..1e6, z in -1e6f64..1e6) {
            let p = VesselParams::default();
            let t = p.saturate(&Vector3::new(x, y, z));
            prop_assert!(t.x.abs() <= 2.0 && t.y.abs() <= 2.0 && t.z.abs() <= 1.5);
        }
    }
}
