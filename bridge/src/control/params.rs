//! Gains and settings of the per-boat controller, with the paper's numbers (Section 5) and the
//! additions the spec makes (`L1`, `Mbar = M`, the RBF layer's scales and normalisation).

use super::controller::ControlError;
use super::{Mat3, Vec3};
use std::f64::consts::PI;

/// Largest number of RBF nodes: the weight matrix is a fixed-size `MAX_NODES x 3` (the
/// paper's 9; fewer nodes leave rows at zero).
pub const MAX_NODES: usize = 9;

/// Gains of the observer (Eqs. 22-24), the network weight law and the control law (47, 48, 51).
/// Vector gains are diagonal matrices (one entry per axis surge/sway/yaw or x/y/psi).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gains {
    /// Observer position gain K_o1 (1/s).
    pub k_o1: Vec3,
    /// Observer velocity gain K_o2 (N/m, N/m, N m/rad).
    pub k_o2: Vec3,
    /// Network learning rate gamma.
    pub gamma: f64,
    /// Network leakage (sigma-modification) k_w (1/s).
    pub k_w: f64,
    /// Kinematic gain K1 (1/s).
    pub k1: Vec3,
    /// Dynamic gain K2 (N s/m, N s/m, N m s/rad).
    pub k2: Vec3,
    /// Differentiator time constant iota (s): SOLTD speed r = 1/iota, NADSC filter constant.
    pub iota_s: f64,
    /// Barrier bounds k_b (m, m, rad): the law holds only while |z1_l| < k_b_l.
    pub k_b: Vec3,
    /// ADS damping L1 (1/s), added by the spec (the paper does not give it).
    pub l1: Vec3,
}

impl Gains {
    /// The paper's gains: K_o1 = K_o2 = 30, gamma = 1000, k_w = 0.2, K1 = 0.6, K2 = 1.1,
    /// iota = 0.001 s, k_b = [0.6, 0.6, 0.2]; and the spec's L1 = 2.
    pub fn paper() -> Self {
        Self {
            k_o1: Vec3::repeat(30.0),
            k_o2: Vec3::repeat(30.0),
            gamma: 1000.0,
            k_w: 0.2,
            k1: Vec3::repeat(0.6),
            k2: Vec3::repeat(1.1),
            iota_s: 0.001,
            k_b: Vec3::new(0.6, 0.6, 0.2),
            l1: Vec3::repeat(2.0),
        }
    }
}

/// The RBF layer (Eq. 9) on the input of Eq. 21.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RbfParams {
    /// Number of Gaussian nodes l (1..=9).
    pub nodes: usize,
    /// First centre s_1 (scaled units): centres are `s_j [1, ..., 1]`.
    pub centre_min: f64,
    /// Last centre s_l.
    pub centre_max: f64,
    /// Gaussian width d: `h_j = exp(-|zeta - c_j|^2 / d^2)`.
    pub width: f64,
    /// Delay t_d (s) of the delayed pose samples eta(t - t_d), eta(t - 2 t_d).
    pub delay_s: f64,
    /// Scales of the pose channels [m, m, rad]: zeta's eta blocks are eta / eta_scale.
    pub eta_scale: Vec3,
    /// Whether the layer is normalised to sum to one (the spec requires it).
    pub normalised: bool,
}

impl Default for RbfParams {
    /// 9 nodes on [-1, 2], width 2, t_d = 0.1 s, scales [10 m, 10 m, pi rad], normalised.
    fn default() -> Self {
        Self {
            nodes: 9,
            centre_min: -1.0,
            centre_max: 2.0,
            width: 2.0,
            delay_s: 0.1,
            eta_scale: Vec3::new(10.0, 10.0, PI),
            normalised: true,
        }
    }
}

/// Which dynamic law.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Law {
    /// The paper's law: SOLTD (48), ADS (44), dynamic law (51).
    Proposed,
    /// The comparison law of Eq. 70: first-order filter, no ADS.
    Nadsc,
}

impl Law {
    /// `"proposed"` or `"nadsc"`.
    pub fn as_str(&self) -> &'static str {
        match self {
            Law::Proposed => "proposed",
            Law::Nadsc => "nadsc",
        }
    }
}

/// Everything one boat's controller needs besides its graph row and offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ControllerParams {
    /// Gains.
    pub gains: Gains,
    /// RBF layer.
    pub rbf: RbfParams,
    /// Which law.
    pub law: Law,
    /// Nominal inertia Mbar (kg, kg m, kg m^2) of `Mbar nu_dot = tau - f`.
    pub mbar: Mat3,
    /// Actuator limits [N, N, N m]; also the scale of zeta's tau channel.
    pub tau_max: Vec3,
    /// Whether the output is clipped to `tau_max`.
    pub saturated: bool,
    /// Whether the RBF network is on (off: W_hat = 0).
    pub network: bool,
    /// Fixed integration step (s) of the internal states (RK4); 1 ms default.
    pub internal_step_s: f64,
}

impl ControllerParams {
    /// The paper's controller for a boat of nominal inertia `mbar`: paper gains, default RBF,
    /// proposed law, limits [2, 2, 1.5], saturated, network on, 1 ms internal step.
    pub fn paper(mbar: Mat3) -> Self {
        Self {
            gains: Gains::paper(),
            rbf: RbfParams::default(),
            law: Law::Proposed,
            mbar,
            tau_max: Vec3::new(2.0, 2.0, 1.5),
            saturated: true,
            network: true,
            internal_step_s: 0.001,
        }
    }

    /// Check every number.
    ///
    /// # Errors
    /// [`ControlError::BadParams`] naming the first key that breaks its rule.
    pub fn validate(&self) -> Result<(), ControlError> {
        let g = &self.gains;
        let pos_vec = |v: &Vec3| v.iter().all(|x| x.is_finite() && *x > 0.0);
        let bad =
            |key: &'static str, rule: &'static str| Err(ControlError::BadParams { key, rule });
        if !pos_vec(&g.k_o1) {
            return bad("k_o1", "finite and > 0 on every axis");
        }
        if !pos_vec(&g.k_o2) {
            return bad("k_o2", "finite and > 0 on every axis");
        }
        if !(g.gamma.is_finite() && g.gamma >= 0.0) {
            return bad("gamma", "finite and >= 0");
        }
        if !(g.k_w.is_finite() && g.k_w >= 0.0) {
            return bad("k_w", "finite and >= 0");
        }
        if !pos_vec(&g.k1) {
            return bad("k1", "finite and > 0 on every axis");
        }
        if !pos_vec(&g.k2) {
            return bad("k2", "finite and > 0 on every axis");
        }
        if !(g.iota_s.is_finite() && g.iota_s > 0.0) {
            return bad("iota_s", "finite and > 0");
        }
        if !pos_vec(&g.k_b) {
            return bad("k_b", "finite and > 0 on every axis");
        }
        if !g.l1.iter().all(|x| x.is_finite() && *x >= 0.0) {
            return bad("l1", "finite and >= 0 on every axis");
        }
        let r = &self.rbf;
        if r.nodes == 0 || r.nodes > MAX_NODES {
            return bad("rbf.nodes", "between 1 and 9");
        }
        if !(r.centre_min.is_finite() && r.centre_max.is_finite() && r.centre_min <= r.centre_max) {
            return bad("rbf.centre_min", "finite and <= rbf.centre_max");
        }
        if !(r.width.is_finite() && r.width > 0.0) {
            return bad("rbf.width", "finite and > 0");
        }
        if !(r.delay_s.is_finite() && (0.0..=10.0).contains(&r.delay_s)) {
            return bad("rbf.delay_s", "finite, between 0 and 10 s");
        }
        if !pos_vec(&r.eta_scale) {
            return bad("rbf.eta_scale", "finite and > 0 on every axis");
        }
        if !self.mbar.iter().all(|x| x.is_finite()) || self.mbar.try_inverse().is_none() {
            return bad("mbar", "finite and invertible");
        }
        if !pos_vec(&self.tau_max) {
            return bad("tau_max", "finite and > 0 on every axis");
        }
        if !(self.internal_step_s.is_finite()
            && self.internal_step_s >= 1e-5
            && self.internal_step_s <= 0.1)
        {
            return bad("internal_step_s", "between 1e-5 and 0.1 s");
        }
        // The ring buffer of past poses holds 2 t_d / step samples: keep it bounded.
        if r.delay_s / self.internal_step_s > 100_000.0 {
            return bad("rbf.delay_s", "at most 1e5 internal steps");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_params_validate() {
        let p = ControllerParams::paper(Mat3::from_diagonal(&Vec3::new(25.8, 33.8, 2.76)));
        assert_eq!(p.validate(), Ok(()));
        assert_eq!(Law::Nadsc.as_str(), "nadsc");
        let mut bad = p;
        bad.gains.iota_s = 0.0;
        assert_eq!(
            bad.validate(),
            Err(ControlError::BadParams {
                key: "iota_s",
                rule: "finite and > 0"
            })
        );
        let mut bad = p;
        bad.mbar = Mat3::zeros();
        assert!(matches!(
            bad.validate(),
            Err(ControlError::BadParams { key: "mbar", .. })
        ));
    }
}
