//! The running bridge: link tasks (one per endpoint: a UDP socket and its peer map, or a
//! reconnecting TCP / serial stream, [`super::stream`]), the router task (the only writer of sockets and of the `.tlog`), one task per boat
//! ([`super::boat`]), a CSV writer, and the coordinator (heartbeat, ground-station commands,
//! NAMED_VALUE_FLOAT, engage/start, Ctrl-C).

use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::Path;
use std::sync::atomic::{AtomicU8, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant, SystemTime};

use mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavCmd, MavModeFlag, MavResult, MavSeverity, MavState, MavType, COMMAND_ACK_DATA,
    HEARTBEAT_DATA, NAMED_VALUE_FLOAT_DATA, STATUSTEXT_DATA,
};
use tokio::net::UdpSocket;
use tokio::sync::{mpsc, oneshot, watch};
use tracing::{debug, info, warn};

use super::boat::{
    run_boat, BoatCmd, BoatContext, BoatSnapshot, Dest, DirectOut, HoldReason, Outgoing, Phase,
    StateRecord,
};
use super::latency::{frame_msgid, is_pose, is_setpoint, Latency, PoseMark};
use super::route::{FrameKind, LinkId, LinkRole, Route, RouteTable};
use super::settings::{OnBoatLost, RunSettings};
use super::signing::{spawn_filter, unix_now_us, Rejections, Signer, SigningState};
use super::stream::{run_serial_link, run_tcp_link};
use super::tlog::Tlog;
use super::wire::{char_array, encode, parse_datagram, Endpoint, Frame, Msg};

/// The bridge's component id (MAV_COMP_ID_ONBOARD_COMPUTER).
pub const BRIDGE_COMPID: u8 = 191;

/// Why the bridge could not start or stopped.
#[derive(Debug, thiserror::Error)]
pub enum BridgeError {
    /// A socket could not be bound.
    #[error("endpoint {endpoint}: {source}")]
    Bind {
        /// The endpoint.
        endpoint: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The `.tlog` or CSV could not be written.
    #[error("{0}")]
    Log(String),
}

/// Frames received by a link.
#[derive(Debug)]
pub(super) struct Received {
    /// The link.
    pub(super) link: LinkId,
    /// Its frames, in order.
    pub(super) frames: Vec<Frame>,
}

/// Handle of a running bridge.
#[derive(Debug)]
pub struct RunningBridge {
    /// Every boat's snapshot.
    pub snapshots: Vec<watch::Receiver<BoatSnapshot>>,
    /// Local addresses of the links, in link order (boats' distinct endpoints, then GCS).
    pub local_addrs: Vec<SocketAddr>,
    /// Ground-station links' local addresses.
    pub gcs_addrs: Vec<SocketAddr>,
    /// Pose-to-setpoint latency of the udpout links (`flotilla run --latency-report`).
    pub latency: Arc<Latency>,
    /// With a signing key: the receive check's state (its counters), shared by every link.
    signing: Option<Arc<std::sync::Mutex<SigningState>>>,
    stop: Option<oneshot::Sender<()>>,
    done: tokio::task::JoinHandle<Result<(), BridgeError>>,
}

impl RunningBridge {
    /// Ask for a clean stop (neutral + HOLD for every boat) and wait for it.
    ///
    /// # Errors
    /// The bridge's own error, if it failed.
    pub async fn shutdown(mut self) -> Result<(), BridgeError> {
        if let Some(s) = self.stop.take() {
            let _ = s.send(());
        }
        self.wait().await
    }

    /// Wait until the bridge stops by itself (stop_after_s) or fails.
    ///
    /// # Errors
    /// The bridge's own error.
    pub async fn wait(&mut self) -> Result<(), BridgeError> {
        match (&mut self.done).await {
            Ok(r) => r,
            Err(e) => Err(BridgeError::Log(format!("bridge task: {e}"))),
        }
    }

    /// Whether the bridge has stopped.
    #[must_use]
    pub fn is_finished(&self) -> bool {
        self.done.is_finished()
    }

    /// A sender that stops the bridge cleanly when fired.
    pub fn take_stop(&mut self) -> Option<oneshot::Sender<()>> {
        self.stop.take()
    }

    /// Frames dropped by the signing check so far, by reason (`None` without a key).
    #[must_use]
    pub fn signing_rejections(&self) -> Option<Rejections> {
        self.signing.as_ref().map(|s| {
            s.lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .rejections()
        })
    }
}

/// A link's transport, opened (UDP) or to be connected by its task (TCP, serial).
enum LinkIo {
    Udp(Arc<UdpSocket>, Option<SocketAddr>),
    Tcp(String),
    Serial { path: String, baud: u32 },
}

async fn bind(ep: &Endpoint) -> Result<LinkIo, BridgeError> {
    let err = |source| BridgeError::Bind {
        endpoint: ep.to_string(),
        source,
    };
    match ep {
        Endpoint::UdpIn(addr) => Ok(LinkIo::Udp(
            Arc::new(UdpSocket::bind(addr).await.map_err(err)?),
            None,
        )),
        Endpoint::UdpOut(addr) => {
            let local: SocketAddr = if addr.is_ipv4() {
                "0.0.0.0:0".parse().expect("literal")
            } else {
                "[::]:0".parse().expect("literal")
            };
            Ok(LinkIo::Udp(
                Arc::new(UdpSocket::bind(local).await.map_err(err)?),
                Some(*addr),
            ))
        }
        // Connected (and reconnected) by the link task: a boat that is not there yet is just
        // a boat that has not connected, like a silent UDP peer.
        Endpoint::Tcp(addr) => Ok(LinkIo::Tcp(addr.clone())),
        Endpoint::Serial { path, baud } => Ok(LinkIo::Serial {
            path: path.clone(),
            baud: *baud,
        }),
    }
}

/// One UDP link: receives datagrams into the router, sends what the router gives it to every
/// peer (the fixed target for udpout, every peer heard within 30 s for udpin).
async fn run_link(
    id: LinkId,
    sock: Arc<UdpSocket>,
    target: Option<SocketAddr>,
    to_router: mpsc::Sender<Received>,
    mut outbound: mpsc::Receiver<Arc<Vec<u8>>>,
    (pose_rx, latency): (Arc<PoseMark>, Arc<Latency>),
    boats: Option<Vec<(u8, mpsc::Sender<Frame>)>>,
) {
    let mut peers: HashMap<SocketAddr, Instant> = HashMap::new();
    // `None`: the link's one boat task reads the socket itself (`OwnRx`); this task only sends.
    let read = boats.is_some();
    let boats = boats.unwrap_or_default();
    loop {
        tokio::select! {
            r = sock.readable(), if read => {
                if let Err(e) = r {
                    debug!(link = id, "readable: {e}");
                    continue;
                }
                // The datagrams queued (at most 64, then the other branch gets its turn), read
                // into the thread's buffer (not one 64 KiB buffer per link: 64 MB at 1000
                // boats) and parsed before anything is awaited.
                for _ in 0..64 {
                    let Some((from, frames)) = recv_parsed(&sock, id) else { break };
                    let now = Instant::now();
                    // udpout sends to its fixed target: no peer map to keep (one insert per
                    // datagram saved at scale).
                    if target.is_none() {
                        peers.insert(from, now);
                    }
                    // When the last pose datagram arrived, until its setpoint goes out.
                    if frames.iter().any(|f| is_pose(f.msgid)) {
                        pose_rx.mark(now);
                    }
                    // The link's boats' frames straight to their tasks when the router has
                    // nothing to do with them (no ground station, .tlog or key: `boats` is
                    // empty otherwise); the rest (other system ids) to the router, which drops
                    // them.
                    let frames = if boats.is_empty() {
                        frames
                    } else {
                        let mut rest = Vec::new();
                        for f in frames {
                            match boats.iter().find(|(sysid, _)| *sysid == f.sysid) {
                                Some((_, tx)) => { let _ = tx.try_send(f); }
                                None => rest.push(f),
                            }
                        }
                        rest
                    };
                    if !frames.is_empty() && to_router.send(Received { link: id, frames }).await.is_err() {
                        return;
                    }
                }
            },
            b = outbound.recv() => {
                let Some(bytes) = b else { break };
                if let Some(t) = target {
                    if let Err(e) = sock.send_to(&bytes, t).await {
                        debug!(link = id, "send to {t}: {e}");
                    }
                    if frame_msgid(&bytes).is_some_and(is_setpoint) {
                        if let Some(d) = pose_rx.take() {
                            latency.record(d);
                        }
                    }
                } else {
                    let now = Instant::now();
                    peers.retain(|_, seen| now.duration_since(*seen) < Duration::from_secs(30));
                    for p in peers.keys() {
                        if let Err(e) = sock.send_to(&bytes, p).await {
                            debug!(link = id, "send to {p}: {e}");
                        }
                    }
                }
            }
        }
    }
}

thread_local! {
    /// One receive buffer per runtime thread, shared by the links it runs.
    static RECV_BUF: std::cell::RefCell<Vec<u8>> = std::cell::RefCell::new(vec![0u8; 65_536]);
}

/// One datagram from `sock` if one is queued, parsed; `None` when none is (or on an error:
/// transient on UDP, e.g. ICMP port unreachable surfaced by the OS).
fn recv_parsed(sock: &UdpSocket, id: LinkId) -> Option<(SocketAddr, Vec<Frame>)> {
    RECV_BUF.with(|b| {
        let mut buf = b.borrow_mut();
        match sock.try_recv_from(&mut buf) {
            Ok((n, from)) => Some((from, parse_datagram(&buf[..n]))),
            Err(e) => {
                if e.kind() != std::io::ErrorKind::WouldBlock {
                    debug!(link = id, "recv: {e}");
                }
                None
            }
        }
    })
}

/// A boat task reading its own link's socket: a udpout link that carries one boat, when the
/// router adds nothing to its frames (no ground station, `.tlog` or key). A pose datagram then
/// wakes one task, the boat's, instead of the link's and then the boat's over a channel (two
/// wake-ups per pose, often on the other runtime thread). docs/performance.md, "At scale".
#[derive(Debug)]
pub struct OwnRx {
    sock: Arc<UdpSocket>,
    link: LinkId,
    sysid: u8,
    to_router: mpsc::Sender<Received>,
    pose: Arc<PoseMark>,
}

impl OwnRx {
    /// Readiness of the socket (cancel-safe).
    pub(super) async fn readable(&self) -> std::io::Result<()> {
        self.sock.readable().await
    }

    /// The datagrams queued (at most 64, as a link task reads), parsed: the boat's frames into
    /// `frames`, in order, any other system's to the router (which drops what it has no route
    /// for). `false` once the router is gone.
    pub(super) async fn drain(&self, frames: &mut Vec<Frame>) -> bool {
        for _ in 0..64 {
            let Some((_, got)) = recv_parsed(&self.sock, self.link) else {
                break;
            };
            if got.iter().any(|f| is_pose(f.msgid)) {
                self.pose.mark(Instant::now());
            }
            let mut rest = Vec::new();
            for f in got {
                if f.sysid == self.sysid {
                    frames.push(f);
                } else {
                    rest.push(f);
                }
            }
            if !rest.is_empty()
                && self
                    .to_router
                    .send(Received {
                        link: self.link,
                        frames: rest,
                    })
                    .await
                    .is_err()
            {
                return false;
            }
        }
        true
    }
}

/// Stream-rate requests (the bridge sets GLOBAL_POSITION_INT 33, LOCAL_POSITION_NED 32 and
/// ATTITUDE 30 itself).
#[allow(deprecated)] // REQUEST_DATA_STREAM is deprecated, and still what MAVProxy and QGC send
fn frame_kind(f: &Frame) -> FrameKind {
    let controlled = |id: f32| [30.0, 32.0, 33.0].contains(&id.round());
    match &f.msg {
        Some(Msg::REQUEST_DATA_STREAM(_)) => FrameKind::StreamRate,
        Some(Msg::COMMAND_LONG(c))
            if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL && controlled(c.param1) =>
        {
            FrameKind::StreamRate
        }
        Some(Msg::COMMAND_INT(c))
            if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL && controlled(c.param1) =>
        {
            FrameKind::StreamRate
        }
        _ => FrameKind::Other,
    }
}

/// The router: the only place frames are encoded, sent and logged.
struct Router {
    table: RouteTable,
    links: Vec<mpsc::Sender<Arc<Vec<u8>>>>,
    boats: Vec<mpsc::Sender<Frame>>,
    bridge_cmds: mpsc::Sender<Frame>,
    tlog: Option<Tlog>,
    bridge_sysid: u8,
    /// The bridge's sequence number, shared with the boats that send directly.
    seq: Arc<AtomicU8>,
    /// With a signing key: signs every frame the bridge makes, once per link.
    signer: Option<Signer>,
    /// Last forward to the ground stations of each high-rate (sysid, msgid).
    gcs_decimate: HashMap<(u8, u32), Instant>,
}

/// Streams the bridge asks for at the control rate (up to 200 Hz); ground stations get them at
/// most every [`GCS_STREAM_PERIOD`], unchanged otherwise.
const HIGH_RATE: [u32; 3] = [30, 32, 33];
/// 10 Hz of each high-rate stream per boat to the ground stations.
const GCS_STREAM_PERIOD: Duration = Duration::from_millis(100);

impl Router {
    /// Whether this boat frame may go to the ground stations now (rate limit of high-rate
    /// streams).
    fn gcs_due(&mut self, f: &Frame) -> bool {
        if !HIGH_RATE.contains(&f.msgid) {
            return true;
        }
        let now = Instant::now();
        match self.gcs_decimate.get(&(f.sysid, f.msgid)) {
            Some(t) if now.duration_since(*t) < GCS_STREAM_PERIOD => false,
            _ => {
                self.gcs_decimate.insert((f.sysid, f.msgid), now);
                true
            }
        }
    }

    fn log(&mut self, bytes: &[u8]) {
        if let Some(t) = &mut self.tlog {
            if let Err(e) = t.write(SystemTime::now(), bytes) {
                warn!("{e}; tlog off");
                self.tlog = None;
            }
        }
    }

    fn send_links(&self, links: &[LinkId], bytes: &Arc<Vec<u8>>) {
        for l in links {
            // A full link queue means the socket cannot keep up: drop, as a radio would.
            let _ = self.links[*l].try_send(Arc::clone(bytes));
        }
    }

    fn received(&mut self, r: Received) {
        for f in r.frames {
            self.table.learn(r.link, f.sysid);
            self.log(&f.bytes);
            let route = self
                .table
                .route(r.link, f.sysid, f.compid, f.target(), frame_kind(&f));
            match route {
                Route::Drop => {}
                Route::Boat { boat, forward } => {
                    if !forward.is_empty() && self.gcs_due(&f) {
                        self.send_links(&forward, &Arc::new(f.bytes.clone()));
                    }
                    let _ = self.boats[boat].try_send(f);
                }
                Route::Bridge { forward } => {
                    self.send_links(&forward, &Arc::new(f.bytes.clone()));
                    if f.target().is_some_and(|t| t.0 == self.bridge_sysid) {
                        let _ = self.bridge_cmds.try_send(f);
                    }
                }
                Route::Forward(links) => self.send_links(&links, &Arc::new(f.bytes)),
            }
        }
    }

    fn outgoing(&mut self, o: &Outgoing) {
        if self.signer.is_some() {
            self.outgoing_signed(o);
            return;
        }
        let seq = self.seq.fetch_add(1, Ordering::Relaxed);
        let bytes = Arc::new(encode(self.bridge_sysid, BRIDGE_COMPID, seq, &o.msg));
        self.log(&bytes);
        let links = match o.dest {
            Dest::Link(l) => vec![l],
            Dest::Gcs => self.table.links(LinkRole::Gcs),
            Dest::All => (0..self.links.len()).collect(),
        };
        self.send_links(&links, &bytes);
    }
}

impl Router {
    /// [`Router::outgoing`] with a key: one signed copy per link, its index (mod 256) the
    /// signature's link id; the `.tlog` gets the first copy.
    fn outgoing_signed(&mut self, o: &Outgoing) {
        let Some(mut signer) = self.signer.take() else {
            return;
        };
        let seq = self.seq.fetch_add(1, Ordering::Relaxed);
        let links = match o.dest {
            Dest::Link(l) => vec![l],
            Dest::Gcs => self.table.links(LinkRole::Gcs),
            Dest::All => (0..self.links.len()).collect(),
        };
        let now_us = unix_now_us();
        for (k, l) in links.into_iter().enumerate() {
            let link_id = (l % 256) as u8;
            let bytes = Arc::new(signer.encode(
                self.bridge_sysid,
                BRIDGE_COMPID,
                seq,
                link_id,
                &o.msg,
                now_us,
            ));
            if k == 0 {
                self.log(&bytes);
            }
            self.send_links(&[l], &bytes);
        }
        self.signer = Some(signer);
    }
}

/// Start the bridge on the current tokio runtime.
///
/// `records` receives every controller step (the CSV and the demo's metrics).
///
/// # Errors
/// [`BridgeError`] if a socket cannot be bound or a log cannot be created.
pub async fn start(
    settings: RunSettings,
    records: Option<mpsc::UnboundedSender<StateRecord>>,
) -> Result<RunningBridge, BridgeError> {
    let n = settings.boats.len();
    // Links: one per distinct boat endpoint, then the ground stations.
    let mut endpoints: Vec<Endpoint> = Vec::new();
    let mut boat_link = Vec::with_capacity(n);
    // Distributed mode (super::peer): only this instance's boat has a link of its own.
    let local_boat = settings.distributed.as_ref().map(|d| d.boat);
    for b in &settings.boats {
        if local_boat.is_some_and(|k| k != b.index) {
            boat_link.push(0);
            continue;
        }
        let id = match endpoints.iter().position(|e| *e == b.endpoint) {
            Some(id) => id,
            None => {
                endpoints.push(b.endpoint.clone());
                endpoints.len() - 1
            }
        };
        boat_link.push(id);
    }
    let n_boat_links = endpoints.len();
    endpoints.extend(settings.gcs.iter().cloned());
    let roles: Vec<LinkRole> = (0..endpoints.len())
        .map(|l| {
            if l < n_boat_links {
                LinkRole::Boat
            } else {
                LinkRole::Gcs
            }
        })
        .collect();

    let (rx_tx, mut rx_rx) = mpsc::channel::<Received>(4096);
    let mut link_txs = Vec::new();
    let mut local_addrs = Vec::new();
    let mut sockets = Vec::new();
    for ep in &endpoints {
        let io = bind(ep).await?;
        // Stream links have no local address of their own before they connect.
        let local = match &io {
            LinkIo::Udp(sock, _) => sock.local_addr().map_err(|source| BridgeError::Bind {
                endpoint: ep.to_string(),
                source,
            })?,
            LinkIo::Tcp(_) | LinkIo::Serial { .. } => SocketAddr::from(([0, 0, 0, 0], 0)),
        };
        local_addrs.push(local);
        sockets.push(io);
    }
    let signing = settings
        .signing_key
        .clone()
        .map(|k| Arc::new(std::sync::Mutex::new(SigningState::new(k))));
    let latency = Arc::new(Latency::default());
    let seq = Arc::new(AtomicU8::new(0));
    // Boats whose link is a udpout socket send on it themselves when the router would add
    // nothing (no key to sign with, no .tlog to write): DirectOut, one hop instead of three.
    let direct_ok = settings.signing_key.is_none() && settings.tlog.is_none();
    let mut direct: Vec<Option<DirectOut>> = vec![None; endpoints.len()];
    // Frames from a boat, to its task.
    let (boat_frame_txs, boat_frame_rxs): (Vec<_>, Vec<_>) =
        (0..n).map(|_| mpsc::channel::<Frame>(4096)).unzip();
    // ... straight from the link when the router has nothing to do with them: no ground
    // station to forward to, no .tlog, no key to check (else the router delivers them).
    let deliver_direct = direct_ok && settings.gcs.is_empty();
    let link_boats = |id: LinkId| -> Vec<(u8, mpsc::Sender<Frame>)> {
        if !deliver_direct {
            return Vec::new();
        }
        settings
            .boats
            .iter()
            .filter(|b| boat_link[b.index] == id && local_boat.is_none_or(|k| k == b.index))
            .map(|b| (b.sysid, boat_frame_txs[b.index].clone()))
            .collect()
    };
    let mut own_rx: Vec<Option<OwnRx>> = (0..endpoints.len()).map(|_| None).collect();
    let mut link_tasks = Vec::new();
    for (id, io) in sockets.into_iter().enumerate() {
        let (tx, rx) = mpsc::channel(4096);
        link_txs.push(tx);
        // With a key, every link's frames pass the signing check on their way to the router.
        let to_router = match &signing {
            Some(s) => {
                let (tx, task) = spawn_filter(id, Arc::clone(s), rx_tx.clone());
                link_tasks.push(AbortOnDrop(task));
                tx
            }
            None => rx_tx.clone(),
        };
        link_tasks.push(AbortOnDrop(match io {
            LinkIo::Udp(sock, target) => {
                let pose = Arc::new(PoseMark::default());
                if let (true, true, Some(t)) = (direct_ok, id < n_boat_links, target) {
                    direct[id] = Some(DirectOut {
                        sock: Arc::clone(&sock),
                        target: t,
                        seq: Arc::clone(&seq),
                        pose: Arc::clone(&pose),
                        latency: Arc::clone(&latency),
                    });
                }
                let mut boats = Some(link_boats(id));
                // One boat on a udpout link that delivers straight: the boat reads the socket.
                if let (Some(_), Some([(sysid, _)])) = (&direct[id], boats.as_deref()) {
                    own_rx[id] = Some(OwnRx {
                        sock: Arc::clone(&sock),
                        link: id,
                        sysid: *sysid,
                        to_router: to_router.clone(),
                        pose: Arc::clone(&pose),
                    });
                    boats = None;
                }
                tokio::spawn(run_link(
                    id,
                    sock,
                    target,
                    to_router,
                    rx,
                    (pose, Arc::clone(&latency)),
                    boats,
                ))
            }
            LinkIo::Tcp(addr) => tokio::spawn(run_tcp_link(id, addr, to_router, rx)),
            LinkIo::Serial { path, baud } => {
                tokio::spawn(run_serial_link(id, path, baud, to_router, rx))
            }
        }));
    }
    drop(rx_tx);
    let own = own_rx.iter().filter(|o| o.is_some()).count();
    if own > 0 {
        info!(boats = own, "boats read their own link sockets");
    }

    let tlog = match &settings.tlog {
        Some(p) => Some(Tlog::create(p).map_err(|e| BridgeError::Log(e.to_string()))?),
        None => None,
    };

    // Boat tasks.
    let (out_tx, mut out_rx) = mpsc::channel::<Outgoing>(8192);
    let mut snap_txs = Vec::new();
    let mut snapshots = Vec::new();
    for _ in 0..n {
        let (tx, rx) = watch::channel(BoatSnapshot::default());
        snap_txs.push(tx);
        snapshots.push(rx);
    }
    let (csv_tx, csv_task) = match &settings.states_csv {
        Some(p) => {
            let (tx, rx) = mpsc::unbounded_channel();
            let task = spawn_csv(p, rx, records.clone())?;
            (Some(tx), Some(task))
        }
        None => (records.clone(), None),
    };
    let ctx = BoatContext {
        bridge_sysid: settings.bridge_sysid,
        origin: settings.origin,
        telemetry_rate_hz: settings.telemetry_rate_hz,
        position_timeout: Duration::from_secs_f64(settings.position_timeout_s),
        loop_delay_s: settings.loop_delay_s,
        leader: Arc::new(settings.leader.clone()),
        start_delay_s: settings.start_delay_s,
        // Shared, not copied per boat: 40 KB a boat at 1000 boats.
        snapshots: snapshots.clone().into(),
        mus: settings.boats.iter().map(|b| b.mu).collect(),
        lockstep: settings.lockstep,
        published: Arc::new(tokio::sync::Notify::new()),
        set_params: settings.set_params.clone(),
        safety: settings.safety,
    };
    let mut boat_cmd_txs = Vec::new();
    let mut boat_tasks = Vec::new();
    let mut remote_snap_txs = Vec::new();
    for ((b, snap_tx), frx) in settings.boats.iter().zip(snap_txs).zip(boat_frame_rxs) {
        let (ctx_tx, crx) = mpsc::channel(64);
        if local_boat.is_some_and(|k| k != b.index) {
            // Another instance's boat: its snapshot is written by the peer task.
            remote_snap_txs.push(Some(snap_tx));
            continue;
        }
        remote_snap_txs.push(None);
        boat_cmd_txs.push(ctx_tx);
        boat_tasks.push(AbortOnDrop(tokio::spawn(run_boat(
            b.clone(),
            ctx.clone(),
            (
                boat_link[b.index],
                direct[boat_link[b.index]].clone(),
                own_rx[boat_link[b.index]].take(),
            ),
            frx,
            crx,
            out_tx.clone(),
            snap_tx,
            csv_tx.clone(),
        ))));
    }
    drop(csv_tx);
    let (peer_task, peer_start) = match &settings.distributed {
        Some(d) => {
            let (start_tx, start_rx) = mpsc::channel(8);
            let io = super::peer::PeerIo {
                local: snapshots[d.boat].clone(),
                local_cmd: boat_cmd_txs[0].clone(),
                remote: remote_snap_txs,
                start_req: start_rx,
            };
            let sysids = settings.boats.iter().map(|b| b.sysid).collect();
            let hears = settings.boats[d.boat]
                .links
                .neighbours
                .iter()
                .map(|(j, _)| *j);
            let task = super::peer::spawn(d.clone(), sysids, hears.collect(), io)
                .await
                .map_err(|source| BridgeError::Bind {
                    endpoint: format!("udpout:{} ([distributed] link)", d.link),
                    source,
                })?;
            (Some(AbortOnDrop(task)), Some(start_tx))
        }
        None => (None, None),
    };

    let (bridge_cmd_tx, mut bridge_cmd_rx) = mpsc::channel::<Frame>(256);
    let boat_keys: Vec<(LinkId, u8)> = settings
        .boats
        .iter()
        .map(|b| (boat_link[b.index], b.sysid))
        .collect();
    let mut router = Router {
        table: RouteTable::new(roles, &boat_keys, settings.bridge_sysid),
        links: link_txs,
        boats: boat_frame_txs,
        bridge_cmds: bridge_cmd_tx,
        tlog,
        bridge_sysid: settings.bridge_sysid,
        seq,
        signer: settings.signing_key.clone().map(Signer::new),
        gcs_decimate: HashMap::new(),
    };
    let router_task = tokio::spawn(async move {
        let mut flush = tokio::time::interval(Duration::from_secs(1));
        loop {
            tokio::select! {
                biased;
                o = out_rx.recv() => match o {
                    Some(o) => router.outgoing(&o),
                    None => break,
                },
                r = rx_rx.recv() => match r {
                    Some(r) => router.received(r),
                    None => break,
                },
                _ = flush.tick() => {
                    if let Some(t) = &mut router.tlog { let _ = t.flush(); }
                }
            }
        }
        if let Some(t) = &mut router.tlog {
            let _ = t.flush();
        }
        // Give the link tasks a moment to put the last frames on the wire.
        tokio::time::sleep(Duration::from_millis(50)).await;
        drop(router);
    });

    let (stop_tx, mut stop_rx) = oneshot::channel::<()>();
    let gcs_addrs = local_addrs[n_boat_links..].to_vec();
    let snaps = snapshots.clone();
    let coord = Coordinator {
        s: settings,
        out: out_tx,
        cmds: boat_cmd_txs,
        snaps: snapshots.clone(),
        engaged: false,
        started: false,
        stop_held: false,
        peer_start,
        signing: signing.clone(),
        sig_reported: 0,
    };
    let done = tokio::spawn(async move {
        let mut coord = coord;
        let result = coord.run(&mut stop_rx, &mut bridge_cmd_rx).await;
        coord.shutdown().await;
        drop(coord);
        drop(boat_tasks);
        drop(peer_task);
        let _ = router_task.await;
        drop(link_tasks);
        if let Some(t) = csv_task {
            let _ = t.await;
        }
        result
    });
    Ok(RunningBridge {
        snapshots: snaps,
        local_addrs,
        gcs_addrs,
        signing,
        stop: Some(stop_tx),
        done,
        latency,
    })
}

/// Aborts its task when dropped (STYLE: tasks die with their handle).
#[derive(Debug)]
struct AbortOnDrop<T>(tokio::task::JoinHandle<T>);

impl<T> Drop for AbortOnDrop<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

fn spawn_csv(
    path: &Path,
    mut rx: mpsc::UnboundedReceiver<StateRecord>,
    tee: Option<mpsc::UnboundedSender<StateRecord>>,
) -> Result<tokio::task::JoinHandle<()>, BridgeError> {
    let mut w = csv::Writer::from_path(path)
        .map_err(|e| BridgeError::Log(format!("{}: {e}", path.display())))?;
    let header = [
        "boat",
        "t_s",
        "time_boot_ms",
        "x_m",
        "y_m",
        "psi_rad",
        "x_d_m",
        "y_d_m",
        "psi_d_rad",
        "tau_u_n",
        "tau_v_n",
        "tau_r_nm",
        "tau_c_u_n",
        "tau_c_v_n",
        "tau_c_r_nm",
        "z1_x_m",
        "z1_y_m",
        "z1_psi_rad",
        "blf_ratio",
        "u_hat_mps",
        "v_hat_mps",
        "r_hat_radps",
        "f_hat_u_n",
        "f_hat_v_n",
        "f_hat_r_nm",
    ];
    w.write_record(header)
        .map_err(|e| BridgeError::Log(format!("{}: {e}", path.display())))?;
    Ok(tokio::task::spawn_blocking(move || {
        while let Some(r) = rx.blocking_recv() {
            let o = &r.out;
            let mut row = vec![
                (r.boat + 1).to_string(),
                format!("{:.4}", r.t_s),
                r.time_boot_ms.to_string(),
            ];
            for v in [&r.eta, &r.eta_d, &o.tau, &o.tau_cmd, &o.z1] {
                row.extend(v.iter().map(|x| format!("{x:.6}")));
            }
            row.push(format!("{:.6}", o.blf_ratio));
            for v in [&o.nu_hat, &o.f_hat] {
                row.extend(v.iter().map(|x| format!("{x:.6}")));
            }
            if w.write_record(&row).is_err() {
                break;
            }
            if let Some(t) = &tee {
                let _ = t.send(r);
            }
        }
        let _ = w.flush();
    }))
}

struct Coordinator {
    s: RunSettings,
    out: mpsc::Sender<Outgoing>,
    cmds: Vec<mpsc::Sender<BoatCmd>>,
    snaps: Vec<watch::Receiver<BoatSnapshot>>,
    engaged: bool,
    started: bool,
    stop_held: bool,
    /// Distributed mode: the start goes to the peer task, which agrees on a common start time
    /// with the other instances and starts this boat then.
    peer_start: Option<mpsc::Sender<super::peer::PeerReq>>,
    /// The signing check's state, for its counters.
    signing: Option<Arc<std::sync::Mutex<SigningState>>>,
    /// Rejections already reported in a STATUSTEXT.
    sig_reported: u64,
}

impl Coordinator {
    async fn send(&self, dest: Dest, msg: Msg) {
        let _ = self.out.send(Outgoing { dest, msg }).await;
    }

    async fn statustext(&self, severity: MavSeverity, text: &str) {
        info!("{text}");
        self.send(
            Dest::Gcs,
            Msg::STATUSTEXT(STATUSTEXT_DATA {
                severity,
                text: char_array(text),
            }),
        )
        .await;
    }

    async fn heartbeat(&self) {
        let active = self.engaged;
        self.send(
            Dest::All,
            Msg::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode: 0,
                mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
                autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
                base_mode: MavModeFlag::empty(),
                system_status: if active {
                    MavState::MAV_STATE_ACTIVE
                } else {
                    MavState::MAV_STATE_STANDBY
                },
                mavlink_version: 3,
            }),
        )
        .await;
    }

    async fn engage(&mut self) {
        self.engaged = true;
        self.stop_held = false;
        if let Some(p) = &self.peer_start {
            let _ = p.try_send(super::peer::PeerReq::Engage); // every instance's boat
        }
        self.statustext(
            MavSeverity::MAV_SEVERITY_NOTICE,
            "flotilla: engaging every boat",
        )
        .await;
        for c in &self.cmds {
            let _ = c.send(BoatCmd::Engage).await;
        }
    }

    async fn hold_all(&mut self, why: &str) {
        self.engaged = false;
        for c in &self.cmds {
            let _ = c.send(BoatCmd::Hold(why.to_owned())).await;
        }
    }

    async fn named_values(&self) {
        // Nobody to read them (five per boat and tick: 25,000 a second at 1000 boats and 5 Hz).
        if self.s.gcs.is_empty() && self.s.tlog.is_none() {
            return;
        }
        for (i, s) in self.snaps.iter().enumerate() {
            let (steps, t_ms, values) = {
                let s = s.borrow();
                let values = [
                    ("blf", s.blf_ratio),
                    ("err", s.tracking_error_m),
                    ("fu", s.tau[0]),
                    ("fv", s.tau[1]),
                    ("fr", s.tau[2]),
                ];
                (s.steps, s.time_boot_ms, values)
            };
            if steps == 0 {
                continue;
            }
            for (name, v) in values {
                self.send(
                    Dest::Gcs,
                    Msg::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                        time_boot_ms: t_ms,
                        value: v as f32,
                        name: char_array(&format!("b{}_{name}", i + 1)),
                    }),
                )
                .await;
            }
        }
    }

    /// With a key: the signing counters as NAMED_VALUE_FLOAT (`sig_rej` the total, `sig_uns`
    /// unsigned, `sig_bad` bad signature, `sig_rpl` replay, `sig_old` stale or table full),
    /// and a STATUSTEXT warning when the total has grown since the last one.
    async fn signing_report(&mut self) {
        let Some(s) = &self.signing else {
            return;
        };
        let r = s
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .rejections();
        for (name, v) in [
            ("sig_rej", r.total()),
            ("sig_uns", r.unsigned),
            ("sig_bad", r.bad_signature),
            ("sig_rpl", r.replay),
            ("sig_old", r.stale + r.too_many_streams),
        ] {
            self.send(
                Dest::Gcs,
                Msg::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA {
                    time_boot_ms: 0,
                    value: v as f32,
                    name: char_array(name),
                }),
            )
            .await;
        }
        if r.total() > self.sig_reported {
            self.sig_reported = r.total();
            let text = format!("flotilla: signing dropped {}", r.total());
            warn!("signing: dropped {r}");
            self.send(
                Dest::Gcs,
                Msg::STATUSTEXT(STATUSTEXT_DATA {
                    severity: MavSeverity::MAV_SEVERITY_WARNING,
                    text: char_array(&text),
                }),
            )
            .await;
        }
    }

    /// A command addressed to the bridge: ARM_DISARM 1 engages every boat and starts the
    /// leader, 0 holds every boat; MISSION_START starts the leader.
    async fn bridge_command(&mut self, f: &Frame) {
        let Some(Msg::COMMAND_LONG(c)) = &f.msg else {
            return;
        };
        let result = match c.command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM if c.param1 >= 0.5 => {
                self.engage().await;
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if let Some(p) = &self.peer_start {
                    let _ = p.try_send(super::peer::PeerReq::Hold); // every instance's boat
                }
                self.hold_all("held by the ground station").await;
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_MISSION_START => {
                self.start().await;
                MavResult::MAV_RESULT_ACCEPTED
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        };
        self.send(
            Dest::Gcs,
            Msg::COMMAND_ACK(COMMAND_ACK_DATA {
                command: c.command,
                result,
            }),
        )
        .await;
    }

    async fn start(&mut self) {
        if !self.started {
            self.started = true;
            if let Some(p) = &self.peer_start {
                let _ = p.try_send(super::peer::PeerReq::Start);
                self.statustext(
                    MavSeverity::MAV_SEVERITY_NOTICE,
                    "flotilla: start sent to every instance",
                )
                .await;
                return;
            }
            self.statustext(MavSeverity::MAV_SEVERITY_NOTICE, "flotilla: leader started")
                .await;
            for c in &self.cmds {
                let _ = c.send(BoatCmd::Start).await;
            }
        }
    }

    async fn run(
        &mut self,
        stop: &mut oneshot::Receiver<()>,
        bridge_cmds: &mut mpsc::Receiver<Frame>,
    ) -> Result<(), BridgeError> {
        let mut hb = tokio::time::interval(Duration::from_secs(1));
        let nv_period = Duration::from_secs_f64(1.0 / self.s.named_value_rate_hz.max(0.1));
        let mut nv = tokio::time::interval(nv_period);
        let mut poll = tokio::time::interval(Duration::from_millis(20));
        loop {
            tokio::select! {
                _ = &mut *stop => return Ok(()),
                _ = hb.tick() => self.heartbeat().await,
                _ = nv.tick() => {
                    self.named_values().await;
                    self.signing_report().await;
                }
                f = bridge_cmds.recv() => if let Some(f) = f { self.bridge_command(&f).await },
                _ = poll.tick() => {
                    // Read in place (no copy of a thousand snapshots 50 times a second); the
                    // borrows end before anything is awaited.
                    let every = |f: &dyn Fn(&BoatSnapshot) -> bool| self.snaps.iter().all(|s| f(&s.borrow()));
                    let all_ready = every(&|s| matches!(s.phase, Phase::Ready | Phase::Engaged));
                    let all_driving = every(&|s| s.driving_ready);
                    let held = self.snaps.iter().position(|s| matches!(s.borrow().phase, Phase::Held(HoldReason::Stale | HoldReason::Controller(_) | HoldReason::CannotRejoin(_) | HoldReason::BadTelemetry(_))));
                    // Distributed mode: this instance's boat only (another may be gone).
                    let local = self.s.distributed.as_ref().map(|d| d.boat);
                    let limit_reached = self.s.stop_after_s.is_some_and(|limit| {
                        self.snaps.iter().enumerate()
                            .filter(|(i, _)| local.is_none_or(|k| k == *i))
                            .all(|(_, s)| s.borrow().leader_t_s.is_some_and(|t| t >= limit))
                    });
                    if self.s.arm && !self.engaged && !self.stop_held && all_ready {
                        self.engage().await;
                    }
                    if self.engaged && !self.started && all_driving {
                        self.start().await;
                    }
                    if let Some(h) = held {
                        if self.s.on_boat_lost == OnBoatLost::Stop && !self.stop_held {
                            self.stop_held = true;
                            self.hold_all(&format!("boat {} failsafe: every boat stops", h + 1)).await;
                        }
                    }
                    if limit_reached {
                        return Ok(());
                    }
                }
            }
        }
    }

    async fn shutdown(&mut self) {
        let mut waits = Vec::new();
        for c in &self.cmds {
            let (tx, rx) = oneshot::channel();
            if c.send(BoatCmd::Shutdown(tx)).await.is_ok() {
                waits.push(rx);
            }
        }
        for w in waits {
            let _ = tokio::time::timeout(Duration::from_secs(1), w).await;
        }
        self.statustext(
            MavSeverity::MAV_SEVERITY_NOTICE,
            "flotilla: stopped, every boat held",
        )
        .await;
    }
}
