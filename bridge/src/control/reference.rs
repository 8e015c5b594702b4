//! The virtual leader's path: `eta_d(t)` with analytic first and second derivatives.
//!
//! - [`ReferencePath::Paper`]: the paper's Eq. 69 as the spec restores it (continuous): a line
//!   north at 0.1 m/s for 50 s, two half circles of radius 5 m at 0.1 m/s (heading 0 -> pi ->
//!   0), then a line north again, until 400 s (and on along that line after it).
//! - [`ReferencePath::Line`]: a straight line with a smooth speed ramp.
//! - [`ReferencePath::Waypoints`]: straight segments joined by circular arcs of `turn_radius_m`,
//!   speed ramped up at the start and down at the end, then held at the last point.
//!
//! Assumption A2 (bounded eta_d, eta_d_dot, eta_d_ddot) holds for all three: positions have
//! continuous velocity and bounded acceleration; the heading rate steps where a line meets an
//! arc (as in the paper's Eq. 69), so the heading's second derivative is reported as its
//! piecewise value (0 on lines and arcs at constant speed).
//! Frames: earth NED, heading clockwise from north, continuous (not wrapped).

use super::controller::ControlError;
use super::Vec3;
use std::f64::consts::PI;

/// The leader's state at one time (earth NED): eta_d [m, m, rad], its first [m/s, m/s, rad/s]
/// and second derivatives [m/s^2, m/s^2, rad/s^2].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Reference {
    /// eta_d.
    pub eta_d: Vec3,
    /// d eta_d / dt.
    pub eta_d_dot: Vec3,
    /// d^2 eta_d / dt^2.
    pub eta_d_ddot: Vec3,
}

/// Ramp time of the waypoint path's speed at its start and end (s).
pub const WAYPOINT_RAMP_S: f64 = 10.0;

/// A path for the virtual leader.
#[derive(Debug, Clone, PartialEq)]
pub enum ReferencePath {
    /// Eq. 69 as restored in the spec (continuous).
    Paper,
    /// From `start_ned_m` along `heading_rad` (clockwise from north) at `speed_mps`, reached
    /// after a smooth ramp of `ramp_s` (0: at once).
    Line {
        /// Start [north m, east m].
        start_ned_m: [f64; 2],
        /// Direction and reference heading (rad).
        heading_rad: f64,
        /// Cruise speed (m/s).
        speed_mps: f64,
        /// Speed ramp duration (s).
        ramp_s: f64,
    },
    /// Through `points_ned_m`, corners rounded with arcs of `turn_radius_m` (smaller where a
    /// segment is too short), at `speed_mps` after a ramp of [`WAYPOINT_RAMP_S`].
    Waypoints {
        /// Waypoints [north m, east m].
        points_ned_m: Vec<[f64; 2]>,
        /// Cruise speed (m/s).
        speed_mps: f64,
        /// Corner radius (m).
        turn_radius_m: f64,
    },
}

/// Smoothstep speed profile: speed fraction sigma(x) = 3x^2 - 2x^3 on x = t / T in [0, 1].
/// Returns (distance / (v T), speed / v, acceleration T / v).
fn ramp(x: f64) -> (f64, f64, f64) {
    let x = x.clamp(0.0, 1.0);
    (
        x * x * x - 0.5 * x * x * x * x,
        3.0 * x * x - 2.0 * x * x * x,
        6.0 * x - 6.0 * x * x,
    )
}

impl ReferencePath {
    /// The leader's state at `t_s` (s since the start; before 0 the path's start at rest).
    pub fn sample(&self, t_s: f64) -> Reference {
        match self {
            ReferencePath::Paper => paper(t_s),
            ReferencePath::Line {
                start_ned_m,
                heading_rad,
                speed_mps,
                ramp_s,
            } => {
                let (s, v, a) = speed_profile(t_s, *speed_mps, *ramp_s);
                let (sn, cs) = heading_rad.sin_cos();
                Reference {
                    eta_d: Vec3::new(
                        start_ned_m[0] + s * cs,
                        start_ned_m[1] + s * sn,
                        *heading_rad,
                    ),
                    eta_d_dot: Vec3::new(v * cs, v * sn, 0.0),
                    eta_d_ddot: Vec3::new(a * cs, a * sn, 0.0),
                }
            }
            ReferencePath::Waypoints {
                points_ned_m,
                speed_mps,
                turn_radius_m,
            } => waypoints(points_ned_m, *speed_mps, *turn_radius_m, t_s),
        }
    }

    /// How long the path lasts (s): 400 for the paper, the time to the last waypoint, none for
    /// a line.
    pub fn duration_hint_s(&self) -> Option<f64> {
        match self {
            ReferencePath::Paper => Some(400.0),
            ReferencePath::Line { .. } => None,
            ReferencePath::Waypoints {
                points_ned_m,
                speed_mps,
                turn_radius_m,
            } => {
                let len = Corners::new(points_ned_m, *turn_radius_m).total_length();
                if *speed_mps > 0.0 {
                    let (t_ramp, cruise) = waypoint_timing(len, *speed_mps);
                    Some(2.0 * t_ramp + cruise)
                } else {
                    None
                }
            }
        }
    }

    /// Check the path's numbers.
    ///
    /// # Errors
    /// [`ControlError::BadParams`] naming the key and its rule.
    pub fn validate(&self) -> Result<(), ControlError> {
        let bad =
            |key: &'static str, rule: &'static str| Err(ControlError::BadParams { key, rule });
        match self {
            ReferencePath::Paper => Ok(()),
            ReferencePath::Line {
                start_ned_m,
                heading_rad,
                speed_mps,
                ramp_s,
            } => {
                if !start_ned_m.iter().all(|x| x.is_finite()) || !heading_rad.is_finite() {
                    return bad("start_ned_m", "finite");
                }
                if !(speed_mps.is_finite() && *speed_mps >= 0.0) {
                    return bad("speed_mps", "finite and >= 0");
                }
                if !(ramp_s.is_finite() && *ramp_s >= 0.0) {
                    return bad("ramp_s", "finite and >= 0");
                }
                Ok(())
            }
            ReferencePath::Waypoints {
                points_ned_m,
                speed_mps,
                turn_radius_m,
            } => {
                if points_ned_m.len() < 2 {
                    return bad("points_ned_m", "at least two points");
                }
                if !points_ned_m.iter().flatten().all(|x| x.is_finite()) {
                    return bad("points_ned_m", "finite");
                }
                if points_ned_m
                    .windows(2)
                    .any(|w| (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]) < 1e-6)
                {
                    return bad("points_ned_m", "consecutive points distinct");
                }
                if !(speed_mps.is_finite() && *speed_mps > 0.0) {
                    return bad("speed_mps", "finite and > 0");
                }
                if !(turn_radius_m.is_finite() && *turn_radius_m > 0.0) {
                    return bad("turn_radius_m", "finite and > 0");
                }
                Ok(())
            }
        }
    }
}

/// Distance, speed and acceleration along a line with a smoothstep ramp of `ramp_s`.
fn speed_profile(t_s: f64, v: f64, ramp_s: f64) -> (f64, f64, f64) {
    if t_s <= 0.0 {
        return (0.0, 0.0, 0.0);
    }
    if ramp_s <= 0.0 {
        return (v * t_s, v, 0.0);
    }
    if t_s < ramp_s {
        let (s, sp, a) = ramp(t_s / ramp_s);
        (s * v * ramp_s, sp * v, a * v / ramp_s)
    } else {
        (0.5 * v * ramp_s + v * (t_s - ramp_s), v, 0.0)
    }
}

fn paper(t: f64) -> Reference {
    let v = 0.1;
    let w = 1.0 / 50.0;
    let t1 = 50.0;
    let t2 = 50.0 + 50.0 * PI;
    let t3 = 50.0 + 100.0 * PI;
    if t < 0.0 {
        return Reference::default();
    }
    if t < t1 {
        return Reference {
            eta_d: Vec3::new(t * v, 0.0, 0.0),
            eta_d_dot: Vec3::new(v, 0.0, 0.0),
            eta_d_ddot: Vec3::zeros(),
        };
    }
    if t < t2 {
        let s = (t - t1) * w;
        let (sn, cs) = s.sin_cos();
        return Reference {
            eta_d: Vec3::new(5.0 * sn + 5.0, -5.0 * cs + 5.0, s),
            eta_d_dot: Vec3::new(5.0 * w * cs, 5.0 * w * sn, w),
            eta_d_ddot: Vec3::new(-5.0 * w * w * sn, 5.0 * w * w * cs, 0.0),
        };
    }
    if t < t3 {
        let s = (t - t2) * w;
        let (sn, cs) = s.sin_cos();
        return Reference {
            eta_d: Vec3::new(-5.0 * sn + 5.0, -5.0 * cs + 15.0, PI - s),
            eta_d_dot: Vec3::new(-5.0 * w * cs, 5.0 * w * sn, -w),
            eta_d_ddot: Vec3::new(5.0 * w * w * sn, 5.0 * w * w * cs, 0.0),
        };
    }
    Reference {
        eta_d: Vec3::new(5.0 + (t - t3) * v, 20.0, 0.0),
        eta_d_dot: Vec3::new(v, 0.0, 0.0),
        eta_d_ddot: Vec3::zeros(),
    }
}

/// Ramp time and cruise time for a path of length `len` at speed `v`: ramps of
/// [`WAYPOINT_RAMP_S`] each cover v T / 2; a short path gets shorter ramps and no cruise.
fn waypoint_timing(len: f64, v: f64) -> (f64, f64) {
    let t_ramp = WAYPOINT_RAMP_S.min(len / v);
    (t_ramp, (len - v * t_ramp).max(0.0) / v)
}

/// The rounded-corner geometry of a waypoint list, walked without allocating.
struct Corners<'a> {
    pts: &'a [[f64; 2]],
    radius: f64,
}

/// One piece of the path: a straight line or an arc.
#[derive(Debug, Clone, Copy)]
struct Piece {
    /// Start point.
    p0: [f64; 2],
    /// Heading at the start (continuous).
    psi0: f64,
    /// Length (m).
    len: f64,
    /// Signed curvature (1/m, positive turning clockwise/starboard); 0 on a line.
    kappa: f64,
}

impl<'a> Corners<'a> {
    fn new(pts: &'a [[f64; 2]], radius: f64) -> Self {
        Self {
            pts,
            radius: radius.max(0.0),
        }
    }

    /// Unit direction and length of segment i (from point i to i + 1).
    fn seg(&self, i: usize) -> ([f64; 2], f64) {
        let (a, b) = (self.pts[i], self.pts[i + 1]);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len = dx.hypot(dy);
        if len > 0.0 {
            ([dx / len, dy / len], len)
        } else {
            ([1.0, 0.0], 0.0)
        }
    }

    /// Corner at interior point i (1..n-1): signed turn angle, tangent distance, radius.
    fn corner(&self, i: usize) -> (f64, f64, f64) {
        let (u1, l1) = self.seg(i - 1);
        let (u2, l2) = self.seg(i);
        let cross = u1[0] * u2[1] - u1[1] * u2[0];
        let dot = u1[0] * u2[0] + u1[1] * u2[1];
        let theta = cross.atan2(dot);
        let half_tan = (theta.abs() / 2.0).tan();
        if half_tan < 1e-12 || self.radius <= 0.0 {
            return (theta, 0.0, 0.0);
        }
        // Each segment gives at most half its length to each of its corners.
        let d_max = 0.5 * l1.min(l2);
        let d = (self.radius * half_tan).min(d_max);
        (theta, d, d / half_tan)
    }

    /// Call `f` on every piece in order; stop when it returns false.
    fn walk(&self, mut f: impl FnMut(&Piece) -> bool) {
        let n = self.pts.len();
        if n < 2 {
            return;
        }
        let (u0, _) = self.seg(0);
        let mut psi = u0[1].atan2(u0[0]);
        let mut start = self.pts[0];
        let mut d_in = 0.0;
        for i in 0..n - 1 {
            let (u, len) = self.seg(i);
            let (theta, d_out, radius) = if i + 1 < n - 1 {
                self.corner(i + 1)
            } else {
                (0.0, 0.0, 0.0)
            };
            let line_len = (len - d_in - d_out).max(0.0);
            if !f(&Piece {
                p0: start,
                psi0: psi,
                len: line_len,
                kappa: 0.0,
            }) {
                return;
            }
            let corner_start = [
                self.pts[i + 1][0] - u[0] * d_out,
                self.pts[i + 1][1] - u[1] * d_out,
            ];
            if radius > 0.0 {
                let kappa = theta.signum() / radius;
                if !f(&Piece {
                    p0: corner_start,
                    psi0: psi,
                    len: theta.abs() * radius,
                    kappa,
                }) {
                    return;
                }
            }
            psi += theta;
            let (u_next, _) = if i + 1 < n - 1 {
                self.seg(i + 1)
            } else {
                (u, 0.0)
            };
            start = [
                self.pts[i + 1][0] + u_next[0] * d_out,
                self.pts[i + 1][1] + u_next[1] * d_out,
            ];
            d_in = d_out;
        }
    }

    fn total_length(&self) -> f64 {
        let mut len = 0.0;
        self.walk(|p| {
            len += p.len;
            true
        });
        len
    }
}

impl Piece {
    /// Position and heading at arc length `s` into the piece.
    fn at(&self, s: f64) -> ([f64; 2], f64) {
        if self.kappa == 0.0 {
            let (sn, cs) = self.psi0.sin_cos();
            ([self.p0[0] + s * cs, self.p0[1] + s * sn], self.psi0)
        } else {
            // Centre is to starboard (kappa > 0) or port of the start heading.
            let r = 1.0 / self.kappa;
            let psi = self.psi0 + s * self.kappa;
            let (s0, c0) = self.psi0.sin_cos();
            let (s1, c1) = psi.sin_cos();
            // Earth frame with heading psi: tangent (cos, sin); starboard normal (-sin, cos).
            let centre = [self.p0[0] - r * s0, self.p0[1] + r * c0];
            ([centre[0] + r * s1, centre[1] - r * c1], psi)
        }
    }
}

fn waypoints(pts: &[[f64; 2]], v: f64, radius: f64, t_s: f64) -> Reference {
    let corners = Corners::new(pts, radius);
    let first = match pts.first() {
        Some(p) => *p,
        None => return Reference::default(),
    };
    let total = corners.total_length();
    if v.is_nan() || v <= 0.0 || total <= 0.0 {
        let psi = if pts.len() >= 2 {
            let (u, _) = corners.seg(0);
            u[1].atan2(u[0])
        } else {
            0.0
        };
        return Reference {
            eta_d: Vec3::new(first[0], first[1], psi),
            ..Reference::default()
        };
    }
    let (t_ramp, cruise) = waypoint_timing(total, v);
    // Distance, speed, acceleration along the path: ramp up, cruise, ramp down, hold.
    let (s, sp, acc) = if t_s <= 0.0 {
        (0.0, 0.0, 0.0)
    } else if t_s < t_ramp {
        let (s, sp, a) = ramp(t_s / t_ramp);
        (s * v * t_ramp, sp * v, a * v / t_ramp)
    } else if t_s < t_ramp + cruise {
        (0.5 * v * t_ramp + v * (t_s - t_ramp), v, 0.0)
    } else if t_s < 2.0 * t_ramp + cruise {
        let (s, sp, a) = ramp((2.0 * t_ramp + cruise - t_s) / t_ramp);
        (total - s * v * t_ramp, sp * v, -a * v / t_ramp)
    } else {
        (total, 0.0, 0.0)
    };
    let mut found: Option<(Piece, f64)> = None;
    let mut acc_len = 0.0;
    let mut last: Option<Piece> = None;
    corners.walk(|p| {
        last = Some(*p);
        if s <= acc_len + p.len && p.len > 0.0 {
            found = Some((*p, s - acc_len));
            return false;
        }
        acc_len += p.len;
        true
    });
    let (piece, into) = match (found, last) {
        (Some(f), _) => f,
        (None, Some(p)) => (p, p.len),
        (None, None) => return Reference::default(),
    };
    let (pos, psi) = piece.at(into.clamp(0.0, piece.len));
    let (sn, cs) = psi.sin_cos();
    let k = piece.kappa;
    Reference {
        eta_d: Vec3::new(pos[0], pos[1], psi),
        eta_d_dot: Vec3::new(sp * cs, sp * sn, sp * k),
        eta_d_ddot: Vec3::new(
            acc * cs - sp * sp * k * sn,
            acc * sn + sp * sp * k * cs,
            acc * k,
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Numerical derivative check of a path over [t0, t1].
    fn check_derivatives(path: &ReferencePath, t0: f64, t1: f64, tol: f64) {
        let h = 1e-4;
        let mut t = t0;
        while t < t1 {
            let r = path.sample(t);
            let rp = path.sample(t + h);
            let rm = path.sample(t - h);
            let num_dot = (rp.eta_d - rm.eta_d) / (2.0 * h);
            let num_ddot = (rp.eta_d_dot - rm.eta_d_dot) / (2.0 * h);
            assert!(
                (num_dot - r.eta_d_dot).norm() < tol,
                "t = {t}: {num_dot} vs {}",
                r.eta_d_dot
            );
            assert!(
                (num_ddot - r.eta_d_ddot).norm() < tol,
                "t = {t}: {num_ddot} vs {}",
                r.eta_d_ddot
            );
            t += 0.37;
        }
    }

    #[test]
    fn paper_path_is_continuous_at_the_joins() {
        let p = ReferencePath::Paper;
        for tj in [50.0, 50.0 + 50.0 * PI, 50.0 + 100.0 * PI] {
            let a = p.sample(tj - 1e-9);
            let b = p.sample(tj);
            assert!((a.eta_d - b.eta_d).norm() < 1e-8, "jump at {tj}");
            assert!((a.eta_d_dot.xy() - b.eta_d_dot.xy()).norm() < 1e-8);
        }
        let end1 = p.sample(50.0 + 50.0 * PI);
        assert!((end1.eta_d - Vec3::new(5.0, 10.0, PI)).norm() < 1e-9);
        let end = p.sample(400.0);
        assert!(
            (end.eta_d - Vec3::new(5.0 + (350.0 - 100.0 * PI) / 10.0, 20.0, 0.0)).norm() < 1e-9
        );
        assert_eq!(p.sample(20.0).eta_d, Vec3::new(2.0, 0.0, 0.0));
        check_derivatives(&p, 0.1, 399.0, 1e-6);
        // Speed is 0.1 m/s everywhere and the heading follows the velocity direction.
        for k in 0..400 {
            let r = p.sample(f64::from(k) + 0.5);
            assert!((r.eta_d_dot.xy().norm() - 0.1).abs() < 1e-12);
            let dir = r.eta_d_dot.y.atan2(r.eta_d_dot.x);
            assert!(super::super::math::wrap_angle(dir - r.eta_d.z).abs() < 1e-9);
        }
    }

    #[test]
    fn line_ramps_smoothly() {
        let p = ReferencePath::Line {
            start_ned_m: [1.0, 2.0],
            heading_rad: PI / 2.0,
            speed_mps: 0.5,
            ramp_s: 4.0,
        };
        assert_eq!(p.validate(), Ok(()));
        check_derivatives(&p, 0.01, 20.0, 1e-6);
        let r = p.sample(10.0);
        // 0.5 * 0.5 * 4 = 1 m during the ramp, then 0.5 * 6 = 3 m: 4 m east of the start.
        assert!((r.eta_d - Vec3::new(1.0, 6.0, PI / 2.0)).norm() < 1e-12);
        assert_eq!(p.sample(-1.0).eta_d_dot, Vec3::zeros());
    }

    #[test]
    fn waypoints_round_corners_with_bounded_derivatives() {
        // A square-ish path: north 20 m, east 20 m, south 20 m; radius 3 m.
        let p = ReferencePath::Waypoints {
            points_ned_m: vec![[0.0, 0.0], [20.0, 0.0], [20.0, 20.0], [0.0, 20.0]],
            speed_mps: 0.5,
            turn_radius_m: 3.0,
        };
        assert_eq!(p.validate(), Ok(()));
        let dur = p.duration_hint_s().unwrap();
        // Length: 60 - 4 * 3 + 2 * (pi / 2) * 3 = 48 + 3 pi; time = len / v + ramp.
        let len = 48.0 + 3.0 * PI;
        assert!((dur - (len / 0.5 + WAYPOINT_RAMP_S)).abs() < 1e-9, "{dur}");
        let mut t = 0.0;
        let mut prev = p.sample(0.0);
        while t < dur + 5.0 {
            t += 0.01;
            let r = p.sample(t);
            // continuous position and velocity, bounded acceleration
            assert!((r.eta_d.xy() - prev.eta_d.xy()).norm() < 0.006, "t = {t}");
            assert!(
                (r.eta_d_dot.xy() - prev.eta_d_dot.xy()).norm() < 0.003,
                "t = {t}"
            );
            assert!(
                r.eta_d_ddot.xy().norm() <= 0.5 * 0.5 / 3.0 + 1e-9 + 0.075,
                "t = {t}"
            );
            prev = r;
        }
        let end = p.sample(dur + 1.0);
        assert!(
            (end.eta_d - Vec3::new(0.0, 20.0, PI)).norm() < 1e-9,
            "{}",
            end.eta_d
        );
        assert_eq!(end.eta_d_dot, Vec3::zeros());
        // Derivatives by finite differences away from the joins.
        check_derivatives(&p, 0.05, dur, 2e-3);
    }

    #[test]
    fn waypoint_arc_turns_to_port_with_negative_heading_rate() {
        let p = ReferencePath::Waypoints {
            points_ned_m: vec![[0.0, 0.0], [10.0, 0.0], [10.0, -10.0]],
            speed_mps: 1.0,
            turn_radius_m: 2.0,
        };
        // Heading ends at -pi/2 (west); on the arc the heading rate is -v / R.
        let dur = p.duration_hint_s().unwrap();
        assert!((p.sample(dur + 1.0).eta_d - Vec3::new(10.0, -10.0, -PI / 2.0)).norm() < 1e-9);
        let mid = p.sample(WAYPOINT_RAMP_S / 2.0 + 8.0 + PI / 2.0);
        assert!((mid.eta_d_dot.z + 0.5).abs() < 1e-9, "{}", mid.eta_d_dot);
    }
}
