//! One simulated boat as ArduPilot Rover (FRAME_CLASS 2, omni FRAME_TYPE) shows itself on the
//! wire: a pure state machine, no sockets and no clock.
//!
//! [`BoatVehicle::tick`] advances the Cybership II model (`physics`, the paper's Eq. 12) in
//! fixed 1 ms RK4 steps up to the vehicle time it is given and returns the telemetry that fell
//! due; [`BoatVehicle::handle`] takes one message from a peer and returns the replies. The
//! runtime owns the clock (real time, `--speedup`, or lockstep) and the sockets.
//!
//! What is modelled from ArduPilot Rover (`Rover/GCS_Mavlink.cpp`, `Rover/mode_guided.cpp`,
//! `Rover/failsafe.cpp`, `libraries/GCS_MAVLink/GCS_Common.cpp`): modes MANUAL 0, HOLD 4,
//! GUIDED 15; arming with a position check; RC_CHANNELS_OVERRIDE and MANUAL_CONTROL only from
//! SYSID_MYGCS, with per-channel expiry after RC_OVERRIDE_TIME; GUIDED targets with Rover's
//! type_mask rules and GUID_TIMEOUT; the GCS failsafe; the SRx-style streams at 1 Hz and
//! MAV_CMD_SET_MESSAGE_INTERVAL / REQUEST_MESSAGE; the parameter protocol; an empty mission.
//! `docs/mavlink.md` lists every message, field and difference.

use std::time::Duration;

use mavlink::dialects::ardupilotmega::{
    GpsFixType, MavAutopilot, MavMessage, MavMissionResult, MavModeFlag, MavParamType,
    MavProtocolCapability, MavResult, MavSeverity, MavState, MavSysStatusSensor, MavType,
    ATTITUDE_DATA, AUTOPILOT_VERSION_DATA, GLOBAL_POSITION_INT_DATA, GPS_RAW_INT_DATA,
    HEARTBEAT_DATA, HOME_POSITION_DATA, LOCAL_POSITION_NED_DATA, MESSAGE_INTERVAL_DATA,
    MISSION_ACK_DATA, MISSION_COUNT_DATA, PARAM_VALUE_DATA, RC_CHANNELS_DATA,
    SERVO_OUTPUT_RAW_DATA, STATUSTEXT_DATA, SYSTEM_TIME_DATA, SYS_STATUS_DATA, VFR_HUD_DATA,
};
use mavlink::MavHeader;
use nalgebra::Vector3;

use crate::params::{Params, DEFS};
use crate::physics::{Vessel, VesselParams, VesselState};

/// Physics step: 1 ms of vehicle time (1 kHz RK4).
pub const STEP: Duration = Duration::from_millis(1);

/// Rover mode numbers this simulator implements.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// Pilot (RC override / MANUAL_CONTROL) straight to the thrusters.
    Manual,
    /// Thrusters off.
    Hold,
    /// Kinematic targets from SET_POSITION_TARGET_* / SET_ATTITUDE_TARGET.
    Guided,
}

impl Mode {
    /// Rover's custom_mode number.
    pub fn number(self) -> u32 {
        match self {
            Mode::Manual => 0,
            Mode::Hold => 4,
            Mode::Guided => 15,
        }
    }

    /// The mode for a Rover mode number, if this simulator implements it.
    pub fn from_number(n: u32) -> Option<Self> {
        match n {
            0 => Some(Mode::Manual),
            4 => Some(Mode::Hold),
            15 => Some(Mode::Guided),
            _ => None,
        }
    }

    /// Rover's name for a mode number (for STATUSTEXT).
    pub fn rover_name(n: u32) -> &'static str {
        match n {
            0 => "Manual",
            1 => "Acro",
            3 => "Steering",
            4 => "Hold",
            5 => "Loiter",
            6 => "Follow",
            7 => "Simple",
            8 => "Dock",
            9 => "Circle",
            10 => "Auto",
            11 => "RTL",
            12 => "SmartRTL",
            15 => "Guided",
            16 => "Initialising",
            _ => "Unknown",
        }
    }
}

/// A reply or spontaneous message, sent from (sysid, compid 1) to every peer.
// Moved once from the vehicle to the encoder: boxing the message buys nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum Outgoing {
    /// A message of the dialect.
    Msg(MavMessage),
    /// COMMAND_ACK with a raw command number (covers commands the dialect does not know, and
    /// ArduPilot's ACK of the SET_MODE message, command = 11).
    Ack {
        /// Command number acknowledged.
        command: u16,
        /// Result.
        result: MavResult,
        /// The requester (COMMAND_ACK's target_system extension, as ArduPilot fills it).
        target_system: u8,
        /// The requester's component.
        target_component: u8,
    },
}

/// Counters of what was ignored, for the debug log.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct Ignored {
    /// Messages addressed to another system or component.
    pub other_target: u64,
    /// RC_CHANNELS_OVERRIDE / MANUAL_CONTROL from a sysid other than SYSID_MYGCS.
    pub not_my_gcs: u64,
    /// Setpoints that do not apply now (wrong mode, rejected type_mask or frame, no origin).
    pub setpoint_rejected: u64,
    /// Messages this vehicle has no handler for.
    pub unhandled: u64,
}

/// A telemetry stream: message id and its interval (None = off).
#[derive(Debug, Clone, Copy)]
struct Stream {
    id: u32,
    default: Option<Duration>,
    interval: Option<Duration>,
    next_due: Duration,
}

/// Message ids of the streamed telemetry.
mod id {
    pub const HEARTBEAT: u32 = 0;
    pub const SYS_STATUS: u32 = 1;
    pub const SYSTEM_TIME: u32 = 2;
    pub const GPS_RAW_INT: u32 = 24;
    pub const ATTITUDE: u32 = 30;
    pub const LOCAL_POSITION_NED: u32 = 32;
    pub const GLOBAL_POSITION_INT: u32 = 33;
    pub const SERVO_OUTPUT_RAW: u32 = 36;
    pub const RC_CHANNELS: u32 = 65;
    pub const VFR_HUD: u32 = 74;
    pub const AUTOPILOT_VERSION: u32 = 148;
    pub const HOME_POSITION: u32 = 242;
}

/// ArduPilot's SRx_ groups: REQUEST_DATA_STREAM stream id -> message ids.
fn stream_group(stream_id: u8) -> &'static [u32] {
    match stream_id {
        2 => &[id::SYS_STATUS, id::GPS_RAW_INT],
        3 => &[id::SERVO_OUTPUT_RAW, id::RC_CHANNELS],
        6 => &[id::GLOBAL_POSITION_INT, id::LOCAL_POSITION_NED],
        10 => &[id::ATTITUDE],
        11 => &[id::VFR_HUD],
        12 => &[id::SYSTEM_TIME],
        _ => &[],
    }
}

/// A GUIDED target as Rover's mode_guided keeps it.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Guided {
    /// No target or expired: speed zero, turn rate zero.
    Stop,
    /// Heading (rad, NED) and speed (m/s), set at `at`.
    HeadingSpeed {
        heading_rad: f64,
        speed_mps: f64,
        at: Duration,
    },
    /// Turn rate (rad/s, clockwise positive) and speed, set at `at`.
    TurnRateSpeed {
        rate_radps: f64,
        speed_mps: f64,
        at: Duration,
    },
    /// Position in the local NED frame (never expires).
    Position { north_m: f64, east_m: f64 },
}

/// Gains of the simple speed / heading controller that stands in for Rover's GUIDED controllers.
const SPEED_GAIN_PER_S: f64 = 2.0;
const HEADING_GAIN_PER_S: f64 = 1.5;
const YAW_RATE_GAIN_PER_S: f64 = 4.0;
const MAX_TURN_RATE_RADPS: f64 = 1.0;

/// Where the boat's NED frame sits on the earth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Home {
    /// Latitude (deg).
    pub lat_deg: f64,
    /// Longitude (deg).
    pub lon_deg: f64,
    /// Altitude above the ellipsoid (m).
    pub alt_m: f64,
}

/// Fixed setup of one boat.
#[derive(Debug, Clone)]
pub struct BoatSetup {
    /// MAVLink system id (component is always 1).
    pub sysid: u8,
    /// Default SYSID_MYGCS.
    pub gcs_sysid: u8,
    /// Home / EKF origin.
    pub home: Home,
    /// Vessel model.
    pub vessel: VesselParams,
    /// `[x_north_m, y_east_m, heading_rad]` at boot.
    pub initial: [f64; 3],
    /// Vehicle time before the fake GPS has a 3D fix.
    pub gps_delay: Duration,
    /// Unix time at boot (us), for SYSTEM_TIME.
    pub boot_unix_us: u64,
    /// Whether HEARTBEAT is left to the caller (lockstep: heartbeats go out on wall time).
    pub external_heartbeat: bool,
}

/// Parameter values the 1 kHz loop reads, refreshed on every PARAM_SET (a name lookup per
/// physics step would cost more than the step).
#[derive(Debug, Clone, Copy)]
struct Cache {
    /// [min, max, trim] (us) of RC1, RC3, RC4 at indices 0, 2, 3.
    rc: [[f64; 3]; 4],
    tau_max: Vector3<f64>,
    omni: bool,
    slew_pct_per_s: f64,
    override_time_s: f64,
    guid_timeout_s: f64,
    fs_gcs_enable: bool,
    fs_gcs_timeout_s: f64,
    fs_action: u32,
    gcs_sysid: u32,
    wp_speed_mps: f64,
    wp_radius_m: f64,
}

impl Cache {
    fn from(p: &Params) -> Self {
        let g = |n: &str| f64::from(p.get(n));
        let rc = |n: u8| {
            [
                g(&format!("RC{n}_MIN")),
                g(&format!("RC{n}_MAX")),
                g(&format!("RC{n}_TRIM")),
            ]
        };
        Self {
            rc: [rc(1), [1100.0, 1900.0, 1500.0], rc(3), rc(4)],
            tau_max: Vector3::new(g("SIM_TAU_MAX_X"), g("SIM_TAU_MAX_Y"), g("SIM_TAU_MAX_N")),
            omni: (1.0..=3.0).contains(&g("FRAME_TYPE")),
            slew_pct_per_s: g("MOT_SLEWRATE"),
            override_time_s: g("RC_OVERRIDE_TIME"),
            guid_timeout_s: g("GUID_TIMEOUT"),
            fs_gcs_enable: g("FS_GCS_ENABLE") != 0.0,
            fs_gcs_timeout_s: g("FS_GCS_TIMEOUT"),
            fs_action: g("FS_ACTION") as u32,
            gcs_sysid: g("SYSID_MYGCS") as u32,
            wp_speed_mps: g("WP_SPEED"),
            wp_radius_m: g("WP_RADIUS"),
        }
    }
}

/// One boat's running state.
#[derive(Debug, Clone)]
pub struct BoatVehicle {
    setup: BoatSetup,
    vessel: Vessel,
    params: Params,
    cache: Cache,
    mode: Mode,
    armed: bool,
    time: Duration,
    streams: Vec<Stream>,
    /// RC input per channel 1..8: override value (0 = none) and when it was set.
    rc_value: [u16; 8],
    rc_time: [Duration; 8],
    guided: Guided,
    guided_timeout_said: bool,
    gcs_last_seen: Option<Duration>,
    fs_gcs_bits: bool,
    fs_gcs_triggered: bool,
    /// Slew-limited throttle output, -1..1.
    throttle_out: f64,
    /// Normalised outputs [throttle, lateral, steering] of the last step, -1..1.
    outputs: [f64; 3],
    pending: Vec<Outgoing>,
    ignored: Ignored,
    home_sent: bool,
}

/// Address every COMMAND_ACK in `out` to the requester, as ArduPilot's `command_ack_send`
/// does (the target_system / target_component extension fields).
fn address_acks(out: &mut [Outgoing], from: &MavHeader) {
    for o in out {
        if let Outgoing::Ack {
            target_system,
            target_component,
            ..
        } = o
        {
            *target_system = from.system_id as u8;
            *target_component = from.component_id;
        }
    }
}

fn statustext(severity: MavSeverity, text: &str) -> Outgoing {
    Outgoing::Msg(MavMessage::STATUSTEXT(STATUSTEXT_DATA {
        severity,
        text: text.into(),
    }))
}

fn wrap_pi(a: f64) -> f64 {
    let mut x = (a + std::f64::consts::PI).rem_euclid(2.0 * std::f64::consts::PI);
    if x < 0.0 {
        x += 2.0 * std::f64::consts::PI;
    }
    x - std::f64::consts::PI
}

impl BoatVehicle {
    /// Boot a boat: MANUAL, disarmed, at its initial pose, time zero.
    pub fn new(setup: BoatSetup) -> Self {
        let [x, y, psi] = setup.initial;
        let vessel = Vessel::new(
            setup.vessel,
            VesselState {
                eta: Vector3::new(x, y, psi),
                nu: Vector3::zeros(),
            },
        );
        let params = Params::new(setup.sysid, setup.gcs_sysid, setup.vessel.tau_max);
        let one_hz = Some(Duration::from_secs(1));
        let mut streams: Vec<Stream> = [
            id::HEARTBEAT,
            id::SYS_STATUS,
            id::GPS_RAW_INT,
            id::GLOBAL_POSITION_INT,
            id::LOCAL_POSITION_NED,
            id::ATTITUDE,
            id::VFR_HUD,
            id::RC_CHANNELS,
            id::SERVO_OUTPUT_RAW,
            id::SYSTEM_TIME,
        ]
        .iter()
        .map(|&id| Stream {
            id,
            default: one_hz,
            interval: one_hz,
            next_due: Duration::ZERO,
        })
        .collect();
        streams.push(Stream {
            id: id::HOME_POSITION,
            default: None,
            interval: None,
            next_due: Duration::ZERO,
        });
        if setup.external_heartbeat {
            streams[0].interval = None;
            streams[0].default = None;
        }
        let cache = Cache::from(&params);
        Self {
            setup,
            vessel,
            params,
            cache,
            mode: Mode::Manual,
            armed: false,
            time: Duration::ZERO,
            streams,
            rc_value: [0; 8],
            rc_time: [Duration::ZERO; 8],
            guided: Guided::Stop,
            guided_timeout_said: false,
            gcs_last_seen: None,
            fs_gcs_bits: false,
            fs_gcs_triggered: false,
            throttle_out: 0.0,
            outputs: [0.0; 3],
            pending: Vec::new(),
            ignored: Ignored::default(),
            home_sent: false,
        }
    }

    /// System id.
    pub fn sysid(&self) -> u8 {
        self.setup.sysid
    }

    /// Vehicle time since boot.
    pub fn time(&self) -> Duration {
        self.time
    }

    /// Current mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Whether armed.
    pub fn armed(&self) -> bool {
        self.armed
    }

    /// The vessel (state, applied force).
    pub fn vessel(&self) -> &Vessel {
        &self.vessel
    }

    /// Parameters.
    pub fn params(&self) -> &Params {
        &self.params
    }

    /// What was ignored so far.
    pub fn ignored(&self) -> Ignored {
        self.ignored
    }

    /// Whether the GCS failsafe has acted and not cleared.
    pub fn gcs_failsafe(&self) -> bool {
        self.fs_gcs_triggered
    }

    fn gcs_sysid(&self) -> u32 {
        self.cache.gcs_sysid
    }

    fn has_position(&self) -> bool {
        self.time >= self.setup.gps_delay
    }

    /// Whether `msg` from `from` is a setpoint of the controlling peer (SYSID_MYGCS), the
    /// event that advances time in lockstep.
    pub fn is_lockstep_setpoint(&self, from: &MavHeader, msg: &MavMessage) -> bool {
        from.system_id == self.gcs_sysid()
            && matches!(
                msg,
                MavMessage::RC_CHANNELS_OVERRIDE(_)
                    | MavMessage::MANUAL_CONTROL(_)
                    | MavMessage::SET_POSITION_TARGET_LOCAL_NED(_)
                    | MavMessage::SET_POSITION_TARGET_GLOBAL_INT(_)
                    | MavMessage::SET_ATTITUDE_TARGET(_)
            )
    }

    /// Advance physics to vehicle time `now` in [`STEP`]s and return what fell due: telemetry
    /// whose interval elapsed, and STATUSTEXTs of timeouts and failsafes. `now` earlier than
    /// the vehicle's time changes nothing.
    pub fn tick(&mut self, now: Duration) -> Vec<Outgoing> {
        while self.time + STEP <= now {
            self.check_timeouts();
            let tau = self.thrust_command(STEP.as_secs_f64());
            self.vessel.step(&tau, STEP.as_secs_f64());
            self.time += STEP;
        }
        self.check_timeouts();
        let mut out = std::mem::take(&mut self.pending);
        if self.has_position() && !self.home_sent {
            // ArduPilot sends HOME_POSITION when home is first set.
            self.home_sent = true;
            out.push(Outgoing::Msg(self.home_position()));
        }
        for i in 0..self.streams.len() {
            let s = self.streams[i];
            let Some(interval) = s.interval else { continue };
            if self.time >= s.next_due {
                if let Some(m) = self.telemetry(s.id) {
                    out.push(Outgoing::Msg(m));
                }
                let mut next = s.next_due + interval;
                if next <= self.time {
                    // Fell behind (a long gap between ticks): no burst, restart the phase.
                    next = self.time + interval;
                }
                self.streams[i].next_due = next;
            }
        }
        out
    }

    /// Vehicle time at which [`Self::tick`] next has something to send: now if messages are
    /// pending, else the earliest stream due (None: nothing streams). Physics does not need
    /// ticks (a tick catches up in 1 ms steps), so a runtime may sleep until then; timeouts
    /// found while catching up go out at that tick.
    pub fn next_due(&self) -> Option<Duration> {
        if !self.pending.is_empty() || (self.has_position() && !self.home_sent) {
            return Some(self.time);
        }
        self.streams
            .iter()
            .filter(|s| s.interval.is_some())
            .map(|s| s.next_due)
            .min()
    }

    /// The HEARTBEAT now (the runtime sends it on wall time in lockstep).
    pub fn heartbeat(&self) -> MavMessage {
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        match self.mode {
            Mode::Manual => base |= MavModeFlag::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
            Mode::Guided => base |= MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED,
            Mode::Hold => {}
        }
        if self.armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        let system_status = if self.fs_gcs_triggered {
            MavState::MAV_STATE_CRITICAL
        } else if self.mode == Mode::Hold {
            MavState::MAV_STATE_STANDBY
        } else {
            MavState::MAV_STATE_ACTIVE
        };
        let mavtype = if self.params.get("FRAME_CLASS") == 2.0 {
            MavType::MAV_TYPE_SURFACE_BOAT
        } else {
            MavType::MAV_TYPE_GROUND_ROVER
        };
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: self.mode.number(),
            mavtype,
            autopilot: MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: base,
            system_status,
            mavlink_version: 3,
        })
    }

    // ---- inputs ----------------------------------------------------------------------------

    /// Handle one message from `from` at the vehicle's current time; returns the replies.
    // SET_MODE and REQUEST_DATA_STREAM are deprecated, yet pymavlink and MAVProxy send them
    // and ArduPilot answers them.
    #[allow(deprecated)]
    pub fn handle(&mut self, from: &MavHeader, msg: &MavMessage) -> Vec<Outgoing> {
        if let (Some(ts), tc) = (msg.target_system_id_opt(), msg.target_component_id_opt()) {
            let for_me = ts == 0 || u32::from(ts) == u32::from(self.setup.sysid);
            let comp_ok = tc.is_none_or(|c| c == 0 || c == 1);
            if !for_me || !comp_ok {
                self.ignored.other_target += 1;
                return Vec::new();
            }
        }
        let now = self.time;
        let from_gcs = from.system_id == self.gcs_sysid();
        let mut out = Vec::new();
        match msg {
            MavMessage::HEARTBEAT(_) => {
                if from_gcs {
                    self.gcs_seen(now);
                }
            }
            MavMessage::COMMAND_LONG(c) => {
                let p = [
                    c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7,
                ];
                self.command(c.command as u32, p, &mut out);
            }
            MavMessage::COMMAND_INT(c) => {
                let p = [
                    c.param1, c.param2, c.param3, c.param4, c.x as f32, c.y as f32, c.z,
                ];
                self.command(c.command as u32, p, &mut out);
            }
            MavMessage::SET_MODE(m) => {
                // ArduPilot acknowledges the SET_MODE message with COMMAND_ACK, command = 11.
                let result = if m
                    .base_mode
                    .contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED)
                {
                    self.set_mode_number(m.custom_mode, &mut out)
                } else {
                    MavResult::MAV_RESULT_DENIED
                };
                out.push(Outgoing::Ack {
                    command: 11,
                    result,
                    target_system: 0,
                    target_component: 0,
                });
            }
            MavMessage::PARAM_REQUEST_LIST(_) => {
                for i in 0..self.params.len() {
                    out.push(self.param_value(i));
                }
            }
            MavMessage::PARAM_REQUEST_READ(r) => {
                let idx = if r.param_index >= 0 {
                    Some(r.param_index as usize).filter(|&i| i < self.params.len())
                } else {
                    r.param_id.to_str().ok().and_then(crate::params::index_of)
                };
                if let Some(i) = idx {
                    out.push(self.param_value(i));
                }
            }
            MavMessage::PARAM_SET(s) => {
                if let Ok(name) = s.param_id.to_str() {
                    if let Ok((i, _)) = self.params.set(name, s.param_value) {
                        self.param_changed(name);
                        out.push(self.param_value(i));
                    }
                }
            }
            MavMessage::MISSION_REQUEST_LIST(_) => {
                out.push(Outgoing::Msg(MavMessage::MISSION_COUNT(
                    MISSION_COUNT_DATA {
                        count: 0,
                        target_system: from.system_id as u8,
                        target_component: from.component_id,
                    },
                )));
            }
            MavMessage::MISSION_CLEAR_ALL(_) => out.push(self.mission_ack(from, true)),
            MavMessage::MISSION_COUNT(c) => out.push(self.mission_ack(from, c.count == 0)),
            MavMessage::REQUEST_DATA_STREAM(r) => {
                let sid = r.req_stream_id as u8;
                let interval = (r.start_stop != 0 && r.req_message_rate > 0)
                    .then(|| Duration::from_secs_f64(1.0 / f64::from(r.req_message_rate)));
                let ids: Vec<u32> = if sid == 0 {
                    (1..=12)
                        .flat_map(|g| stream_group(g).iter().copied())
                        .collect()
                } else {
                    stream_group(sid).to_vec()
                };
                for i in ids {
                    self.set_interval(i, interval);
                }
            }
            MavMessage::RC_CHANNELS_OVERRIDE(o) => {
                if !from_gcs {
                    self.ignored.not_my_gcs += 1;
                } else {
                    self.gcs_seen(now);
                    let ignore_overrides = (self.params.get("RC_OPTIONS") as u32) & 2 != 0;
                    let timeout = self.params.get("RC_OVERRIDE_TIME");
                    if !ignore_overrides && timeout != 0.0 {
                        let ch = [
                            o.chan1_raw,
                            o.chan2_raw,
                            o.chan3_raw,
                            o.chan4_raw,
                            o.chan5_raw,
                            o.chan6_raw,
                            o.chan7_raw,
                            o.chan8_raw,
                        ];
                        for (i, &v) in ch.iter().enumerate() {
                            // 0 releases the channel, UINT16_MAX leaves it as it is.
                            if v != u16::MAX {
                                self.rc_value[i] = v;
                                self.rc_time[i] = now;
                            }
                        }
                    }
                }
            }
            MavMessage::MANUAL_CONTROL(m) => {
                if !from_gcs {
                    self.ignored.not_my_gcs += 1;
                } else if u32::from(m.target) != u32::from(self.setup.sysid) {
                    self.ignored.other_target += 1;
                } else {
                    self.gcs_seen(now);
                    if self.params.get("RC_OVERRIDE_TIME") != 0.0 {
                        // GCS_MAVLINK::manual_override: min + (max - min) * (v + 1000) / 2000.
                        self.manual_axis(0, m.y, "RC1", now);
                        self.manual_axis(2, m.z, "RC3", now);
                    }
                }
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(t) => {
                let ok = self.mode == Mode::Guided && self.has_position() && {
                    let frame = t.coordinate_frame as u32;
                    matches!(frame, 1 | 7 | 8 | 9)
                };
                if ok {
                    let frame = t.coordinate_frame as u32;
                    let psi = self.vessel.state().eta.z;
                    let (n, e) = (self.vessel.state().eta.x, self.vessel.state().eta.y);
                    let body = frame == 8 || frame == 9;
                    let pos = match frame {
                        1 => (f64::from(t.x), f64::from(t.y)),
                        7 => (n + f64::from(t.x), e + f64::from(t.y)),
                        _ => {
                            let (s, c) = psi.sin_cos();
                            let (x, y) = (f64::from(t.x), f64::from(t.y));
                            (n + x * c - y * s, e + x * s + y * c)
                        }
                    };
                    let yaw_offset = if body { psi } else { 0.0 };
                    self.guided_target(
                        t.type_mask.bits(),
                        pos,
                        (f64::from(t.vx), f64::from(t.vy)),
                        f64::from(t.yaw),
                        f64::from(t.yaw_rate),
                        yaw_offset,
                    );
                } else {
                    self.ignored.setpoint_rejected += 1;
                }
            }
            MavMessage::SET_POSITION_TARGET_GLOBAL_INT(t) => {
                let frame = t.coordinate_frame as u32;
                // GLOBAL 0, GLOBAL_RELATIVE_ALT 3, GLOBAL_INT 5, GLOBAL_RELATIVE_ALT_INT 6,
                // GLOBAL_TERRAIN_ALT 10, GLOBAL_TERRAIN_ALT_INT 11.
                if self.mode == Mode::Guided
                    && self.has_position()
                    && matches!(frame, 0 | 3 | 5 | 6 | 10 | 11)
                {
                    let h = self.setup.home;
                    let (n, e, _) = map_3d::geodetic2ned(
                        (f64::from(t.lat_int) * 1e-7).to_radians(),
                        (f64::from(t.lon_int) * 1e-7).to_radians(),
                        h.alt_m,
                        h.lat_deg.to_radians(),
                        h.lon_deg.to_radians(),
                        h.alt_m,
                        map_3d::Ellipsoid::WGS84,
                    );
                    self.guided_target(
                        t.type_mask.bits(),
                        (n, e),
                        (f64::from(t.vx), f64::from(t.vy)),
                        f64::from(t.yaw),
                        f64::from(t.yaw_rate),
                        0.0,
                    );
                } else {
                    self.ignored.setpoint_rejected += 1;
                }
            }
            MavMessage::SET_ATTITUDE_TARGET(a) => {
                let mask = a.type_mask.bits();
                if self.mode != Mode::Guided || mask & 64 != 0 {
                    self.ignored.setpoint_rejected += 1;
                } else {
                    let speed = f64::from(a.thrust.clamp(-1.0, 1.0)) * self.wp_speed();
                    self.guided = if mask & 4 != 0 {
                        let [w, x, y, z] = a.q.map(f64::from);
                        let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
                        Guided::HeadingSpeed {
                            heading_rad: yaw,
                            speed_mps: speed,
                            at: now,
                        }
                    } else {
                        Guided::TurnRateSpeed {
                            rate_radps: f64::from(a.body_yaw_rate),
                            speed_mps: speed,
                            at: now,
                        }
                    };
                    self.guided_timeout_said = false;
                }
            }
            _ => self.ignored.unhandled += 1,
        }
        address_acks(&mut out, from);
        out
    }

    /// A COMMAND_LONG / COMMAND_INT whose command number the dialect does not know.
    pub fn handle_unknown_command(
        &mut self,
        from: &MavHeader,
        command: u16,
        target_system: u8,
    ) -> Vec<Outgoing> {
        if target_system != 0 && target_system != self.setup.sysid {
            self.ignored.other_target += 1;
            return Vec::new();
        }
        vec![Outgoing::Ack {
            command,
            result: MavResult::MAV_RESULT_UNSUPPORTED,
            target_system: from.system_id as u8,
            target_component: from.component_id,
        }]
    }

    fn manual_axis(&mut self, ch: usize, v: i16, prefix: &str, now: Duration) {
        let value = if v == i16::MAX {
            0
        } else {
            let min = self.params.get(&format!("{prefix}_MIN"));
            let max = self.params.get(&format!("{prefix}_MAX"));
            (min + (max - min) * (f32::from(v) + 1000.0) / 2000.0).round() as u16
        };
        self.rc_value[ch] = value;
        self.rc_time[ch] = now;
    }

    fn gcs_seen(&mut self, now: Duration) {
        self.gcs_last_seen = Some(now);
    }

    fn wp_speed(&self) -> f64 {
        self.cache.wp_speed_mps
    }

    /// Rover's handle_set_position_target_*: the type_mask decides which target is taken.
    /// Rover's own mask groups (Rover/defines.h): position bits 0|1, velocity 3|4, acceleration
    /// 6|7, yaw 10, yaw rate 11; the z bits and FORCE (9) are never read.
    fn guided_target(
        &mut self,
        mask: u16,
        pos_ne_m: (f64, f64),
        vel_ne_mps: (f64, f64),
        yaw_rad: f64,
        yaw_rate_radps: f64,
        yaw_offset_rad: f64,
    ) {
        let now = self.time;
        let pos_ignore = mask & 0b11 != 0;
        let vel_ignore = mask & 0b11000 != 0;
        let acc_ignore = mask & 0b1100_0000 != 0;
        let yaw_ignore = mask & (1 << 10) != 0;
        let rate_ignore = mask & (1 << 11) != 0;
        let (vx, vy) = vel_ne_mps;
        let speed_max = self.wp_speed();
        let mut speed = 0.0;
        let mut heading = 0.0;
        if !vel_ignore {
            speed = vx.hypot(vy).clamp(-speed_max, speed_max);
            heading = wrap_pi(vy.atan2(vx) + yaw_offset_rad);
        }
        if !yaw_ignore {
            heading = wrap_pi(yaw_rad + yaw_offset_rad);
        }
        let dir = if !vel_ignore && (!yaw_ignore || !rate_ignore) && vx < 0.0 {
            -1.0
        } else {
            1.0
        };
        let target = if !pos_ignore {
            Some(Guided::Position {
                north_m: pos_ne_m.0,
                east_m: pos_ne_m.1,
            })
        } else if !vel_ignore && acc_ignore && yaw_ignore && rate_ignore {
            Some(Guided::HeadingSpeed {
                heading_rad: heading,
                speed_mps: dir * speed,
                at: now,
            })
        } else if !vel_ignore && acc_ignore && yaw_ignore && !rate_ignore {
            Some(Guided::TurnRateSpeed {
                rate_radps: yaw_rate_radps,
                speed_mps: dir * speed,
                at: now,
            })
        } else if !vel_ignore && acc_ignore && !yaw_ignore && rate_ignore {
            Some(Guided::HeadingSpeed {
                heading_rad: heading,
                speed_mps: dir * speed,
                at: now,
            })
        } else if vel_ignore && acc_ignore && !yaw_ignore && rate_ignore {
            Some(Guided::HeadingSpeed {
                heading_rad: heading,
                speed_mps: 0.0,
                at: now,
            })
        } else if vel_ignore && acc_ignore && yaw_ignore && !rate_ignore {
            Some(Guided::TurnRateSpeed {
                rate_radps: yaw_rate_radps,
                speed_mps: 0.0,
                at: now,
            })
        } else {
            None
        };
        match target {
            Some(t) => {
                self.guided = t;
                self.guided_timeout_said = false;
            }
            None => self.ignored.setpoint_rejected += 1,
        }
    }

    fn command(&mut self, cmd: u32, p: [f32; 7], out: &mut Vec<Outgoing>) {
        let result = match cmd {
            // MAV_CMD_DO_SET_MODE
            176 => {
                if (p[0] as u32) & 1 != 0 {
                    self.set_mode_number(p[1] as u32, out)
                } else {
                    MavResult::MAV_RESULT_DENIED
                }
            }
            // MAV_CMD_COMPONENT_ARM_DISARM
            400 => {
                if p[0] == 1.0 {
                    self.arm(p[1] == 2989.0, out)
                } else if p[0] == 0.0 {
                    if self.armed {
                        self.armed = false;
                        out.push(statustext(
                            MavSeverity::MAV_SEVERITY_INFO,
                            "Throttle disarmed",
                        ));
                    }
                    MavResult::MAV_RESULT_ACCEPTED
                } else {
                    MavResult::MAV_RESULT_DENIED
                }
            }
            // MAV_CMD_SET_MESSAGE_INTERVAL: param1 id, param2 us (-1 off, 0 default).
            511 => {
                let msg_id = p[0] as u32;
                if self.streams.iter().any(|s| s.id == msg_id) {
                    let interval = match p[1] {
                        x if x < 0.0 => None,
                        0.0 => self
                            .streams
                            .iter()
                            .find(|s| s.id == msg_id)
                            .and_then(|s| s.default),
                        x => Some(Duration::from_micros(x as u64)),
                    };
                    self.set_interval(msg_id, interval);
                    MavResult::MAV_RESULT_ACCEPTED
                } else {
                    MavResult::MAV_RESULT_FAILED
                }
            }
            // MAV_CMD_GET_MESSAGE_INTERVAL
            510 => {
                let msg_id = p[0] as u32;
                match self.streams.iter().find(|s| s.id == msg_id) {
                    Some(s) => {
                        let interval_us = s.interval.map_or(-1, |d| d.as_micros() as i32);
                        out.push(Outgoing::Msg(MavMessage::MESSAGE_INTERVAL(
                            MESSAGE_INTERVAL_DATA {
                                interval_us,
                                message_id: msg_id as u16,
                            },
                        )));
                        MavResult::MAV_RESULT_ACCEPTED
                    }
                    None => MavResult::MAV_RESULT_FAILED,
                }
            }
            // MAV_CMD_REQUEST_MESSAGE
            512 => match self.one_shot(p[0] as u32) {
                Some(m) => {
                    out.push(Outgoing::Ack {
                        command: 512,
                        result: MavResult::MAV_RESULT_ACCEPTED,
                        target_system: 0,
                        target_component: 0,
                    });
                    out.push(Outgoing::Msg(m));
                    return;
                }
                None => MavResult::MAV_RESULT_FAILED,
            },
            // MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES
            520 => {
                out.push(Outgoing::Ack {
                    command: 520,
                    result: MavResult::MAV_RESULT_ACCEPTED,
                    target_system: 0,
                    target_component: 0,
                });
                out.push(Outgoing::Msg(self.autopilot_version()));
                return;
            }
            // MAV_CMD_GET_HOME_POSITION
            410 => {
                if self.has_position() {
                    out.push(Outgoing::Ack {
                        command: 410,
                        result: MavResult::MAV_RESULT_ACCEPTED,
                        target_system: 0,
                        target_component: 0,
                    });
                    out.push(Outgoing::Msg(self.home_position()));
                    return;
                }
                MavResult::MAV_RESULT_FAILED
            }
            // MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_CMD_MISSION_START: modes not simulated.
            20 | 300 => MavResult::MAV_RESULT_FAILED,
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        };
        out.push(Outgoing::Ack {
            command: cmd as u16,
            result,
            target_system: 0,
            target_component: 0,
        });
    }

    fn set_mode_number(&mut self, n: u32, out: &mut Vec<Outgoing>) -> MavResult {
        match Mode::from_number(n) {
            Some(m) => {
                self.enter_mode(m);
                MavResult::MAV_RESULT_ACCEPTED
            }
            None => {
                out.push(statustext(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    &format!(
                        "Mode change to {} failed: not in simulator",
                        Mode::rover_name(n)
                    ),
                ));
                MavResult::MAV_RESULT_DENIED
            }
        }
    }

    fn enter_mode(&mut self, m: Mode) {
        if m == Mode::Guided && self.mode != Mode::Guided {
            self.guided = Guided::Stop;
        }
        self.mode = m;
    }

    fn arm(&mut self, force: bool, out: &mut Vec<Outgoing>) -> MavResult {
        if self.armed {
            return MavResult::MAV_RESULT_ACCEPTED;
        }
        let checks = self.params.get("ARMING_CHECK") != 0.0 && !force;
        if checks && !self.has_position() {
            out.push(statustext(
                MavSeverity::MAV_SEVERITY_CRITICAL,
                "PreArm: GPS 1: Bad fix",
            ));
            return MavResult::MAV_RESULT_FAILED;
        }
        self.armed = true;
        self.throttle_out = 0.0;
        out.push(statustext(MavSeverity::MAV_SEVERITY_INFO, "Throttle armed"));
        MavResult::MAV_RESULT_ACCEPTED
    }

    fn set_interval(&mut self, msg_id: u32, interval: Option<Duration>) {
        let now = self.time;
        if let Some(s) = self.streams.iter_mut().find(|s| s.id == msg_id) {
            s.interval = interval;
            s.next_due = now;
        }
    }

    fn param_changed(&mut self, name: &str) {
        self.cache = Cache::from(&self.params);
        if name.starts_with("SIM_TAU_MAX_") {
            let t = [
                f64::from(self.params.get("SIM_TAU_MAX_X")),
                f64::from(self.params.get("SIM_TAU_MAX_Y")),
                f64::from(self.params.get("SIM_TAU_MAX_N")),
            ];
            self.vessel.set_tau_max(t);
        }
    }

    fn param_value(&self, i: usize) -> Outgoing {
        let (d, v) = self.params.at(i).expect("index comes from the table");
        Outgoing::Msg(MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: v,
            param_count: DEFS.len() as u16,
            param_index: i as u16,
            param_id: d.name.into(),
            param_type: d.kind,
        }))
    }

    fn mission_ack(&self, from: &MavHeader, accepted: bool) -> Outgoing {
        Outgoing::Msg(MavMessage::MISSION_ACK(MISSION_ACK_DATA {
            target_system: from.system_id as u8,
            target_component: from.component_id,
            mavtype: if accepted {
                MavMissionResult::MAV_MISSION_ACCEPTED
            } else {
                MavMissionResult::MAV_MISSION_UNSUPPORTED
            },
        }))
    }

    // ---- time-driven behaviour -------------------------------------------------------------

    fn override_active(&self, ch: usize) -> bool {
        let v = self.rc_value[ch];
        if v == 0 {
            return false;
        }
        let t = self.cache.override_time_s;
        if t < 0.0 {
            return true;
        }
        t > 0.0 && (self.time - self.rc_time[ch]).as_secs_f64() < t
    }

    /// The PWM the autopilot sees on channel `ch` (0-based): the override while active, else 0
    /// (no RC receiver).
    fn rc_in(&self, ch: usize) -> u16 {
        if self.override_active(ch) {
            self.rc_value[ch]
        } else {
            0
        }
    }

    /// RC input as -1..1 about trim, by RCn_MIN/MAX/TRIM; no input reads as trim.
    fn rc_norm(&self, ch: usize) -> f64 {
        let pwm = self.rc_in(ch);
        if pwm == 0 {
            return 0.0;
        }
        let [min, max, trim] = self.cache.rc[ch];
        let pwm = f64::from(pwm);
        let x = if pwm > trim {
            (pwm - trim) / (max - trim).max(1.0)
        } else {
            (pwm - trim) / (trim - min).max(1.0)
        };
        x.clamp(-1.0, 1.0)
    }

    fn check_timeouts(&mut self) {
        let now = self.time;
        // GUIDED velocity / heading / turn-rate targets expire after GUID_TIMEOUT.
        if let Guided::HeadingSpeed { at, .. } | Guided::TurnRateSpeed { at, .. } = self.guided {
            let timeout = self.cache.guid_timeout_s;
            if (now - at).as_secs_f64() > timeout {
                self.guided = Guided::Stop;
                if self.mode == Mode::Guided && !self.guided_timeout_said {
                    self.guided_timeout_said = true;
                    let text = format!("target not received last {timeout:.0}secs, stopping");
                    self.pending
                        .push(statustext(MavSeverity::MAV_SEVERITY_WARNING, &text));
                }
            }
        }
        // Ground-station failsafe (Rover::gcs_failsafe_check + failsafe_trigger).
        if !self.cache.fs_gcs_enable {
            return;
        }
        let Some(seen) = self.gcs_last_seen else {
            return;
        };
        let lost = (now - seen).as_secs_f64() > self.cache.fs_gcs_timeout_s;
        if !lost {
            if self.fs_gcs_bits {
                self.fs_gcs_bits = false;
                if self.fs_gcs_triggered {
                    self.fs_gcs_triggered = false;
                    self.pending.push(statustext(
                        MavSeverity::MAV_SEVERITY_INFO,
                        "GCS Failsafe Cleared",
                    ));
                }
            }
            return;
        }
        self.fs_gcs_bits = true;
        if !self.fs_gcs_triggered && self.mode != Mode::Hold {
            self.fs_gcs_triggered = true;
            self.pending.push(statustext(
                MavSeverity::MAV_SEVERITY_WARNING,
                "GCS Failsafe",
            ));
            self.rc_value = [0; 8];
            match self.cache.fs_action {
                0 => {}
                // RTL, SmartRTL are not simulated: Rover falls through to Hold when they fail.
                1..=4 => self.enter_mode(Mode::Hold),
                _ => {
                    if self.armed {
                        self.armed = false;
                        self.pending.push(statustext(
                            MavSeverity::MAV_SEVERITY_INFO,
                            "Throttle disarmed",
                        ));
                    }
                }
            }
        }
    }

    /// Body-frame force command for the next step [surge N, sway N, yaw N m], and the
    /// normalised outputs it came from.
    fn thrust_command(&mut self, dt_s: f64) -> Vector3<f64> {
        let tau_max = self.cache.tau_max;
        let omni = self.cache.omni;
        // Desired normalised outputs [throttle, lateral, steering].
        let want = if !self.armed {
            [0.0; 3]
        } else {
            match self.mode {
                Mode::Hold => [0.0; 3],
                Mode::Manual => {
                    let lateral = if omni { self.rc_norm(3) } else { 0.0 };
                    [self.rc_norm(2), lateral, self.rc_norm(0)]
                }
                Mode::Guided => self.guided_outputs(&tau_max),
            }
        };
        // MOT_SLEWRATE: throttle may change by at most this many percent per second.
        let slew = self.cache.slew_pct_per_s;
        self.throttle_out = if slew > 0.0 {
            let max_step = slew / 100.0 * dt_s;
            self.throttle_out + (want[0] - self.throttle_out).clamp(-max_step, max_step)
        } else {
            want[0]
        };
        self.outputs = [self.throttle_out, want[1], want[2]];
        Vector3::new(
            self.outputs[0] * tau_max.x,
            self.outputs[1] * tau_max.y,
            self.outputs[2] * tau_max.z,
        )
    }

    /// GUIDED: a speed loop on surge and a heading / turn-rate loop on yaw, with the model's
    /// damping as feed-forward; no lateral thrust (Rover never strafes in GUIDED).
    fn guided_outputs(&self, tau_max: &Vector3<f64>) -> [f64; 3] {
        let s = self.vessel.state();
        let (u, r, psi) = (s.nu.x, s.nu.z, s.eta.z);
        let (speed, rate) = match self.guided {
            Guided::Stop => (0.0, 0.0),
            Guided::HeadingSpeed {
                heading_rad,
                speed_mps,
                ..
            } => (
                speed_mps,
                (HEADING_GAIN_PER_S * wrap_pi(heading_rad - psi))
                    .clamp(-MAX_TURN_RATE_RADPS, MAX_TURN_RATE_RADPS),
            ),
            Guided::TurnRateSpeed {
                rate_radps,
                speed_mps,
                ..
            } => (speed_mps, rate_radps),
            Guided::Position { north_m, east_m } => {
                let (dn, de) = (north_m - s.eta.x, east_m - s.eta.y);
                let dist = dn.hypot(de);
                if dist <= self.cache.wp_radius_m.max(0.05) {
                    (0.0, 0.0)
                } else {
                    let err = wrap_pi(de.atan2(dn) - psi);
                    // Slow down near the point and while pointing away from it.
                    let speed = self.wp_speed().min(0.5 * dist) * err.cos().max(0.0);
                    (
                        speed,
                        (HEADING_GAIN_PER_S * err).clamp(-MAX_TURN_RATE_RADPS, MAX_TURN_RATE_RADPS),
                    )
                }
            }
        };
        let p = self.vessel.params();
        let nu_d = Vector3::new(speed, 0.0, rate);
        let d = p.damping_matrix(&nu_d) * nu_d;
        let surge = d.x + p.m11_kg * SPEED_GAIN_PER_S * (speed - u);
        let yaw = d.z + p.m33_kg_m2 * YAW_RATE_GAIN_PER_S * (rate - r);
        let norm = |f: f64, m: f64| {
            if m > 0.0 {
                (f / m).clamp(-1.0, 1.0)
            } else {
                0.0
            }
        };
        [norm(surge, tau_max.x), 0.0, norm(yaw, tau_max.z)]
    }

    // ---- telemetry -------------------------------------------------------------------------

    fn time_boot_ms(&self) -> u32 {
        self.time.as_millis() as u32
    }

    /// Position as (lat_deg, lon_deg, alt_m) from the local NED frame, by map_3d (WGS-84).
    pub fn geodetic(&self) -> (f64, f64, f64) {
        let h = self.setup.home;
        let s = self.vessel.state();
        let (lat, lon, alt) = map_3d::ned2geodetic(
            s.eta.x,
            s.eta.y,
            0.0,
            h.lat_deg.to_radians(),
            h.lon_deg.to_radians(),
            h.alt_m,
            map_3d::Ellipsoid::WGS84,
        );
        (lat.to_degrees(), lon.to_degrees(), alt)
    }

    /// Earth-frame velocity [north, east] (m/s).
    fn vel_ne(&self) -> (f64, f64) {
        let s = self.vessel.state();
        let v = crate::physics::rotation(s.eta.z) * s.nu;
        (v.x, v.y)
    }

    fn heading_cdeg(&self) -> u16 {
        let deg = wrap_pi(self.vessel.state().eta.z)
            .to_degrees()
            .rem_euclid(360.0);
        ((deg * 100.0).round() as u16) % 36000
    }

    fn one_shot(&self, msg_id: u32) -> Option<MavMessage> {
        match msg_id {
            id::AUTOPILOT_VERSION => Some(self.autopilot_version()),
            id::HOME_POSITION => self.has_position().then(|| self.home_position()),
            id::HEARTBEAT => Some(self.heartbeat()),
            other => self.telemetry(other),
        }
    }

    // PARAM_FLOAT is deprecated in favour of PARAM_ENCODE_C_CAST; both are set, as clients
    // of either age look for one of them.
    #[allow(deprecated)]
    fn autopilot_version(&self) -> MavMessage {
        type C = MavProtocolCapability;
        let capabilities = C::MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
            | C::MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | C::MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | C::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | C::MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
            | C::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | C::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
            | C::MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | C::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST;
        MavMessage::AUTOPILOT_VERSION(AUTOPILOT_VERSION_DATA {
            capabilities,
            uid: u64::from(self.setup.sysid),
            // 4.5.7 official (FIRMWARE_VERSION_TYPE_OFFICIAL = 255), as ArduPilot packs it.
            flight_sw_version: (4 << 24) | (5 << 16) | (7 << 8) | 255,
            middleware_sw_version: 0,
            os_sw_version: 0,
            board_version: 0,
            vendor_id: 0,
            product_id: 0,
            flight_custom_version: *b"flotilla",
            middleware_custom_version: [0; 8],
            os_custom_version: [0; 8],
        })
    }

    fn home_position(&self) -> MavMessage {
        let h = self.setup.home;
        MavMessage::HOME_POSITION(HOME_POSITION_DATA {
            latitude: (h.lat_deg * 1e7).round() as i32,
            longitude: (h.lon_deg * 1e7).round() as i32,
            altitude: (h.alt_m * 1000.0).round() as i32,
            x: 0.0,
            y: 0.0,
            z: 0.0,
            q: [1.0, 0.0, 0.0, 0.0],
            approach_x: 0.0,
            approach_y: 0.0,
            approach_z: 0.0,
        })
    }

    fn sensors(&self) -> (MavSysStatusSensor, MavSysStatusSensor, MavSysStatusSensor) {
        type S = MavSysStatusSensor;
        let present = S::MAV_SYS_STATUS_SENSOR_3D_GYRO
            | S::MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | S::MAV_SYS_STATUS_SENSOR_3D_MAG
            | S::MAV_SYS_STATUS_SENSOR_GPS
            | S::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
            | S::MAV_SYS_STATUS_SENSOR_YAW_POSITION
            | S::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
            | S::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
            | S::MAV_SYS_STATUS_AHRS
            | S::MAV_SYS_STATUS_SENSOR_BATTERY
            | S::MAV_SYS_STATUS_PREARM_CHECK;
        let mut enabled = present;
        if !self.armed {
            enabled.remove(S::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS);
        }
        // ArduPilot sets the GEOFENCE health bit whenever no fence has failed, also with no
        // fence at all; MAVProxy reads a clear bit as "fence breach".
        let mut health = present | S::MAV_SYS_STATUS_GEOFENCE;
        if !self.has_position() {
            health.remove(S::MAV_SYS_STATUS_SENSOR_GPS | S::MAV_SYS_STATUS_PREARM_CHECK);
        }
        (present, enabled, health)
    }

    /// A streamed message for `msg_id` now, if this vehicle sends that message.
    fn telemetry(&self, msg_id: u32) -> Option<MavMessage> {
        let t_ms = self.time_boot_ms();
        let s = *self.vessel.state();
        let (vn, ve) = self.vel_ne();
        let fix = self.has_position();
        let (lat, lon, alt) = self.geodetic();
        let lat_e7 = (lat * 1e7).round() as i32;
        let lon_e7 = (lon * 1e7).round() as i32;
        let pwm = |x: f64| (1500.0 + 400.0 * x).round() as u16;
        let m = match msg_id {
            id::HEARTBEAT => self.heartbeat(),
            id::SYS_STATUS => {
                let (present, enabled, health) = self.sensors();
                MavMessage::SYS_STATUS(SYS_STATUS_DATA {
                    onboard_control_sensors_present: present,
                    onboard_control_sensors_enabled: enabled,
                    onboard_control_sensors_health: health,
                    load: 100,
                    voltage_battery: 12_600,
                    current_battery: -1,
                    drop_rate_comm: 0,
                    errors_comm: 0,
                    errors_count1: 0,
                    errors_count2: 0,
                    errors_count3: 0,
                    errors_count4: 0,
                    battery_remaining: 100,
                })
            }
            id::GPS_RAW_INT => {
                let speed = vn.hypot(ve);
                let cog = if speed > 0.01 {
                    (ve.atan2(vn).to_degrees().rem_euclid(360.0) * 100.0) as u16 % 36000
                } else {
                    0
                };
                MavMessage::GPS_RAW_INT(GPS_RAW_INT_DATA {
                    time_usec: self.time.as_micros() as u64,
                    lat: if fix { lat_e7 } else { 0 },
                    lon: if fix { lon_e7 } else { 0 },
                    alt: if fix {
                        (alt * 1000.0).round() as i32
                    } else {
                        0
                    },
                    eph: if fix { 121 } else { u16::MAX },
                    epv: if fix { 200 } else { u16::MAX },
                    vel: (speed * 100.0).round() as u16,
                    cog,
                    fix_type: if fix {
                        GpsFixType::GPS_FIX_TYPE_3D_FIX
                    } else {
                        GpsFixType::GPS_FIX_TYPE_NO_FIX
                    },
                    satellites_visible: if fix { 10 } else { 0 },
                })
            }
            id::GLOBAL_POSITION_INT => {
                if !fix {
                    return None;
                }
                MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                    time_boot_ms: t_ms,
                    lat: lat_e7,
                    lon: lon_e7,
                    alt: (alt * 1000.0).round() as i32,
                    relative_alt: 0,
                    vx: (vn * 100.0).round() as i16,
                    vy: (ve * 100.0).round() as i16,
                    vz: 0,
                    hdg: self.heading_cdeg(),
                })
            }
            id::LOCAL_POSITION_NED => {
                if !fix {
                    return None;
                }
                MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                    time_boot_ms: t_ms,
                    x: s.eta.x as f32,
                    y: s.eta.y as f32,
                    z: 0.0,
                    vx: vn as f32,
                    vy: ve as f32,
                    vz: 0.0,
                })
            }
            id::ATTITUDE => MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: t_ms,
                roll: 0.0,
                pitch: 0.0,
                yaw: wrap_pi(s.eta.z) as f32,
                rollspeed: 0.0,
                pitchspeed: 0.0,
                yawspeed: s.nu.z as f32,
            }),
            id::VFR_HUD => MavMessage::VFR_HUD(VFR_HUD_DATA {
                airspeed: vn.hypot(ve) as f32,
                groundspeed: vn.hypot(ve) as f32,
                alt: alt as f32,
                climb: 0.0,
                heading: (self.heading_cdeg() / 100) as i16,
                throttle: (self.outputs[0].abs() * 100.0).round() as u16,
            }),
            id::RC_CHANNELS => {
                let c: Vec<u16> = (0..8).map(|i| self.rc_in(i)).collect();
                MavMessage::RC_CHANNELS(RC_CHANNELS_DATA {
                    time_boot_ms: t_ms,
                    chan1_raw: c[0],
                    chan2_raw: c[1],
                    chan3_raw: c[2],
                    chan4_raw: c[3],
                    chan5_raw: c[4],
                    chan6_raw: c[5],
                    chan7_raw: c[6],
                    chan8_raw: c[7],
                    chancount: if c.iter().any(|&v| v != 0) { 8 } else { 0 },
                    rssi: 255,
                    ..Default::default()
                })
            }
            id::SERVO_OUTPUT_RAW => MavMessage::SERVO_OUTPUT_RAW(SERVO_OUTPUT_RAW_DATA {
                time_usec: self.time.as_micros() as u32,
                servo1_raw: pwm(self.outputs[2]),
                servo2_raw: 0,
                servo3_raw: pwm(self.outputs[0]),
                servo4_raw: pwm(self.outputs[1]),
                servo5_raw: 0,
                servo6_raw: 0,
                servo7_raw: 0,
                servo8_raw: 0,
                port: 0,
            }),
            id::SYSTEM_TIME => MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA {
                time_unix_usec: self.setup.boot_unix_us + self.time.as_micros() as u64,
                time_boot_ms: t_ms,
            }),
            id::HOME_POSITION => {
                if !fix {
                    return None;
                }
                self.home_position()
            }
            _ => return None,
        };
        Some(m)
    }
}

/// `target_system_id` / `target_component_id` of the crate, named so the intent reads at the
/// call site; MANUAL_CONTROL's `target` is checked by its handler.
trait Targets {
    fn target_system_id_opt(&self) -> Option<u8>;
    fn target_component_id_opt(&self) -> Option<u8>;
}

impl Targets for MavMessage {
    fn target_system_id_opt(&self) -> Option<u8> {
        mavlink::Message::target_system_id(self)
    }
    fn target_component_id_opt(&self) -> Option<u8> {
        mavlink::Message::target_component_id(self)
    }
}

/// Param type of a definition (re-exported for the docs test).
pub fn param_type(name: &str) -> Option<MavParamType> {
    DEFS.iter().find(|d| d.name == name).map(|d| d.kind)
}
