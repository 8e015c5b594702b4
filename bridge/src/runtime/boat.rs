//! One task per boat. It owns everything about its boat: link and parameter state, the mode
//! and arming handshake, the failsafes, and the boat's [`Controller`]. Messages from the boat
//! and operator commands come in over `mpsc`; its snapshot (pose, observer velocity nu_hat for
//! the neighbours' Eq. 47, margins) goes out over `watch`.
//!
//! Time: the controller's `dt_s` is the measurement period in vehicle time (GLOBAL_POSITION_INT
//! `time_boot_ms`), and the leader's time advances by the same vehicle `dt_s`, so a run works at
//! any simulator speedup. Staleness of the position is judged in wall time (a silent link stops
//! vehicle time).

use std::collections::BTreeMap;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::{
    MavCmd, MavModeFlag, MavParamType, MavResult, MavSeverity, COMMAND_LONG_DATA,
    PARAM_REQUEST_READ_DATA, PARAM_SET_DATA, STATUSTEXT_DATA,
};
use tokio::sync::{mpsc, watch};
use tracing::{debug, info, warn, Instrument};

use super::bridge::{OwnRx, BRIDGE_COMPID};
use super::geo::{Origin, Unwrap};
use super::latency::{frame_msgid, is_setpoint, Latency, PoseMark};
use super::output::{self, Profile, RcCal, RcChannel};
use super::predict::Predictor;
use super::rejoin::{slot_neighbour, Rejoin};
use super::route::LinkId;
use super::settings::BoatSettings;
use super::telemetry_check::{self as check, Action, Bad, BoatSafety, Stream, TelemetryGuard};
use super::wire::{char_array, char_text, encode, Frame, Msg};
use crate::control::{
    rotation, ControlError, ControlOutput, Controller, Neighbour, Reference, ReferencePath, Vec3,
};

/// Sending straight on a boat's UDP socket (udpout: one fixed target), past the router: a
/// pose's setpoint then takes one task hop instead of three. Used only where the router adds
/// nothing to a boat's own messages: no signing key (one signer) and no `.tlog` (one writer).
/// docs/architecture.md, "From a datagram to a force"; docs/performance.md, "At scale".
#[derive(Debug, Clone)]
pub struct DirectOut {
    /// The link's socket (its task receives on it).
    pub sock: Arc<tokio::net::UdpSocket>,
    /// The boat's address.
    pub target: std::net::SocketAddr,
    /// The bridge's sequence number, shared with the router.
    pub seq: Arc<AtomicU8>,
    /// The link's last pose instant, for the latency histogram.
    pub pose: Arc<PoseMark>,
    /// The latency histogram.
    pub latency: Arc<Latency>,
}

impl DirectOut {
    /// Encode and send now; a full socket buffer drops the datagram, as a radio would.
    fn send(&self, sysid: u8, msg: &Msg) {
        let seq = self.seq.fetch_add(1, Ordering::Relaxed);
        let bytes = encode(sysid, BRIDGE_COMPID, seq, msg);
        if let Err(e) = self.sock.try_send_to(&bytes, self.target) {
            debug!("send to {}: {e}", self.target);
            return;
        }
        if frame_msgid(&bytes).is_some_and(is_setpoint) {
            if let Some(d) = self.pose.take() {
                self.latency.record(d);
            }
        }
    }
}

/// Where an outgoing message goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dest {
    /// One link.
    Link(LinkId),
    /// Every ground-station link.
    Gcs,
    /// Every link.
    All,
}

/// A message for the router to encode (bridge sysid, compid 191), log and send.
#[derive(Debug, Clone)]
pub struct Outgoing {
    /// Where.
    pub dest: Dest,
    /// What.
    pub msg: Msg,
}

/// Operator commands to a boat task.
#[derive(Debug)]
pub enum BoatCmd {
    /// Take control: set the profile's mode, arm, and drive once the leader runs. Clears a
    /// latched failsafe.
    Engage,
    /// Start the leader's clock (vehicle time).
    Start,
    /// Neutral output and HOLD, with this reason in a STATUSTEXT.
    Hold(String),
    /// Neutral output and HOLD, then answer (Ctrl-C).
    Shutdown(tokio::sync::oneshot::Sender<()>),
}

/// Why a boat is held.
#[derive(Debug, Clone, PartialEq)]
pub enum HoldReason {
    /// Position older than the timeout; cleared when fresh positions return.
    Stale,
    /// The controller refused (barrier about to break, non-finite); latched until Engage.
    Controller(String),
    /// The operator or another boat's failsafe; latched until Engage.
    Operator(String),
    /// Back after a position loss, but outside the barrier set (|z1_l| >= k_b_l) even with
    /// the slot shift of the rejoin: the law is undefined there, so the boat is not driven;
    /// latched until Engage.
    CannotRejoin(String),
    /// Telemetry failed its checks ([`super::telemetry_check`]): the text names what; latched
    /// until Engage (the operator decides whether the sensors are fine again).
    BadTelemetry(String),
}

/// Where a boat is in its life.
#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    /// No heartbeat yet, or parameters still being read.
    Connecting,
    /// The boat would ignore the bridge: the text says which parameter to set.
    Refused(String),
    /// Parameters fine, not engaged.
    Ready,
    /// Engaged: mode and arming being confirmed, or driving.
    Engaged,
    /// Neutral output and HOLD.
    Held(HoldReason),
}

/// What a boat task publishes.
#[derive(Debug, Clone)]
pub struct BoatSnapshot {
    /// Phase.
    pub phase: Phase,
    /// Latest measured pose (m, m, rad continuous) in the local frame.
    pub eta: Option<Vec3>,
    /// Observer velocity estimate (body frame); zero when not driving.
    pub nu_hat: Vec3,
    /// Vehicle time of the latest pose, ms.
    pub time_boot_ms: u32,
    /// Leader time (s) of the latest pose, once the boat is driving: a neighbour's pose is
    /// advanced by the difference to the instant of the boat's own sample.
    pub eta_leader_t_s: Option<f64>,
    /// Vehicle mode and armed state from the last heartbeat.
    pub mode: Option<u32>,
    /// Armed bit of the last heartbeat.
    pub armed: bool,
    /// The heartbeat shows the profile's mode and armed, and the leader may start.
    pub driving_ready: bool,
    /// Leader time (s), `None` before the start.
    pub leader_t_s: Option<f64>,
    /// Latest barrier ratio max_l |z1_l| / k_b_l.
    pub blf_ratio: f64,
    /// Latest position tracking error |(x, y) - (x_d, y_d) - mu|, m.
    pub tracking_error_m: f64,
    /// Latest applied force (N, N, N m).
    pub tau: Vec3,
    /// Control steps taken.
    pub steps: u64,
    /// The boats that hear this one use its slot, not its pose (held, lost, or on its way
    /// back: docs/control-law.md, "A held neighbour").
    pub stand_in: bool,
    /// Telemetry samples that failed their checks since the start (dropped or holding).
    pub bad_samples: u64,
}

impl Default for BoatSnapshot {
    fn default() -> Self {
        Self {
            phase: Phase::Connecting,
            eta: None,
            nu_hat: Vec3::zeros(),
            time_boot_ms: 0,
            eta_leader_t_s: None,
            mode: None,
            armed: false,
            driving_ready: false,
            leader_t_s: None,
            blf_ratio: 0.0,
            tracking_error_m: 0.0,
            tau: Vec3::zeros(),
            steps: 0,
            stand_in: false,
            bad_samples: 0,
        }
    }
}

/// One controller step as recorded (CSV and the demo's metrics).
#[derive(Debug, Clone)]
pub struct StateRecord {
    /// 0-based boat index.
    pub boat: usize,
    /// Leader time, s (vehicle time since the start).
    pub t_s: f64,
    /// The boat's time_boot_ms of the measurement.
    pub time_boot_ms: u32,
    /// Measured pose.
    pub eta: Vec3,
    /// The leader's reference at `t_s`.
    pub eta_d: Vec3,
    /// The law's output.
    pub out: ControlOutput,
}

/// Shared, read-only context of every boat task.
#[derive(Debug, Clone)]
pub struct BoatContext {
    /// Bridge system id.
    pub bridge_sysid: u8,
    /// Local frame origin.
    pub origin: Origin,
    /// Requested telemetry rate, Hz: also the setpoint rate (the law runs once per pose).
    pub telemetry_rate_hz: f64,
    /// Wall-clock position timeout.
    pub position_timeout: Duration,
    /// Round trip from a pose's instant to its force acting on the boat (s); 0: no loop-delay
    /// compensation ([`super::predict`]).
    pub loop_delay_s: f64,
    /// Leader path.
    pub leader: Arc<ReferencePath>,
    /// Leader delay after the start, s.
    pub start_delay_s: f64,
    /// Every boat's snapshot (neighbours are read from here).
    pub snapshots: Arc<[watch::Receiver<BoatSnapshot>]>,
    /// Every boat's offset mu.
    pub mus: Arc<[Vec3]>,
    /// Lockstep simulator: every setpoint advances the boat's clock by one telemetry period
    /// (one setpoint per pose), and the bridge kicks a silent boat.
    pub lockstep: bool,
    /// Parameters the operator asked the bridge to set at connect (PARAM_SET, then checked).
    pub set_params: Vec<(String, f32)>,
    /// Woken whenever a boat publishes (lockstep: boats wait for the slowest one).
    pub published: Arc<tokio::sync::Notify>,
    /// Telemetry checks and rejoin limits.
    pub safety: BoatSafety,
}

/// The parameters read at connect (MAV_GCS_SYSID is the 4.7 name of SYSID_MYGCS: either).
const PARAMS: [&str; 13] = [
    "SYSID_MYGCS",
    "MAV_GCS_SYSID",
    "RC_OVERRIDE_TIME",
    "MOT_SLEWRATE",
    "RC1_MIN",
    "RC1_MAX",
    "RC1_TRIM",
    "RC3_MIN",
    "RC3_MAX",
    "RC3_TRIM",
    "RC4_MIN",
    "RC4_MAX",
    "RC4_TRIM",
];

/// Resend interval for setup requests and mode/arm commands (wall clock).
const RETRY: Duration = Duration::from_millis(500);
/// No message from the boat for this long: the link is lost; setup is redone on return.
const LINK_LOST: Duration = Duration::from_secs(3);
/// Lockstep: setpoint silence after which a boat's clock is kicked (wall clock).
/// Lockstep: longest wait for a slower boat (a boat that stopped answering must not stall
/// the others into their own position timeout).
const LOCKSTEP_MAX_WAIT: Duration = Duration::from_millis(100);
const LOCKSTEP_KICK: Duration = Duration::from_millis(60);
/// The same while driving: only a lost datagram stalls the loop; kick well before the
/// position timeout, with the last command (what a real boat keeps applying).
const LOCKSTEP_KICK_DRIVING: Duration = Duration::from_millis(200);
/// Period of a boat's wall tick (failsafe checks, retries, lockstep kicks). Lockstep kicks a
/// silent boat after [`LOCKSTEP_KICK`], so it ticks at 50 Hz; on time the tick only has to
/// notice a stale position well within the 1 s failsafe budget: 10 Hz, or a quarter of a
/// shorter position timeout. At 1000 boats 50 Hz ticks were 50,000 wake-ups a second
/// (docs/performance.md, "At scale").
fn tick_period(lockstep: bool, position_timeout: Duration) -> Duration {
    if lockstep {
        Duration::from_millis(20)
    } else {
        (position_timeout / 4).clamp(Duration::from_millis(5), Duration::from_millis(100))
    }
}

/// Longest time since the last law step for which a pose with a stale heading is left out
/// (`try_control`, with a loop delay).
const MAX_SKIP_S: f64 = 0.1;
/// Longest time a neighbour's pose is advanced (or taken back) to the boat's own instant;
/// older data is the position timeout's business.
const MAX_ALIGN_S: f64 = 0.25;
/// Vehicle time going back by more than this is a reboot.
const REBOOT_BACKSTEP_MS: u32 = 1000;
/// Message ids.
const MSG_ATTITUDE: u32 = 30;
const MSG_LOCAL_POSITION_NED: u32 = 32;
const MSG_GLOBAL_POSITION_INT: u32 = 33;
const MSG_GPS_GLOBAL_ORIGIN: u32 = 49;
const MSG_HOME_POSITION: u32 = 242;
/// The streams asked for at the telemetry rate, in the order their acks are counted.
const STREAMS: [u32; 3] = [
    MSG_GLOBAL_POSITION_INT,
    MSG_ATTITUDE,
    MSG_LOCAL_POSITION_NED,
];
/// GLOBAL_POSITION_INT interval once LOCAL_POSITION_NED is used (5 Hz, for ground stations).
const GPI_DISPLAY_INTERVAL_US: f32 = 200_000.0;
/// LOCAL_POSITION_NED silent this long (wall): fall back to GLOBAL_POSITION_INT.
const LOCAL_STALE: Duration = Duration::from_millis(300);

/// The boat task's state (owned by the task only).
struct Boat {
    s: BoatSettings,
    ctx: BoatContext,
    link: LinkId,
    out: mpsc::Sender<Outgoing>,
    /// Messages to the boat go straight on its socket (else through the router).
    direct: Option<DirectOut>,
    records: Option<mpsc::UnboundedSender<StateRecord>>,
    snap_tx: watch::Sender<BoatSnapshot>,
    snap: BoatSnapshot,

    last_rx: Option<Instant>,
    setup_needed: bool,
    intervals_acked: [bool; 3],
    /// NED of the boat's EKF origin (GPS_GLOBAL_ORIGIN, else HOME_POSITION) in the swarm frame.
    ekf_origin_ned: Option<([f64; 2], bool)>,
    last_local_wall: Option<Instant>,
    last_setup_sent: Option<Instant>,
    params: BTreeMap<String, f32>,
    /// [`Boat::params_complete`] as of the last change of `params` (asked on every tick).
    params_ok: bool,
    refused_reported: Option<String>,
    cal: RcCal,

    want_engaged: bool,
    started: bool,
    leader_t_s: f64,
    last_mode_cmd: Option<Instant>,
    controller: Option<Controller>,

    unwrap: Unwrap,
    att: Option<(u32, f64)>,
    pos_waiting: Option<(u32, [f64; 2])>,
    last_pos_wall: Option<Instant>,
    last_meas_ms: Option<u32>,
    /// Vehicle time (ms) up to which the law has been stepped (its forces sent).
    last_step_ms: Option<f64>,
    last_hold_cmd: Option<Instant>,
    /// A sample waiting to be used (lockstep: until the slowest boat catches up).
    pending: Option<(u32, Vec3)>,
    pending_since: Option<Instant>,
    last_setpoint_wall: Option<Instant>,
    last_cmd: Option<Msg>,
    /// Back from a position loss: the next controller is a cold start that must be checked.
    rejoining: bool,
    /// The return to the slot in progress (its shift d(t)).
    rejoin: Option<Rejoin>,
    /// Loop-delay compensation: the forces sent and the last pose ([`Predictor`]).
    predictor: Predictor,
    /// The observer's lumped estimate of the last step (body frame), for the predictor.
    f_hat: Vec3,
    /// Per-message checks of the telemetry.
    guard: TelemetryGuard,
    /// The last accepted pose for the GPS-jump check: time (ms), (north, east) m, earth
    /// velocity of the observer then (m/s). `None`: accept the next pose as it is.
    jump_ref: Option<(u32, [f64; 2], [f64; 2])>,
    /// The streams were asked for again since the last pose (position silent, link alive).
    streams_reasked: bool,
    /// The mode and arming last seen are stale (held, rebooted): heartbeats count again only
    /// after the boat has answered a mode or arming command sent since, as heartbeats queued
    /// before it (a stalled bridge, a boat that had not yet taken the HOLD) show the old state.
    mode_unconfirmed: bool,
}

/// Spawn-ready boat task body.
///
/// Runs until `cmds` closes or a Shutdown completes.
#[allow(clippy::too_many_arguments)]
pub fn run_boat(
    settings: BoatSettings,
    ctx: BoatContext,
    link: (LinkId, Option<DirectOut>, Option<OwnRx>),
    from_boat: mpsc::Receiver<Frame>,
    cmds: mpsc::Receiver<BoatCmd>,
    out: mpsc::Sender<Outgoing>,
    snap_tx: watch::Sender<BoatSnapshot>,
    records: Option<mpsc::UnboundedSender<StateRecord>>,
) -> impl std::future::Future<Output = ()> + Send {
    let span = tracing::info_span!("boat", boat = settings.index + 1, sysid = settings.sysid);
    boat_loop(settings, ctx, link, from_boat, cmds, out, snap_tx, records).instrument(span)
}

#[allow(clippy::too_many_arguments)]
async fn boat_loop(
    settings: BoatSettings,
    ctx: BoatContext,
    (link, direct, own_rx): (LinkId, Option<DirectOut>, Option<OwnRx>),
    mut from_boat: mpsc::Receiver<Frame>,
    mut cmds: mpsc::Receiver<BoatCmd>,
    out: mpsc::Sender<Outgoing>,
    snap_tx: watch::Sender<BoatSnapshot>,
    records: Option<mpsc::UnboundedSender<StateRecord>>,
) {
    let mbar = settings.params.mbar;
    let mut b = Boat {
        s: settings,
        ctx,
        link,
        out,
        direct,
        records,
        snap_tx,
        snap: BoatSnapshot::default(),
        last_rx: None,
        setup_needed: true,
        intervals_acked: [false; 3],
        ekf_origin_ned: None,
        last_local_wall: None,
        last_setup_sent: None,
        params: BTreeMap::new(),
        params_ok: false,
        refused_reported: None,
        cal: RcCal::default(),
        want_engaged: false,
        started: false,
        leader_t_s: 0.0,
        last_mode_cmd: None,
        controller: None,
        unwrap: Unwrap::default(),
        att: None,
        pos_waiting: None,
        last_pos_wall: None,
        last_meas_ms: None,
        last_step_ms: None,
        last_hold_cmd: None,
        rejoining: false,
        rejoin: None,
        guard: TelemetryGuard::default(),
        jump_ref: None,
        streams_reasked: false,
        mode_unconfirmed: false,
        pending: None,
        pending_since: None,
        last_setpoint_wall: None,
        last_cmd: None,
        predictor: Predictor::new(&mbar),
        f_hat: Vec3::zeros(),
    };
    // Wall tick: failsafe checks and retries, well inside the 1 s reaction budget.
    let mut tick = tokio::time::interval(tick_period(b.ctx.lockstep, b.ctx.position_timeout));
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut own_frames = Vec::new();
    loop {
        tokio::select! {
            frame = from_boat.recv() => match frame {
                Some(f) => b.on_frame(&f).await,
                None => break,
            },
            r = own_readable(own_rx.as_ref()), if own_rx.is_some() => {
                let own = own_rx.as_ref().expect("branch enabled only with a socket");
                if let Err(e) = r {
                    debug!("readable: {e}");
                    continue;
                }
                if !own.drain(&mut own_frames).await {
                    break;
                }
                for f in own_frames.drain(..) {
                    b.on_frame(&f).await;
                }
            },
            cmd = cmds.recv() => match cmd {
                Some(BoatCmd::Shutdown(done)) => {
                    let ours = b.commandable();
                    b.hold(HoldReason::Operator("bridge shutting down".into())).await;
                    // Repeat HOLD: a single datagram may be lost.
                    for _ in 0..if ours { 2 } else { 0 } {
                        tokio::time::sleep(Duration::from_millis(30)).await;
                        b.send_neutral().await;
                        b.send_mode(output::mode::HOLD).await;
                    }
                    let _ = done.send(());
                    break;
                }
                Some(c) => b.on_cmd(c).await,
                None => break,
            },
            _ = tick.tick() => b.on_tick().await,
            _ = b.ctx.published.clone().notified_owned(), if b.pending.is_some() => b.try_control().await,
        }
    }
}

/// The boat's own socket becoming readable; never, without one (the branch is disabled then).
async fn own_readable(own: Option<&OwnRx>) -> std::io::Result<()> {
    match own {
        Some(o) => o.readable().await,
        None => std::future::pending().await,
    }
}

impl Boat {
    fn publish(&mut self) {
        self.snap.leader_t_s = self.started.then_some(self.leader_t_s);
        self.snap_tx.send_replace(self.snap.clone());
        // Only lockstep boats wait for each other.
        if self.ctx.lockstep {
            self.ctx.published.notify_waiters();
        }
    }

    /// Send a setpoint (force or neutral) to the boat.
    async fn send_setpoint(&mut self, msg: Msg) {
        self.last_setpoint_wall = Some(Instant::now());
        self.send(msg).await;
    }

    async fn send(&self, msg: Msg) {
        if let Some(d) = &self.direct {
            d.send(self.ctx.bridge_sysid, &msg);
            return;
        }
        let _ = self
            .out
            .send(Outgoing {
                dest: Dest::Link(self.link),
                msg,
            })
            .await;
    }

    async fn statustext(&self, severity: MavSeverity, text: &str) {
        let text = format!("{}: {text}", self.s.name);
        match severity {
            MavSeverity::MAV_SEVERITY_INFO | MavSeverity::MAV_SEVERITY_NOTICE => info!("{text}"),
            _ => warn!("{text}"),
        }
        let _ = self
            .out
            .send(Outgoing {
                dest: Dest::Gcs,
                msg: Msg::STATUSTEXT(STATUSTEXT_DATA {
                    severity,
                    text: char_array(&text),
                }),
            })
            .await;
    }

    async fn command_long(&self, command: MavCmd, p: [f32; 7]) {
        self.send(Msg::COMMAND_LONG(COMMAND_LONG_DATA {
            param1: p[0],
            param2: p[1],
            param3: p[2],
            param4: p[3],
            param5: p[4],
            param6: p[5],
            param7: p[6],
            command,
            target_system: self.s.sysid,
            target_component: 1,
            confirmation: 0,
        }))
        .await;
    }

    async fn send_mode(&self, mode: u32) {
        // param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, param2 = Rover mode number.
        self.command_long(
            MavCmd::MAV_CMD_DO_SET_MODE,
            [1.0, mode as f32, 0.0, 0.0, 0.0, 0.0, 0.0],
        )
        .await;
    }

    async fn send_neutral(&mut self) {
        if self.snap.eta.is_some() || self.last_rx.is_some() {
            self.send_setpoint(output::neutral(self.s.profile, self.s.sysid, &self.cal))
                .await;
        }
    }

    /// Neutral for one sample (lockstep: keeps the boat's clock going).
    async fn send_neutral_sample(&mut self) {
        if matches!(self.snap.phase, Phase::Refused(_)) {
            return; // never command a boat that was refused, not even to pace its clock
        }
        self.send_neutral().await;
    }

    async fn send_setup(&mut self) {
        let interval_us = (1e6 / self.ctx.telemetry_rate_hz).round() as f32;
        if self.ekf_origin_ned.is_none_or(|(_, exact)| !exact) {
            for id in [MSG_GPS_GLOBAL_ORIGIN, MSG_HOME_POSITION] {
                self.command_long(
                    MavCmd::MAV_CMD_REQUEST_MESSAGE,
                    [id as f32, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                )
                .await;
            }
        }
        for (k, id) in STREAMS.into_iter().enumerate() {
            if !self.intervals_acked[k] {
                self.command_long(
                    MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                    [id as f32, interval_us, 0.0, 0.0, 0.0, 0.0, 0.0],
                )
                .await;
            }
        }
        for (name, value) in self.ctx.set_params.clone() {
            if self.params.get(&name) != Some(&value) {
                self.send(Msg::PARAM_SET(PARAM_SET_DATA {
                    param_value: value,
                    target_system: self.s.sysid,
                    target_component: 1,
                    param_id: char_array(&name),
                    param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
                }))
                .await;
            }
        }
        for name in PARAMS {
            let known = self.params.contains_key(name)
                || (name == "MAV_GCS_SYSID" && self.params.contains_key("SYSID_MYGCS"));
            if !known {
                self.send(Msg::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
                    param_index: -1,
                    target_system: self.s.sysid,
                    target_component: 1,
                    param_id: char_array(name),
                }))
                .await;
            }
        }
        self.last_setup_sent = Some(Instant::now());
    }

    fn params_complete(&self) -> bool {
        let gcs =
            self.params.contains_key("SYSID_MYGCS") || self.params.contains_key("MAV_GCS_SYSID");
        let rest = PARAMS[2..].iter().all(|p| self.params.contains_key(*p));
        let set = self
            .ctx
            .set_params
            .iter()
            .all(|(n, v)| self.params.get(n) == Some(v));
        gcs && rest && set
    }

    /// The parameter check at connect: `Err` says which parameter to set.
    fn check_params(&self) -> Result<(), String> {
        let (name, gcs) = match self.params.get("MAV_GCS_SYSID") {
            Some(v) => ("MAV_GCS_SYSID", *v),
            None => (
                "SYSID_MYGCS",
                self.params.get("SYSID_MYGCS").copied().unwrap_or(255.0),
            ),
        };
        if self.s.profile != Profile::GuidedVelocity
            && gcs.round() as i64 != i64::from(self.ctx.bridge_sysid)
        {
            return Err(format!(
                "{name} is {gcs}: it ignores the bridge's overrides; set {name} = {}",
                self.ctx.bridge_sysid
            ));
        }
        let slew = self.params.get("MOT_SLEWRATE").copied().unwrap_or(0.0);
        if self.s.profile != Profile::GuidedVelocity && slew != 0.0 {
            return Err(format!(
                "MOT_SLEWRATE is {slew} %/s: it rate-limits the surge force; set MOT_SLEWRATE = 0"
            ));
        }
        let rc_time = self.params.get("RC_OVERRIDE_TIME").copied().unwrap_or(3.0);
        if self.s.profile != Profile::GuidedVelocity {
            if rc_time == 0.0 {
                return Err(
                    "RC_OVERRIDE_TIME is 0 (overrides disabled): set RC_OVERRIDE_TIME = 1".into(),
                );
            }
            // One setpoint per pose: the override must outlive a few telemetry periods.
            if rc_time > 0.0 && f64::from(rc_time) < 3.0 / self.ctx.telemetry_rate_hz {
                return Err(format!(
                    "RC_OVERRIDE_TIME is {rc_time} s, under 3 telemetry periods: set RC_OVERRIDE_TIME = 1"
                ));
            }
        }
        Ok(())
    }

    fn update_cal(&mut self) {
        let ch = |n: u8, p: &BTreeMap<String, f32>| {
            let d = RcChannel::default();
            let get =
                |k: &str, dflt: f64| p.get(&format!("RC{n}_{k}")).map_or(dflt, |v| f64::from(*v));
            RcChannel {
                min_us: get("MIN", d.min_us),
                max_us: get("MAX", d.max_us),
                trim_us: get("TRIM", d.trim_us),
            }
        };
        self.cal = RcCal {
            ch1: ch(1, &self.params),
            ch3: ch(3, &self.params),
            ch4: ch(4, &self.params),
        };
    }

    async fn evaluate_params(&mut self) {
        if !self.params_complete() {
            return;
        }
        self.update_cal();
        match self.check_params() {
            Ok(()) => {
                if matches!(self.snap.phase, Phase::Connecting | Phase::Refused(_)) {
                    self.snap.phase = if self.want_engaged {
                        Phase::Engaged
                    } else {
                        Phase::Ready
                    };
                    self.refused_reported = None;
                    info!("parameters fine, cal {:?}", self.cal);
                }
            }
            Err(why) => {
                if self.refused_reported.as_deref() != Some(why.as_str()) {
                    self.statustext(MavSeverity::MAV_SEVERITY_ERROR, &format!("refused: {why}"))
                        .await;
                    self.refused_reported = Some(why.clone());
                }
                if !matches!(self.snap.phase, Phase::Held(_)) {
                    self.snap.phase = Phase::Refused(why);
                }
            }
        }
        self.publish();
    }

    async fn on_frame(&mut self, f: &Frame) {
        let now = Instant::now();
        let was_lost = self
            .last_rx
            .is_none_or(|t| now.duration_since(t) > LINK_LOST);
        self.last_rx = Some(now);
        if f.compid != 1 {
            return;
        }
        let Some(msg) = &f.msg else { return };
        if was_lost {
            if self.snap.eta.is_some() {
                info!("link back: redoing setup");
            }
            self.setup_needed = true;
            // The boat may have lost its rates (reboot, another ground station): ask again.
            self.intervals_acked = [false; 3];
        }
        match msg {
            Msg::HEARTBEAT(hb) => {
                if self.mode_unconfirmed {
                    debug!(
                        "heartbeat (mode {}) not used: it may predate our command",
                        hb.custom_mode
                    );
                } else {
                    self.snap.mode = Some(hb.custom_mode);
                    self.snap.armed = hb
                        .base_mode
                        .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                }
                if self.setup_needed {
                    self.setup_needed = false;
                    self.send_setup().await;
                }
                self.publish();
            }
            Msg::PARAM_VALUE(pv) => {
                let name = char_text(&pv.param_id);
                if PARAMS.contains(&name.as_str())
                    || self.ctx.set_params.iter().any(|(n, _)| *n == name)
                {
                    let changed =
                        self.params.insert(name.clone(), pv.param_value) != Some(pv.param_value);
                    self.params_ok = self.params_complete();
                    if changed {
                        debug!("param {name} = {}", pv.param_value);
                    }
                    self.evaluate_params().await;
                }
            }
            Msg::COMMAND_ACK(ack) => {
                if matches!(
                    ack.command,
                    MavCmd::MAV_CMD_DO_SET_MODE | MavCmd::MAV_CMD_COMPONENT_ARM_DISARM
                ) && self.mode_unconfirmed
                {
                    // The boat has taken a command sent after the hold or reboot: the
                    // heartbeats from here on show its state after it (one link keeps order).
                    self.mode_unconfirmed = false;
                }
                if ack.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL
                    && ack.result == MavResult::MAV_RESULT_ACCEPTED
                {
                    // Acks do not say which message: count them in order of sending (the
                    // REQUEST_MESSAGE acks are a different command).
                    if let Some(k) = self.intervals_acked.iter().position(|a| !a) {
                        self.intervals_acked[k] = true;
                    }
                } else if ack.result != MavResult::MAV_RESULT_ACCEPTED {
                    debug!("command {:?} answered {:?}", ack.command, ack.result);
                }
            }
            Msg::GLOBAL_POSITION_INT(p) => {
                self.check_reboot(p.time_boot_ms).await;
                let values = check::check_global(p.lat, p.lon);
                if !self
                    .checked(Stream::GlobalPosition, p.time_boot_ms, values)
                    .await
                {
                    return;
                }
                // 1e-7 deg is ~1 cm: too coarse for the paper's gains, so it is the fallback
                // when LOCAL_POSITION_NED (float metres) or the EKF origin is missing.
                let local_fresh = self
                    .last_local_wall
                    .is_some_and(|t| t.elapsed() < LOCAL_STALE);
                if !local_fresh && self.last_local_wall.is_some() {
                    // LOCAL_POSITION_NED stopped: GLOBAL_POSITION_INT back at the full rate.
                    self.last_local_wall = None;
                    self.intervals_acked[0] = false;
                    self.send_setup().await;
                }
                if !local_fresh {
                    let ned = self.ctx.origin.ned_m(p.lat, p.lon);
                    self.position(p.time_boot_ms, ned).await;
                }
            }
            Msg::LOCAL_POSITION_NED(p) => {
                self.check_reboot(p.time_boot_ms).await;
                let values = check::check_local(p.x, p.y);
                if !self
                    .checked(Stream::LocalPosition, p.time_boot_ms, values)
                    .await
                {
                    return;
                }
                if let Some((o, _)) = self.ekf_origin_ned {
                    if self.last_local_wall.is_none() {
                        // Float metres from here on: GLOBAL_POSITION_INT only for display.
                        self.command_long(
                            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                            [
                                MSG_GLOBAL_POSITION_INT as f32,
                                GPI_DISPLAY_INTERVAL_US,
                                0.0,
                                0.0,
                                0.0,
                                0.0,
                                0.0,
                            ],
                        )
                        .await;
                    }
                    self.last_local_wall = Some(Instant::now());
                    let ned = [o[0] + f64::from(p.x), o[1] + f64::from(p.y)];
                    self.position(p.time_boot_ms, ned).await;
                }
            }
            Msg::GPS_GLOBAL_ORIGIN(g) => {
                self.ekf_origin_ned = Some((self.ctx.origin.ned_m(g.latitude, g.longitude), true));
            }
            // ArduPilot sets home and the EKF origin at the first fix; GPS_GLOBAL_ORIGIN, when
            // the boat sends it, is the exact one.
            Msg::HOME_POSITION(h) if self.ekf_origin_ned.is_none_or(|(_, exact)| !exact) => {
                self.ekf_origin_ned = Some((self.ctx.origin.ned_m(h.latitude, h.longitude), false));
            }
            Msg::ATTITUDE(a) => {
                self.check_reboot(a.time_boot_ms).await;
                let values = check::check_heading(a.yaw);
                if !self.checked(Stream::Attitude, a.time_boot_ms, values).await {
                    return;
                }
                self.attitude(a.time_boot_ms, f64::from(a.yaw)).await;
            }
            _ => {}
        }
    }

    /// Apply the telemetry checks' verdict on one sample; `true`: use it.
    async fn checked(&mut self, stream: Stream, t_ms: u32, values: Result<(), Bad>) -> bool {
        let action = self
            .guard
            .sample(stream, t_ms, values, self.ctx.safety.samples_to_hold);
        self.snap.bad_samples = self.guard.bad_total;
        match action {
            Action::Use => true,
            Action::Duplicate => false,
            Action::Drop(bad) => {
                debug!(
                    "{stream:?} sample at {t_ms} ms dropped: {bad} ({} bad so far)",
                    self.guard.bad_total
                );
                // Lockstep: a dropped pose must not stop the boat's clock (else the position
                // timeout would fire before the bad samples are counted): the last command, as
                // a real boat keeps applying it, or neutral.
                // A held boat's clock is kept going by the wall-clock kick only.
                if self.ctx.lockstep && !matches!(self.snap.phase, Phase::Held(_)) {
                    match (self.snap.phase == Phase::Engaged, self.last_cmd.clone()) {
                        (true, Some(cmd)) => self.send_setpoint(cmd).await,
                        _ => self.send_neutral_sample().await,
                    }
                }
                false
            }
            Action::Hold(bad) => {
                self.bad_telemetry(&bad).await;
                false
            }
        }
    }

    /// Hold for bad telemetry: STATUSTEXT `held: bad telemetry: KIND`, then the figures (a
    /// STATUSTEXT holds 50 characters).
    async fn bad_telemetry(&mut self, bad: &Bad) {
        if matches!(self.snap.phase, Phase::Held(_)) {
            // Already held: counted; a held boat's clock is kept going by the kick only.
            debug!("bad telemetry while held: {bad}");
            return;
        }
        warn!(
            "bad telemetry: {bad} ({} bad samples so far)",
            self.guard.bad_total
        );
        if !self.commandable() {
            if self.ctx.lockstep {
                self.send_neutral_sample().await;
            }
            return;
        }
        self.hold(HoldReason::BadTelemetry(bad.kind().to_owned()))
            .await;
        self.statustext(MavSeverity::MAV_SEVERITY_INFO, &bad.to_string())
            .await;
    }

    async fn check_reboot(&mut self, t_ms: u32) {
        let Some(last) = self.last_meas_ms else {
            return;
        };
        if t_ms + REBOOT_BACKSTEP_MS < last {
            self.statustext(MavSeverity::MAV_SEVERITY_WARNING, "rebooted: redoing setup")
                .await;
            self.setup_needed = true;
            self.intervals_acked = [false; 3];
            self.ekf_origin_ned = None;
            self.last_local_wall = None;
            self.params.clear();
            self.params_ok = false;
            self.unwrap.reset();
            self.controller = None;
            self.last_meas_ms = None;
            self.last_step_ms = None;
            self.att = None;
            self.pos_waiting = None;
            self.pending = None;
            self.guard.reset();
            self.jump_ref = None;
            self.rejoin = None;
            // A rebooted autopilot is disarmed, in its boot mode: the mode and arming last seen
            // are of the old boot. Drive only once a fresh heartbeat shows the profile's mode
            // and armed (and arm it meanwhile): with the old `armed` the law pushed a disarmed
            // boat that stood still until its x barrier broke (docs/reliability.md, restart).
            self.snap.mode = None;
            self.snap.armed = false;
            self.snap.driving_ready = false;
            self.last_mode_cmd = None;
            // Only a boat the bridge commands gets the commands whose answer lifts this.
            self.mode_unconfirmed = self.commandable();
            // Picked up again while the leader runs: a rejoin into the slot.
            self.rejoining = self.started;
            if self.started {
                self.snap.stand_in = true;
            }
            if !matches!(self.snap.phase, Phase::Held(_)) {
                self.snap.phase = Phase::Connecting;
            }
            self.send_setup().await;
            // Neighbours see the stand-in at once, not at the next pose.
            self.publish();
        }
    }

    /// A position sample (GLOBAL_POSITION_INT) with the latest attitude's heading is a pose;
    /// every pose triggers the law.
    /// A position sample: used at once if the attitude of the same instant is in, else kept
    /// until that attitude comes (or the next position, with the latest attitude).
    async fn position(&mut self, t_ms: u32, ned: [f64; 2]) {
        if self.last_meas_ms.is_some_and(|l| t_ms <= l) {
            return;
        }
        if let Some((tp, p)) = self.pos_waiting.take() {
            if tp < t_ms {
                self.measurement(tp, p).await;
            }
        }
        if self.att.is_some_and(|(ta, _)| ta == t_ms) {
            self.measurement(t_ms, ned).await;
        } else {
            self.pos_waiting = Some((t_ms, ned));
        }
    }

    async fn attitude(&mut self, t_ms: u32, yaw: f64) {
        self.att = Some((t_ms, yaw));
        if let Some((tp, p)) = self.pos_waiting {
            if tp <= t_ms {
                self.pos_waiting = None;
                self.measurement(tp, p).await;
            }
        }
    }

    async fn measurement(&mut self, t_ms: u32, ned: [f64; 2]) {
        let Some((_, yaw)) = self.att else {
            if self.ctx.lockstep {
                self.send_neutral_sample().await;
            }
            return;
        };
        let psi = self.unwrap.next(yaw);
        let eta = Vec3::new(ned[0], ned[1], psi);
        if !eta.iter().all(|v| v.is_finite()) || self.last_meas_ms.is_some_and(|l| t_ms <= l) {
            return;
        }
        // GPS jump: only against the prediction of a boat being driven (a held or idle boat
        // may drift or be moved; on Engage the next pose is taken as it is).
        if let (Some((t0, p0, v0)), Phase::Engaged) = (self.jump_ref, &self.snap.phase) {
            let dt_s = f64::from(t_ms.saturating_sub(t0)) * 1e-3;
            if let Err(bad) = check::check_jump(ned, p0, v0, dt_s, self.ctx.safety.max_jump_m) {
                self.guard.bad_total += 1;
                self.snap.bad_samples = self.guard.bad_total;
                self.bad_telemetry(&bad).await;
                return;
            }
        }
        let vel = rotation(psi) * self.snap.nu_hat;
        self.jump_ref = Some((t_ms, ned, [vel.x, vel.y]));
        self.last_meas_ms = Some(t_ms);
        self.last_pos_wall = Some(Instant::now());
        self.streams_reasked = false;
        self.snap.eta = Some(eta);
        self.snap.time_boot_ms = t_ms;
        self.snap.eta_leader_t_s = match self.last_step_ms {
            Some(last) if self.started && self.controller.is_some() => {
                Some(self.leader_t_s + (f64::from(t_ms) - last) * 1e-3)
            }
            _ => None,
        };

        if let Phase::Held(HoldReason::Stale) = self.snap.phase {
            // Fresh positions again: rejoin with a new controller from here.
            self.statustext(MavSeverity::MAV_SEVERITY_NOTICE, "position back: rejoining")
                .await;
            // The leader went on meanwhile: take up the others' leader time.
            if let Some(t) = self.fastest_other_leader_t() {
                self.leader_t_s = self.leader_t_s.max(t);
            }
            self.controller = None;
            self.last_step_ms = None;
            self.rejoining = true;
            self.snap.phase = Phase::Engaged;
            self.last_mode_cmd = None;
            // The boat was told to HOLD and its heartbeats may not have reached us meanwhile:
            // the mode and arming we last saw are stale. Drive it only once a fresh heartbeat
            // shows MANUAL (else the law would push a boat that ignores the overrides until
            // its barrier breaks).
            self.snap.mode = None;
            self.snap.armed = false;
            self.snap.driving_ready = false;
            // A heartbeat still queued from before the HOLD (a stalled bridge: held and back
            // within a millisecond) would show MANUAL for a boat that is in HOLD now.
            self.mode_unconfirmed = true;
        }
        if let Some((old, _)) = self.pending {
            debug!("sample at {old} ms replaced by {t_ms} ms before it was used");
        }
        self.pending = Some((t_ms, eta));
        self.pending_since = Some(Instant::now());
        self.try_control().await;
        self.publish();
    }

    fn mode_ok(&self) -> bool {
        self.snap.mode == Some(self.s.profile.mode()) && self.snap.armed
    }

    /// The leader times of the other boats that are engaged and driving.
    fn other_leader_times(&self) -> impl Iterator<Item = f64> + '_ {
        self.ctx
            .snapshots
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != self.s.index)
            .filter_map(|(_, s)| {
                let s = s.borrow();
                (s.phase == Phase::Engaged && s.driving_ready)
                    .then_some(s.leader_t_s)
                    .flatten()
            })
    }

    /// The slowest other driving boat's leader time (lockstep pacing).
    fn slowest_other_leader_t(&self) -> Option<f64> {
        self.other_leader_times().reduce(f64::min)
    }

    /// The most advanced other driving boat's leader time.
    fn fastest_other_leader_t(&self) -> Option<f64> {
        self.other_leader_times().reduce(f64::max)
    }

    async fn try_control(&mut self) {
        let Some((t_ms, eta)) = self.pending else {
            return;
        };
        if self.snap.phase != Phase::Engaged {
            self.pending = None;
            if matches!(self.snap.phase, Phase::Held(_)) || self.ctx.lockstep {
                self.send_neutral_sample().await;
            }
            return;
        }
        self.snap.driving_ready = self.mode_ok();
        if !self.snap.driving_ready || !self.started {
            self.pending = None;
            self.send_neutral_sample().await;
            return;
        }
        let tel_period_s = 1.0 / self.ctx.telemetry_rate_hz;
        if self.ctx.lockstep && self.controller.is_some() {
            if let Some(slowest) = self.slowest_other_leader_t() {
                let waited = self
                    .pending_since
                    .is_some_and(|t| t.elapsed() > LOCKSTEP_MAX_WAIT);
                // Step from t only once every other driving boat has reached t too (half a
                // period of slack for rounding): a boat then never uses a neighbour's pose more
                // than one period old. With 1.5 periods of slack (two poses apart) the 50 Hz
                // demo tracked to 7.4 mm after 50 s instead of 2.3 mm (in process: 1.8 mm).
                if self.leader_t_s > slowest + 0.5 * tel_period_s && !waited {
                    debug!(
                        "sample at {t_ms} ms waits: leader time {:.3} s ahead of {slowest:.3} s",
                        self.leader_t_s
                    );
                    return; // keep it pending until the others catch up
                }
            }
        }
        self.pending = None;
        let t_now_ms = f64::from(t_ms);
        let cold = self.controller.is_none();
        // With a loop delay, a position whose ATTITUDE was lost (`position` then takes the
        // latest one: half a period or more older, or the one the last pose already had; the
        // two streams need not be in phase) is not stepped: through the predictor's two-pose
        // velocity a heading that stood still for a period and then jumped becomes a yaw rate
        // error times the delay, what broke the heading barrier with 20 % loss and 100 ms each
        // way (bridge/tests/runtime_link_faults.rs). The boat keeps the last force, as after a
        // lost pose; the neighbours see the heading moved on with the yaw rate.
        let heading_ms = self.att.map(|(ta, _)| ta);
        let heading_age_s = heading_ms.map_or(0.0, |ta| (f64::from(t_ms) - f64::from(ta)) * 1e-3);
        let stale_heading =
            heading_age_s >= 0.5 * tel_period_s || self.predictor.heading_reused(heading_ms);
        // At most MAX_SKIP_S since the last step: a heading stream that is slow or out of step
        // (a SET_MESSAGE_INTERVAL not applied yet) must not leave the boat undriven.
        let since_step_s = self.last_step_ms.map_or(0.0, |l| (t_now_ms - l) * 1e-3);
        if !cold
            && self.ctx.loop_delay_s > 0.0
            && !self.ctx.lockstep
            && stale_heading
            && since_step_s < MAX_SKIP_S
        {
            let r = self.snap.nu_hat.z;
            if let Some(e) = self.snap.eta.as_mut() {
                e.z += r * heading_age_s;
            }
            debug!("sample at {t_ms} ms skipped: its heading is of {heading_ms:?} ms");
            return;
        }
        if cold && self.rejoining {
            // A cold start from the pose measured now. The mode handshake took time in which
            // the others' leader time went on: take it up again at this moment, not when the
            // positions came back.
            if let Some(t) = self.fastest_other_leader_t() {
                self.leader_t_s = self.leader_t_s.max(t);
            }
        }
        // One call per pose over the whole interval since the last one: the core interpolates
        // the sampled inputs across it (docs/control-law.md, "Sampled measurements"). Extra
        // calls on a held pose would feed it a pose that stands still: 20 ms poses with 5 ms
        // updates track to 44 mm instead of 1.8 mm (bridge/tests/runtime_sampling.rs).
        let dt_s = if cold {
            0.0
        } else {
            let last = self.last_step_ms.unwrap_or(t_now_ms);
            let dt_ms = t_now_ms - last;
            if dt_ms <= 0.0 {
                debug!("sample at {t_ms} ms already covered (stepped to {last} ms)");
                return;
            }
            dt_ms * 1e-3
        };
        let leader_t_s = self.leader_t_s + dt_s;
        let lt = (leader_t_s - self.ctx.start_delay_s).max(0.0);
        // The law runs at the instant its force will act: loop_delay_s after the pose
        // (docs/control-law.md, "Loop delay"); the measured instant for the records.
        let delay_s = if cold { 0.0 } else { self.ctx.loop_delay_s };
        let reference_now: Reference = self.ctx.leader.sample(lt);
        let reference: Reference = if delay_s > 0.0 {
            self.ctx.leader.sample(lt + delay_s)
        } else {
            reference_now
        };
        let Some(mut neighbours) = self.neighbours(&reference, leader_t_s + delay_s) else {
            self.send_neutral_sample().await;
            return;
        };
        self.leader_t_s = leader_t_s;
        self.last_step_ms = Some(t_now_ms);
        let Some(controller) = self.controller.as_mut() else {
            match Controller::new(self.s.params, self.s.links.clone(), self.s.mu, eta) {
                Ok(c) => {
                    if std::mem::take(&mut self.rejoining)
                        && !self.start_return(&c, &eta, &neighbours, &reference).await
                    {
                        return;
                    }
                    self.controller = Some(c);
                    self.send_neutral_sample().await;
                }
                Err(e) => self.hold(HoldReason::Controller(e.to_string())).await,
            }
            return;
        };
        // On the way back: the reference and the neighbours as shifted by d(t).
        let seen = match &self.rejoin {
            Some(rj) => rj.apply(self.leader_t_s, &reference, &mut neighbours),
            None => reference,
        };
        if cold {
            self.predictor.reset();
        }
        let eta_law = if delay_s > 0.0 {
            self.predictor.predict(
                leader_t_s,
                &eta,
                leader_t_s - heading_age_s,
                delay_s,
                &self.f_hat,
            )
        } else {
            eta
        };
        let out = match controller.step(&eta_law, &neighbours, &seen, dt_s) {
            Ok(out) => out,
            Err(e) => {
                self.hold(HoldReason::Controller(e.to_string())).await;
                return;
            }
        };
        // The last check before anything goes out: finite and inside the limits.
        if let Err(e) = check::check_command(&out.tau, &self.s.params.tau_max, &out.alpha) {
            self.hold(HoldReason::Controller(format!("command refused: {e}")))
                .await;
            return;
        }
        let msg = output::command(
            self.s.profile,
            self.s.sysid,
            &out.tau,
            &self.s.params.tau_max,
            &out.alpha,
            eta[2],
            &self.cal,
        );
        self.last_cmd = Some(msg.clone());
        if self.ctx.loop_delay_s > 0.0 {
            // The prediction assumes each force reaches the boat: sent twice, a setpoint is
            // lost only if both copies are (p^2, 4 % at 20 % loss per datagram).
            self.send_setpoint(msg.clone()).await;
        }
        self.send_setpoint(msg).await;
        if self.ctx.loop_delay_s > 0.0 {
            // Only a predicting boat keeps its forces (16 KB a boat once the history is full).
            self.predictor.sent(leader_t_s, out.tau);
            self.predictor.set_heading_ms(heading_ms);
            // The neighbours read the pose the law ran on, at its instant t + D: moved on
            // with the forces in flight, where the measured one moved on with nu_hat alone
            // is off by their effect (delay only: error after 30 s 2.5 mm instead of 19 mm
            // in bridge/tests/runtime_link_faults.rs).
            self.snap.eta = Some(eta_law);
            self.snap.eta_leader_t_s = Some(leader_t_s + delay_s);
        }
        self.f_hat = out.f_hat;
        // Neighbours read this estimate (Eq. 47).
        self.snap.nu_hat = out.nu_hat;
        self.snap.tau = out.tau;
        // Error against the real slot (not the shifted one the returning boat follows).
        let e = eta - reference_now.eta_d - self.s.mu;
        self.snap.tracking_error_m = e.xy().norm();
        self.snap.blf_ratio = out.blf_ratio;
        self.snap.steps += 1;
        if self.rejoin.is_some_and(|rj| rj.done(self.leader_t_s)) {
            self.rejoin = None;
            self.snap.stand_in = false;
            self.statustext(MavSeverity::MAV_SEVERITY_NOTICE, "rejoined formation")
                .await;
            info!(
                "rejoined: tracking error {:.4} m",
                self.snap.tracking_error_m
            );
        }
        if let Some(r) = &self.records {
            let _ = r.send(StateRecord {
                boat: self.s.index,
                t_s: lt,
                time_boot_ms: t_ms,
                eta,
                eta_d: reference_now.eta_d,
                out,
            });
        }
    }

    /// The neighbours' data for Eq. 45 and Eq. 47 at this boat's `reference`: a neighbour
    /// being driven gives its latest pose and observer velocity; one held, lost or on its way
    /// back gives its slot ([`slot_neighbour`]). `None` if one has never had a pose.
    fn neighbours(&self, reference: &Reference, leader_t_s: f64) -> Option<Vec<Neighbour>> {
        let mut neighbours = Vec::with_capacity(self.s.links.neighbours.len());
        for (j, w) in &self.s.links.neighbours {
            let snap = self.ctx.snapshots[*j].borrow();
            let mu = self.ctx.mus[*j];
            // Not driven (held, returning, or not engaged yet: a simulator restart brings every
            // boat back at once, some still connecting): its slot, so a returning boat's view
            // of it does not jump when it is engaged.
            if snap.stand_in || snap.phase != Phase::Engaged {
                neighbours.push(slot_neighbour(reference, mu, *w));
            } else {
                let n = Neighbour {
                    eta: snap.eta?,
                    nu_hat: snap.nu_hat,
                    mu,
                    weight: *w,
                };
                // The neighbour's pose is of another instant (its own telemetry, up to a
                // period apart): advance it to this sample's (docs/control-law.md,
                // "Neighbours of another instant").
                let age_s = snap.eta_leader_t_s.map_or(0.0, |t| {
                    let max = MAX_ALIGN_S + self.ctx.loop_delay_s;
                    (leader_t_s - t).clamp(-max, max)
                });
                neighbours.push(n.advanced(age_s));
            }
        }
        Some(neighbours)
    }

    /// Start the return to the slot for the cold-started controller `c`: the shift d(0) that
    /// puts z1 at zero, then z1 evaluated once (a step of dt = 0 on a copy) before the boat is
    /// driven. `false` (and held, `cannot rejoin`) if even shifted the law refuses.
    async fn start_return(
        &mut self,
        c: &Controller,
        eta: &Vec3,
        neighbours: &[Neighbour],
        reference: &Reference,
    ) -> bool {
        let safety = self.ctx.safety;
        let rj = Rejoin::new(
            eta,
            &self.s.mu,
            self.s.links.leader_weight,
            neighbours,
            reference,
            self.leader_t_s,
            safety.rejoin_speed_mps,
            safety.rejoin_yaw_rate_radps,
        );
        let mut seen_neigh = neighbours.to_vec();
        let seen = match &rj {
            Some(rj) => rj.apply(self.leader_t_s, reference, &mut seen_neigh),
            None => *reference,
        };
        let mut probe = c.clone();
        if let Err(ControlError::BarrierBroken { axis, z1, k_b }) =
            probe.step(eta, &seen_neigh, &seen, 0.0)
        {
            // STATUSTEXT holds 50 characters: the figures go in a second one.
            let name = ["x", "y", "psi"].get(axis).copied().unwrap_or("?");
            self.hold(HoldReason::CannotRejoin(format!(
                "outside barrier on axis {name}"
            )))
            .await;
            self.statustext(
                MavSeverity::MAV_SEVERITY_INFO,
                &format!("|z1_{name}| = {:.3} >= k_b = {k_b}", z1.abs()),
            )
            .await;
            return false;
        }
        if let Some(rj) = rj {
            let text = format!(
                "returning to slot: {:.2} m, {:.0} s",
                rj.d0.xy().norm(),
                rj.duration_s
            );
            info!("{text}: d0 = {:?}", rj.d0);
            self.statustext(MavSeverity::MAV_SEVERITY_NOTICE, &text)
                .await;
        }
        self.rejoin = rj;
        true
    }

    /// Whether the bridge may command this boat: the operator engaged it and it passed the
    /// parameter checks. A refused, connecting or never-engaged boat is never commanded.
    fn commandable(&self) -> bool {
        self.want_engaged && !matches!(self.snap.phase, Phase::Connecting | Phase::Refused(_))
    }

    async fn hold(&mut self, reason: HoldReason) {
        if !self.commandable() {
            debug!(
                "not holding a boat the bridge does not command ({:?})",
                self.snap.phase
            );
            return;
        }
        let text = match &reason {
            HoldReason::Stale => "held: position lost".to_owned(),
            HoldReason::Controller(e) => format!("held: controller: {e}"),
            HoldReason::Operator(e) => format!("held: {e}"),
            HoldReason::CannotRejoin(e) => format!("cannot rejoin: {e}"),
            HoldReason::BadTelemetry(e) => format!("held: bad telemetry: {e}"),
        };
        if self.snap.phase != Phase::Held(reason.clone()) {
            self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, &text)
                .await;
        }
        self.snap.phase = Phase::Held(reason);
        self.snap.nu_hat = Vec3::zeros();
        self.snap.driving_ready = false;
        self.snap.tau = Vec3::zeros();
        self.controller = None;
        self.rejoin = None;
        // Its neighbours carry on with its slot (docs/control-law.md, "A held neighbour").
        self.snap.stand_in = self.started;
        self.send_neutral().await;
        self.send_mode(output::mode::HOLD).await;
        self.last_hold_cmd = Some(Instant::now());
        self.publish();
    }

    async fn on_cmd(&mut self, cmd: BoatCmd) {
        match cmd {
            BoatCmd::Engage => {
                self.want_engaged = true;
                match self.snap.phase {
                    Phase::Ready | Phase::Held(_) => {
                        self.snap.phase = Phase::Engaged;
                        // Joining a swarm that already runs is a rejoin: the others' leader
                        // time, and the barrier check before the first force.
                        self.rejoining = self.started;
                        self.snap.stand_in = self.started;
                        self.rejoin = None;
                        // The operator vouches for the pose it has now (a GPS jump).
                        self.jump_ref = None;
                        self.controller = None;
                        self.last_step_ms = None;
                        self.last_mode_cmd = None;
                        self.statustext(
                            MavSeverity::MAV_SEVERITY_NOTICE,
                            &format!("engaging ({})", self.s.profile.as_str()),
                        )
                        .await;
                    }
                    _ => {}
                }
                self.publish();
            }
            BoatCmd::Start => {
                if !self.started {
                    self.started = true;
                    self.leader_t_s = 0.0;
                    self.controller = None;
                    self.rejoin = None;
                    self.rejoining = false;
                    // A boat held before the start stands in for its slot from the start on.
                    self.snap.stand_in = matches!(self.snap.phase, Phase::Held(_));
                    self.last_step_ms = None;
                    self.publish();
                }
            }
            BoatCmd::Hold(why) => self.hold(HoldReason::Operator(why)).await,
            BoatCmd::Shutdown(_) => unreachable!("handled by the task loop"),
        }
    }

    async fn on_tick(&mut self) {
        let now = Instant::now();
        let Some(last_rx) = self.last_rx else { return };
        // Lockstep: a sample waiting for a slower boat is looked at again at every tick too,
        // not only when a boat publishes, so that LOCKSTEP_MAX_WAIT ends the wait even when
        // every other boat is waiting as well.
        if self.pending.is_some() {
            self.try_control().await;
        }
        // Lockstep: a boat that got no setpoint for a while has a stopped clock (no position
        // yet, a lost datagram, telemetry off): kick it with one sample of neutral.
        let driving = self.snap.phase == Phase::Engaged && self.snap.driving_ready && self.started;
        let kick_after = if driving {
            LOCKSTEP_KICK_DRIVING
        } else {
            LOCKSTEP_KICK
        };
        if self.ctx.lockstep
            && self.pending.is_none()
            && self
                .last_setpoint_wall
                .is_none_or(|t| now.duration_since(t) > kick_after)
        {
            match (driving, self.last_cmd.clone()) {
                (true, Some(cmd)) => {
                    debug!("lockstep kick with the last command");
                    self.send_setpoint(cmd).await;
                }
                _ => self.send_neutral_sample().await,
            }
        }
        // Position silent while the boat still talks (heartbeats): it may have rebooted within
        // LINK_LOST, or another ground station changed its rates. Ask for the streams again:
        // their first sample shows a reboot (time_boot_ms back), where the boat's default rates
        // (1 Hz; in lockstep 1 s of vehicle time is 50 setpoints) would take seconds.
        if !self.streams_reasked
            && now.duration_since(last_rx) < LINK_LOST
            && self
                .last_pos_wall
                .is_some_and(|t| now.duration_since(t) > self.ctx.position_timeout)
        {
            self.streams_reasked = true;
            info!("position silent, link alive: asking for the streams again");
            self.intervals_acked = [false; 3];
            self.last_setup_sent = None;
        }
        // Setup and parameters: retry until complete.
        let setup_pending = !self.params_ok
            || !self.intervals_acked.iter().all(|a| *a)
            || self.ekf_origin_ned.is_none();
        if setup_pending
            && now.duration_since(last_rx) < LINK_LOST
            && self
                .last_setup_sent
                .is_none_or(|t| now.duration_since(t) > RETRY)
        {
            self.send_setup().await;
        }
        match self.snap.phase.clone() {
            Phase::Engaged => {
                // Failsafe: stale position.
                let stale = self
                    .last_pos_wall
                    .is_none_or(|t| now.duration_since(t) > self.ctx.position_timeout);
                if stale && self.last_pos_wall.is_some() {
                    self.hold(HoldReason::Stale).await;
                    return;
                }
                if !self.mode_ok()
                    && self
                        .last_mode_cmd
                        .is_none_or(|t| now.duration_since(t) > RETRY)
                {
                    self.last_mode_cmd = Some(now);
                    if self.snap.mode != Some(self.s.profile.mode()) {
                        self.send_mode(self.s.profile.mode()).await;
                    }
                    if !self.snap.armed {
                        self.command_long(
                            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
                            [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
                        )
                        .await;
                    }
                }
                let ready = self.mode_ok();
                if ready != self.snap.driving_ready {
                    self.snap.driving_ready = ready;
                    self.publish();
                }
            }
            Phase::Held(_)
                if self.snap.mode != Some(output::mode::HOLD)
                    && self
                        .last_hold_cmd
                        .is_none_or(|t| now.duration_since(t) > RETRY) =>
            {
                self.last_hold_cmd = Some(now);
                self.send_neutral().await;
                self.send_mode(output::mode::HOLD).await;
            }
            _ => {}
        }
    }
}
