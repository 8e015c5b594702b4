//! Distributed mode (`flotilla run --config FILE --boat K`, docs/distributed.md): this
//! instance drives boat K only; the other boats of the config are driven by their own
//! instances, and this task is how they are seen.
//!
//! Over the shared link (a hub that forwards every datagram to every other instance) the task
//! - publishes boat K's measured pose and its observer's velocity estimate nu_hat (the inputs
//!   a neighbour's Eq. 47 needs) as ODOMETRY at the control rate, stamped with the common time,
//!   and a HEARTBEAT carrying the boat task's phase;
//! - decodes the other instances' ODOMETRY into those boats' `watch` snapshots, which boat K's
//!   task already reads as neighbours, exactly as in a central run;
//! - agrees on the leader's start time: the start command (ground station or `--arm`) is
//!   broadcast as COMMAND_INT MISSION_START with the start time, acknowledged with COMMAND_ACK;
//!   every instance takes the earliest start it heard and starts its leader then;
//! - estimates each other instance's clock offset from TIMESYNC exchanges, so that stamps and
//!   start times from another clock are read in this one.
//!
//! Neighbour data older than `neighbour_max_age_s` is not used as fresh
//! (docs/control-law.md, "Stale neighbours"): [`judge`] either moves the last pose on with the
//! last nu_hat over the data's age ([`extrapolate`], constant body velocity), or reports the
//! neighbour lost, and this boat is held.

use std::collections::{BTreeSet, VecDeque};
use std::net::SocketAddr;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavCmd, MavFrame, MavModeFlag, MavResult, MavState, MavType, COMMAND_ACK_DATA,
    COMMAND_INT_DATA, HEARTBEAT_DATA, ODOMETRY_DATA, TIMESYNC_DATA,
};
use tokio::net::UdpSocket;
use tokio::sync::{mpsc, watch};
use tracing::{debug, info, warn, Instrument};

use super::boat::{BoatCmd, BoatSnapshot, HoldReason, Phase};
use super::geo::Unwrap;
use super::settings::{DistributedSettings, Problem, SettingsError, StaleNeighbour};
use super::wire::{encode, parse_datagram, Endpoint, Frame, Msg};
use crate::config::Config;
use crate::control::math::advance_pose;
use crate::control::Vec3;

/// Component id of an instance on the shared link (MAV_COMP_ID_ONBOARD_COMPUTER); its system
/// id is its boat's (`[[boat]] sysid`): the companion computer of that boat.
pub const PEER_COMPID: u8 = 191;
/// No HEARTBEAT nor ODOMETRY from an instance for this long: it is gone.
const PEER_LOST: Duration = Duration::from_secs(2);
/// HEARTBEAT period on the shared link.
const HEARTBEAT_PERIOD: Duration = Duration::from_millis(500);
/// TIMESYNC request period (faster for the first [`TIMESYNC_FAST_FOR`]).
const TIMESYNC_PERIOD: Duration = Duration::from_secs(1);
const TIMESYNC_FAST_PERIOD: Duration = Duration::from_millis(250);
const TIMESYNC_FAST_FOR: Duration = Duration::from_secs(5);
/// The start proposal is repeated this often until the start (a datagram may be lost).
const START_REPEAT: Duration = Duration::from_millis(100);
/// An engage or hold is repeated this long (every [`START_REPEAT`]).
const ARM_REPEAT_FOR: Duration = Duration::from_millis(500);
/// Staleness is re-judged this often (a stale neighbour's extrapolated pose moves on).
const TICK: Duration = Duration::from_millis(10);

/// Build the distributed settings for `--boat K` (1-based) from the config's `[distributed]`.
///
/// # Errors
/// [`SettingsError`] if the table is missing, K is not a boat, or the link is not `udpout:`.
pub fn distributed_settings(
    cfg: &Config,
    boat: usize,
) -> Result<DistributedSettings, SettingsError> {
    let err = |key: &str, rule: String| SettingsError {
        origin: cfg.origin.clone(),
        problems: vec![Problem {
            key: key.into(),
            rule,
        }],
    };
    let Some(d) = &cfg.distributed else {
        return Err(err(
            "distributed",
            "--boat needs a [distributed] table (link = \"udpout:HUB:PORT\")".into(),
        ));
    };
    if boat == 0 || boat > cfg.boats.len() {
        return Err(err(
            "--boat",
            format!(
                "{boat} is not a boat of the config (1..={})",
                cfg.boats.len()
            ),
        ));
    }
    let link = match Endpoint::parse(&d.link) {
        Ok(Endpoint::UdpOut(a)) => a,
        Ok(_) => return Err(err("distributed.link", "must be udpout:HOST:PORT".into())),
        Err(e) => return Err(err("distributed.link", e.to_string())),
    };
    let stale_neighbour = match d.stale_neighbour.as_str() {
        "stop" => StaleNeighbour::Stop,
        _ => StaleNeighbour::Extrapolate,
    };
    Ok(DistributedSettings {
        boat: boat - 1,
        link,
        neighbour_max_age_s: d.neighbour_max_age_s,
        stale_neighbour,
        start_lead_s: d.start_lead_s,
        clock_offset_us: 0,
    })
}

// ---------------------------------------------------------------- pure parts

/// How a neighbour's latest data may be used.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NeighbourView {
    /// Within the age limit: use it as it is.
    Fresh,
    /// Stale, policy `extrapolate`: use this pose (and the last nu_hat).
    Extrapolated(Vec3),
    /// Stale, policy `stop`: the neighbour is lost.
    Lost,
}

/// Judge a neighbour's data of age `age_s` (s, by its common-time stamp) against
/// `max_age_s` under `policy`.
#[must_use]
pub fn judge(
    policy: StaleNeighbour,
    eta: &Vec3,
    nu_hat: &Vec3,
    age_s: f64,
    max_age_s: f64,
) -> NeighbourView {
    if age_s <= max_age_s {
        return NeighbourView::Fresh;
    }
    match policy {
        StaleNeighbour::Extrapolate => {
            NeighbourView::Extrapolated(advance_pose(eta, nu_hat, age_s.max(0.0)))
        }
        StaleNeighbour::Stop => NeighbourView::Lost,
    }
}

/// Clock offset of one other instance from TIMESYNC exchanges (NTP's rule: the exchange with
/// the shortest round trip is the least disturbed by queueing).
#[derive(Debug, Clone, Default)]
pub struct ClockOffset {
    /// (round trip, offset), ns, newest last.
    samples: VecDeque<(i64, i64)>,
}

/// Exchanges kept for the minimum-round-trip choice.
const OFFSET_WINDOW: usize = 16;

impl ClockOffset {
    /// One answered request: sent at `ts1_ns` (our clock), stamped `tc1_ns` by the other
    /// instance (its clock), answer back at `now_ns` (our clock). A negative or over-a-second
    /// round trip is not an answer to a recent request and is ignored.
    pub fn sample(&mut self, ts1_ns: i64, tc1_ns: i64, now_ns: i64) {
        let rtt = now_ns - ts1_ns;
        if !(0..=1_000_000_000).contains(&rtt) {
            return;
        }
        let offset = tc1_ns - (ts1_ns + rtt / 2);
        self.samples.push_back((rtt, offset));
        if self.samples.len() > OFFSET_WINDOW {
            self.samples.pop_front();
        }
    }

    /// Their clock minus ours (ns), `None` before the first exchange.
    #[must_use]
    pub fn offset_ns(&self) -> Option<i64> {
        self.samples.iter().min_by_key(|s| s.0).map(|s| s.1)
    }
}

/// The boat task's phase as carried in the instance HEARTBEAT's `custom_mode` (bits 0-3; bit 4
/// driving_ready, bit 5 leader started).
#[must_use]
pub fn phase_code(phase: &Phase) -> u32 {
    match phase {
        Phase::Connecting => 0,
        Phase::Refused(_) => 1,
        Phase::Ready => 2,
        Phase::Engaged => 3,
        Phase::Held(HoldReason::Stale) => 4,
        Phase::Held(HoldReason::Controller(_)) => 5,
        Phase::Held(HoldReason::Operator(_)) => 6,
        Phase::Held(HoldReason::CannotRejoin(_)) => 7,
        Phase::Held(HoldReason::BadTelemetry(_)) => 8,
    }
}

/// The inverse of [`phase_code`] (reasons' texts are not carried: "remote").
#[must_use]
pub fn phase_from_code(code: u32) -> Phase {
    let r = || "remote".to_owned();
    match code & 0xf {
        1 => Phase::Refused(r()),
        2 => Phase::Ready,
        3 => Phase::Engaged,
        4 => Phase::Held(HoldReason::Stale),
        5 => Phase::Held(HoldReason::Controller(r())),
        6 => Phase::Held(HoldReason::Operator(r())),
        7 => Phase::Held(HoldReason::CannotRejoin(r())),
        8 => Phase::Held(HoldReason::BadTelemetry(r())),
        _ => Phase::Connecting,
    }
}

/// ODOMETRY of a boat: `x`, `y` the pose in the common local NED frame (`[bridge] origin`),
/// `q` the heading (rotation about down), `vx`, `vy`, `yawspeed` the observer's nu_hat in the
/// body frame (FRD), `time_usec` the common time (UNIX epoch, us) of the pose.
#[must_use]
pub fn odometry(stamp_us: i64, eta: &Vec3, nu_hat: &Vec3) -> Msg {
    let half = 0.5 * eta[2];
    let mut nan_first = [0.0f32; 21];
    nan_first[0] = f32::NAN; // MAVLink: covariance unknown
    Msg::ODOMETRY(ODOMETRY_DATA {
        time_usec: u64::try_from(stamp_us).unwrap_or(0),
        x: eta[0] as f32,
        y: eta[1] as f32,
        z: 0.0,
        q: [half.cos() as f32, 0.0, 0.0, half.sin() as f32],
        vx: nu_hat[0] as f32,
        vy: nu_hat[1] as f32,
        vz: 0.0,
        rollspeed: 0.0,
        pitchspeed: 0.0,
        yawspeed: nu_hat[2] as f32,
        pose_covariance: nan_first,
        velocity_covariance: nan_first,
        frame_id: MavFrame::MAV_FRAME_LOCAL_NED,
        child_frame_id: MavFrame::MAV_FRAME_BODY_FRD,
    })
}

/// The inverse of [`odometry`]: (stamp us, pose with heading in (-pi, pi], nu_hat).
#[must_use]
pub fn from_odometry(o: &ODOMETRY_DATA) -> (i64, Vec3, Vec3) {
    let [w, x, y, z] = o.q.map(f64::from);
    let yaw = (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z));
    (
        i64::try_from(o.time_usec).unwrap_or(i64::MAX),
        Vec3::new(f64::from(o.x), f64::from(o.y), yaw),
        Vec3::new(f64::from(o.vx), f64::from(o.vy), f64::from(o.yawspeed)),
    )
}

/// A start time (UNIX us) in COMMAND_INT's x (s) and y (us).
fn split_us(t_us: i64) -> (i32, i32) {
    (
        i32::try_from(t_us.div_euclid(1_000_000)).unwrap_or(i32::MAX),
        t_us.rem_euclid(1_000_000) as i32,
    )
}

fn join_us(x: i32, y: i32) -> i64 {
    i64::from(x) * 1_000_000 + i64::from(y)
}

// ---------------------------------------------------------------- the task

/// What the coordinator asks of the other instances.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PeerReq {
    /// Engage every boat (ARM 1 to this instance, or `--arm` with every boat ready).
    Engage,
    /// Hold every boat (ARM 0 to this instance).
    Hold,
    /// Start the leader (agree on a common start time).
    Start,
}

/// What the peer task needs from the bridge.
#[derive(Debug)]
pub(super) struct PeerIo {
    /// Boat K's snapshot (published as ODOMETRY).
    pub(super) local: watch::Receiver<BoatSnapshot>,
    /// Boat K's commands (Start at the agreed time, Hold when a neighbour is lost).
    pub(super) local_cmd: mpsc::Sender<BoatCmd>,
    /// The other boats' snapshot senders, by boat index (`None` for K).
    pub(super) remote: Vec<Option<watch::Sender<BoatSnapshot>>>,
    /// Requests from the coordinator (operator's ARM / MISSION_START, or `--arm`).
    pub(super) start_req: mpsc::Receiver<PeerReq>,
}

/// Last ODOMETRY of a remote boat, in this instance's clock.
#[derive(Debug, Clone, Copy)]
struct Odom {
    stamp_us: i64,
    eta: Vec3,
    nu_hat: Vec3,
}

#[derive(Debug)]
struct Remote {
    tx: watch::Sender<BoatSnapshot>,
    unwrap: Unwrap,
    odom: Option<Odom>,
    heard: Option<Instant>,
    code: Option<u32>,
}

struct Peer {
    d: DistributedSettings,
    sysids: Vec<u8>,
    /// Boat K's graph neighbours.
    neighbours: Vec<usize>,
    sock: UdpSocket,
    seq: u8,
    io_local: watch::Receiver<BoatSnapshot>,
    local_cmd: mpsc::Sender<BoatCmd>,
    remote: Vec<Option<Remote>>,
    clocks: Vec<ClockOffset>,
    /// Our TIMESYNC requests' ts1 (ns), to tell answers to us from answers to others.
    asked: VecDeque<i64>,
    /// Start proposals heard before their sender's clock offset was known: (boat, t_us theirs).
    pending_starts: Vec<(usize, i64)>,
    /// The agreed start (our clock, us) and whether boat K was started.
    start_us: Option<i64>,
    started: bool,
    acked: BTreeSet<usize>,
    last_sent_ms: Option<u32>,
    last_code: Option<u32>,
    held_for: Option<usize>,
    born: Instant,
    /// ARM_DISARM to broadcast (param1) until this time, repeated like the start.
    arm_repeat: Option<(f32, Instant)>,
    /// Last ARM_DISARM heard from each instance (its copies are repeated: act once).
    arm_heard: Vec<Option<(bool, Instant)>>,
}

/// Bind the shared link's socket and spawn the peer task.
///
/// # Errors
/// The socket cannot be bound.
pub(super) async fn spawn(
    d: DistributedSettings,
    sysids: Vec<u8>,
    neighbours: Vec<usize>,
    io: PeerIo,
) -> std::io::Result<tokio::task::JoinHandle<()>> {
    let local: SocketAddr = if d.link.is_ipv4() {
        "0.0.0.0:0".parse().expect("literal")
    } else {
        "[::]:0".parse().expect("literal")
    };
    let sock = UdpSocket::bind(local).await?;
    let n = sysids.len();
    let remote = io
        .remote
        .into_iter()
        .map(|tx| {
            tx.map(|tx| Remote {
                tx,
                unwrap: Unwrap::default(),
                odom: None,
                heard: None,
                code: None,
            })
        })
        .collect();
    let span = tracing::info_span!("peer", boat = d.boat + 1, sysid = sysids[d.boat]);
    let peer = Peer {
        d,
        sysids,
        neighbours,
        sock,
        seq: 0,
        io_local: io.local,
        local_cmd: io.local_cmd,
        remote,
        clocks: vec![ClockOffset::default(); n],
        asked: VecDeque::new(),
        pending_starts: Vec::new(),
        start_us: None,
        started: false,
        acked: BTreeSet::new(),
        last_sent_ms: None,
        last_code: None,
        held_for: None,
        born: Instant::now(),
        arm_repeat: None,
        arm_heard: vec![None; n],
    };
    Ok(tokio::spawn(peer.run(io.start_req).instrument(span)))
}

impl Peer {
    /// This instance's clock: UNIX time in us (plus the test-only offset).
    fn now_us(&self) -> i64 {
        let t = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| i64::try_from(d.as_micros()).unwrap_or(i64::MAX));
        t + self.d.clock_offset_us
    }

    async fn send(&mut self, msg: &Msg) {
        let bytes = encode(self.sysids[self.d.boat], PEER_COMPID, self.seq, msg);
        self.seq = self.seq.wrapping_add(1);
        if let Err(e) = self.sock.send_to(&bytes, self.d.link).await {
            debug!("send to {}: {e}", self.d.link);
        }
    }

    async fn run(mut self, mut start_req: mpsc::Receiver<PeerReq>) {
        let mut buf = vec![0u8; 65536];
        let mut tick = tokio::time::interval(TICK);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let mut hb = tokio::time::interval(HEARTBEAT_PERIOD);
        let mut ts = tokio::time::interval(TIMESYNC_FAST_PERIOD);
        let mut repeat = tokio::time::interval(START_REPEAT);
        let mut ts_slow = false;
        let far = tokio::time::Instant::now() + Duration::from_secs(86_400 * 365);
        loop {
            let start_at = match (self.start_us, self.started) {
                (Some(t), false) => {
                    let left_us = (t - self.now_us()).max(0);
                    tokio::time::Instant::now()
                        + Duration::from_micros(u64::try_from(left_us).unwrap_or(0))
                }
                _ => far,
            };
            tokio::select! {
                r = self.sock.recv_from(&mut buf) => match r {
                    Ok((n, _)) => {
                        for f in parse_datagram(&buf[..n]) {
                            self.on_frame(&f).await;
                        }
                    }
                    Err(e) => debug!("recv: {e}"),
                },
                c = self.io_local.changed() => {
                    if c.is_err() { break; }
                    self.on_local().await;
                }
                r = start_req.recv() => match r {
                    Some(PeerReq::Start) => self.propose().await,
                    Some(PeerReq::Engage) => self.broadcast_arm(1.0).await,
                    Some(PeerReq::Hold) => self.broadcast_arm(0.0).await,
                    None => break,
                },
                _ = tokio::time::sleep_until(start_at), if start_at != far => self.fire_start().await,
                _ = tick.tick() => self.refresh_all().await,
                _ = hb.tick() => self.heartbeat().await,
                _ = ts.tick() => {
                    self.timesync_request().await;
                    if !ts_slow && self.born.elapsed() > TIMESYNC_FAST_FOR {
                        ts_slow = true;
                        ts = tokio::time::interval(TIMESYNC_PERIOD);
                    }
                }
                _ = repeat.tick(), if (self.start_us.is_some() && !self.started) || self.arm_repeat.is_some() => {
                    if self.start_us.is_some() && !self.started {
                        self.send_start().await;
                    }
                    if let Some((p1, until)) = self.arm_repeat {
                        if Instant::now() > until {
                            self.arm_repeat = None;
                        } else {
                            self.send_arm(p1).await;
                        }
                    }
                }
            }
        }
    }

    async fn heartbeat(&mut self) {
        let s = self.io_local.borrow().clone();
        let code = phase_code(&s.phase)
            | (u32::from(s.driving_ready) << 4)
            | (u32::from(s.leader_t_s.is_some()) << 5);
        self.last_code = Some(code);
        let system_status = match s.phase {
            Phase::Engaged => MavState::MAV_STATE_ACTIVE,
            Phase::Held(_) => MavState::MAV_STATE_CRITICAL,
            _ => MavState::MAV_STATE_STANDBY,
        };
        self.send(&Msg::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: code,
            mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status,
            mavlink_version: 3,
        }))
        .await;
    }

    /// Boat K's snapshot changed: a new pose goes out as ODOMETRY, a new phase as HEARTBEAT.
    async fn on_local(&mut self) {
        let s = self.io_local.borrow_and_update().clone();
        let code = phase_code(&s.phase)
            | (u32::from(s.driving_ready) << 4)
            | (u32::from(s.leader_t_s.is_some()) << 5);
        if self.last_code != Some(code) {
            self.heartbeat().await;
        }
        let Some(eta) = s.eta else { return };
        if self.last_sent_ms == Some(s.time_boot_ms) {
            return;
        }
        self.last_sent_ms = Some(s.time_boot_ms);
        let msg = odometry(self.now_us(), &eta, &s.nu_hat);
        self.send(&msg).await;
    }

    async fn timesync_request(&mut self) {
        let ts1 = self.now_us() * 1000;
        self.asked.push_back(ts1);
        if self.asked.len() > 8 {
            self.asked.pop_front();
        }
        self.send(&Msg::TIMESYNC(TIMESYNC_DATA { tc1: 0, ts1 }))
            .await;
    }

    fn boat_of(&self, f: &Frame) -> Option<usize> {
        if f.compid != PEER_COMPID {
            return None;
        }
        let j = self.sysids.iter().position(|s| *s == f.sysid)?;
        (j != self.d.boat).then_some(j)
    }

    async fn on_frame(&mut self, f: &Frame) {
        let Some(j) = self.boat_of(f) else { return };
        let Some(msg) = &f.msg else { return };
        if let Some(r) = self.remote[j].as_mut() {
            r.heard = Some(Instant::now());
        }
        match msg {
            Msg::HEARTBEAT(h) => {
                if let Some(r) = self.remote[j].as_mut() {
                    r.code = Some(h.custom_mode);
                }
                self.refresh(j).await;
            }
            Msg::ODOMETRY(o) => {
                let Some(off) = self.clocks[j].offset_ns() else {
                    return; // its stamps cannot be read yet
                };
                let (stamp, mut eta, nu_hat) = from_odometry(o);
                let stamp_us = stamp - off / 1000;
                let my_psi = self.io_local.borrow().eta.map(|e| e[2]);
                if let Some(r) = self.remote[j].as_mut() {
                    if r.odom.is_none() {
                        // First pose: the 2 pi branch nearest to this boat's heading (a
                        // formation's headings are within pi of each other); continuous after.
                        if let Some(p) = my_psi {
                            r.unwrap.seed(p);
                        }
                    }
                    eta[2] = r.unwrap.next(eta[2]);
                    if r.odom.is_none_or(|old| stamp_us > old.stamp_us) {
                        r.odom = Some(Odom {
                            stamp_us,
                            eta,
                            nu_hat,
                        });
                    }
                }
                self.refresh(j).await;
            }
            Msg::TIMESYNC(t) => {
                if t.tc1 == 0 {
                    let tc1 = self.now_us() * 1000;
                    self.send(&Msg::TIMESYNC(TIMESYNC_DATA { tc1, ts1: t.ts1 }))
                        .await;
                } else if self.asked.contains(&t.ts1) {
                    let now = self.now_us() * 1000;
                    let first = self.clocks[j].offset_ns().is_none();
                    self.clocks[j].sample(t.ts1, t.tc1, now);
                    if first {
                        if let Some(o) = self.clocks[j].offset_ns() {
                            info!("boat {} clock offset {:.3} ms", j + 1, o as f64 * 1e-6);
                        }
                    }
                    self.take_pending_starts().await;
                }
            }
            Msg::COMMAND_INT(c) if c.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                let arm = c.param1 >= 0.5;
                let repeat = self.arm_heard[j]
                    .is_some_and(|(a, t)| a == arm && t.elapsed() < ARM_REPEAT_FOR * 2);
                self.arm_heard[j] = Some((arm, Instant::now()));
                if !repeat {
                    info!(
                        "{} from boat {}'s instance",
                        if arm { "engage" } else { "hold" },
                        j + 1
                    );
                    let cmd = if arm {
                        BoatCmd::Engage
                    } else {
                        BoatCmd::Hold(format!("held by the ground station (via boat {})", j + 1))
                    };
                    let _ = self.local_cmd.send(cmd).await;
                }
            }
            Msg::COMMAND_INT(c) if c.command == MavCmd::MAV_CMD_MISSION_START => {
                self.pending_starts.push((j, join_us(c.x, c.y)));
                self.take_pending_starts().await;
            }
            Msg::COMMAND_ACK(a)
                if a.command == MavCmd::MAV_CMD_MISSION_START
                    && a.result == MavResult::MAV_RESULT_ACCEPTED
                    && self.acked.insert(j) =>
            {
                let alive = self.alive_remotes();
                if alive.iter().all(|k| self.acked.contains(k)) {
                    info!(
                        "start acknowledged by every instance heard ({})",
                        alive.len()
                    );
                }
            }
            _ => {}
        }
    }

    fn alive_remotes(&self) -> Vec<usize> {
        self.remote
            .iter()
            .enumerate()
            .filter_map(|(j, r)| {
                r.as_ref()
                    .and_then(|r| r.heard)
                    .filter(|t| t.elapsed() < PEER_LOST)
                    .map(|_| j)
            })
            .collect()
    }

    /// Proposals whose sender's clock is known: read them in our clock and keep the earliest.
    async fn take_pending_starts(&mut self) {
        let mut keep = Vec::new();
        for (j, t_theirs) in std::mem::take(&mut self.pending_starts) {
            let Some(off) = self.clocks[j].offset_ns() else {
                keep.push((j, t_theirs));
                continue;
            };
            let t = t_theirs - off / 1000;
            if self.started {
                continue;
            }
            if self.start_us.is_none_or(|s| t < s) {
                info!(
                    "start from boat {}'s instance: in {:.3} s",
                    j + 1,
                    (t - self.now_us()) as f64 * 1e-6
                );
                self.start_us = Some(t);
                self.acked.clear();
            }
            // Agree (within the offset estimate's jitter) or answer with our earlier start.
            if self.start_us.is_some_and(|s| (s - t).abs() <= 2_000) {
                self.send(&Msg::COMMAND_ACK(COMMAND_ACK_DATA {
                    command: MavCmd::MAV_CMD_MISSION_START,
                    result: MavResult::MAV_RESULT_ACCEPTED,
                }))
                .await;
            } else {
                self.send_start().await;
            }
        }
        self.pending_starts = keep;
    }

    /// The operator's start (or `--arm`): propose now + start_lead_s unless a start is agreed.
    async fn propose(&mut self) {
        if self.start_us.is_none() {
            let t = self.now_us() + (self.d.start_lead_s * 1e6) as i64;
            info!("proposing the start in {:.3} s", self.d.start_lead_s);
            self.start_us = Some(t);
            self.acked.clear();
        }
        self.send_start().await;
    }

    /// The operator's ARM (1) or DISARM (0) to this instance, for every other instance's boat:
    /// COMMAND_INT ARM_DISARM, repeated for [`ARM_REPEAT_FOR`].
    async fn broadcast_arm(&mut self, param1: f32) {
        self.arm_repeat = Some((param1, Instant::now() + ARM_REPEAT_FOR));
        self.send_arm(param1).await;
    }

    async fn send_arm(&mut self, param1: f32) {
        self.send(&Msg::COMMAND_INT(COMMAND_INT_DATA {
            param1,
            param2: 0.0,
            param3: 0.0,
            param4: 0.0,
            x: 0,
            y: 0,
            z: 0.0,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: 0,
            target_component: 0,
            frame: MavFrame::MAV_FRAME_GLOBAL,
            current: 0,
            autocontinue: 0,
        }))
        .await;
    }

    async fn send_start(&mut self) {
        let Some(t) = self.start_us else { return };
        let (x, y) = split_us(t);
        self.send(&Msg::COMMAND_INT(COMMAND_INT_DATA {
            param1: (self.d.boat + 1) as f32,
            param2: 0.0,
            param3: 0.0,
            param4: 0.0,
            x,
            y,
            z: 0.0,
            command: MavCmd::MAV_CMD_MISSION_START,
            target_system: 0,
            target_component: 0,
            frame: MavFrame::MAV_FRAME_GLOBAL,
            current: 0,
            autocontinue: 0,
        }))
        .await;
    }

    async fn fire_start(&mut self) {
        if self.started || self.start_us.is_none_or(|t| t > self.now_us()) {
            return;
        }
        self.started = true;
        info!("leader started (common time)");
        let _ = self.local_cmd.send(BoatCmd::Start).await;
    }

    async fn refresh_all(&mut self) {
        for j in 0..self.remote.len() {
            self.refresh(j).await;
        }
    }

    /// Re-judge remote boat j and publish its snapshot; hold boat K if j is a lost neighbour.
    async fn refresh(&mut self, j: usize) {
        let now_us = self.now_us();
        let max_age = self.d.neighbour_max_age_s;
        let policy = self.d.stale_neighbour;
        let start_us = self.start_us.filter(|_| self.started);
        let Some(r) = self.remote[j].as_mut() else {
            return;
        };
        let alive = r.heard.is_some_and(|t| t.elapsed() < PEER_LOST);
        let mut snap = BoatSnapshot::default();
        let mut lost = false;
        if let Some(code) = r.code {
            snap.phase = phase_from_code(code);
            snap.driving_ready = code & (1 << 4) != 0;
        }
        if let Some(o) = r.odom {
            let age_s = (now_us - o.stamp_us) as f64 * 1e-6;
            let mut extrapolated_to_now = false;
            snap.time_boot_ms = (o.stamp_us / 1000) as u32;
            snap.nu_hat = o.nu_hat;
            snap.eta = Some(o.eta);
            match judge(policy, &o.eta, &o.nu_hat, age_s, max_age) {
                NeighbourView::Fresh => {}
                NeighbourView::Extrapolated(eta) => {
                    // Moved on to now: its instant is now, not the stamp's.
                    snap.eta = Some(eta);
                    extrapolated_to_now = true;
                    snap.phase = Phase::Held(HoldReason::Stale);
                    snap.driving_ready = false;
                }
                NeighbourView::Lost => {
                    snap.phase = Phase::Held(HoldReason::Stale);
                    snap.driving_ready = false;
                    lost = true;
                }
            }
            if let (Some(s), true) = (start_us, r.code.is_some_and(|c| c & (1 << 5) != 0)) {
                // The pose's instant on the leader's clock: boat K's task advances the pose
                // from there to its own sample (docs/control-law.md, "Neighbours of another
                // instant"), fresh or extrapolated alike.
                let t = (o.stamp_us - s) as f64 * 1e-6;
                snap.leader_t_s = Some(t.max(0.0));
                let t_now = (now_us - s) as f64 * 1e-6;
                snap.eta_leader_t_s = Some(if extrapolated_to_now { t_now } else { t });
            }
        }
        if !alive && r.heard.is_some() {
            snap.phase = Phase::Held(HoldReason::Stale);
            snap.driving_ready = false;
        }
        r.tx.send_replace(snap);
        if lost && self.neighbours.contains(&j) && self.held_for.is_none() {
            let engaged = self.io_local.borrow().phase == Phase::Engaged;
            if engaged {
                self.held_for = Some(j);
                warn!("neighbour boat {} lost (stale_neighbour = stop)", j + 1);
                let _ = self
                    .local_cmd
                    .send(BoatCmd::Hold(format!("neighbour boat {} lost", j + 1)))
                    .await;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Vec3, b: &Vec3, tol: f64) -> bool {
        (a - b).abs().max() < tol
    }

    /// Constant body velocity without turning: a straight line along the heading.
    #[test]
    fn extrapolate_straight() {
        let eta = Vec3::new(1.0, 2.0, std::f64::consts::FRAC_PI_2);
        let got = advance_pose(&eta, &Vec3::new(0.5, 0.1, 0.0), 2.0);
        // heading east: surge goes +y, sway (starboard) goes -x
        assert!(
            close(&got, &Vec3::new(1.0 - 0.2, 3.0, eta[2]), 1e-12),
            "{got}"
        );
    }

    /// With a turn rate the pose follows the arc of radius u / r; small steps of Eq. 1 agree.
    #[test]
    fn extrapolate_arc_matches_integration() {
        let eta = Vec3::new(0.0, 0.0, 0.3);
        let nu = Vec3::new(0.4, -0.05, 0.2);
        let got = advance_pose(&eta, &nu, 3.0);
        let mut e = eta;
        let h = 1e-5;
        for _ in 0..300_000 {
            let r = flotilla_sim::physics::rotation(e[2]);
            e += r * nu * h;
        }
        assert!(close(&got, &e, 1e-5), "{got} vs {e}");
        // a full circle comes back
        let full = advance_pose(&eta, &Vec3::new(0.4, 0.0, 0.2), std::f64::consts::TAU / 0.2);
        assert!(close(&full.xy().push(0.0), &Vec3::zeros(), 1e-12), "{full}");
    }

    #[test]
    fn judge_fresh_extrapolated_or_lost() {
        let eta = Vec3::new(1.0, 0.0, 0.0);
        let nu = Vec3::new(0.5, 0.0, 0.0);
        let ex = StaleNeighbour::Extrapolate;
        assert_eq!(judge(ex, &eta, &nu, 0.5, 0.5), NeighbourView::Fresh);
        assert_eq!(
            judge(StaleNeighbour::Stop, &eta, &nu, 0.2, 0.5),
            NeighbourView::Fresh
        );
        match judge(ex, &eta, &nu, 0.8, 0.5) {
            NeighbourView::Extrapolated(p) => {
                assert!(close(&p, &Vec3::new(1.4, 0.0, 0.0), 1e-12), "{p}");
            }
            v => panic!("{v:?}"),
        }
        assert_eq!(
            judge(StaleNeighbour::Stop, &eta, &nu, 0.8, 0.5),
            NeighbourView::Lost
        );
    }

    /// Offset +2.5 s, one-way delays 1 + 9 ms then 1 + 1 ms: the symmetric exchange wins
    /// and gives the offset exactly; the asymmetric one alone is 4 ms off.
    #[test]
    fn clock_offset_from_timesync_min_rtt() {
        let off = 2_500_000_000i64;
        let mut c = ClockOffset::default();
        assert_eq!(c.offset_ns(), None);
        // ours 0 -> theirs at 1 ms (their clock 1 ms + off) -> back 9 ms later
        c.sample(0, 1_000_000 + off, 10_000_000);
        assert_eq!(c.offset_ns(), Some(off - 4_000_000));
        c.sample(100_000_000, 101_000_000 + off, 102_000_000);
        assert_eq!(c.offset_ns(), Some(off));
        // answers to old or foreign requests are ignored
        c.sample(200_000_000, 0, 100_000_000);
        c.sample(0, 0, 5_000_000_000);
        assert_eq!(c.offset_ns(), Some(off));
    }

    #[test]
    fn odometry_round_trip() {
        let eta = Vec3::new(12.25, -3.5, -2.9);
        let nu = Vec3::new(0.31, -0.02, 0.07);
        let Msg::ODOMETRY(o) = odometry(1_765_000_000_123_456, &eta, &nu) else {
            unreachable!()
        };
        let (t, e, n) = from_odometry(&o);
        assert_eq!(t, 1_765_000_000_123_456);
        assert!(close(&e, &eta, 1e-5), "{e}");
        assert!(close(&n, &nu, 1e-6), "{n}");
        // and through the wire
        let bytes = encode(3, PEER_COMPID, 7, &odometry(5, &eta, &nu));
        // 10 header + 230 payload (nothing trimmed: the last byte, child_frame_id, is 12) + 2 CRC:
        // the figure docs/distributed.md's bandwidth is computed from.
        assert_eq!(bytes.len(), 242);
        let f = parse_datagram(&bytes);
        assert_eq!(f.len(), 1);
        assert_eq!((f[0].sysid, f[0].compid, f[0].msgid), (3, PEER_COMPID, 331));
    }

    #[test]
    fn phase_codes_round_trip_and_start_time_split() {
        for p in [
            Phase::Connecting,
            Phase::Ready,
            Phase::Engaged,
            Phase::Held(HoldReason::Stale),
        ] {
            assert_eq!(phase_from_code(phase_code(&p)), p);
        }
        assert!(matches!(
            phase_from_code(5 | 16),
            Phase::Held(HoldReason::Controller(_))
        ));
        let t = 1_765_000_123_456_789;
        let (x, y) = split_us(t);
        assert_eq!(join_us(x, y), t);
    }
}
