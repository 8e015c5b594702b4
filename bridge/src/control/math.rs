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

/// Wrap an angle (rad) to (-pi, pi]. Non-finite input comes back unchanged (NaN stays NaN,
/// so a caller's finiteness check still sees it).
#[inline]
pub fn wrap_angle(angle_rad: f64) -> f64 {
    if !angle_rad.is_finite() {
        return angle_rad;
    }
    if angle_rad > -PI && angle_rad <= PI {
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
#[inline]
pub fn saturate(tau: &Vec3, tau_max: &Vec3) -> Vec3 {
    Vec3::new(
        tau.x.clamp(-tau_max.x, tau_max.x),
        tau.y.clamp(-tau_max.y, tau_max.y),
        tau.z.clamp(-tau_max.z, tau_max.z),
    )
}

/// `a - b` with the heading part wrapped to (-pi, pi].
#[inline]
pub fn pose_diff(a: &Vec3, b: &Vec3) -> Vec3 {
    Vec3::new(a.x - b.x, a.y - b.y, wrap_angle(a.z - b.z))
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
}
