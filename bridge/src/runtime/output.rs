//! Output profiles: how a saturated force (or the kinematic law's velocity) becomes the
//! autopilot's own pass-through input. No force setpoint exists on the wire
//! (docs/mavlink.md, "Bridge"), so each profile states its mapping exactly.
//!
//! - `rc-override`: RC_CHANNELS_OVERRIDE in MANUAL. Per axis l with channel c (ch3 surge tau_u,
//!   ch4 sway tau_v, ch1 yaw tau_r): `PWM = trim + (tau/tau_max)(max - trim)` for tau >= 0 and
//!   `trim + (tau/tau_max)(trim - min)` for tau < 0, rounded to the nearest microsecond and
//!   clamped to [min, max]. Channels 2, 5..8 are sent as 65535 (leave unchanged).
//! - `manual-control`: MANUAL_CONTROL in MANUAL, `z = 1000 tau_u/tau_max_u`,
//!   `y = 1000 tau_r/tau_max_r`, rounded; x and r = INT16_MAX (unused). The sway force is dropped.
//! - `guided-velocity`: SET_POSITION_TARGET_LOCAL_NED in GUIDED with type_mask 1511
//!   (velocity + yaw rate): `(vx, vy) = R(psi) (alpha_u, alpha_v)` in MAV_FRAME_LOCAL_NED and
//!   `yaw_rate = alpha_r`, where alpha is the kinematic law's body velocity (Eq. 47).

use mavlink::dialects::ardupilotmega::{
    MavFrame, PositionTargetTypemask, MANUAL_CONTROL_DATA, RC_CHANNELS_OVERRIDE_DATA,
    SET_POSITION_TARGET_LOCAL_NED_DATA,
};

use super::wire::Msg;
use crate::control::Vec3;

/// Rover flight modes the bridge uses (custom_mode numbers).
pub mod mode {
    /// MANUAL: pass-through of RC / MANUAL_CONTROL to the motors.
    pub const MANUAL: u32 = 0;
    /// HOLD: motors stopped.
    pub const HOLD: u32 = 4;
    /// GUIDED: kinematic targets.
    pub const GUIDED: u32 = 15;
}

/// How a boat is commanded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Profile {
    /// RC_CHANNELS_OVERRIDE ch3/ch4/ch1 in MANUAL (all three axes).
    RcOverride,
    /// MANUAL_CONTROL z/y in MANUAL (surge and yaw only).
    ManualControl,
    /// SET_POSITION_TARGET_LOCAL_NED velocity + yaw rate in GUIDED.
    GuidedVelocity,
}

impl Profile {
    /// Parse the config's `output` value.
    #[must_use]
    pub fn parse(text: &str) -> Option<Self> {
        match text {
            "rc-override" => Some(Self::RcOverride),
            "manual-control" => Some(Self::ManualControl),
            "guided-velocity" => Some(Self::GuidedVelocity),
            _ => None,
        }
    }

    /// The config spelling.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Self::RcOverride => "rc-override",
            Self::ManualControl => "manual-control",
            Self::GuidedVelocity => "guided-velocity",
        }
    }

    /// The Rover mode this profile drives in.
    #[must_use]
    pub fn mode(self) -> u32 {
        match self {
            Self::RcOverride | Self::ManualControl => mode::MANUAL,
            Self::GuidedVelocity => mode::GUIDED,
        }
    }
}

/// One RC channel's calibration (RCn_MIN / RCn_MAX / RCn_TRIM), microseconds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RcChannel {
    /// RCn_MIN.
    pub min_us: f64,
    /// RCn_MAX.
    pub max_us: f64,
    /// RCn_TRIM.
    pub trim_us: f64,
}

impl Default for RcChannel {
    fn default() -> Self {
        Self {
            min_us: 1100.0,
            max_us: 1900.0,
            trim_us: 1500.0,
        }
    }
}

impl RcChannel {
    /// PWM for a normalised command `u = tau / tau_max` in [-1, 1] (clamped).
    #[must_use]
    pub fn pwm(&self, u: f64) -> u16 {
        let u = if u.is_finite() {
            u.clamp(-1.0, 1.0)
        } else {
            0.0
        };
        let span = if u >= 0.0 {
            self.max_us - self.trim_us
        } else {
            self.trim_us - self.min_us
        };
        let pwm = (self.trim_us + u * span)
            .round()
            .clamp(self.min_us, self.max_us);
        // RC values are well inside u16 after the clamp.
        pwm.clamp(0.0, 65534.0) as u16
    }
}

/// The RC calibration of the three channels the bridge drives.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RcCal {
    /// ch1: steering, yaw moment tau_r.
    pub ch1: RcChannel,
    /// ch3: throttle, surge force tau_u.
    pub ch3: RcChannel,
    /// ch4: lateral, sway force tau_v.
    pub ch4: RcChannel,
}

/// Leave an RC channel unchanged.
pub const RC_UNCHANGED: u16 = u16::MAX;

/// The message that applies `tau_body` (N, N, N m; already saturated) or `alpha_body`
/// (m/s, m/s, rad/s) to boat `target_sysid` with heading `heading_rad`.
#[must_use]
pub fn command(
    profile: Profile,
    target_sysid: u8,
    tau_body: &Vec3,
    tau_max: &Vec3,
    alpha_body: &Vec3,
    heading_rad: f64,
    cal: &RcCal,
) -> Msg {
    let norm = |l: usize| {
        if tau_max[l] > 0.0 {
            tau_body[l] / tau_max[l]
        } else {
            0.0
        }
    };
    match profile {
        Profile::RcOverride => Msg::RC_CHANNELS_OVERRIDE(RC_CHANNELS_OVERRIDE_DATA {
            chan1_raw: cal.ch1.pwm(norm(2)),
            chan2_raw: RC_UNCHANGED,
            chan3_raw: cal.ch3.pwm(norm(0)),
            chan4_raw: cal.ch4.pwm(norm(1)),
            chan5_raw: RC_UNCHANGED,
            chan6_raw: RC_UNCHANGED,
            chan7_raw: RC_UNCHANGED,
            chan8_raw: RC_UNCHANGED,
            target_system: target_sysid,
            target_component: 1,
        }),
        Profile::ManualControl => {
            let axis = |u: f64| {
                let u = if u.is_finite() {
                    u.clamp(-1.0, 1.0)
                } else {
                    0.0
                };
                (u * 1000.0).round() as i16
            };
            Msg::MANUAL_CONTROL(MANUAL_CONTROL_DATA {
                x: i16::MAX,
                y: axis(norm(2)),
                z: axis(norm(0)),
                r: i16::MAX,
                buttons: 0,
                target: target_sysid,
            })
        }
        Profile::GuidedVelocity => {
            let (s, c) = heading_rad.sin_cos();
            let finite = |v: f64| if v.is_finite() { v as f32 } else { 0.0 };
            let vx = c * alpha_body[0] - s * alpha_body[1];
            let vy = s * alpha_body[0] + c * alpha_body[1];
            Msg::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
                time_boot_ms: 0,
                x: 0.0,
                y: 0.0,
                z: 0.0,
                vx: finite(vx),
                vy: finite(vy),
                vz: 0.0,
                afx: 0.0,
                afy: 0.0,
                afz: 0.0,
                yaw: 0.0,
                yaw_rate: finite(alpha_body[2]),
                type_mask: PositionTargetTypemask::from_bits_truncate(
                    GUIDED_VELOCITY_YAW_RATE_MASK,
                ),
                target_system: target_sysid,
                target_component: 1,
                coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            })
        }
    }
}

/// Rover's accepted type_mask for velocity + yaw rate.
pub const GUIDED_VELOCITY_YAW_RATE_MASK: u16 = 1511;

/// Neutral output: zero force / zero velocity in the profile's own message.
#[must_use]
pub fn neutral(profile: Profile, target_sysid: u8, cal: &RcCal) -> Msg {
    command(
        profile,
        target_sysid,
        &Vec3::zeros(),
        &Vec3::new(1.0, 1.0, 1.0),
        &Vec3::zeros(),
        0.0,
        cal,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pwm_mapping_per_side() {
        let ch = RcChannel {
            min_us: 1000.0,
            max_us: 1900.0,
            trim_us: 1500.0,
        };
        assert_eq!(ch.pwm(0.0), 1500);
        assert_eq!(ch.pwm(1.0), 1900);
        assert_eq!(ch.pwm(-1.0), 1000);
        assert_eq!(ch.pwm(0.5), 1700);
        assert_eq!(ch.pwm(-0.5), 1250);
        assert_eq!(ch.pwm(3.0), 1900);
        assert_eq!(ch.pwm(f64::NAN), 1500);
    }

    #[test]
    fn rc_override_channels_carry_the_right_axes() {
        let msg = command(
            Profile::RcOverride,
            4,
            &Vec3::new(1.0, -2.0, 0.75),
            &Vec3::new(2.0, 2.0, 1.5),
            &Vec3::zeros(),
            0.0,
            &RcCal::default(),
        );
        let Msg::RC_CHANNELS_OVERRIDE(rc) = msg else {
            panic!("wrong message")
        };
        assert_eq!(
            (rc.chan3_raw, rc.chan4_raw, rc.chan1_raw),
            (1700, 1100, 1700)
        );
        assert_eq!((rc.chan2_raw, rc.target_system), (RC_UNCHANGED, 4));
    }

    #[test]
    fn manual_control_drops_sway() {
        let Msg::MANUAL_CONTROL(mc) = command(
            Profile::ManualControl,
            2,
            &Vec3::new(-1.0, 2.0, 1.5),
            &Vec3::new(2.0, 2.0, 1.5),
            &Vec3::zeros(),
            0.0,
            &RcCal::default(),
        ) else {
            panic!("wrong message")
        };
        assert_eq!((mc.z, mc.y, mc.x, mc.target), (-500, 1000, i16::MAX, 2));
    }

    #[test]
    fn guided_velocity_rotates_to_ned() {
        let Msg::SET_POSITION_TARGET_LOCAL_NED(sp) = command(
            Profile::GuidedVelocity,
            1,
            &Vec3::zeros(),
            &Vec3::new(2.0, 2.0, 1.5),
            &Vec3::new(1.0, 0.0, 0.1),
            std::f64::consts::FRAC_PI_2,
            &RcCal::default(),
        ) else {
            panic!("wrong message")
        };
        assert!(sp.vx.abs() < 1e-6 && (sp.vy - 1.0).abs() < 1e-6);
        assert_eq!(sp.type_mask.bits(), 1511);
        assert!((sp.yaw_rate - 0.1).abs() < 1e-7);
    }
}
