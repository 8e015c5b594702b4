//! The RBF network's layer (the paper's Eq. 9) on the input of Eq. 21, as the spec restores it.
//!
//! `zeta = [eta(t), eta(t - t_d), eta(t - 2 t_d), tau(t - dt)]` (12 channels), each eta block
//! divided by `eta_scale` ([10 m, 10 m, pi rad]) and tau by `tau_max`. l Gaussian nodes with
//! centres `c_j = s_j [1, ..., 1]`, s_j evenly spaced on `[centre_min, centre_max]`, and
//! `h_j = exp(-|zeta - c_j|^2 / d^2)` with width d. The layer is normalised to sum to one: the
//! observer-network loop is stable per axis only if
//! `gamma |h|^2 < (K_o1 + k_w)(K_o1 k_w mbar + K_o2) - K_o2 k_w`, about 1.4e3 in yaw with the
//! paper's gains (gamma = 1000, so |h|^2 < 1.4). A normalised layer has |h| <= 1 always; an
//! unnormalised one does not.
//!
//! The delayed poses come from [`PoseHistory`], a ring buffer sampled on the controller's fixed
//! internal-step grid and sized once at construction.

use super::params::{RbfParams, MAX_NODES};
use super::Vec3;
use nalgebra::SVector;

/// The layer's output: the first `nodes` entries are used, the rest stay zero.
pub type HVec = SVector<f64, MAX_NODES>;

/// Precomputed layer: centres, inverse scales, inverse width.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RbfLayer {
    nodes: usize,
    centres: [f64; MAX_NODES],
    inv_eta_scale: Vec3,
    inv_tau_scale: Vec3,
    inv_width_sq: f64,
    normalised: bool,
    /// Centre spacing s_(j+1) - s_j (0 for one node).
    delta: f64,
    /// `exp(-24 delta^2 / d^2)`, the constant factor between consecutive node ratios.
    kappa: f64,
    /// `12 delta^2 / d^2`, so that `kappa = exp(-2 b)`.
    b: f64,
    /// `kappa` is a normal number (no underflow), so `kappa / ratio` is a ratio too.
    kappa_normal: bool,
}

impl RbfLayer {
    /// A layer for `params`, with `tau_max` the scale of the tau channel. `params` must have
    /// passed [`super::ControllerParams::validate`].
    pub fn new(params: &RbfParams, tau_max: &Vec3) -> Self {
        let nodes = params.nodes.clamp(1, MAX_NODES);
        let mut centres = [0.0; MAX_NODES];
        for (j, c) in centres.iter_mut().enumerate().take(nodes) {
            *c = if nodes == 1 {
                0.5 * (params.centre_min + params.centre_max)
            } else {
                params.centre_min
                    + (params.centre_max - params.centre_min) * j as f64 / (nodes - 1) as f64
            };
        }
        let inv_width_sq = 1.0 / (params.width * params.width);
        let delta = if nodes > 1 {
            centres[1] - centres[0]
        } else {
            0.0
        };
        let kappa = (-24.0 * delta * delta * inv_width_sq).exp();
        Self {
            nodes,
            centres,
            inv_eta_scale: params.eta_scale.map(|s| 1.0 / s),
            inv_tau_scale: tau_max.map(|s| 1.0 / s),
            inv_width_sq,
            normalised: params.normalised,
            delta,
            kappa,
            b: 12.0 * delta * delta * inv_width_sq,
            kappa_normal: kappa.is_normal(),
        }
    }

    /// Number of nodes l.
    pub fn nodes(&self) -> usize {
        self.nodes
    }

    /// Centre s_j of node j (scaled units).
    pub fn centre(&self, j: usize) -> f64 {
        self.centres[j]
    }

    /// `h(zeta)` for the poses now, t_d ago and 2 t_d ago, and the previous applied force.
    #[inline(always)]
    pub fn eval(&self, eta_now: &Vec3, eta_d1: &Vec3, eta_d2: &Vec3, tau_prev: &Vec3) -> HVec {
        let z = [
            eta_now.component_mul(&self.inv_eta_scale),
            eta_d1.component_mul(&self.inv_eta_scale),
            eta_d2.component_mul(&self.inv_eta_scale),
            tau_prev.component_mul(&self.inv_tau_scale),
        ];
        // |zeta - s 1|^2 = |zeta|^2 - 2 s sum(zeta) + 12 s^2: one pass over zeta for all nodes.
        let sum: f64 = z.iter().map(|v| v.sum()).sum();
        let sum_sq: f64 = z.iter().map(|v| v.norm_squared()).sum();
        let n = self.nodes;
        let delta = self.delta;
        if delta <= 0.0 {
            return self.eval_direct(sum, sum_sq);
        }
        // The exponent E_j is a convex parabola in j: start at its integer minimum j0 and walk
        // outwards with ratios h_(j+1) / h_j = exp(-(E_(j+1) - E_j)), which change by the
        // constant factor exp(-24 delta^2 / d^2) per node: one or two exp calls instead of l,
        // and no ratio above one (nothing overflows; far nodes underflow to 0 harmlessly).
        let w = self.inv_width_sq;
        let expo = |s: f64| (sum_sq - 2.0 * s * sum + 12.0 * s * s).max(0.0) * w;
        let vertex = sum / 12.0;
        let j0 = nearest_index((vertex - self.centres[0]) / delta, n - 1);
        let kappa = self.kappa;
        let mut h = HVec::zeros();
        h[j0] = if self.normalised {
            1.0
        } else {
            (-expo(self.centres[j0])).exp()
        };
        // The first ratios each way are exp(-x - b) upwards and exp(x - b) downwards, with
        // x = 24 delta (s_j0 - vertex) w and b = 12 delta^2 w: their product is kappa =
        // exp(-2 b). With nodes on both sides j0 is the vertex's nearest node (|x| <= b, both
        // ratios in [kappa, 1]), so one exp gives both; at an end only one side has nodes.
        let x = (-2.0 * delta * sum + 24.0 * delta * self.centres[j0]) * w;
        let b = self.b;
        let up = (j0 + 1 < n).then(|| (-x - b).exp());
        if let Some(mut ratio) = up {
            // upwards: D_j = E_(j+1) - E_j
            for j in j0 + 1..n {
                h[j] = h[j - 1] * ratio;
                ratio *= kappa;
            }
        }
        if j0 > 0 {
            // downwards: E_(j-1) - E_j = -D_(j-1)
            let mut ratio = match up {
                Some(u) if self.kappa_normal && u > 0.0 => kappa / u,
                _ => (x - b).exp(),
            };
            for j in (0..j0).rev() {
                h[j] = h[j + 1] * ratio;
                ratio *= kappa;
            }
        }
        if self.normalised {
            h *= 1.0 / h.sum();
        }
        h
    }
}

/// `x.round().clamp(0, max) as usize` without the libm `round` call (round half away from
/// zero: for 0 < x < max, `x - trunc(x)` is exact). NaN gives 0, as the cast does.
#[inline(always)]
fn nearest_index(x: f64, max: usize) -> usize {
    if x <= 0.0 {
        0
    } else if x >= max as f64 {
        max
    } else {
        let t = x as usize;
        if x - t as f64 >= 0.5 {
            t + 1
        } else {
            t
        }
    }
}

impl RbfLayer {
    /// `h` node by node from `|zeta|^2` and `sum(zeta)` (one exp per node): the reference for
    /// the recurrence of [`RbfLayer::eval`], and the path for a single node.
    fn eval_direct(&self, sum: f64, sum_sq: f64) -> HVec {
        let n = self.nodes;
        let mut expo = [0.0; MAX_NODES];
        for (e, s) in expo.iter_mut().zip(&self.centres).take(n) {
            *e = (sum_sq - 2.0 * s * sum + 12.0 * s * s).max(0.0) * self.inv_width_sq;
        }
        let min_expo = expo[..n].iter().copied().fold(f64::INFINITY, f64::min);
        let mut h = HVec::zeros();
        if self.normalised {
            // Shift by the smallest exponent before exp: the ratio is unchanged and far from the
            // centres no node underflows to a 0/0.
            for (hj, e) in h.iter_mut().zip(&expo).take(n) {
                *hj = (min_expo - e).exp();
            }
            let total = h.sum();
            h /= total;
        } else {
            for (hj, e) in h.iter_mut().zip(&expo).take(n) {
                *hj = (-e).exp();
            }
        }
        h
    }

    /// [`RbfLayer::eval_direct`] on the same input as [`RbfLayer::eval`] (tests).
    #[cfg(test)]
    fn eval_reference(
        &self,
        eta_now: &Vec3,
        eta_d1: &Vec3,
        eta_d2: &Vec3,
        tau_prev: &Vec3,
    ) -> HVec {
        let mut zeta = [0.0; 12];
        for l in 0..3 {
            zeta[l] = eta_now[l] * self.inv_eta_scale[l];
            zeta[3 + l] = eta_d1[l] * self.inv_eta_scale[l];
            zeta[6 + l] = eta_d2[l] * self.inv_eta_scale[l];
            zeta[9 + l] = tau_prev[l] * self.inv_tau_scale[l];
        }
        let sum: f64 = zeta.iter().sum();
        let sum_sq: f64 = zeta.iter().map(|z| z * z).sum();
        self.eval_direct(sum, sum_sq)
    }
}

/// Past poses on a fixed time grid (the controller's internal step), for eta(t - t_d) and
/// eta(t - 2 t_d). Sized once: `2 D + 1` samples with `D = round(t_d / step)`.
#[derive(Debug, Clone, PartialEq)]
pub struct PoseHistory {
    buf: Vec<Vec3>,
    head: usize,
    delay_samples: usize,
}

impl PoseHistory {
    /// A history filled with `eta0` (the boat is taken to have been at rest there before t = 0).
    pub fn new(delay_s: f64, step_s: f64, eta0: &Vec3) -> Self {
        let delay_samples = (delay_s / step_s).round().max(0.0) as usize;
        Self {
            buf: vec![*eta0; 2 * delay_samples + 1],
            head: 0,
            delay_samples,
        }
    }

    /// Append the sample of the next grid point.
    #[inline(always)]
    pub fn push(&mut self, eta: &Vec3) {
        self.head += 1;
        if self.head == self.buf.len() {
            self.head = 0;
        }
        self.buf[self.head] = *eta;
    }

    /// Fill every sample with `eta` (after a gap longer than the buffer).
    pub fn fill(&mut self, eta: &Vec3) {
        self.buf.iter_mut().for_each(|s| *s = *eta);
    }

    /// Number of samples the buffer holds.
    pub fn capacity(&self) -> usize {
        self.buf.len()
    }

    /// The sample `k` grid steps before the newest (`k < capacity`: the delays are D and 2 D
    /// of `2 D + 1`; no integer division).
    #[inline(always)]
    fn back(&self, k: usize) -> &Vec3 {
        let n = self.buf.len();
        debug_assert!(k < n);
        let i = self.head + n - k;
        &self.buf[if i >= n { i - n } else { i }]
    }

    /// eta(t - t_d) and eta(t - 2 t_d) relative to the newest sample.
    #[inline(always)]
    pub fn delayed(&self) -> (&Vec3, &Vec3) {
        (
            self.back(self.delay_samples),
            self.back(2 * self.delay_samples),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn layer() -> RbfLayer {
        RbfLayer::new(&RbfParams::default(), &Vec3::new(2.0, 2.0, 1.5))
    }

    #[test]
    fn centres_are_evenly_spaced_on_minus_one_to_two() {
        let l = layer();
        assert_eq!(l.nodes(), 9);
        for j in 0..9 {
            assert!((l.centre(j) - (-1.0 + 0.375 * j as f64)).abs() < 1e-15);
        }
    }

    #[test]
    fn normalised_layer_sums_to_one_and_matches_hand_value() {
        let l = layer();
        let z = Vec3::zeros();
        // zeta = 0: |zeta - s_j 1|^2 = 12 s_j^2, h_j ~ exp(-3 s_j^2) (width 2).
        let h = l.eval(&z, &z, &z, &z);
        let raw: Vec<f64> = (0..9).map(|j| (-3.0 * l.centre(j).powi(2)).exp()).collect();
        let total: f64 = raw.iter().sum();
        for j in 0..9 {
            assert!((h[j] - raw[j] / total).abs() < 1e-14, "node {j}");
        }
        assert!((h.sum() - 1.0).abs() < 1e-14);
        assert!(h.iter().skip(9).all(|x| *x == 0.0));
        // Far outside the centres the layer still sums to one (no 0/0).
        let far = Vec3::new(1e4, -3e3, 50.0 * PI);
        let h = l.eval(&far, &far, &far, &Vec3::new(2.0, -2.0, 1.5));
        assert!(h.iter().all(|x| x.is_finite()));
        assert!((h.sum() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn unnormalised_layer_is_the_plain_gaussian() {
        let p = RbfParams {
            normalised: false,
            ..RbfParams::default()
        };
        let l = RbfLayer::new(&p, &Vec3::new(2.0, 2.0, 1.5));
        // eta = [10, 10, pi] scales to ones; tau = tau_max scales to ones: zeta = 1 (12 dims).
        let e = Vec3::new(10.0, 10.0, PI);
        let h = l.eval(&e, &e, &e, &Vec3::new(2.0, 2.0, 1.5));
        for j in 0..9 {
            let want = (-12.0 * (1.0 - l.centre(j)).powi(2) / 4.0).exp();
            assert!((h[j] - want).abs() < 1e-14);
        }
        // node at s = 1 (j = 16/3?) not on the grid; node 5 (s = 0.875) is the largest.
        let argmax = (0..9).max_by(|&a, &b| h[a].total_cmp(&h[b])).unwrap();
        assert_eq!(argmax, 5);
    }

    proptest::proptest! {
        #[test]
        fn recurrence_matches_node_by_node_evaluation(
            a in proptest::array::uniform3(-30f64..30.0),
            b in proptest::array::uniform3(-30f64..30.0),
            t in proptest::array::uniform3(-5f64..5.0),
            normalised in proptest::bool::ANY,
            nodes in 2usize..=MAX_NODES,
            width in 0.5f64..4.0,
        ) {
            // Any node count and width: the one-exp path (nodes on both sides of the vertex)
            // and the two ends (the vertex outside the centres) both against one exp per node.
            let p = RbfParams { normalised, nodes, width, ..RbfParams::default() };
            let l = RbfLayer::new(&p, &Vec3::new(2.0, 2.0, 1.5));
            let (a, b, t) = (Vec3::from(a), Vec3::from(b), Vec3::from(t));
            let fast = l.eval(&a, &b, &a, &t);
            let slow = l.eval_reference(&a, &b, &a, &t);
            for j in 0..MAX_NODES {
                let tol = 1e-12 * slow[j].abs().max(1e-300) + 1e-300;
                proptest::prop_assert!((fast[j] - slow[j]).abs() <= tol.max(1e-13 * slow.amax()),
                    "node {}: {} vs {}", j, fast[j], slow[j]);
            }
        }
    }

    #[test]
    fn nearest_index_is_round_then_clamp() {
        for k in -40..200 {
            let x = 0.05 * f64::from(k) - 0.5;
            for max in [0usize, 1, 3, 8] {
                let want = x.round().clamp(0.0, max as f64) as usize;
                assert_eq!(nearest_index(x, max), want, "x = {x}, max = {max}");
            }
        }
        assert_eq!(nearest_index(f64::NAN, 8), 0);
        assert_eq!(nearest_index(2.5, 8), 3);
        assert_eq!(nearest_index(f64::INFINITY, 8), 8);
    }

    /// Eq. 9 written out: the 12 channels of zeta, `|zeta - c_j|^2` channel by channel, one
    /// `exp` per node, then divided by the sum if normalised. From the parameters, not from the
    /// layer's precomputed constants.
    fn straightforward(p: &RbfParams, tau_max: &Vec3, eta: [&Vec3; 3], tau: &Vec3) -> Vec<f64> {
        let mut zeta = Vec::with_capacity(12);
        for e in eta {
            for l in 0..3 {
                zeta.push(e[l] / p.eta_scale[l]);
            }
        }
        for l in 0..3 {
            zeta.push(tau[l] / tau_max[l]);
        }
        let n = p.nodes;
        let h: Vec<f64> = (0..n)
            .map(|j| {
                let c = p.centre_min + (p.centre_max - p.centre_min) * j as f64 / (n - 1) as f64;
                let dist_sq: f64 = zeta.iter().map(|z| (z - c) * (z - c)).sum();
                (-dist_sq / (p.width * p.width)).exp()
            })
            .collect();
        let total: f64 = h.iter().sum();
        if p.normalised {
            h.iter().map(|x| x / total).collect()
        } else {
            h
        }
    }

    proptest::proptest! {
        /// The optimised layer (two sums, one or two `exp` calls and a recurrence) equals Eq. 9
        /// computed node by node to 1e-12 (relative) over the poses and forces a boat sees.
        #[test]
        fn optimised_layer_equals_the_straightforward_formula(
            now in proptest::array::uniform3(-30f64..30.0),
            d1 in proptest::array::uniform3(-30f64..30.0),
            d2 in proptest::array::uniform3(-30f64..30.0),
            psi in proptest::array::uniform3(-2.0 * PI..2.0 * PI),
            frac in proptest::array::uniform3(-1f64..1.0),
            normalised in proptest::bool::ANY,
        ) {
            let p = RbfParams { normalised, ..RbfParams::default() };
            let tau_max = Vec3::new(2.0, 2.0, 1.5);
            let l = RbfLayer::new(&p, &tau_max);
            let pose = |x: [f64; 3], k: usize| Vec3::new(x[0], x[1], psi[k]);
            let (a, b, c) = (pose(now, 0), pose(d1, 1), pose(d2, 2));
            let tau = Vec3::from(frac).component_mul(&tau_max);
            let fast = l.eval(&a, &b, &c, &tau);
            let want = straightforward(&p, &tau_max, [&a, &b, &c], &tau);
            for (j, w) in want.iter().enumerate() {
                proptest::prop_assert!(*w > 1e-250, "node {}: {} (test range too wide)", j, w);
                proptest::prop_assert!((fast[j] - w).abs() <= 1e-12 * w,
                    "node {}: {} vs {}", j, fast[j], w);
            }
            proptest::prop_assert!(fast.iter().skip(want.len()).all(|x| *x == 0.0));
        }
    }

    #[test]
    fn history_returns_delayed_samples() {
        // t_d = 3 steps: capacity 7.
        let mut hist = PoseHistory::new(0.003, 0.001, &Vec3::zeros());
        assert_eq!(hist.capacity(), 7);
        for k in 1..=20 {
            hist.push(&Vec3::repeat(f64::from(k)));
            let (d1, d2) = hist.delayed();
            assert_eq!(d1.x, f64::from((k - 3).max(0)));
            assert_eq!(d2.x, f64::from((k - 6).max(0)));
        }
    }
}
