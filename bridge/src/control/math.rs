//! Small shared pieces: the rotation `R(psi)` of Eq. 12, heading wrapping and saturation.
//!
//! Frames: earth NED (x north, y east, psi clockwise from north), body surge/sway/yaw; see
//! `docs/frames-and-units.md`.

use super::{Mat3, Vec3};
use std::f64::consts::{PI, TAU};

/// Rotation from body to earth frame: `eta_dot = R(psi) nu`,
/// `R = [[c, -s, 0], [s, c, 0], [0, 0, 1]]`.
#[inline]
pub fn rotation(heading_rad: f64) -> Mat3 {
    let (s, c) = heading_rad.sin_cos();
    Mat3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0)
}

/// `R(psi)` kept as its cosine and sine: `R v` and `R^T v` in four products instead of the nine
/// of a 3 x 3 matrix (same sums in the same order as the matrix product, so the same result
/// but for the sign of an exact zero). One `sin_cos` per heading, shared by every product.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rot {
    /// cos(psi).
    pub c: f64,
    /// sin(psi).
    pub s: f64,
}

impl Rot {
    /// The rotation of heading `heading_rad`.
    #[inline(always)]
    pub fn new(heading_rad: f64) -> Self {
        let (s, c) = heading_rad.sin_cos();
        Self { c, s }
    }

    /// `R(psi) v` (body to earth).
    #[inline(always)]
    pub fn apply(&self, v: &Vec3) -> Vec3 {
        Vec3::new(
            self.c * v.x - self.s * v.y,
            self.s * v.x + self.c * v.y,
            v.z,
        )
    }

    /// `R(psi)^T v` (earth to body).
    #[inline(always)]
    pub fn apply_t(&self, v: &Vec3) -> Vec3 {
        Vec3::new(
            self.c * v.x + self.s * v.y,
            -self.s * v.x + self.c * v.y,
            v.z,
        )
    }
}

/// A 3 x 3 matrix kept with whether surge stands apart (`m01 = m02 = m10 = m20 = 0`, as in
/// every inertia of Eq. 2 and its inverse): then `M v` takes 5 products instead of 9. The
/// skipped entries are exact zeros, so the result is the full product's but for the sign of an
/// exact zero.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SparseMat3 {
    m: Mat3,
    surge_apart: bool,
}

impl SparseMat3 {
    /// `m`, with its zeros found.
    pub fn new(m: Mat3) -> Self {
        let surge_apart =
            m[(0, 1)] == 0.0 && m[(0, 2)] == 0.0 && m[(1, 0)] == 0.0 && m[(2, 0)] == 0.0;
        Self { m, surge_apart }
    }

    /// `M v`.
    #[inline(always)]
    pub fn mul(&self, v: &Vec3) -> Vec3 {
        let m = &self.m;
        if self.surge_apart {
            Vec3::new(
                m[(0, 0)] * v.x,
                m[(1, 1)] * v.y + m[(1, 2)] * v.z,
                m[(2, 1)] * v.y + m[(2, 2)] * v.z,
            )
        } else {
            m * v
        }
    }
}

/// Wrap an angle (rad) to (-pi, pi]. Non-finite input comes back unchanged (NaN stays NaN,
/// so a caller's finiteness check still sees it).
#[inline(always)]
pub fn wrap_angle(angle_rad: f64) -> f64 {
    // The common case (already wrapped) inline, in one comparison; NaN fails it and goes to
    // the slow path, and so do -pi and pi, which it maps to pi.
    if angle_rad.abs() < PI {
        return angle_rad;
    }
    wrap_angle_slow(angle_rad)
}

#[cold]
#[inline(never)]
fn wrap_angle_slow(angle_rad: f64) -> f64 {
    if !angle_rad.is_finite() {
        return angle_rad;
    }
    let w = (angle_rad + PI).rem_euclid(TAU) - PI;
    // rem_euclid lands in [-pi, pi): move -pi to +pi so the interval is (-pi, pi].
    if w <= -PI {
        w + TAU
    } else {
        w
    }
}

/// Clip each axis of `tau` to `[-tau_max_l, tau_max_l]`.
#[inline(always)]
pub fn saturate(tau: &Vec3, tau_max: &Vec3) -> Vec3 {
    Vec3::new(
        tau.x.clamp(-tau_max.x, tau_max.x),
        tau.y.clamp(-tau_max.y, tau_max.y),
        tau.z.clamp(-tau_max.z, tau_max.z),
    )
}

/// `a - b` with the heading part wrapped to (-pi, pi].
#[inline(always)]
pub fn pose_diff(a: &Vec3, b: &Vec3) -> Vec3 {
    Vec3::new(a.x - b.x, a.y - b.y, wrap_angle(a.z - b.z))
}

/// The pose reached from `eta` (m, m, rad; NED) after `dt_s` of the constant body velocity
/// `nu` (m/s, m/s, rad/s): the exact solution of eta_dot = R(psi) nu (Eq. 1) with nu constant,
/// an arc of radius u / r (a straight line when r = 0). `dt_s` may be negative (earlier).
#[must_use]
pub fn advance_pose(eta: &Vec3, nu: &Vec3, dt_s: f64) -> Vec3 {
    let (u, v, r) = (nu[0], nu[1], nu[2]);
    let dpsi = r * dt_s;
    let half = 0.5 * dpsi;
    // integral_0^T (cos, sin)(psi0 + r t) dt = T sinc(r T / 2) (cos, sin)(psi0 + r T / 2)
    let sinc = if half.abs() < 1e-9 {
        1.0
    } else {
        half.sin() / half
    };
    let mid = eta[2] + half;
    let ic = dt_s * sinc * mid.cos();
    let is = dt_s * sinc * mid.sin();
    Vec3::new(
        eta[0] + u * ic - v * is,
        eta[1] + u * is + v * ic,
        eta[2] + dpsi,
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    #[test]
    fn rotation_hand_values() {
        // surge at heading 0 goes north; at +90 deg (east) it goes east; sway is starboard.
        let r0 = rotation(0.0);
        assert!((r0 * Vec3::new(1.0, 0.0, 0.0) - Vec3::new(1.0, 0.0, 0.0)).norm() < 1e-15);
        let r90 = rotation(FRAC_PI_2);
        assert!((r90 * Vec3::new(1.0, 0.0, 0.0) - Vec3::new(0.0, 1.0, 0.0)).norm() < 1e-15);
        assert!((r90 * Vec3::new(0.0, 1.0, 0.0) - Vec3::new(-1.0, 0.0, 0.0)).norm() < 1e-15);
        // 30 deg: cos = sqrt(3)/2, sin = 1/2
        let r30 = rotation(PI / 6.0);
        let c = 3f64.sqrt() / 2.0;
        assert!((r30[(0, 0)] - c).abs() < 1e-15 && (r30[(0, 1)] + 0.5).abs() < 1e-15);
        assert!((r30[(1, 0)] - 0.5).abs() < 1e-15 && (r30[(1, 1)] - c).abs() < 1e-15);
        assert_eq!(r30[(2, 2)], 1.0);
        // orthogonal: R^T R = I
        assert!((r30.transpose() * r30 - Mat3::identity()).norm() < 1e-15);
    }

    #[test]
    fn rot_equals_the_matrix_products() {
        for k in -20..20 {
            let psi = 0.41 * f64::from(k);
            let (m, r) = (rotation(psi), Rot::new(psi));
            let v = Vec3::new(0.3 * f64::from(k), -1.7, 0.25);
            assert_eq!(r.apply(&v), m * v);
            assert_eq!(r.apply_t(&v), m.transpose() * v);
        }
    }

    #[test]
    fn sparse_product_equals_the_full_one() {
        let block = Mat3::new(25.8, 0.0, 0.0, 0.0, 33.8, 1.0115, 0.0, 1.0115, 2.76);
        let full = Mat3::new(25.8, 0.3, -0.1, 0.2, 33.8, 1.0115, -0.4, 1.0115, 2.76);
        for m in [block, block.try_inverse().unwrap(), full] {
            let sm = SparseMat3::new(m);
            assert_eq!(sm.surge_apart, m[(0, 1)] == 0.0, "{m}");
            for k in -10..10 {
                let v = Vec3::new(0.3 * f64::from(k), -1.7 + f64::from(k), 0.25 * f64::from(k));
                assert_eq!(sm.mul(&v), m * v);
            }
        }
    }

    #[test]
    fn wrap_is_half_open_at_minus_pi() {
        assert_eq!(wrap_angle(PI), PI);
        assert!((wrap_angle(-PI) - PI).abs() < 1e-15);
        assert!((wrap_angle(3.0 * PI) - PI).abs() < 1e-12);
        assert!((wrap_angle(1.5 * PI) + 0.5 * PI).abs() < 1e-12);
        assert!((wrap_angle(-1.5 * PI) - 0.5 * PI).abs() < 1e-12);
        assert_eq!(wrap_angle(0.3), 0.3);
        assert!(wrap_angle(f64::NAN).is_nan());
        for k in -50..50 {
            let a = 0.37 * f64::from(k);
            let w = wrap_angle(a);
            assert!(w > -PI && w <= PI, "{a} -> {w}");
            assert!(((a - w) / TAU - ((a - w) / TAU).round()).abs() < 1e-9);
        }
    }

    /// `wrap_angle` as it was, with the interval test `-pi < a <= pi`.
    fn wrap_by_interval(a: f64) -> f64 {
        if a > -PI && a <= PI {
            a
        } else {
            wrap_angle_slow(a)
        }
    }

    #[test]
    fn wrap_fast_test_is_the_interval_test_at_the_edges() {
        // `|a| < pi` takes the fast path exactly where `-pi < a <= pi` did, but for pi itself,
        // which the slow path gives back unchanged.
        let mut edges = vec![
            0.0,
            -0.0,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::MAX,
        ];
        for x in [PI, -PI, TAU, -TAU, 3.0 * PI, -3.0 * PI] {
            edges.extend([x, x.next_up(), x.next_down()]);
        }
        for a in edges {
            assert_eq!(
                wrap_angle(a).to_bits(),
                wrap_by_interval(a).to_bits(),
                "{a}"
            );
        }
    }

    proptest::proptest! {
        #[test]
        fn wrap_fast_test_is_the_interval_test(a in -40.0f64..40.0) {
            proptest::prop_assert_eq!(wrap_angle(a).to_bits(), wrap_by_interval(a).to_bits());
        }
    }
}
