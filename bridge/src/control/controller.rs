//! One boat's controller: the NASO observer with its RBF network (Eqs. 22-24), the barrier
//! errors (Eq. 45), the kinematic law (Eq. 47), the tracking differentiator SOLTD (Eq. 48), the
//! auxiliary dynamic system ADS (Eq. 44) and the dynamic law (Eq. 51); or the comparison law
//! NADSC (Eq. 70). All as restored in `shared/spec/control-law.md`.
//!
//! Internal states (observer, weights, differentiator, ADS) have fast poles (r = 1/iota =
//! 1000 1/s) and are integrated with RK4 on their own fixed step (`internal_step_s`, 1 ms),
//! sub-stepping when the measurement period `dt_s` is longer (telemetry at 10-50 Hz, the force
//! held over each period). Order inside [`Controller::step`] at a measurement time t_k:
//!
//! 1. check the inputs; compute z1 (Eq. 45) and alpha_k (Eq. 47) from the new measurement and
//!    the neighbours' estimates, and check the barrier set;
//! 2. integrate the internal states over `[t_{k-1}, t_k]`, the interval that ends now. The
//!    sampled inputs (own pose, neighbours' poses and earth-frame velocities, reference) are
//!    interpolated linearly between the two calls; each sub-step holds its end point's
//!    measurement (observer) and alpha (Eq. 47 recomputed there, so the SOLTD sees a
//!    continuous input and no steps), and its start point's h(zeta) and command tau_c, so the
//!    ADS input `tau - tau_c` sees the held force against the command the law gives at that
//!    instant. With `dt_s` equal to the internal step this is the plain discretisation
//!    (new measurement held, ADS input of step k-1);
//! 3. evaluate h(zeta) at t_k (with tau(t - dt) the force applied over the last interval) and
//!    the dynamic law: tau_c, then tau = sat(tau_c). NADSC's `nu_r_dot` is the filter's mean
//!    rate over the interval just integrated.
//!
//! Nothing here allocates after [`Controller::new`].

use super::graph::BoatLinks;
use super::math::{advance_pose, pose_diff, saturate, wrap_angle, Rot, SparseMat3};
use super::params::{ControllerParams, Law, MAX_NODES};
use super::rbf::{HVec, PoseHistory, RbfLayer};
use super::reference::Reference;
use super::Vec3;
use nalgebra::SMatrix;

/// Network weights W_hat: one column per axis (surge, sway, yaw), one row per node.
type WMat = SMatrix<f64, MAX_NODES, 3>;

/// Longest measurement period one step integrates over (s); a longer gap is a link loss.
pub const MAX_DT_S: f64 = 10.0;

/// What a neighbour j tells boat i.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Neighbour {
    /// Its measured pose eta_j [m, m, rad] (earth NED).
    pub eta: Vec3,
    /// Its observer's velocity estimate nu_hat_j [m/s, m/s, rad/s] (its body frame).
    pub nu_hat: Vec3,
    /// Its offset mu_j [m, m, rad].
    pub mu: Vec3,
    /// a_ij used in Eqs. 45 and 47 (normally the graph's weight, 1).
    pub weight: f64,
}

/// Heading rotations a caller already has for one step, handed to
/// [`Controller::step_into`] so that it takes no `sin_cos` of its own for them: `own` is
/// `Rot::new(eta_meas.z)` and `neighbours[k]` is `Rot::new(neighbours[k].eta.z)`, of exactly
/// those angles (so the results keep their bits). The in-process scenario's plants keep their
/// heading's sine and cosine, and each boat's rotation is shared by every boat that hears it.
#[derive(Debug, Clone, Copy)]
pub struct KnownRots<'a> {
    /// `Rot::new(eta_meas.z)`.
    pub own: Rot,
    /// `Rot::new(neighbours[k].eta.z)`, one per neighbour, in the links' order.
    pub neighbours: &'a [Rot],
}

impl Neighbour {
    /// The neighbour as it is predicted `dt_s` later (negative: earlier), holding its body
    /// velocity estimate ([`advance_pose`]: the exact arc of Eq. 1). Used when its sample is
    /// not of the same instant as the boat's own (docs/control-law.md, "Neighbours of another
    /// instant") and for stale data in distributed mode.
    #[must_use]
    pub fn advanced(&self, dt_s: f64) -> Self {
        Self {
            eta: advance_pose(&self.eta, &self.nu_hat, dt_s),
            ..*self
        }
    }
}

/// One step's result.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ControlOutput {
    /// tau_c before saturation [N, N, N m] (body frame).
    pub tau_cmd: Vec3,
    /// Saturated force: what must be applied [N, N, N m] (body frame).
    pub tau: Vec3,
    /// First error z1 (Eq. 45) [m, m, rad].
    pub z1: Vec3,
    /// max_l |z1_l| / k_b_l: below 1 inside the barrier set.
    pub blf_ratio: f64,
    /// Virtual control alpha (Eq. 47) [m/s, m/s, rad/s] (body frame).
    pub alpha: Vec3,
    /// Observer velocity estimate nu_hat [m/s, m/s, rad/s] (body frame).
    pub nu_hat: Vec3,
    /// Observer pose estimate eta_hat [m, m, rad] (heading continuous, not wrapped).
    pub eta_hat: Vec3,
    /// Network estimate of the lumped force f = W_hat^T h [N, N, N m] (body frame).
    pub f_hat: Vec3,
}

/// Why a step or a construction failed. On a step error the caller applies its safe action.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ControlError {
    /// An input (or a result) is NaN or infinite.
    #[error("non-finite {what}")]
    NonFinite {
        /// Which input.
        what: &'static str,
    },
    /// |z1_l| reached k_b_l: the barrier law is undefined there.
    #[error("barrier broken on axis {axis}: |z1| = {} >= k_b = {k_b}", .z1.abs())]
    BarrierBroken {
        /// 0-based axis (0 x, 1 y, 2 heading).
        axis: usize,
        /// The error z1_l, with its sign (the message gives |z1_l|).
        z1: f64,
        /// Its bound k_b_l.
        k_b: f64,
    },
    /// A parameter or an argument breaks its rule.
    #[error("bad parameter {key}: must be {rule}")]
    BadParams {
        /// Which parameter.
        key: &'static str,
        /// The rule it breaks.
        rule: &'static str,
    },
}

/// Internal states integrated by RK4.
#[derive(Debug, Clone, Copy, PartialEq)]
struct State {
    eta_hat: Vec3,
    nu_hat: Vec3,
    w: WMat,
    nu_r: Vec3,
    nu_rd: Vec3,
    beta: Vec3,
}

impl State {
    /// `x * 0` is 0 for a finite x and NaN otherwise: sums of those instead of 42 branches,
    /// in independent lanes (a NaN reaches the total whatever the order, so the order is free
    /// and the adds need not wait for each other).
    #[inline(always)]
    fn is_finite(&self) -> bool {
        let mut acc = [0.0f64; 3];
        for v in [
            &self.eta_hat,
            &self.nu_hat,
            &self.nu_r,
            &self.nu_rd,
            &self.beta,
        ] {
            for l in 0..3 {
                acc[l] += v[l] * 0.0;
            }
        }
        for col in self.w.column_iter() {
            for (j, x) in col.iter().enumerate() {
                acc[j % 3] += x * 0.0;
            }
        }
        acc[0] + acc[1] + acc[2] == 0.0
    }
}

/// The states the RK4 stages work on: the observer and W, which is carried as (a, q). The
/// differentiator (or NADSC's filter) and the ADS are linear, time-invariant and decoupled
/// from these with their inputs held, so their RK4 step is a fixed linear map ([`LinMaps`]).
#[derive(Debug, Clone, Copy)]
struct Stage {
    eta_hat: Vec3,
    nu_hat: Vec3,
    q: Vec3,
    a: f64,
}

impl Stage {
    /// `self = x + k h`, in place (no `Stage` returned by value per RK4 stage).
    #[inline(always)]
    fn set_axpy(&mut self, x: &Stage, k: &Stage, h: f64) {
        self.eta_hat = x.eta_hat + k.eta_hat * h;
        self.nu_hat = x.nu_hat + k.nu_hat * h;
        self.q = x.q + k.q * h;
        self.a = x.a + k.a * h;
    }
}

/// One RK4 step of `x' = A x + B u`, `u` held, is `x+ = M x + N u` with
/// `M = I + hA (I + hA/2 (I + hA/3 (I + hA/4)))` and `N = h (I + hA/2 (I + hA/3 (I + hA/4))) B`
/// (the four stages multiplied out; equal to the staged RK4 up to rounding). Used for the
/// SOLTD (Eq. 48, per axis `A = [0 1; -r^2 -2r]`, `B = [0; r^2]`), NADSC's filter
/// (`A = -1/iota`, `B = 1/iota`) and the ADS (Eq. 44, per axis `A = -l1`, `B = 1` on
/// `Mbar^-1 (tau - tau_c)`), for the sub-step `hs` they were made for.
#[derive(Debug, Clone, Copy, PartialEq)]
struct LinMaps {
    hs: f64,
    /// SOLTD (or, for NADSC, the filter in `td_m[0][0]`, `td_n[0]`).
    td_m: [[f64; 2]; 2],
    td_n: [f64; 2],
    /// ADS, per axis.
    ads_m: Vec3,
    ads_n: Vec3,
}

impl LinMaps {
    fn new(hs: f64, law: Law, r: f64, l1: &Vec3) -> Self {
        let (td_m, td_n) = match law {
            Law::Proposed => {
                let a = nalgebra::Matrix2::new(0.0, 1.0, -r * r, -2.0 * r);
                let b = nalgebra::Vector2::new(0.0, r * r);
                let (m, n) = rk4_map(&(a * hs), hs);
                let n = n * b;
                (
                    [[m[(0, 0)], m[(0, 1)]], [m[(1, 0)], m[(1, 1)]]],
                    [n[0], n[1]],
                )
            }
            Law::Nadsc => {
                let (m, n) = rk4_map_scalar(-r * hs, hs);
                ([[m, 0.0], [0.0, 1.0]], [n * r, 0.0])
            }
        };
        let mut ads_m = Vec3::zeros();
        let mut ads_n = Vec3::zeros();
        for l in 0..3 {
            let (m, n) = rk4_map_scalar(-l1[l] * hs, hs);
            ads_m[l] = m;
            ads_n[l] = n;
        }
        Self {
            hs,
            td_m,
            td_n,
            ads_m,
            ads_n,
        }
    }
}

/// `(M, N / B)` of [`LinMaps`] for `z = hA` (2 x 2).
fn rk4_map(
    z: &nalgebra::Matrix2<f64>,
    hs: f64,
) -> (nalgebra::Matrix2<f64>, nalgebra::Matrix2<f64>) {
    let i = nalgebra::Matrix2::identity();
    let s = i + z * 0.5 * (i + z * (1.0 / 3.0) * (i + z * 0.25));
    (i + z * s, s * hs)
}

/// The same for a scalar `z = hA`.
fn rk4_map_scalar(z: f64, hs: f64) -> (f64, f64) {
    let s = 1.0 + z * 0.5 * (1.0 + z * (1.0 / 3.0) * (1.0 + z * 0.25));
    (1.0 + z * s, s * hs)
}

/// Inputs held over one integration interval (constant products precomputed).
struct Held<'a> {
    eta: &'a Vec3,
    rot: &'a Rot,
    /// `Mbar^-1 tau`.
    minv_tau: Vec3,
    /// `Mbar^-1 (tau - tau_c)`, the ADS input.
    minv_ads: Vec3,
    alpha: &'a Vec3,
    h: &'a HVec,
}

/// The boat's own inputs at one instant: pose, its rotation, the reference and the weights.
struct Ends<'a> {
    eta: &'a Vec3,
    rot: &'a Rot,
    eta_d: &'a Vec3,
    eta_d_dot: &'a Vec3,
    a_i0: f64,
    d_i: f64,
}

/// One boat's controller. A fixed setup (`new`) that is then stepped.
#[derive(Debug, Clone)]
pub struct Controller {
    params: ControllerParams,
    links: BoatLinks,
    mu: Vec3,
    mbar_inv: SparseMat3,
    /// `params.mbar` (for Eq. 51 and NADSC's Eq. 70).
    mbar: SparseMat3,
    /// r = 1 / iota (SOLTD, NADSC filter).
    r: f64,
    /// The linear parts' RK4 maps for the last sub-step length (remade when it changes).
    maps: LinMaps,
    layer: RbfLayer,
    history: PoseHistory,
    /// Grid samples pushed into `history` since t = 0.
    grid_index: u64,
    /// The internal states, double-buffered: `states[cur]` is the current one; a step
    /// integrates into the other buffer and flips `cur` only if the result is finite, so the
    /// roll-back costs nothing (no 264-byte copy per step).
    states: [State; 2],
    cur: usize,
    /// Force applied over the interval that ends at the next measurement.
    tau_applied: Vec3,
    /// tau_c of the last step (the ADS input is `tau_applied - tau_c_prev`).
    tau_c_prev: Vec3,
    /// h(zeta) at the last measurement time (used on the first sub-step).
    h_prev: HVec,
    /// `W^T h_prev` for the current states: the first sub-step's `c0` (the last step's `f_hat`
    /// on the normal path, so it is not worked out twice).
    wh_prev: Vec3,
    /// The measured heading made continuous (the RBF input must not jump at +-pi).
    psi_cont: f64,
    /// The inputs of the last call (the start of the next interval), for interpolation.
    prev: Option<Sample>,
    /// Each neighbour's pose and earth-frame velocity `R(psi_j) nu_hat_j` at the last call,
    /// in the links' order (sized once).
    prev_neigh: Vec<(Vec3, Vec3)>,
    /// The same at this call (scratch, swapped with `prev_neigh` after each call).
    cur_neigh: Vec<(Vec3, Vec3)>,
    time_s: f64,
}

/// A call's own inputs, kept for the interpolation over the next interval.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Sample {
    /// Measured pose with the heading continuous.
    eta: Vec3,
    eta_d: Vec3,
    eta_d_dot: Vec3,
}

impl Controller {
    /// `links`: this boat's row of the graph; `mu`: its offset [m, m, rad]; `eta0`: its first
    /// measured pose [m, m, rad] (earth NED). Initial state: `eta_hat = eta0`, everything else 0.
    ///
    /// # Errors
    /// [`ControlError::BadParams`] if the parameters or the links are invalid,
    /// [`ControlError::NonFinite`] if `mu` or `eta0` is.
    pub fn new(
        params: ControllerParams,
        links: BoatLinks,
        mu: Vec3,
        eta0: Vec3,
    ) -> Result<Self, ControlError> {
        params.validate()?;
        if !links.leader_weight.is_finite()
            || links.leader_weight < 0.0
            || links
                .neighbours
                .iter()
                .any(|(_, w)| !w.is_finite() || *w < 0.0)
        {
            return Err(ControlError::BadParams {
                key: "links",
                rule: "weights finite and >= 0",
            });
        }
        if links.a_id() <= 0.0 {
            return Err(ControlError::BadParams {
                key: "links",
                rule: "hearing the leader or at least one boat",
            });
        }
        if !finite(&mu) {
            return Err(ControlError::NonFinite { what: "mu" });
        }
        if !finite(&eta0) {
            return Err(ControlError::NonFinite { what: "eta0" });
        }
        let mbar_inv = params.mbar.try_inverse().ok_or(ControlError::BadParams {
            key: "mbar",
            rule: "finite and invertible",
        })?;
        let layer = RbfLayer::new(&params.rbf, &params.tau_max);
        let history = PoseHistory::new(params.rbf.delay_s, params.internal_step_s, &eta0);
        let h_prev = layer.eval(&eta0, &eta0, &eta0, &Vec3::zeros());
        let n_neigh = links.neighbours.len();
        let r = 1.0 / params.gains.iota_s;
        Ok(Self {
            params,
            links,
            mu,
            mbar_inv: SparseMat3::new(mbar_inv),
            mbar: SparseMat3::new(params.mbar),
            r,
            maps: LinMaps::new(params.internal_step_s, params.law, r, &params.gains.l1),
            layer,
            history,
            grid_index: 0,
            states: [State {
                eta_hat: eta0,
                nu_hat: Vec3::zeros(),
                w: WMat::zeros(),
                nu_r: Vec3::zeros(),
                nu_rd: Vec3::zeros(),
                beta: Vec3::zeros(),
            }; 2],
            cur: 0,
            tau_applied: Vec3::zeros(),
            tau_c_prev: Vec3::zeros(),
            h_prev,
            wh_prev: Vec3::zeros(),
            psi_cont: eta0.z,
            prev: None,
            prev_neigh: vec![(Vec3::zeros(), Vec3::zeros()); n_neigh],
            cur_neigh: vec![(Vec3::zeros(), Vec3::zeros()); n_neigh],
            time_s: 0.0,
        })
    }

    /// One control step.
    ///
    /// `eta_meas`: measured pose [m, m, rad] (earth NED; heading in any branch, it is made
    /// continuous inside); `neighbours`: one per entry of `links().neighbours`, same order;
    /// `reference`: the leader's eta_d and derivatives; `dt_s`: time since the previous call
    /// (<= 10 s; 0 on the very first call, at t = 0, computes the initial output without
    /// integrating anything). Over `[t - dt_s, t]` the inputs are interpolated between this
    /// call and the last and the force set for that interval is held (module docs); the
    /// returned `tau` is meant to be held until the next call.
    ///
    /// # Errors
    /// - [`ControlError::NonFinite`] for a NaN or infinite input; nothing changes.
    /// - [`ControlError::BadParams`] for a bad `dt_s`, a wrong number of neighbours, a negative
    ///   weight or no link left; nothing changes.
    /// - [`ControlError::BarrierBroken`] if some |z1_l| >= k_b_l: the observer and the network
    ///   still advance (they do not depend on z1), the differentiator and the ADS hold, and the
    ///   applied force is taken to be zero until [`Controller::set_applied`] says otherwise.
    /// - [`ControlError::NonFinite`] `"internal state"` if the integration overflows (the
    ///   state is rolled back) or `"tau_c"` if the command does; the applied force is then taken
    ///   to be zero.
    pub fn step(
        &mut self,
        eta_meas: &Vec3,
        neighbours: &[Neighbour],
        reference: &Reference,
        dt_s: f64,
    ) -> Result<ControlOutput, ControlError> {
        let mut out = ControlOutput::default();
        self.step_into(eta_meas, None, neighbours, reference, dt_s, &mut out)
            .map(|()| out)
    }

    /// [`Controller::step`] writing its output into `out` (left as it was on an error), forced
    /// inline with everything it calls on the normal path, so that a loop compiled for a wider
    /// instruction set takes the whole step with it (the scenario's stepping,
    /// `scenario::pipeline`), and a caller that keeps its outputs saves the copy. Same
    /// operations, same results. With `known` it takes the heading rotations from the caller
    /// instead of working them out ([`KnownRots`]).
    ///
    /// # Errors
    /// As [`Controller::step`]; also [`ControlError::BadParams`] if `known` does not hold one
    /// rotation per neighbour.
    #[inline(always)]
    pub fn step_into(
        &mut self,
        eta_meas: &Vec3,
        known: Option<KnownRots<'_>>,
        neighbours: &[Neighbour],
        reference: &Reference,
        dt_s: f64,
        out: &mut ControlOutput,
    ) -> Result<(), ControlError> {
        if !finite(eta_meas) {
            return Err(ControlError::NonFinite { what: "eta_meas" });
        }
        if !dt_s.is_finite() {
            return Err(ControlError::NonFinite { what: "dt_s" });
        }
        if !(0.0..=MAX_DT_S).contains(&dt_s) {
            return Err(ControlError::BadParams {
                key: "dt_s",
                rule: ">= 0 and <= 10 s",
            });
        }
        if !all_finite([
            &reference.eta_d,
            &reference.eta_d_dot,
            &reference.eta_d_ddot,
        ]) {
            return Err(ControlError::NonFinite { what: "reference" });
        }
        if neighbours.len() != self.links.neighbours.len() {
            return Err(ControlError::BadParams {
                key: "neighbours",
                rule: "one entry per link, in the links' order",
            });
        }
        if known.is_some_and(|k| k.neighbours.len() != neighbours.len()) {
            return Err(ControlError::BadParams {
                key: "known.neighbours",
                rule: "one rotation per neighbour",
            });
        }
        let mut d_i = 0.0;
        for n in neighbours {
            if !(all_finite([&n.eta, &n.nu_hat, &n.mu]) && n.weight.is_finite()) {
                return Err(ControlError::NonFinite { what: "neighbour" });
            }
            if n.weight < 0.0 {
                return Err(ControlError::BadParams {
                    key: "neighbour.weight",
                    rule: ">= 0",
                });
            }
            d_i += n.weight;
        }
        let a_i0 = self.links.leader_weight;
        let a_id = d_i + a_i0;
        if a_id <= 0.0 {
            return Err(ControlError::BadParams {
                key: "neighbour.weight",
                rule: "leaving the leader or at least one link",
            });
        }

        // Continuous heading: the RBF input and eta_hat's heading never jump by 2 pi.
        let psi = self.psi_cont + wrap_angle(eta_meas.z - self.psi_cont);
        let eta = Vec3::new(eta_meas.x, eta_meas.y, psi);
        // psi is eta_meas.z itself unless the heading has turned past pi since the start (or
        // rounds differently there): only then is the caller's rotation not psi's.
        let rot = match known {
            Some(k) if psi.to_bits() == eta_meas.z.to_bits() => {
                debug_assert_eq!(k.own, Rot::new(psi));
                k.own
            }
            _ => Rot::new(psi),
        };

        // Eq. 45 and Eq. 47 at t_k from the new measurement.
        let ends = Ends {
            eta: &eta,
            rot: &rot,
            eta_d: &reference.eta_d,
            eta_d_dot: &reference.eta_d_dot,
            a_i0,
            d_i,
        };
        match known {
            Some(k) => {
                for ((c, n), r) in self.cur_neigh.iter_mut().zip(neighbours).zip(k.neighbours) {
                    debug_assert_eq!(*r, Rot::new(n.eta.z));
                    *c = (n.eta, r.apply(&n.nu_hat));
                }
            }
            None => {
                for (c, n) in self.cur_neigh.iter_mut().zip(neighbours) {
                    *c = (n.eta, Rot::new(n.eta.z).apply(&n.nu_hat));
                }
            }
        }
        let (z1, alpha_in_set) = self.kinematic(
            &ends,
            self.cur_neigh
                .iter()
                .zip(neighbours)
                .map(|(c, n)| (c.0, c.1, n.mu, n.weight)),
        );
        let k_b = self.params.gains.k_b;
        let mut blf_ratio: f64 = 0.0;
        let mut broken = None;
        for l in 0..3 {
            blf_ratio = blf_ratio.max(z1[l].abs() / k_b[l]);
            // The set's own test, as `kinematic` makes it (a ratio can round up to 1 just
            // inside): no step waits for the divisions.
            if z1[l].abs() >= k_b[l] && broken.is_none() {
                broken = Some(l);
            }
        }
        let alpha = match (broken, alpha_in_set) {
            (None, Some(a)) => a,
            _ => self.st().nu_r,
        };

        let old = self.cur;
        if dt_s > 0.0 {
            self.cur ^= 1;
            self.integrate(&ends, &alpha, neighbours, broken.is_some(), dt_s, old);
        }
        if !self.st().is_finite() {
            self.cur = old;
            return Err(ControlError::NonFinite {
                what: "internal state",
            });
        }
        self.psi_cont = psi;
        self.prev = Some(Sample {
            eta,
            eta_d: reference.eta_d,
            eta_d_dot: reference.eta_d_dot,
        });
        std::mem::swap(&mut self.prev_neigh, &mut self.cur_neigh);

        if let Some(axis) = broken {
            // The law is undefined outside the barrier set: hold the differentiator and the ADS,
            // keep the observer, and assume the caller applies nothing.
            let saved = self.states[old];
            let st = &mut self.states[self.cur];
            st.nu_r = saved.nu_r;
            st.nu_rd = saved.nu_rd;
            st.beta = saved.beta;
            let (d1, d2) = self.history.delayed();
            self.h_prev = self.layer.eval(&eta, d1, d2, &self.tau_applied);
            self.wh_prev = wt_h(&self.states[self.cur].w, &self.h_prev);
            self.tau_applied = Vec3::zeros();
            self.tau_c_prev = Vec3::zeros();
            return Err(ControlError::BarrierBroken {
                axis,
                z1: z1[axis],
                k_b: k_b[axis],
            });
        }

        // h(zeta) at t_k: tau(t - dt) is the force applied over the interval just integrated.
        let (d1, d2) = self.history.delayed();
        let h = if self.params.network {
            self.layer.eval(&eta, d1, d2, &self.tau_applied)
        } else {
            HVec::zeros()
        };
        let s = &self.states[self.cur];
        let f_hat = wt_h(&s.w, &h);
        let tau_c = match self.params.law {
            // Eq. 49 and Eq. 51.
            Law::Proposed => self.proposed_tau_c(&f_hat),
            Law::Nadsc => {
                // Eq. 70: first-order filter, no ADS.
                let z2 = s.nu_hat - s.nu_r;
                let g = &self.params.gains;
                // nu_r_dot is the rate the filter really moved over the interval just
                // integrated. The point value (alpha_k - nu_r) / iota, with alpha_k held over an
                // interval as long as iota, gives only 60 % of a ramping alpha's rate at 1 ms
                // (RK4 factor 0.375 per step) and makes the figures depend on the step; the
                // mean rate is exact for a ramp and reproduces the spec's continuous figures.
                // At the first call the filter has not moved yet.
                let nu_r_dot = if dt_s > 0.0 {
                    (s.nu_r - self.states[old].nu_r) / dt_s
                } else {
                    Vec3::zeros()
                };
                -g.k2.component_mul(&z2) + f_hat + self.mbar.mul(&nu_r_dot)
            }
        };
        if !finite(&tau_c) {
            // The states are finite (checked above) and time has advanced: keep them, and
            // assume the caller applies its safe action (nothing).
            self.wh_prev = wt_h(&self.st().w, &self.h_prev);
            self.tau_applied = Vec3::zeros();
            self.tau_c_prev = Vec3::zeros();
            return Err(ControlError::NonFinite { what: "tau_c" });
        }
        let tau = if self.params.saturated {
            saturate(&tau_c, &self.params.tau_max)
        } else {
            tau_c
        };
        self.h_prev = h;
        self.wh_prev = f_hat;
        self.tau_applied = tau;
        self.tau_c_prev = tau_c;
        *out = ControlOutput {
            tau_cmd: tau_c,
            tau,
            z1,
            blf_ratio,
            alpha,
            nu_hat: s.nu_hat,
            eta_hat: s.eta_hat,
            f_hat,
        };
        Ok(())
    }

    /// Eq. 51 from the current states: `tau_c = -K2 z2 + W_hat^T h + Mbar (nu_rd - L1 beta)`,
    /// `z2 = nu_hat - nu_r - beta` (Eq. 49); `f_hat = W_hat^T h`.
    #[inline(always)]
    fn proposed_tau_c(&self, f_hat: &Vec3) -> Vec3 {
        let g = &self.params.gains;
        let s = self.st();
        let z2 = s.nu_hat - s.nu_r - s.beta;
        -g.k2.component_mul(&z2) + f_hat + self.mbar.mul(&(s.nu_rd - g.l1.component_mul(&s.beta)))
    }

    /// Eq. 45 (z1, heading differences wrapped) and Eq. 47 (alpha, with
    /// `kappa = 2 a_id + d_i / 2` and `z3_l = z1_l / (k_b_l^2 - z1_l^2)`); alpha is `None`
    /// outside the barrier set. `neigh` yields `(eta_j, R(psi_j) nu_hat_j, mu_j, a_ij)`.
    #[inline(always)]
    fn kinematic(
        &self,
        at: &Ends<'_>,
        neigh: impl Iterator<Item = (Vec3, Vec3, Vec3, f64)>,
    ) -> (Vec3, Option<Vec3>) {
        let g = &self.params.gains;
        let eta = at.eta;
        let mut z1 = (eta - at.eta_d - self.mu) * at.a_i0;
        z1.z = at.a_i0 * wrap_angle(eta.z - at.eta_d.z - self.mu.z);
        let mut neigh_vel = at.eta_d_dot * at.a_i0;
        for (eta_j, vel_j, mu_j, w) in neigh {
            let rel = pose_diff(eta, &eta_j) - (self.mu - mu_j);
            let rel = Vec3::new(rel.x, rel.y, wrap_angle(rel.z));
            z1 += rel * w;
            neigh_vel += vel_j * w;
        }
        if (0..3).any(|l| z1[l].abs() >= g.k_b[l]) {
            return (z1, None);
        }
        let a_id = at.d_i + at.a_i0;
        let kappa = 2.0 * a_id + 0.5 * at.d_i;
        let z3 = barrier_z3(&z1, &g.k_b);
        let alpha = at
            .rot
            .apply_t(&((-g.k1.component_mul(&z1) - z3 * kappa + neigh_vel) / a_id));
        (z1, Some(alpha))
    }

    /// Integrate the internal states over the interval `[t_k - dt_s, t_k]` that ends at this
    /// call, in `n = ceil(dt_s / internal_step_s)` equal sub-steps. The sampled inputs (the
    /// boat's pose, the neighbours' poses and earth-frame velocities, the reference) are
    /// interpolated linearly between the last call's and this call's values (first-order
    /// hold: both ends are known now), and each sub-step holds the inputs of its end point
    /// (the observer's measurement, alpha of Eq. 47 recomputed there for the SOLTD) and of its
    /// start point (h(zeta) and the command tau_c that the ADS compares with the applied
    /// force). With `n = 1` this is the plain discretisation: new measurement and alpha held,
    /// ADS input `tau - tau_c` of the last call.
    #[inline(always)]
    fn integrate(
        &mut self,
        end: &Ends<'_>,
        alpha_end: &Vec3,
        neighbours: &[Neighbour],
        broken: bool,
        dt_s: f64,
        old: usize,
    ) {
        let step = self.params.internal_step_s;
        let n_sub = ceil_at_least_one(dt_s / step - 1e-9);
        let hs = dt_s / n_sub as f64;
        if self.maps.hs != hs {
            self.maps = LinMaps::new(hs, self.params.law, self.r, &self.params.gains.l1);
        }
        let tau = self.tau_applied;
        let minv_tau = self.mbar_inv.mul(&tau);
        if n_sub == 1 {
            // The plain discretisation (the loop's one pass, without its interpolation): the
            // sub-step ends at this call and starts at the last (h_prev, wh_prev, tau_c_prev).
            let h = self.h_prev;
            let held = Held {
                eta: end.eta,
                rot: end.rot,
                minv_tau,
                minv_ads: self.mbar_inv.mul(&(tau - self.tau_c_prev)),
                alpha: alpha_end,
                h: &h,
            };
            debug_assert_eq!(self.wh_prev, wt_h(&self.states[old].w, &h));
            let c0 = self.wh_prev;
            self.rk4(&held, &c0, hs, old);
            self.time_s += hs;
            self.advance_history(end.eta);
            return;
        }
        let start = self.prev.unwrap_or(Sample {
            eta: *end.eta,
            eta_d: *end.eta_d,
            eta_d_dot: *end.eta_d_dot,
        });
        let has_prev = self.prev.is_some();
        // The pose at fraction `s` of the interval (heading continuous: `end.eta` was made
        // continuous against `start.eta`).
        let pose_at = |s: f64| start.eta + (end.eta - start.eta) * s;
        let mut h = self.h_prev;
        let mut minv_ads = self.mbar_inv.mul(&(tau - self.tau_c_prev));
        for k in 0..n_sub {
            // The first sub-step starts from the current states, the others from the buffer
            // being integrated (`self.cur`, already flipped by the caller).
            let from = if k == 0 { old } else { self.cur };
            if k > 0 {
                let eta_s = pose_at(k as f64 / n_sub as f64);
                if self.params.network {
                    let (d1, d2) = self.history.delayed();
                    h = self.layer.eval(&eta_s, d1, d2, &tau);
                }
                if self.params.law == Law::Proposed {
                    let f_hat = wt_h(&self.st().w, &h);
                    minv_ads = self.mbar_inv.mul(&(tau - self.proposed_tau_c(&f_hat)));
                }
            }
            let (eta_e, rot_e, alpha_e);
            if k + 1 == n_sub {
                eta_e = *end.eta;
                rot_e = *end.rot;
                alpha_e = *alpha_end;
            } else {
                let s = (k + 1) as f64 / n_sub as f64;
                eta_e = pose_at(s);
                rot_e = Rot::new(eta_e.z);
                alpha_e = if broken {
                    *alpha_end
                } else {
                    let eta_d = start.eta_d + pose_diff(end.eta_d, &start.eta_d) * s;
                    let eta_d_dot = start.eta_d_dot + (end.eta_d_dot - start.eta_d_dot) * s;
                    let at = Ends {
                        eta: &eta_e,
                        rot: &rot_e,
                        eta_d: &eta_d,
                        eta_d_dot: &eta_d_dot,
                        a_i0: end.a_i0,
                        d_i: end.d_i,
                    };
                    let neigh = self
                        .prev_neigh
                        .iter()
                        .zip(&self.cur_neigh)
                        .zip(neighbours)
                        .map(|((p, c), n)| {
                            let (eta0, vel0) = if has_prev { *p } else { *c };
                            (
                                eta0 + pose_diff(&c.0, &eta0) * s,
                                vel0 + (c.1 - vel0) * s,
                                n.mu,
                                n.weight,
                            )
                        });
                    // Between two poses inside the barrier set the interpolated error is
                    // inside too (z1 is affine in the poses); hold nu_r if rounding says not.
                    self.kinematic(&at, neigh)
                        .1
                        .unwrap_or(self.states[from].nu_r)
                };
            }
            let held = Held {
                eta: &eta_e,
                rot: &rot_e,
                minv_tau,
                minv_ads,
                alpha: &alpha_e,
                h: &h,
            };
            let c0 = if k == 0 {
                debug_assert_eq!(self.wh_prev, wt_h(&self.states[from].w, &h));
                self.wh_prev
            } else {
                wt_h(&self.states[from].w, &h)
            };
            self.rk4(&held, &c0, hs, from);
            self.time_s += hs;
            self.advance_history(&eta_e);
        }
    }

    /// Push the held pose for every grid point passed (the grid is `internal_step_s` from 0).
    #[inline(always)]
    fn advance_history(&mut self, eta: &Vec3) {
        let step = self.params.internal_step_s;
        // time_s >= 0: the cast truncates, which is floor here (and avoids a libm call).
        // Through i64: one instruction where u64 takes several, the same value below 2^63
        // steps (NaN gives 0 either way).
        let target = ((self.time_s / step) + 1e-6) as i64 as u64;
        if target <= self.grid_index {
            return;
        }
        let pushes = target - self.grid_index;
        if pushes as usize >= self.history.capacity() {
            self.history.fill(eta);
        } else {
            for _ in 0..pushes {
                self.history.push(eta);
            }
        }
        self.grid_index = target;
    }

    /// One RK4 step of all internal states. The weight law is linear with h held, so
    /// `W(t) = a(t) W0 + h q(t)^T` with `a_dot = -k_w a`, `q_dot = gamma p - k_w q` (a(0) = 1,
    /// q(0) = 0) and `W^T h = a W0^T h + |h|^2 q`: RK4 on (a, q) is RK4 on W exactly, at the cost
    /// of four scalars instead of 9 x 3 per stage.
    #[inline(always)]
    fn rk4(&mut self, held: &Held<'_>, c0: &Vec3, hs: f64, from: usize) {
        let to = self.cur;
        let st = &self.states[from];
        let hh = held.h.norm_squared();
        let s0 = Stage {
            eta_hat: st.eta_hat,
            nu_hat: st.nu_hat,
            q: Vec3::zeros(),
            a: 1.0,
        };
        let (nu_r0, nu_rd0, beta0) = (st.nu_r, st.nu_rd, st.beta);
        // Stages written in place (no moves).
        let (mut k1, mut k2, mut k3, mut k4, mut x) = (s0, s0, s0, s0, s0);
        self.deriv(&s0, held, c0, hh, &mut k1);
        x.set_axpy(&s0, &k1, hs / 2.0);
        self.deriv(&x, held, c0, hh, &mut k2);
        x.set_axpy(&s0, &k2, hs / 2.0);
        self.deriv(&x, held, c0, hh, &mut k3);
        x.set_axpy(&s0, &k3, hs);
        self.deriv(&x, held, c0, hh, &mut k4);
        let sixth = hs / 6.0;
        let comb = |x0: &Vec3, a: &Vec3, b: &Vec3, c: &Vec3, d: &Vec3| {
            x0 + (a + (b + c) * 2.0 + d) * sixth
        };
        let network = self.params.network;
        let st = &mut self.states[to];
        st.eta_hat = comb(
            &s0.eta_hat,
            &k1.eta_hat,
            &k2.eta_hat,
            &k3.eta_hat,
            &k4.eta_hat,
        );
        st.nu_hat = comb(&s0.nu_hat, &k1.nu_hat, &k2.nu_hat, &k3.nu_hat, &k4.nu_hat);
        let m = &self.maps;
        debug_assert_eq!(m.hs, hs);
        match self.params.law {
            Law::Proposed => {
                let [[m00, m01], [m10, m11]] = m.td_m;
                let [n0, n1] = m.td_n;
                for l in 0..3 {
                    let (x, v, u) = (nu_r0[l], nu_rd0[l], held.alpha[l]);
                    st.nu_r[l] = m00 * x + m01 * v + n0 * u;
                    st.nu_rd[l] = m10 * x + m11 * v + n1 * u;
                }
                st.beta = m.ads_m.component_mul(&beta0) + m.ads_n.component_mul(&held.minv_ads);
            }
            Law::Nadsc => {
                // nu_rd and beta stay (zero).
                st.nu_r = nu_r0 * m.td_m[0][0] + held.alpha * m.td_n[0];
                st.nu_rd = nu_rd0;
                st.beta = beta0;
            }
        }
        if network {
            let q = comb(&s0.q, &k1.q, &k2.q, &k3.q, &k4.q);
            let a = 1.0 + (k1.a + (k2.a + k3.a) * 2.0 + k4.a) * sixth;
            // W a + h q^T entry by entry (same products and sums as the matrix expression,
            // without two 27-entry temporaries), from the `from` buffer into the `to` one.
            if from == to {
                w_update(&mut st.w, None, held.h, &q, a);
            } else {
                let [b0, b1] = &mut self.states;
                let (src, dst) = if to == 1 { (&*b0, b1) } else { (&*b1, b0) };
                w_update(&mut dst.w, Some(&src.w), held.h, &q, a);
            }
        } else if from != to {
            // Network off: W stays as it is (zero).
            self.states[to].w = self.states[from].w;
        }
    }

    /// Right-hand side of Eqs. 22-24 (observer and weights, in the (a, q) form of
    /// [`Controller::rk4`]), inputs held; written into `out`. The SOLTD (Eq. 48) or the NADSC
    /// filter and the ADS (Eq. 44) are stepped by [`LinMaps`].
    #[inline(always)]
    fn deriv(&self, s: &Stage, held: &Held<'_>, c0: &Vec3, hh: f64, out: &mut Stage) {
        let g = &self.params.gains;
        let mut eta_tilde = s.eta_hat - held.eta;
        eta_tilde.z = wrap_angle(eta_tilde.z);
        let p = held.rot.apply_t(&eta_tilde);
        let f_hat = c0 * s.a + s.q * hh;
        out.eta_hat = held.rot.apply(&s.nu_hat) - g.k_o1.component_mul(&eta_tilde);
        out.nu_hat = held.minv_tau - self.mbar_inv.mul(&(f_hat + g.k_o2.component_mul(&p)));
        if self.params.network {
            out.q = p * g.gamma - s.q * g.k_w;
            out.a = -g.k_w * s.a;
        } else {
            out.q = Vec3::zeros();
            out.a = 0.0;
        }
    }

    /// The current internal states.
    #[inline(always)]
    fn st(&self) -> &State {
        &self.states[self.cur]
    }

    /// Tell the controller what force was really applied over the interval up to the next
    /// step (e.g. neutral during a hold) [N, N, N m]; default is its own saturated output.
    /// Non-finite components are taken as 0.
    pub fn set_applied(&mut self, tau: Vec3) {
        self.tau_applied = tau.map(|x| if x.is_finite() { x } else { 0.0 });
    }

    /// Observer velocity estimate nu_hat [m/s, m/s, rad/s] (body frame).
    pub fn nu_hat(&self) -> Vec3 {
        self.st().nu_hat
    }

    /// Observer pose estimate eta_hat [m, m, rad] (heading continuous).
    pub fn eta_hat(&self) -> Vec3 {
        self.st().eta_hat
    }

    /// Network estimate of the lumped force at the last step, W_hat^T h [N, N, N m].
    pub fn f_hat(&self) -> Vec3 {
        self.wh_prev
    }

    /// Offset mu [m, m, rad].
    pub fn mu(&self) -> Vec3 {
        self.mu
    }

    /// This boat's row of the graph.
    pub fn links(&self) -> &BoatLinks {
        &self.links
    }

    /// Parameters.
    pub fn params(&self) -> &ControllerParams {
        &self.params
    }

    /// Time integrated since construction (s).
    pub fn time_s(&self) -> f64 {
        self.time_s
    }

    /// The force the controller assumes applied over the next interval.
    pub fn applied(&self) -> Vec3 {
        self.tau_applied
    }

    /// Differentiator output nu_r (SOLTD, Eq. 48, or the NADSC filter) [m/s, m/s, rad/s].
    pub fn nu_r(&self) -> Vec3 {
        self.st().nu_r
    }

    /// Differentiator derivative estimate nu_rd (SOLTD; 0 under NADSC).
    pub fn nu_rd(&self) -> Vec3 {
        self.st().nu_rd
    }

    /// ADS state beta (Eq. 44) [m/s, m/s, rad/s]; 0 under NADSC.
    pub fn beta(&self) -> Vec3 {
        self.st().beta
    }
}

/// The barrier term of Eq. 47, `z3_l = z1_l / (k_b_l^2 - z1_l^2)`, for `|z1_l| < k_b_l`
/// (the caller checks the set: outside it the sign flips and the law pushes the wrong way).
#[inline(always)]
pub fn barrier_z3(z1: &Vec3, k_b: &Vec3) -> Vec3 {
    Vec3::from_fn(|l, _| z1[l] / (k_b[l] * k_b[l] - z1[l] * z1[l]))
}

/// `W^T h`: the sums of nalgebra's `tr_mul` (per column, the products of rows i and i + 4
/// paired for the first eight rows and added in order, then the ninth) with one addition to
/// zero per column instead of its nine, which gives the same bits.
#[inline(always)]
fn wt_h(w: &WMat, h: &HVec) -> Vec3 {
    const { assert!(MAX_NODES == 9) };
    let w: &[f64; 3 * MAX_NODES] = w.as_slice().try_into().expect("3 columns of MAX_NODES");
    let h: &[f64; MAX_NODES] = h.as_slice().try_into().expect("MAX_NODES entries");
    let col = |l: usize| {
        let p = |i: usize| w[l * MAX_NODES + i] * h[i];
        // The leading `0.0 +` is the one addition to zero that can change a result: it turns
        // an all-negative-zero column's -0 into +0, as nalgebra's sum does.
        0.0 + (p(0) + p(4)) + (p(1) + p(5)) + (p(2) + p(6)) + (p(3) + p(7)) + p(8)
    };
    Vec3::new(col(0), col(1), col(2))
}

/// `dst = src a + h q^T` (`src` = `dst` if `None`).
#[inline(always)]
fn w_update(dst: &mut WMat, src: Option<&WMat>, h: &HVec, q: &Vec3, a: f64) {
    // Into a local first: `src` and `dst` are the two state buffers picked at run time, so
    // the compiler cannot tell that they never overlap and would keep every load before the
    // previous store (27 scalar updates); from a local array to another it pairs the lanes.
    let w0: [f64; 3 * MAX_NODES] = match src {
        Some(s) => s.as_slice().try_into().expect("3 columns of MAX_NODES"),
        None => dst.as_slice().try_into().expect("3 columns of MAX_NODES"),
    };
    let h = h.as_slice();
    let mut out = [0.0f64; 3 * MAX_NODES];
    for (l, &ql) in q.iter().enumerate() {
        for j in 0..MAX_NODES {
            out[l * MAX_NODES + j] = w0[l * MAX_NODES + j] * a + h[j] * ql;
        }
    }
    dst.as_mut_slice().copy_from_slice(&out);
}

/// `x.ceil().max(1.0) as u64` for `x <= 1e6` (dt <= 10 s, step >= 1e-5 s) without the libm
/// `ceil` call: the cast truncates, exactly, below 2^53.
#[inline(always)]
fn ceil_at_least_one(x: f64) -> u64 {
    // NaN gives 1 too, as `max(1.0)` does.
    if x.is_nan() || x <= 1.0 {
        return 1;
    }
    let t = x as u64;
    if (t as f64) < x {
        t + 1
    } else {
        t
    }
}

#[inline(always)]
fn finite(v: &Vec3) -> bool {
    all_finite([v])
}

/// Every component finite: `x * 0` is 0 for a finite x and NaN otherwise (as in
/// `State::is_finite`), so one comparison for all of them and no overflow from summing.
#[inline(always)]
fn all_finite<const N: usize>(vs: [&Vec3; N]) -> bool {
    let mut acc = 0.0;
    for v in vs {
        acc += v.x * 0.0 + v.y * 0.0 + v.z * 0.0;
    }
    acc == 0.0
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::Mat3;
    use proptest::prelude::*;

    #[test]
    fn neighbour_advanced_follows_its_velocity() {
        let n = Neighbour {
            eta: Vec3::new(1.0, 2.0, std::f64::consts::FRAC_PI_2),
            nu_hat: Vec3::new(0.5, 0.0, 0.0),
            mu: Vec3::new(0.3, 0.0, 0.0),
            weight: 1.0,
        };
        // Heading east at 0.5 m/s: 40 ms later it is 2 cm further east, nothing else moves.
        let a = n.advanced(0.04);
        assert!((a.eta - Vec3::new(1.0, 2.02, std::f64::consts::FRAC_PI_2)).norm() < 1e-12);
        assert_eq!((a.nu_hat, a.mu, a.weight), (n.nu_hat, n.mu, n.weight));
        // Back and forth is the identity; a steady turn keeps its radius to second order.
        assert!((a.advanced(-0.04).eta - n.eta).norm() < 1e-12);
        let turn = Neighbour {
            nu_hat: Vec3::new(1.0, 0.0, 1.0),
            eta: Vec3::zeros(),
            ..n
        };
        // Unit radius circle about (0, 1): exactly on the arc.
        let p = turn.advanced(0.1).eta;
        let exact = Vec3::new(0.1f64.sin(), 1.0 - 0.1f64.cos(), 0.1);
        assert!((p - exact).norm() < 1e-12, "{p} vs {exact}");
    }

    fn mbar() -> Mat3 {
        Mat3::new(25.8, 0.0, 0.0, 0.0, 33.8, 1.0948, 0.0, 1.0948, 2.76)
    }

    fn leader_only() -> BoatLinks {
        BoatLinks {
            leader_weight: 1.0,
            neighbours: vec![],
        }
    }

    /// The staged RK4 of `x' = A x + B u` (u held), written out as in [`Controller::rk4`].
    fn rk4_staged(
        a: &nalgebra::Matrix2<f64>,
        b: &nalgebra::Vector2<f64>,
        x: &nalgebra::Vector2<f64>,
        u: f64,
        h: f64,
    ) -> nalgebra::Vector2<f64> {
        let f = |x: &nalgebra::Vector2<f64>| a * x + b * u;
        let k1 = f(x);
        let k2 = f(&(x + k1 * (h / 2.0)));
        let k3 = f(&(x + k2 * (h / 2.0)));
        let k4 = f(&(x + k3 * h));
        x + (k1 + (k2 + k3) * 2.0 + k4) * (h / 6.0)
    }

    #[test]
    fn linear_maps_are_the_staged_rk4() {
        // SOLTD, NADSC's filter and the ADS at r h = 1 (the default), 0.5 and 0.05, over 200
        // steps of a changing input: the map and the four stages agree to rounding.
        let (r, l1) = (1000.0, Vec3::new(2.0, 0.5, 40.0));
        for hs in [1e-3, 5e-4, 5e-5] {
            let td = LinMaps::new(hs, Law::Proposed, r, &l1);
            let filt = LinMaps::new(hs, Law::Nadsc, r, &l1);
            let a_td = nalgebra::Matrix2::new(0.0, 1.0, -r * r, -2.0 * r);
            let b_td = nalgebra::Vector2::new(0.0, r * r);
            let a_f = nalgebra::Matrix2::new(-r, 0.0, 0.0, 0.0);
            let b_f = nalgebra::Vector2::new(r, 0.0);
            let (mut x_td, mut y_td) = (nalgebra::Vector2::new(0.3, -2.0), (0.3, -2.0));
            let (mut x_f, mut y_f) = (nalgebra::Vector2::new(-0.7, 0.0), -0.7);
            let (mut x_b, mut y_b) = (Vec3::new(1.0, -3.0, 0.2), Vec3::new(1.0, -3.0, 0.2));
            for k in 0..200 {
                let u = (k as f64 * 0.37).sin() * 2.0;
                x_td = rk4_staged(&a_td, &b_td, &x_td, u, hs);
                let [[m00, m01], [m10, m11]] = td.td_m;
                y_td = (
                    m00 * y_td.0 + m01 * y_td.1 + td.td_n[0] * u,
                    m10 * y_td.0 + m11 * y_td.1 + td.td_n[1] * u,
                );
                x_f = rk4_staged(&a_f, &b_f, &x_f, u, hs);
                y_f = filt.td_m[0][0] * y_f + filt.td_n[0] * u;
                for l in 0..3 {
                    let a = nalgebra::Matrix2::new(-l1[l], 0.0, 0.0, 0.0);
                    let b = nalgebra::Vector2::new(1.0, 0.0);
                    let xb = rk4_staged(&a, &b, &nalgebra::Vector2::new(x_b[l], 0.0), u, hs);
                    x_b[l] = xb[0];
                    y_b[l] = td.ads_m[l] * y_b[l] + td.ads_n[l] * u;
                }
                let close = |p: f64, q: f64| (p - q).abs() <= 1e-12 * (1.0 + p.abs().max(q.abs()));
                assert!(
                    close(x_td[0], y_td.0) && close(x_td[1], y_td.1),
                    "SOLTD at hs {hs}, step {k}: {x_td:?} vs {y_td:?}"
                );
                assert!(
                    close(x_f[0], y_f),
                    "filter at hs {hs}, step {k}: {} vs {y_f}",
                    x_f[0]
                );
                for l in 0..3 {
                    assert!(close(x_b[l], y_b[l]), "ADS axis {l} at hs {hs}, step {k}");
                }
            }
            // NADSC leaves nu_rd and beta where they are.
            assert_eq!(
                (
                    filt.td_m[0][1],
                    filt.td_m[1][0],
                    filt.td_m[1][1],
                    filt.td_n[1]
                ),
                (0.0, 0.0, 1.0, 0.0)
            );
        }
    }

    #[test]
    fn ceil_at_least_one_is_ceil_then_max_one() {
        for k in -100..3000 {
            let x = 0.37 * f64::from(k) - 1e-9;
            assert_eq!(ceil_at_least_one(x), x.ceil().max(1.0) as u64, "{x}");
        }
        for x in [1.0, 2.0, 20.0 - 1e-9, 20.0, 1e6, f64::NAN] {
            assert_eq!(ceil_at_least_one(x), x.ceil().max(1.0) as u64, "{x}");
        }
    }

    #[test]
    fn overflow_rolls_the_states_back_and_the_next_step_works() {
        let p = ControllerParams::paper(mbar());
        let eta = Vec3::new(0.1, 0.0, 0.0);
        let mut c = Controller::new(p, leader_only(), Vec3::zeros(), eta).unwrap();
        let r = Reference::default();
        for _ in 0..5 {
            c.step(&eta, &[], &r, 0.001).unwrap();
        }
        // A finite but enormous applied force drives the observer until its RK4 overflows; the
        // failing step must leave every state as it was (at 1 ms and at 20 ms sub-steps).
        let snap = |c: &Controller| (c.nu_hat(), c.eta_hat(), c.nu_r(), c.nu_rd(), c.beta());
        let mut before = snap(&c);
        for dt in [0.001, 0.02] {
            let mut failed = false;
            for _ in 0..10_000 {
                before = snap(&c);
                c.set_applied(Vec3::new(f64::MAX, 0.0, 0.0));
                match c.step(&eta, &[], &r, dt) {
                    Ok(_) => {}
                    Err(e) => {
                        assert_eq!(
                            e,
                            ControlError::NonFinite {
                                what: "internal state"
                            }
                        );
                        failed = true;
                        break;
                    }
                }
            }
            assert!(failed, "dt {dt}: no overflow");
            assert_eq!(snap(&c), before, "dt {dt}");
        }
        c.set_applied(Vec3::zeros());
        let out = c.step(&eta, &[], &r, 0.001).unwrap();
        assert!(out.nu_hat.iter().all(|x| x.is_finite()));
        assert_ne!(c.eta_hat(), before.1);
    }

    #[test]
    fn barrier_term_hand_values() {
        let kb = Vec3::new(0.6, 0.6, 0.2);
        let z3 = barrier_z3(&Vec3::new(0.3, -0.3, 0.1), &kb);
        // 0.3 / (0.36 - 0.09) = 10/9; 0.1 / (0.04 - 0.01) = 10/3.
        assert!((z3.x - 10.0 / 9.0).abs() < 1e-12);
        assert!((z3.y + 10.0 / 9.0).abs() < 1e-12);
        assert!((z3.z - 10.0 / 3.0).abs() < 1e-12);
        assert_eq!(barrier_z3(&Vec3::zeros(), &kb), Vec3::zeros());
    }

    /// A boat on its slot with the leader moving at a constant velocity: alpha is constant
    /// (R^T eta_d_dot) and the SOLTD must follow it as a critically damped second-order system,
    /// nu_r = alpha (1 - (1 + r t) e^(-r t)), nu_rd = alpha r^2 t e^(-r t).
    fn soltd_step(internal_step_s: f64, steps: usize) -> Vec<(f64, Vec3, Vec3)> {
        let mut p = ControllerParams::paper(mbar());
        p.internal_step_s = internal_step_s;
        let mu = Vec3::new(1.2, 0.0, 0.0);
        let reference = Reference {
            eta_d: Vec3::zeros(),
            eta_d_dot: Vec3::new(0.1, 0.0, 0.0),
            eta_d_ddot: Vec3::zeros(),
        };
        let eta = mu; // on the slot: z1 = 0
        let mut c = Controller::new(p, leader_only(), mu, eta).unwrap();
        let out = c.step(&eta, &[], &reference, 0.0).unwrap();
        assert_eq!(out.alpha, Vec3::new(0.1, 0.0, 0.0));
        let mut trace = vec![];
        for k in 1..=steps {
            c.step(&eta, &[], &reference, internal_step_s).unwrap();
            trace.push((k as f64 * internal_step_s, c.nu_r(), c.nu_rd()));
        }
        trace
    }

    #[test]
    fn soltd_step_response_is_critically_damped() {
        let r = 1000.0;
        for (t, nu_r, nu_rd) in soltd_step(1e-4, 100) {
            let want = 0.1 * (1.0 - (1.0 + r * t) * (-r * t).exp());
            let want_d = 0.1 * r * r * t * (-r * t).exp();
            // RK4 at r h = 0.1: global error of order (r h)^4 = 1e-4 of alpha.
            assert!(
                (nu_r.x - want).abs() < 1e-4 * 0.1,
                "t = {t}: {} vs {want}",
                nu_r.x
            );
            assert!((nu_rd.x - want_d).abs() < 1e-4 * 0.1 * r, "t = {t}");
            assert_eq!(nu_r.y, 0.0);
        }
        // At the default 1 ms step (r h = 1) RK4 keeps the shape within 3 % of the step (the
        // largest deviation, 2.7 %, is at the first step) and never overshoots.
        let coarse = soltd_step(1e-3, 20);
        for &(t, nu_r, _) in &coarse {
            let want = 0.1 * (1.0 - (1.0 + r * t) * (-r * t).exp());
            assert!(
                (nu_r.x - want).abs() < 0.03 * 0.1,
                "t = {t}: {} vs {want}",
                nu_r.x
            );
            assert!(nu_r.x <= 0.1 + 1e-12);
        }
        // Half the way up at about t = 1.68 / r, 99.5 % after 8 / r.
        assert!((coarse[7].1.x - 0.1).abs() < 0.1 * 0.005);
    }

    #[test]
    fn non_finite_inputs_are_refused_and_change_nothing() {
        let p = ControllerParams::paper(mbar());
        let mu = Vec3::zeros();
        let mut c = Controller::new(p, leader_only(), mu, Vec3::new(0.1, 0.0, 0.0)).unwrap();
        let r = Reference::default();
        let before = (c.nu_hat(), c.eta_hat(), c.time_s());
        let nan = Vec3::new(f64::NAN, 0.0, 0.0);
        assert_eq!(
            c.step(&nan, &[], &r, 0.001),
            Err(ControlError::NonFinite { what: "eta_meas" })
        );
        let bad_ref = Reference {
            eta_d_dot: Vec3::new(0.0, f64::INFINITY, 0.0),
            ..r
        };
        assert_eq!(
            c.step(&Vec3::zeros(), &[], &bad_ref, 0.001),
            Err(ControlError::NonFinite { what: "reference" })
        );
        assert_eq!(
            c.step(&Vec3::zeros(), &[], &r, f64::NAN),
            Err(ControlError::NonFinite { what: "dt_s" })
        );
        assert!(matches!(
            c.step(&Vec3::zeros(), &[], &r, -1.0),
            Err(ControlError::BadParams { key: "dt_s", .. })
        ));
        assert!(matches!(
            c.step(&Vec3::zeros(), &[Neighbour::default()], &r, 0.001),
            Err(ControlError::BadParams {
                key: "neighbours",
                ..
            })
        ));
        assert_eq!(before, (c.nu_hat(), c.eta_hat(), c.time_s()));
    }

    #[test]
    fn barrier_broken_names_the_axis_and_never_divides() {
        let p = ControllerParams::paper(mbar());
        let mut c = Controller::new(p, leader_only(), Vec3::zeros(), Vec3::zeros()).unwrap();
        let r = Reference::default();
        // heading error exactly k_b3 = 0.2 rad: the denominator would be zero.
        let err = c
            .step(&Vec3::new(0.0, 0.0, 0.2), &[], &r, 0.001)
            .unwrap_err();
        assert_eq!(
            err,
            ControlError::BarrierBroken {
                axis: 2,
                z1: 0.2,
                k_b: 0.2
            }
        );
        assert_eq!(
            err.to_string(),
            "barrier broken on axis 2: |z1| = 0.2 >= k_b = 0.2"
        );
        assert_eq!(c.applied(), Vec3::zeros());
        let err = c
            .step(&Vec3::new(0.0, -0.7, 0.0), &[], &r, 0.001)
            .unwrap_err();
        assert!(matches!(err, ControlError::BarrierBroken { axis: 1, .. }));
        // The message gives the magnitude; the field keeps the sign.
        assert!(matches!(err, ControlError::BarrierBroken { z1, .. } if z1 < 0.0));
        assert!(
            err.to_string()
                .starts_with("barrier broken on axis 1: |z1| = 0."),
            "{err}"
        );
        // Back inside: the law works again and the output is finite.
        let out = c.step(&Vec3::new(0.05, 0.0, 0.0), &[], &r, 0.001).unwrap();
        assert!(out.tau.iter().all(|x| x.is_finite()));
        assert!((out.blf_ratio - 0.05 / 0.6).abs() < 1e-12);
    }

    #[test]
    fn heading_error_wraps_across_pi() {
        // Reference heading pi, boat at -pi + 0.05 (the same direction 0.05 rad further).
        let p = ControllerParams::paper(mbar());
        let mut c =
            Controller::new(p, leader_only(), Vec3::zeros(), Vec3::new(0.0, 0.0, -PI_M)).unwrap();
        let r = Reference {
            eta_d: Vec3::new(0.0, 0.0, std::f64::consts::PI),
            ..Default::default()
        };
        let out = c.step(&Vec3::new(0.0, 0.0, -PI_M), &[], &r, 0.0).unwrap();
        assert!((out.z1.z - 0.05).abs() < 1e-12, "{}", out.z1.z);
        // The observer's heading stays continuous and its innovation wraps: no 2 pi kick.
        for _ in 0..100 {
            // The boat is held still (no force applied), as the measurement says.
            c.set_applied(Vec3::zeros());
            let out = c.step(&Vec3::new(0.0, 0.0, -PI_M), &[], &r, 0.001).unwrap();
            assert!(out.nu_hat.z.abs() < 1e-6, "{}", out.nu_hat.z);
        }
    }
    const PI_M: f64 = std::f64::consts::PI - 0.05;

    /// `wt_h` and nalgebra's `tr_mul` bit for bit.
    fn assert_wt_h_is_tr_mul(w: &WMat, h: &HVec) {
        let (ours, theirs) = (wt_h(w, h), w.tr_mul(h));
        for l in 0..3 {
            assert_eq!(ours[l].to_bits(), theirs[l].to_bits(), "axis {l}: {w} {h}");
        }
    }

    #[test]
    fn wt_h_is_tr_mul_on_zero_columns() {
        // A column of zeros and one of negative zeros, whose sum nalgebra makes +0.
        let mut w = WMat::from_fn(|j, l| (j as f64 - 4.0) * (l as f64 + 0.5));
        w.column_mut(1).fill(0.0);
        w.column_mut(2).fill(-0.0);
        assert_wt_h_is_tr_mul(&w, &HVec::from_fn(|j, _| 0.1 * j as f64));
    }

    #[test]
    fn known_rotations_give_the_same_bits_and_are_checked() {
        // A boat hearing the leader and one neighbour, its heading turning through pi twice:
        // the caller's rotations (of the wrapped headings) give the same outputs, bit for bit,
        // as the controller's own, also once its continuous heading has passed pi.
        use std::f64::consts::PI;
        let links = BoatLinks {
            leader_weight: 1.0,
            neighbours: vec![(1, 1.0)],
        };
        let p = ControllerParams::paper(mbar());
        let pose = |t: f64, off: f64| {
            let psi = 3.0 + 0.5 * t;
            Vec3::new(0.2 * t + off, 0.1 * t, wrap_angle(psi + off))
        };
        let eta0 = pose(0.0, 0.01);
        let mut own = Controller::new(p, links.clone(), Vec3::zeros(), eta0).unwrap();
        let mut given = own.clone();
        for k in 0..16_000 {
            let t = k as f64 * 0.001;
            let dt = if k == 0 { 0.0 } else { 0.001 };
            let eta = pose(t, 0.01);
            let nb = Neighbour {
                eta: pose(t, -0.01),
                nu_hat: Vec3::new(0.2, 0.05, 0.5),
                mu: Vec3::zeros(),
                weight: 1.0,
            };
            let r = Reference {
                eta_d: pose(t, 0.0),
                eta_d_dot: Vec3::new(0.2, 0.1, 0.5),
                eta_d_ddot: Vec3::zeros(),
            };
            let a = own.step(&eta, &[nb], &r, dt);
            let rots = [Rot::new(nb.eta.z)];
            let known = KnownRots {
                own: Rot::new(eta.z),
                neighbours: &rots,
            };
            let mut out = ControlOutput::default();
            let b = given
                .step_into(&eta, Some(known), &[nb], &r, dt, &mut out)
                .map(|()| out);
            assert_eq!(a, b, "step {k}");
            assert!(a.is_ok(), "step {k}: {a:?}");
        }
        // 3 + 8 rad: the continuous heading went past pi (where psi is not eta_meas.z).
        assert!(own.eta_hat().z > 3.0 * PI, "{}", own.eta_hat().z);
        let before = (given.nu_hat(), given.eta_hat(), given.time_s());
        let known = KnownRots {
            own: Rot::new(0.0),
            neighbours: &[],
        };
        assert!(matches!(
            given.step_into(
                &Vec3::zeros(),
                Some(known),
                &[Neighbour::default()],
                &Reference::default(),
                0.001,
                &mut ControlOutput::default(),
            ),
            Err(ControlError::BadParams {
                key: "known.neighbours",
                ..
            })
        ));
        assert_eq!(before, (given.nu_hat(), given.eta_hat(), given.time_s()));
    }

    #[test]
    fn sub_steps_match_fine_steps() {
        // One 20 ms step equals twenty 1 ms steps with the same held inputs.
        let p = ControllerParams::paper(mbar());
        let mu = Vec3::new(1.0, 0.0, 0.0);
        let eta0 = Vec3::new(1.1, 0.1, 0.05);
        let r = Reference {
            eta_d_dot: Vec3::new(0.1, 0.0, 0.0),
            ..Default::default()
        };
        let mut a = Controller::new(p, leader_only(), mu, eta0).unwrap();
        let mut b = a.clone();
        a.step(&eta0, &[], &r, 0.0).unwrap();
        b.step(&eta0, &[], &r, 0.0).unwrap();
        a.set_applied(Vec3::new(0.5, -0.2, 0.1));
        b.set_applied(Vec3::new(0.5, -0.2, 0.1));
        let oa = a.step(&eta0, &[], &r, 0.02).unwrap();
        let mut ob = None;
        for _ in 0..20 {
            b.set_applied(Vec3::new(0.5, -0.2, 0.1));
            ob = Some(b.step(&eta0, &[], &r, 0.001).unwrap());
        }
        let ob = ob.unwrap();
        assert!(
            (oa.nu_hat - ob.nu_hat).norm() < 1e-9,
            "{} {}",
            oa.nu_hat,
            ob.nu_hat
        );
        assert!((a.nu_r() - b.nu_r()).norm() < 1e-9);
        assert!((a.time_s() - 0.02).abs() < 1e-15);
    }

    /// At a telemetry period the sampled inputs are interpolated between calls and alpha is
    /// recomputed every internal step, so a boat whose pose ramps, sampled every 20 ms, drives
    /// the SOLTD, the ADS and the observer exactly as when stepped every 1 ms (a held pose
    /// would step alpha at each call: nu_rd would spike within the period and be about 0 at
    /// its end).
    #[test]
    fn sampled_ramp_matches_fine_steps() {
        let p = ControllerParams::paper(mbar());
        let r = Reference {
            eta_d_dot: Vec3::new(0.1, 0.0, 0.0),
            ..Default::default()
        };
        // From a 0.1 m, 0.05 rad error, the boat drifts: z1 ramps on every axis.
        let pose = |t: f64| Vec3::new(0.1 + 0.02 * t, -0.05 + 0.01 * t, 0.05 - 0.03 * t);
        let mut coarse = Controller::new(p, leader_only(), Vec3::zeros(), pose(0.0)).unwrap();
        let mut fine = coarse.clone();
        coarse.step(&pose(0.0), &[], &r, 0.0).unwrap();
        fine.step(&pose(0.0), &[], &r, 0.0).unwrap();
        let tau = Vec3::new(0.5, -0.2, 0.1);
        for k in 1..=50 {
            coarse.set_applied(tau);
            let oc = coarse.step(&pose(k as f64 * 0.02), &[], &r, 0.02).unwrap();
            let mut of = None;
            for m in 1..=20 {
                fine.set_applied(tau);
                let t = (k - 1) as f64 * 0.02 + m as f64 * 0.001;
                of = Some(fine.step(&pose(t), &[], &r, 0.001).unwrap());
            }
            let of = of.unwrap();
            let close = |a: Vec3, b: Vec3, what: &str| {
                assert!(
                    (a - b).norm() <= 1e-9 * (1.0 + b.norm()),
                    "k = {k}: {what} {a} vs {b}"
                );
            };
            close(coarse.nu_rd(), fine.nu_rd(), "nu_rd");
            close(coarse.nu_r(), fine.nu_r(), "nu_r");
            close(coarse.beta(), fine.beta(), "beta");
            close(oc.nu_hat, of.nu_hat, "nu_hat");
            close(oc.tau_cmd, of.tau_cmd, "tau_c");
        }
        // The ramp's rate reaches the SOLTD's derivative (not 0, as with a held pose).
        assert!(coarse.nu_rd().norm() > 0.05, "{}", coarse.nu_rd());
    }

    proptest! {
        #[test]
        fn wt_h_is_tr_mul(
            w in proptest::collection::vec(-1e3f64..1e3, 3 * MAX_NODES),
            h in proptest::array::uniform9(0.0f64..1.0),
        ) {
            assert_wt_h_is_tr_mul(&WMat::from_column_slice(&w), &HVec::from(h));
        }

        #[test]
        fn saturation_never_exceeds_its_limit(
            t in proptest::array::uniform3(-1e300f64..1e300),
            m in proptest::array::uniform3(1e-6f64..1e6),
        ) {
            let (tau, max) = (Vec3::from(t), Vec3::from(m));
            let s = saturate(&tau, &max);
            for l in 0..3 {
                prop_assert!(s[l].abs() <= max[l]);
                if tau[l].abs() <= max[l] { prop_assert_eq!(s[l], tau[l]); }
            }
        }

        #[test]
        fn output_is_finite_for_any_finite_input_inside_the_barrier_set(
            frac in proptest::array::uniform3(-0.999f64..0.999),
            frac_n in proptest::array::uniform3(-0.45f64..0.45),
            eta_d in proptest::array::uniform3(-1e3f64..1e3),
            eta_d_dot in proptest::array::uniform3(-10f64..10.0),
            nu_n in proptest::array::uniform3(-100f64..100.0),
            dts in proptest::collection::vec(1e-5f64..0.5, 1..8),
            law_nadsc in any::<bool>(),
            saturated in any::<bool>(),
        ) {
            // Boat 0 hears the leader and one neighbour; the neighbour's pose is placed so
            // that z1 = frac * k_b.
            let mut p = ControllerParams::paper(mbar());
            p.law = if law_nadsc { Law::Nadsc } else { Law::Proposed };
            p.saturated = saturated;
            let kb = p.gains.k_b;
            let links = BoatLinks { leader_weight: 1.0, neighbours: vec![(1, 1.0)] };
            let mu = Vec3::new(1.2, 0.0, 0.0);
            let mu_j = Vec3::new(-1.2, 0.0, 0.0);
            let eta_d = Vec3::from(eta_d);
            let e_leader = Vec3::from(frac_n).component_mul(&kb);
            let eta = eta_d + mu + e_leader;
            let z1 = Vec3::from(frac).component_mul(&kb);
            // z1 = e_leader + (eta - eta_j - (mu - mu_j)) => eta_j = eta - (mu - mu_j) - (z1 - e_leader)
            let eta_j = eta - (mu - mu_j) - (z1 - e_leader);
            let reference = Reference { eta_d, eta_d_dot: Vec3::from(eta_d_dot), eta_d_ddot: Vec3::zeros() };
            let nb = [Neighbour { eta: eta_j, nu_hat: Vec3::from(nu_n), mu: mu_j, weight: 1.0 }];
            let mut c = Controller::new(p, links, mu, eta).unwrap();
            for dt in dts {
                match c.step(&eta, &nb, &reference, dt) {
                    Ok(out) => {
                        for v in [out.tau_cmd, out.tau, out.z1, out.alpha, out.nu_hat, out.eta_hat, out.f_hat] {
                            prop_assert!(v.iter().all(|x| x.is_finite()), "{:?}", out);
                        }
                        prop_assert!(out.blf_ratio < 1.0);
                        if saturated {
                            prop_assert!(saturate(&out.tau, &p.tau_max) == out.tau);
                        }
                    }
                    Err(e) => prop_assert!(false, "{e}"),
                }
            }
        }

        #[test]
        fn arbitrary_inputs_never_panic_or_return_nan(
            eta in proptest::array::uniform3(proptest::num::f64::ANY),
            eta_d in proptest::array::uniform3(proptest::num::f64::ANY),
            dt in proptest::num::f64::ANY,
        ) {
            let p = ControllerParams::paper(mbar());
            let mut c = Controller::new(p, leader_only(), Vec3::zeros(), Vec3::zeros()).unwrap();
            let r = Reference { eta_d: Vec3::from(eta_d), ..Default::default() };
            if let Ok(out) = c.step(&Vec3::from(eta), &[], &r, dt) {
                prop_assert!(out.tau.iter().chain(out.tau_cmd.iter()).all(|x| x.is_finite()));
            }
        }
    }
}
