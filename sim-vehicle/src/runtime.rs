//! The thin async layer: one UDP socket and one task per boat, the clock, and the peers.
//!
//! Each boat's task owns its [`BoatVehicle`] and its socket. Every datagram's sender becomes a
//! peer, kept while it was heard within the peer timeout; every outgoing frame goes to every
//! live peer and to every fixed `--out` address (rust-mavlink's `udpin` would answer only the
//! last sender). Time: vehicle time is wall time since start times `speedup`; in lockstep it
//! advances by one quantum per setpoint from SYSID_MYGCS, and HEARTBEAT goes out on wall time.

use std::collections::HashMap;
use std::io::Write;
use std::net::SocketAddr;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use thiserror::Error;
use tokio::net::UdpSocket;
use tokio::sync::watch;
use tracing::{debug, info, info_span, warn, Instrument};

use crate::config::{BoatInit, SimConfig};
use crate::link::{BoatLink, Event};
use crate::physics::VesselParams;
use crate::signing::{Signing, SigningKey};
use crate::vehicle::{BoatSetup, BoatVehicle, Home};

/// How the simulator runs.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Scenario.
    pub config: SimConfig,
    /// Number of boats.
    pub boats: usize,
    /// Address of boat 1; boat k listens on port + k - 1 (port 0: every boat ephemeral).
    pub listen: SocketAddr,
    /// Vehicle seconds per wall second (ignored in lockstep).
    pub speedup: f64,
    /// Advance time only on the controller's setpoints.
    pub lockstep: bool,
    /// Vehicle time per setpoint in lockstep.
    pub lockstep_step: Duration,
    /// Fixed destinations every frame also goes to.
    pub outs: Vec<SocketAddr>,
    /// A peer not heard for this long (wall time) is forgotten.
    pub peer_timeout: Duration,
    /// Boat k of N boots (starts its clock, heartbeat and streams) `boot_spread * (k - 1) / N`
    /// after the process starts, as boats of a fleet boot at unrelated moments; zero: all at
    /// once, which lines every boat's telemetry up within a millisecond (docs/performance.md,
    /// "At scale").
    pub boot_spread: Duration,
}

/// Startup failures.
#[derive(Debug, Error)]
pub enum RunError {
    /// A boat's socket cannot be bound.
    #[error("boat {boat} (sysid {sysid}): cannot bind {addr}: {source}")]
    Bind {
        /// Boat number (1-based).
        boat: usize,
        /// System id.
        sysid: u8,
        /// Address.
        addr: SocketAddr,
        /// Cause.
        source: std::io::Error,
    },
    /// Port overflow for boat k.
    #[error("boat {boat}: port {base} + {offset} is past 65535")]
    Port {
        /// Boat number.
        boat: usize,
        /// Base port.
        base: u16,
        /// Offset.
        offset: usize,
    },
}

/// Wall-clock period of the loop in lockstep (time moves with setpoints there).
const TICK: Duration = Duration::from_millis(2);
/// On time, a boat sleeps until its next telemetry falls due, at most this long (so timeouts
/// found by the physics catch-up go out within it). Polling every 2 ms instead cost 1000 boats
/// more than a core in timer wake-ups alone (docs/performance.md, "At scale").
const MAX_IDLE: Duration = Duration::from_millis(20);

/// Bind every boat, print one line per boat (`boat K sysid S udp ADDR`) on stdout, run until
/// `shutdown` turns true. With `signing_key` every boat requires signed traffic and signs its
/// own (`crate::signing`).
///
/// # Errors
/// [`RunError`] if a socket cannot be bound; nothing runs then.
pub async fn run(
    opts: RunOptions,
    signing_key: Option<SigningKey>,
    shutdown: watch::Receiver<bool>,
) -> Result<(), RunError> {
    let mut bound = Bound::bind(opts).await?;
    if let Some(key) = signing_key {
        bound = bound.with_signing_key(key);
    }
    {
        let mut out = std::io::stdout().lock();
        for (i, (b, addr)) in bound.boats.iter().zip(bound.addrs()).enumerate() {
            // One machine-readable line per boat: tests and the bridge's demo read these.
            let _ = writeln!(out, "boat {} sysid {} udp {}", i + 1, b.sysid, addr);
        }
        let _ = out.flush();
    }
    bound.serve(shutdown).await;
    Ok(())
}

/// Every boat's socket, bound and not yet served.
#[derive(Debug)]
pub struct Bound {
    opts: RunOptions,
    boats: Vec<BoatInit>,
    sockets: Vec<UdpSocket>,
    signing_key: Option<SigningKey>,
}

impl Bound {
    /// Bind boat k on the listen port + k - 1 (or an ephemeral port when it is 0).
    ///
    /// # Errors
    /// [`RunError`] naming the boat whose socket cannot be bound.
    pub async fn bind(opts: RunOptions) -> Result<Self, RunError> {
        let boats = opts.config.boats_for(opts.boats);
        let mut sockets = Vec::with_capacity(boats.len());
        for (i, b) in boats.iter().enumerate() {
            let mut addr = opts.listen;
            if opts.listen.port() != 0 {
                let port = usize::from(opts.listen.port()) + i;
                let port = u16::try_from(port).map_err(|_| RunError::Port {
                    boat: i + 1,
                    base: opts.listen.port(),
                    offset: i,
                })?;
                addr.set_port(port);
            }
            let sock = UdpSocket::bind(addr)
                .await
                .map_err(|source| RunError::Bind {
                    boat: i + 1,
                    sysid: b.sysid,
                    addr,
                    source,
                })?;
            sockets.push(sock);
        }
        Ok(Self {
            opts,
            boats,
            sockets,
            signing_key: None,
        })
    }

    /// Every boat starts with `key` set: unsigned traffic is rejected, replies are signed.
    pub fn with_signing_key(mut self, key: SigningKey) -> Self {
        self.signing_key = Some(key);
        self
    }

    /// Local address of every boat, in order.
    pub fn addrs(&self) -> Vec<SocketAddr> {
        self.sockets
            .iter()
            .map(|s| s.local_addr().unwrap_or(self.opts.listen))
            .collect()
    }

    /// System ids, in order.
    pub fn sysids(&self) -> Vec<u8> {
        self.boats.iter().map(|b| b.sysid).collect()
    }

    /// Run every boat until `shutdown` turns true.
    pub async fn serve(self, mut shutdown: watch::Receiver<bool>) {
        let opts = self.opts;
        let boot_unix_us = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map(|d| d.as_micros() as u64)
            .unwrap_or(0);
        let mut tasks = Vec::new();
        let n = self.boats.len().max(1) as u32;
        for (i, (b, sock)) in self.boats.into_iter().zip(self.sockets).enumerate() {
            let setup = setup_for(&opts, &b, boot_unix_us);
            let span = info_span!("boat", boat = i + 1, sysid = b.sysid);
            let link = BoatLink::new(
                BoatVehicle::new(setup),
                Signing::new(self.signing_key.clone()),
                opts.lockstep.then_some(opts.lockstep_step),
            );
            let mut task = BoatTask::new(sock, link, &opts, shutdown.clone());
            task.boot_delay = opts.boot_spread * i as u32 / n;
            tasks.push(tokio::spawn(task.run().instrument(span)));
        }
        info!(
            boats = tasks.len(),
            speedup = opts.speedup,
            lockstep = opts.lockstep,
            signing = self.signing_key.is_some(),
            "running"
        );
        let _ = shutdown.wait_for(|s| *s).await;
        for t in tasks {
            let _ = t.await;
        }
        info!("stopped");
    }
}

fn setup_for(opts: &RunOptions, b: &BoatInit, boot_unix_us: u64) -> BoatSetup {
    let c = &opts.config;
    BoatSetup {
        sysid: b.sysid,
        gcs_sysid: c.gcs_sysid,
        home: Home {
            lat_deg: c.home_lat_deg,
            lon_deg: c.home_lon_deg,
            alt_m: c.home_alt_m,
        },
        vessel: VesselParams {
            tau_max: b.tau_max.unwrap_or(c.vessel.tau_max),
            ..c.vessel
        },
        initial: b.initial,
        gps_delay: Duration::from_secs_f64(c.gps_delay_s),
        boot_unix_us,
        external_heartbeat: opts.lockstep,
    }
}

struct BoatTask {
    sock: UdpSocket,
    link: BoatLink,
    peers: HashMap<SocketAddr, Instant>,
    outs: Vec<SocketAddr>,
    peer_timeout: Duration,
    speedup: f64,
    lockstep: bool,
    start: Instant,
    /// Wall time before this boat boots ([`RunOptions::boot_spread`]).
    boot_delay: Duration,
    shutdown: watch::Receiver<bool>,
}

/// Unix time (us) for signatures; 0 if the clock is before 1970.
fn unix_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

impl BoatTask {
    fn new(
        sock: UdpSocket,
        link: BoatLink,
        opts: &RunOptions,
        shutdown: watch::Receiver<bool>,
    ) -> Self {
        Self {
            sock,
            link,
            peers: HashMap::new(),
            outs: opts.outs.clone(),
            peer_timeout: opts.peer_timeout,
            speedup: opts.speedup,
            lockstep: opts.lockstep,
            start: Instant::now(),
            boot_delay: Duration::ZERO,
            shutdown,
        }
    }

    /// Wall time since start times the speedup (the link ignores it in lockstep).
    fn clock(&self) -> Duration {
        self.start.elapsed().mul_f64(self.speedup)
    }

    /// When to tick next: the next telemetry due (on time), or one [`TICK`] (lockstep).
    fn next_wake(&self) -> Instant {
        let now = Instant::now();
        if self.lockstep {
            return now + TICK;
        }
        let idle = now + MAX_IDLE;
        match self.link.next_due() {
            Some(due) => (self.start + due.div_f64(self.speedup)).clamp(now, idle),
            None => idle,
        }
    }

    async fn run(mut self) {
        if !self.boot_delay.is_zero() {
            // Still booting: the socket is bound, nothing answers yet.
            let mut shutdown = self.shutdown.clone();
            tokio::select! {
                () = tokio::time::sleep(self.boot_delay) => {}
                _ = shutdown.wait_for(|s| *s) => return,
            }
            self.start = Instant::now();
        }
        let mut buf = vec![0u8; 65_536];
        let tick = tokio::time::sleep(Duration::ZERO);
        tokio::pin!(tick);
        let mut heartbeat = tokio::time::interval(Duration::from_secs(1));
        heartbeat.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        let lockstep = self.lockstep;
        // One shutdown future for the whole loop, not a new one per wake-up.
        let mut shutdown = self.shutdown.clone();
        let stop = shutdown.changed();
        tokio::pin!(stop);
        loop {
            tokio::select! {
                _ = &mut stop => break,
                () = &mut tick => {
                    let out = self.link.tick(self.clock(), unix_us());
                    self.send_all(out).await;
                    tick.as_mut().reset(self.next_wake().into());
                }
                _ = heartbeat.tick(), if lockstep => {
                    let out = self.link.heartbeat(unix_us());
                    self.send_all(out).await;
                }
                r = self.sock.recv_from(&mut buf) => match r {
                    Ok((n, from)) => {
                        self.peers.insert(from, Instant::now());
                        let handled = self.link.datagram(&buf[..n], self.clock(), unix_us());
                        log_events(&handled.events, from);
                        self.send_all(handled.send).await;
                        // A new stream rate or a queued message may be due sooner.
                        let wake = self.next_wake();
                        if wake < tick.deadline().into_std() {
                            tick.as_mut().reset(wake.into());
                        }
                    }
                    // ICMP port unreachable from a vanished peer shows up here on Linux:
                    // transient, the peer times out.
                    Err(e) => debug!(error = %e, "recv error"),
                },
            }
        }
        let c = self.link.counters();
        let mut dropped: Vec<String> = c
            .dropped
            .iter()
            .map(|(k, v)| format!("{k:?}={v}"))
            .collect();
        dropped.sort();
        info!(
            dropped = %dropped.join(","),
            ignored = ?self.link.vehicle().ignored(),
            signing = self.link.signing().enabled(),
            signed_accepted = c.signed_accepted,
            signing_rejected = %c.rejected,
            "boat stopped"
        );
    }

    async fn send_all(&mut self, out: Vec<Vec<u8>>) {
        if out.is_empty() {
            return;
        }
        let now = Instant::now();
        let timeout = self.peer_timeout;
        self.peers
            .retain(|_, seen| now.duration_since(*seen) < timeout);
        let dests: Vec<SocketAddr> = self.peers.keys().chain(&self.outs).copied().collect();
        for bytes in &out {
            for d in &dests {
                if let Err(e) = self.sock.send_to(bytes, d).await {
                    // Transient on UDP (buffer full, peer gone): the next frame tries again.
                    warn!(error = %e, to = %d, "send failed");
                }
            }
        }
    }
}

/// Log what a datagram did: drops and rejections at debug (one line each, with the running
/// count), the first rejection of each reason and every SETUP_SIGNING at info. No key bytes.
fn log_events(events: &[Event], from: SocketAddr) {
    for e in events {
        match e {
            Event::Dropped(reason) => debug!(?reason, %from, "dropped bytes"),
            Event::Rejected {
                reason,
                sysid,
                compid,
                msgid,
                count,
            } => {
                if *count == 1 {
                    info!(?reason, %from, sysid, compid, msgid, "signing: first frame rejected for this reason");
                }
                debug!(?reason, %from, sysid, compid, msgid, count, "signing: frame rejected");
            }
            Event::SigningSetup {
                sysid,
                compid,
                enabled,
            } => info!(%from, sysid, compid, enabled, "SETUP_SIGNING applied"),
            Event::SigningSetupRefused { sysid } => {
                warn!(%from, sysid, "SETUP_SIGNING refused: armed")
            }
            Event::Ignored(ig) => debug!(ignored = ?ig, "message ignored"),
        }
    }
}
