//! Checks on a boat's telemetry before it reaches the law, and a last check on every command
//! before it is sent (issue 5, "Bad input"). Pure: a sample and the last state in, a verdict
//! out; no clock, no I/O. The boat task ([`super::boat`]) applies the verdict.
//!
//! Per message (GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE):
//! - values: finite; latitude in [-90, 90] deg, longitude in [-180, 180] deg; LOCAL_POSITION_NED
//!   x, y within [`MAX_LOCAL_M`] of the EKF origin; heading in (-pi, pi] (with f32 rounding:
//!   ArduPilot's `wrap_PI` may give f32 pi, which is 9e-8 above f64 pi);
//! - time: `time_boot_ms` newer than the last of the same message. Equal is a duplicate
//!   (dropped, not bad); older by up to the reboot step is "backwards" (bad); older by more is a
//!   reboot, which the boat task handles before these checks.
//!
//! Rule ([`TelemetryGuard`]): a single bad sample is dropped and counted (a datagram reordered
//! by the link is "backwards" and harmless); `samples_to_hold` consecutive bad samples of one
//! message hold the boat. Per pose (after the sample checks): a position more than
//! `max_jump_m + 1 m/s x dt` away from the last pose advanced by the observer's velocity over
//! the elapsed vehicle time is a GPS jump and holds the boat at once.
//!
//! The command guard ([`check_command`]): the force about to be sent is finite and inside
//! +-tau_max (and the kinematic velocity finite), else the boat gets neutral and HOLD instead.

use std::f64::consts::PI;
use std::fmt;

use crate::control::Vec3;

/// LOCAL_POSITION_NED farther than this from the EKF origin is absurd (m): no swarm on one
/// telemetry link works 100 km from where its autopilots started.
pub const MAX_LOCAL_M: f64 = 1.0e5;
/// Heading tolerance beyond pi for f32 rounding (rad).
const HEADING_EPS_RAD: f64 = 1e-6;
/// Speed the prediction may be wrong by (m/s): a held boat drifts, the observer lags. Over one
/// 20 ms period it adds 2 cm to the jump limit; over a 3 s outage 3 m.
pub const JUMP_SPEED_SLACK_MPS: f64 = 1.0;

/// Limits for the checks and the rejoin (the `[bridge]` keys of the same names).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoatSafety {
    /// GPS jump limit (m), `[bridge] max_position_jump_m`.
    pub max_jump_m: f64,
    /// Consecutive bad samples of one message that hold the boat, `[bridge] bad_samples_to_hold`.
    pub samples_to_hold: u32,
    /// Mean speed of the slot shift during a rejoin (m/s), `[bridge] rejoin_speed_mps`.
    pub rejoin_speed_mps: f64,
    /// Mean heading rate of the slot shift during a rejoin (rad/s),
    /// `[bridge] rejoin_yaw_rate_radps`.
    pub rejoin_yaw_rate_radps: f64,
}

impl Default for BoatSafety {
    fn default() -> Self {
        Self {
            max_jump_m: 5.0,
            samples_to_hold: 5,
            rejoin_speed_mps: 0.1,
            rejoin_yaw_rate_radps: 0.1,
        }
    }
}

/// The telemetry messages checked, each with its own time and count.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stream {
    /// GLOBAL_POSITION_INT.
    GlobalPosition = 0,
    /// LOCAL_POSITION_NED.
    LocalPosition = 1,
    /// ATTITUDE.
    Attitude = 2,
}

/// What is wrong with a sample.
#[derive(Debug, Clone, PartialEq)]
pub enum Bad {
    /// NaN or infinite value.
    NonFinite {
        /// Which field.
        what: &'static str,
    },
    /// Latitude outside [-90, 90] deg.
    Latitude {
        /// Value, deg.
        deg: f64,
    },
    /// Longitude outside [-180, 180] deg.
    Longitude {
        /// Value, deg.
        deg: f64,
    },
    /// LOCAL_POSITION_NED beyond [`MAX_LOCAL_M`].
    LocalRange {
        /// Which field.
        what: &'static str,
        /// Value, m.
        m: f64,
    },
    /// Heading outside (-pi, pi].
    Heading {
        /// Value, rad.
        rad: f64,
    },
    /// `time_boot_ms` older than the last of the same message.
    TimeBackwards {
        /// This sample's time, ms.
        t_ms: u32,
        /// The newest seen, ms.
        last_ms: u32,
    },
    /// The position is far from the prediction.
    Jump {
        /// Distance from the prediction, m.
        dist_m: f64,
        /// The limit at this elapsed time, m.
        limit_m: f64,
    },
}

impl Bad {
    /// A short name for the first STATUSTEXT (50 characters each).
    #[must_use]
    pub fn kind(&self) -> &'static str {
        match self {
            Self::NonFinite { .. } => "non-finite",
            Self::Latitude { .. } => "latitude",
            Self::Longitude { .. } => "longitude",
            Self::LocalRange { .. } => "local position",
            Self::Heading { .. } => "heading",
            Self::TimeBackwards { .. } => "time backwards",
            Self::Jump { .. } => "GPS jump",
        }
    }
}

impl fmt::Display for Bad {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFinite { what } => write!(f, "{what} not finite"),
            Self::Latitude { deg } => write!(f, "lat {deg:.2} deg outside [-90, 90]"),
            Self::Longitude { deg } => write!(f, "lon {deg:.2} deg outside [-180, 180]"),
            Self::LocalRange { what, m } => write!(f, "{what} {m:.3e} m beyond 1e5 m"),
            Self::Heading { rad } => write!(f, "heading {rad:.2} rad outside (-pi, pi]"),
            Self::TimeBackwards { t_ms, last_ms } => {
                write!(f, "time {t_ms} ms before {last_ms} ms")
            }
            Self::Jump { dist_m, limit_m } => {
                write!(f, "jump {dist_m:.1} m > {limit_m:.1} m from prediction")
            }
        }
    }
}

/// GLOBAL_POSITION_INT's position (1e-7 deg).
///
/// # Errors
/// [`Bad::Latitude`] / [`Bad::Longitude`] out of range.
pub fn check_global(lat_e7: i32, lon_e7: i32) -> Result<(), Bad> {
    let lat = f64::from(lat_e7) * 1e-7;
    let lon = f64::from(lon_e7) * 1e-7;
    if lat.abs() > 90.0 {
        return Err(Bad::Latitude { deg: lat });
    }
    if lon.abs() > 180.0 {
        return Err(Bad::Longitude { deg: lon });
    }
    Ok(())
}

/// LOCAL_POSITION_NED's x (north) and y (east), m.
///
/// # Errors
/// [`Bad::NonFinite`] or [`Bad::LocalRange`].
pub fn check_local(x_m: f32, y_m: f32) -> Result<(), Bad> {
    for (what, v) in [("local x", x_m), ("local y", y_m)] {
        if !v.is_finite() {
            return Err(Bad::NonFinite { what });
        }
        if f64::from(v).abs() > MAX_LOCAL_M {
            return Err(Bad::LocalRange {
                what,
                m: f64::from(v),
            });
        }
    }
    Ok(())
}

/// ATTITUDE's yaw, rad: finite and in (-pi, pi] (within f32 rounding; -pi is pi).
///
/// # Errors
/// [`Bad::NonFinite`] or [`Bad::Heading`].
pub fn check_heading(yaw_rad: f32) -> Result<(), Bad> {
    if !yaw_rad.is_finite() {
        return Err(Bad::NonFinite { what: "heading" });
    }
    let y = f64::from(yaw_rad);
    if y.abs() > PI + HEADING_EPS_RAD {
        return Err(Bad::Heading { rad: y });
    }
    Ok(())
}

/// A GPS jump: `ned_m` against the last pose `last_ned_m` advanced by the earth-frame velocity
/// `vel_ned_mps` (the observer's) over `dt_s` of vehicle time.
///
/// # Errors
/// [`Bad::Jump`] if farther than `max_jump_m + JUMP_SPEED_SLACK_MPS * dt_s`;
/// [`Bad::NonFinite`] for a non-finite position.
pub fn check_jump(
    ned_m: [f64; 2],
    last_ned_m: [f64; 2],
    vel_ned_mps: [f64; 2],
    dt_s: f64,
    max_jump_m: f64,
) -> Result<(), Bad> {
    if !(ned_m[0].is_finite() && ned_m[1].is_finite()) {
        return Err(Bad::NonFinite { what: "position" });
    }
    let dt_s = dt_s.max(0.0);
    let px = last_ned_m[0] + vel_ned_mps[0] * dt_s;
    let py = last_ned_m[1] + vel_ned_mps[1] * dt_s;
    let dist_m = (ned_m[0] - px).hypot(ned_m[1] - py);
    let limit_m = max_jump_m + JUMP_SPEED_SLACK_MPS * dt_s;
    // A NaN prediction (or limit) counts as a jump.
    if dist_m.is_nan() || limit_m.is_nan() || dist_m > limit_m {
        return Err(Bad::Jump { dist_m, limit_m });
    }
    Ok(())
}

/// What to do with a sample.
#[derive(Debug, Clone, PartialEq)]
pub enum Action {
    /// Good: use it.
    Use,
    /// Same time as the last of its message (a duplicated datagram): ignore, not counted.
    Duplicate,
    /// Bad, dropped and counted; not yet enough in a row to hold.
    Drop(Bad),
    /// Bad, and the `samples_to_hold`-th in a row of its message: hold the boat.
    Hold(Bad),
}

/// Per-message times and counts of bad samples.
#[derive(Debug, Clone, Default)]
pub struct TelemetryGuard {
    last_ms: [Option<u32>; 3],
    in_a_row: [u32; 3],
    /// Bad samples seen since the start, all messages.
    pub bad_total: u64,
}

impl TelemetryGuard {
    /// Judge one sample of `stream` at `t_ms` whose values checked `values`.
    /// `samples_to_hold` (>= 1) bad ones in a row give [`Action::Hold`].
    pub fn sample(
        &mut self,
        stream: Stream,
        t_ms: u32,
        values: Result<(), Bad>,
        samples_to_hold: u32,
    ) -> Action {
        let k = stream as usize;
        let verdict = match (values, self.last_ms[k]) {
            (Err(b), _) => Err(b),
            (Ok(()), Some(last)) if t_ms == last => return Action::Duplicate,
            (Ok(()), Some(last)) if t_ms < last => Err(Bad::TimeBackwards {
                t_ms,
                last_ms: last,
            }),
            (Ok(()), _) => Ok(()),
        };
        match verdict {
            Ok(()) => {
                self.last_ms[k] = Some(t_ms);
                self.in_a_row[k] = 0;
                Action::Use
            }
            Err(b) => {
                self.bad_total += 1;
                self.in_a_row[k] += 1;
                if self.in_a_row[k] >= samples_to_hold.max(1) {
                    Action::Hold(b)
                } else {
                    Action::Drop(b)
                }
            }
        }
    }

    /// Forget the times and the runs (a reboot: the clock restarts), keep the total.
    pub fn reset(&mut self) {
        self.last_ms = [None; 3];
        self.in_a_row = [0; 3];
    }
}

/// Why a command must not be sent.
#[derive(Debug, Clone, PartialEq)]
pub enum BadCommand {
    /// A force or velocity component is NaN or infinite.
    NonFinite {
        /// 0-based axis.
        axis: usize,
    },
    /// |tau_l| > tau_max_l.
    OverLimit {
        /// 0-based axis.
        axis: usize,
        /// Value (N or N m).
        tau: f64,
        /// Limit.
        tau_max: f64,
    },
}

impl fmt::Display for BadCommand {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::NonFinite { axis } => write!(f, "non-finite command on axis {axis}"),
            Self::OverLimit { axis, tau, tau_max } => {
                write!(f, "force {tau:.3} over {tau_max} on axis {axis}")
            }
        }
    }
}

/// The last check before a command goes out: `tau` (body frame, N, N, N m) finite and inside
/// +-`tau_max` (1e-9 relative slack for rounding), `alpha` (m/s, m/s, rad/s) finite.
///
/// # Errors
/// The first broken rule.
pub fn check_command(tau: &Vec3, tau_max: &Vec3, alpha: &Vec3) -> Result<(), BadCommand> {
    for axis in 0..3 {
        if !tau[axis].is_finite() || !alpha[axis].is_finite() {
            return Err(BadCommand::NonFinite { axis });
        }
        let lim = tau_max[axis] * (1.0 + 1e-9);
        if tau[axis].abs() > lim {
            return Err(BadCommand::OverLimit {
                axis,
                tau: tau[axis],
                tau_max: tau_max[axis],
            });
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn global_position_in_range_passes_lat_95_and_lon_181_fail() {
        assert_eq!(check_global(-353_632_620, 1_491_652_370), Ok(()));
        assert_eq!(check_global(900_000_000, -1_800_000_000), Ok(()));
        let e = check_global(950_000_000, 0).unwrap_err();
        assert!(matches!(e, Bad::Latitude { deg } if (deg - 95.0).abs() < 1e-9));
        assert_eq!(e.to_string(), "lat 95.00 deg outside [-90, 90]");
        assert!(matches!(
            check_global(0, 1_810_000_000),
            Err(Bad::Longitude { .. })
        ));
        assert!(matches!(
            check_global(i32::MIN, 0),
            Err(Bad::Latitude { .. })
        ));
    }

    #[test]
    fn local_position_nan_inf_and_absurd_fail() {
        assert_eq!(check_local(12.5, -3.0), Ok(()));
        assert_eq!(
            check_local(f32::NAN, 0.0),
            Err(Bad::NonFinite { what: "local x" })
        );
        assert_eq!(
            check_local(0.0, f32::NEG_INFINITY),
            Err(Bad::NonFinite { what: "local y" })
        );
        assert!(matches!(
            check_local(2.0e5, 0.0),
            Err(Bad::LocalRange {
                what: "local x",
                ..
            })
        ));
    }

    #[test]
    fn heading_outside_minus_pi_pi_fails_f32_pi_passes() {
        assert_eq!(check_heading(std::f32::consts::PI), Ok(()));
        assert_eq!(check_heading(-std::f32::consts::PI), Ok(()));
        assert_eq!(check_heading(0.3), Ok(()));
        let e = check_heading(4.0).unwrap_err();
        assert_eq!(e.to_string(), "heading 4.00 rad outside (-pi, pi]");
        assert!(matches!(check_heading(-3.2), Err(Bad::Heading { .. })));
        assert_eq!(
            check_heading(f32::NAN),
            Err(Bad::NonFinite { what: "heading" })
        );
    }

    #[test]
    fn jump_of_100_m_fails_motion_along_the_observer_velocity_passes() {
        // 1 m/s north for 0.02 s: 2 cm ahead of the last pose is the prediction.
        assert_eq!(
            check_jump([0.02, 0.0], [0.0, 0.0], [1.0, 0.0], 0.02, 5.0),
            Ok(())
        );
        // 4 m off after one period: inside 5 m.
        assert_eq!(
            check_jump([4.0, 0.0], [0.0, 0.0], [0.0, 0.0], 0.02, 5.0),
            Ok(())
        );
        let e = check_jump([100.0, 0.0], [0.0, 0.0], [0.0, 0.0], 0.02, 5.0).unwrap_err();
        assert!(matches!(e, Bad::Jump { dist_m, .. } if (dist_m - 100.0).abs() < 1e-9));
        // A boat moving at 2 m/s for 10 s is predicted 20 m on: no jump at 20 m, one at 0 m.
        assert_eq!(
            check_jump([20.0, 0.0], [0.0, 0.0], [2.0, 0.0], 10.0, 5.0),
            Ok(())
        );
        assert!(check_jump([0.0, 0.0], [0.0, 0.0], [2.0, 0.0], 10.0, 5.0).is_err());
        // A long outage widens the limit by 1 m/s: 7 m after 3 s is not a jump.
        assert_eq!(
            check_jump([7.0, 0.0], [0.0, 0.0], [0.0, 0.0], 3.0, 5.0),
            Ok(())
        );
        assert!(check_jump([f64::NAN, 0.0], [0.0, 0.0], [0.0, 0.0], 0.02, 5.0).is_err());
        assert!(check_jump([0.0, 0.0], [0.0, 0.0], [f64::NAN, 0.0], 0.02, 5.0).is_err());
    }

    #[test]
    fn guard_drops_single_bad_samples_and_holds_on_the_nth_in_a_row() {
        let mut g = TelemetryGuard::default();
        let a = Stream::Attitude;
        assert_eq!(g.sample(a, 100, Ok(()), 3), Action::Use);
        assert!(matches!(
            g.sample(a, 120, check_heading(4.0), 3),
            Action::Drop(_)
        ));
        // A good sample ends the run.
        assert_eq!(g.sample(a, 140, Ok(()), 3), Action::Use);
        assert!(matches!(
            g.sample(a, 160, check_heading(4.0), 3),
            Action::Drop(_)
        ));
        assert!(matches!(
            g.sample(a, 180, check_heading(4.0), 3),
            Action::Drop(_)
        ));
        // Bad samples of another message do not add to this one's run.
        assert!(matches!(
            g.sample(Stream::LocalPosition, 180, check_local(f32::NAN, 0.0), 3),
            Action::Drop(_)
        ));
        let held = g.sample(a, 200, check_heading(4.0), 3);
        assert_eq!(held, Action::Hold(Bad::Heading { rad: 4.0 }));
        assert_eq!(g.bad_total, 5);
    }

    #[test]
    fn guard_time_backwards_is_bad_duplicates_are_ignored() {
        let mut g = TelemetryGuard::default();
        let p = Stream::LocalPosition;
        assert_eq!(g.sample(p, 1000, Ok(()), 2), Action::Use);
        assert_eq!(g.sample(p, 1000, Ok(()), 2), Action::Duplicate);
        // One reordered datagram: dropped, the next in order is used.
        assert_eq!(
            g.sample(p, 980, Ok(()), 2),
            Action::Drop(Bad::TimeBackwards {
                t_ms: 980,
                last_ms: 1000
            })
        );
        assert_eq!(g.sample(p, 1020, Ok(()), 2), Action::Use);
        // A clock that steps back 500 ms and stays there: held on the second sample.
        assert!(matches!(g.sample(p, 540, Ok(()), 2), Action::Drop(_)));
        assert!(matches!(
            g.sample(p, 560, Ok(()), 2),
            Action::Hold(Bad::TimeBackwards { .. })
        ));
        assert_eq!(g.bad_total, 3);
        // Other messages keep their own time.
        assert_eq!(g.sample(Stream::Attitude, 560, Ok(()), 2), Action::Use);
        g.reset();
        assert_eq!(g.sample(p, 10, Ok(()), 2), Action::Use);
    }

    #[test]
    fn command_guard_refuses_non_finite_and_over_limit() {
        let max = Vec3::new(2.0, 2.0, 1.5);
        let z = Vec3::zeros();
        assert_eq!(check_command(&Vec3::new(2.0, -2.0, 1.5), &max, &z), Ok(()));
        assert_eq!(
            check_command(&Vec3::new(f64::NAN, 0.0, 0.0), &max, &z),
            Err(BadCommand::NonFinite { axis: 0 })
        );
        assert_eq!(
            check_command(&Vec3::zeros(), &max, &Vec3::new(0.0, f64::INFINITY, 0.0)),
            Err(BadCommand::NonFinite { axis: 1 })
        );
        assert!(matches!(
            check_command(&Vec3::new(0.0, 0.0, -1.6), &max, &z),
            Err(BadCommand::OverLimit { axis: 2, .. })
        ));
    }
}
