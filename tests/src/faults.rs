//! A fault-injecting UDP relay for one bridge-to-boat link, the link faults of issue 5: loss,
//! fixed delay, uniform jitter, duplication, reordering and cuts, each per direction, drawn from
//! a seeded RNG so that a run's faults can be replayed. A tamper hook rewrites or drops the
//! boat's frames (bad-telemetry tests).
//!
//! Layout: the bridge sends to [`FaultRelay::addr`] (the front socket); the relay forwards from
//! its back socket to the boat and sends the boat's datagrams back to the last address the
//! bridge sent from. A datagram passes, in order: the tamper hook (boat to bridge only), the
//! cut, loss, reordering (held back until the next datagram of that direction has been queued,
//! or for at most [`REORDER_MAX_HOLD`]), the delay `delay + U(-jitter, +jitter)` (at least 0;
//! with a jitter larger than the gap between datagrams, jitter reorders too, as netem does), and
//! duplication (a second copy right behind it). A cut also drops what is still in flight.
//! Three threads (two receivers, one sender that owns the delay queue); all stop on drop.

use std::cmp::Reverse;
use std::collections::BinaryHeap;
use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

use mavlink::{MAVLinkMessageRaw, MAVLinkV1MessageRaw, MAVLinkV2MessageRaw, MavHeader, Message};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::MavMessage;

/// The longest a datagram picked for reordering waits for the next one before it goes alone.
pub const REORDER_MAX_HOLD: Duration = Duration::from_millis(200);

/// How long the receiving threads block before they look at the stop flag.
const POLL: Duration = Duration::from_millis(20);

/// The faults of one direction. `Default` is a perfect link.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Faults {
    /// Probability that a datagram is dropped (0..=1).
    pub loss: f64,
    /// Fixed one-way delay.
    pub delay: Duration,
    /// Half-width of the uniform jitter added to `delay` (the sum is clamped at 0).
    pub jitter: Duration,
    /// Probability that a datagram is sent twice (the copy right behind the original).
    pub duplicate: f64,
    /// Probability that a datagram is held back and sent after the next one.
    pub reorder: f64,
}

/// Counters of one direction, in datagrams.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct DirStats {
    /// Received by the relay.
    pub received: u64,
    /// Sent on (copies included).
    pub sent: u64,
    /// Dropped: loss, cut (also in flight), tamper hook, or nowhere to send.
    pub dropped: u64,
    /// Extra copies sent.
    pub duplicated: u64,
    /// Sent after a datagram that arrived later.
    pub reordered: u64,
    /// Frames changed or dropped by the tamper hook.
    pub tampered: u64,
}

/// Both directions' counters.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RelayStats {
    /// Bridge to boat.
    pub to_boat: DirStats,
    /// Boat to bridge.
    pub from_boat: DirStats,
}

/// The tamper hook's type: see [`FaultRelay::tamper_from_boat`].
pub type Tamper = Box<dyn FnMut(&mut MavMessage) -> bool + Send>;

const TO_BOAT: usize = 0;
const FROM_BOAT: usize = 1;

struct Queued {
    due: Instant,
    seq: u64,
    dir: usize,
    bytes: Vec<u8>,
    /// Counted as reordered when sent.
    reordered: bool,
}

impl PartialEq for Queued {
    fn eq(&self, o: &Self) -> bool {
        (self.due, self.seq) == (o.due, o.seq)
    }
}
impl Eq for Queued {}
impl PartialOrd for Queued {
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        Some(self.cmp(o))
    }
}
impl Ord for Queued {
    fn cmp(&self, o: &Self) -> std::cmp::Ordering {
        (self.due, self.seq).cmp(&(o.due, o.seq))
    }
}

struct Inner {
    faults: [Faults; 2],
    rng: ChaCha8Rng,
    queue: BinaryHeap<Reverse<Queued>>,
    seq: u64,
    /// Per direction: a datagram held back for reordering, with when it arrived.
    held: [Option<(Instant, Vec<u8>)>; 2],
    /// Per direction: dropped until this instant.
    cut_until: [Option<Instant>; 2],
    stats: [DirStats; 2],
    client: Option<SocketAddr>,
    boat: SocketAddr,
    tamper: Option<Tamper>,
}

impl Inner {
    fn is_cut(&self, dir: usize, now: Instant) -> bool {
        self.cut_until[dir].is_some_and(|t| now < t)
    }

    fn push(&mut self, due: Instant, dir: usize, bytes: Vec<u8>, reordered: bool) {
        self.seq += 1;
        self.queue.push(Reverse(Queued {
            due,
            seq: self.seq,
            dir,
            bytes,
            reordered,
        }));
    }

    /// One datagram arrived: apply the faults of `dir` and queue what is left.
    fn arrive(&mut self, dir: usize, bytes: Vec<u8>, now: Instant) {
        self.stats[dir].received += 1;
        let bytes = if dir == FROM_BOAT && self.tamper.is_some() {
            match self.tampered(&bytes) {
                Some(b) => b,
                None => {
                    self.stats[dir].dropped += 1;
                    return;
                }
            }
        } else {
            bytes
        };
        let f = self.faults[dir];
        if self.is_cut(dir, now) || self.rng.random::<f64>() < f.loss {
            self.stats[dir].dropped += 1;
            return;
        }
        if self.held[dir].is_none() && f.reorder > 0.0 && self.rng.random::<f64>() < f.reorder {
            self.held[dir] = Some((now, bytes));
            return;
        }
        let jitter_s = f.jitter.as_secs_f64();
        let delay_s = if jitter_s > 0.0 {
            f.delay.as_secs_f64() + self.rng.random_range(-jitter_s..=jitter_s)
        } else {
            f.delay.as_secs_f64()
        };
        let due = now + Duration::from_secs_f64(delay_s.max(0.0));
        let dup = f.duplicate > 0.0 && self.rng.random::<f64>() < f.duplicate;
        if dup {
            self.stats[dir].duplicated += 1;
            self.push(due, dir, bytes.clone(), false);
        }
        self.push(due, dir, bytes, false);
        if let Some((_, held)) = self.held[dir].take() {
            self.push(due, dir, held, true);
        }
    }

    /// The tamper hook over every frame of a datagram from the boat; `None` if nothing is left.
    fn tampered(&mut self, bytes: &[u8]) -> Option<Vec<u8>> {
        let hook = self.tamper.as_mut()?;
        let mut out = Vec::with_capacity(bytes.len());
        let mut reader = mavlink::MavlinkReader::new(bytes);
        let mut any = false;
        let mut changed = 0;
        while let Ok(raw) = reader.read_any_raw_message::<MavMessage>() {
            any = true;
            let raw_bytes = match &raw {
                MAVLinkMessageRaw::V1(m) => m.raw_bytes().to_vec(),
                MAVLinkMessageRaw::V2(m) => m.raw_bytes().to_vec(),
            };
            let Ok(mut msg) = MavMessage::parse(raw.version(), raw.message_id(), raw.payload())
            else {
                out.extend_from_slice(&raw_bytes);
                continue;
            };
            let before = msg.clone();
            if !hook(&mut msg) {
                changed += 1;
                continue;
            }
            if msg == before {
                out.extend_from_slice(&raw_bytes);
                continue;
            }
            changed += 1;
            let (compid, seq) = match &raw {
                MAVLinkMessageRaw::V1(m) => (m.component_id(), m.sequence()),
                MAVLinkMessageRaw::V2(m) => (m.component_id(), m.sequence()),
            };
            let header = MavHeader {
                system_id: raw.system_id(),
                component_id: compid,
                sequence: seq,
            };
            match raw {
                MAVLinkMessageRaw::V1(_) => {
                    let mut r = MAVLinkV1MessageRaw::new();
                    r.serialize_message(header, &msg);
                    out.extend_from_slice(r.raw_bytes());
                }
                MAVLinkMessageRaw::V2(_) => {
                    let mut r = MAVLinkV2MessageRaw::new();
                    r.serialize_message(header, &msg);
                    out.extend_from_slice(r.raw_bytes());
                }
            }
        }
        if !any {
            // Not MAVLink: the hook has nothing to judge, pass it on as it is.
            return Some(bytes.to_vec());
        }
        self.stats[FROM_BOAT].tampered += changed;
        (!out.is_empty()).then_some(out)
    }
}

struct Shared {
    inner: Mutex<Inner>,
    wake: Condvar,
    stop: AtomicBool,
}

impl Shared {
    fn lock(&self) -> MutexGuard<'_, Inner> {
        // A panicking hook poisons the lock; the counters are still meaningful.
        self.inner
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

/// A fault-injecting relay between a bridge and one boat, on 127.0.0.1. Stops when dropped.
pub struct FaultRelay {
    /// Where the bridge should send (the relay's front address).
    pub addr: SocketAddr,
    shared: Arc<Shared>,
}

impl std::fmt::Debug for FaultRelay {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FaultRelay")
            .field("addr", &self.addr)
            .field("stats", &self.stats())
            .finish_non_exhaustive()
    }
}

impl FaultRelay {
    /// Relay to `boat` with these faults; `seed` fixes every random draw.
    ///
    /// # Panics
    /// If the loopback sockets cannot be bound or the threads started.
    #[must_use]
    pub fn new(boat: SocketAddr, to_boat: Faults, from_boat: Faults, seed: u64) -> Self {
        let front = UdpSocket::bind("127.0.0.1:0").expect("bind relay front");
        let back = UdpSocket::bind("127.0.0.1:0").expect("bind relay back");
        for s in [&front, &back] {
            s.set_read_timeout(Some(POLL)).expect("read timeout");
        }
        let addr = front.local_addr().expect("relay address");
        let shared = Arc::new(Shared {
            inner: Mutex::new(Inner {
                faults: [to_boat, from_boat],
                rng: ChaCha8Rng::seed_from_u64(seed),
                queue: BinaryHeap::new(),
                seq: 0,
                held: [None, None],
                cut_until: [None, None],
                stats: [DirStats::default(); 2],
                client: None,
                boat,
                tamper: None,
            }),
            wake: Condvar::new(),
            stop: AtomicBool::new(false),
        });
        let sockets = [
            back.try_clone().expect("clone socket"),
            front.try_clone().expect("clone socket"),
        ];
        for (dir, sock) in [(TO_BOAT, front), (FROM_BOAT, back)] {
            let sh = shared.clone();
            std::thread::Builder::new()
                .name(format!("relay-rx-{dir}"))
                .spawn(move || receive(&sh, &sock, dir))
                .expect("relay thread");
        }
        let sh = shared.clone();
        std::thread::Builder::new()
            .name("relay-tx".into())
            .spawn(move || send_loop(&sh, &sockets))
            .expect("relay thread");
        Self { addr, shared }
    }

    /// Change both directions' faults (from the next datagram on; queued ones keep their time).
    pub fn set_faults(&self, to_boat: Faults, from_boat: Faults) {
        self.shared.lock().faults = [to_boat, from_boat];
    }

    /// Drop everything, both ways, until [`FaultRelay::restore`].
    pub fn cut(&self) {
        self.cut_dirs(&[TO_BOAT, FROM_BOAT], None);
    }

    /// Drop only the boat's datagrams until [`FaultRelay::restore`]: the bridge stops hearing
    /// the boat while its commands (HOLD) still reach it.
    pub fn cut_from_boat(&self) {
        self.cut_dirs(&[FROM_BOAT], None);
    }

    /// Drop everything, both ways, for `d`.
    pub fn cut_for(&self, d: Duration) {
        self.cut_dirs(&[TO_BOAT, FROM_BOAT], Some(d));
    }

    /// Drop only the boat's datagrams for `d`.
    pub fn cut_from_boat_for(&self, d: Duration) {
        self.cut_dirs(&[FROM_BOAT], Some(d));
    }

    fn cut_dirs(&self, dirs: &[usize], d: Option<Duration>) {
        let now = Instant::now();
        // A century stands for "until restored".
        let until = now + d.unwrap_or(Duration::from_secs(100 * 365 * 86_400));
        let mut g = self.shared.lock();
        for &dir in dirs {
            g.cut_until[dir] = Some(until);
        }
    }

    /// End any cut.
    pub fn restore(&self) {
        self.shared.lock().cut_until = [None, None];
    }

    /// Forward to another boat address from now on (the simulator restarted on another port).
    pub fn set_boat(&self, boat: SocketAddr) {
        self.shared.lock().boat = boat;
    }

    /// Rewrite frames from the boat: the closure gets each decoded message (ardupilotmega
    /// dialect) and may change it (it is re-encoded with the same sysid/compid/seq, unsigned)
    /// or return false to drop it; None removes the hook. Frames that do not decode and
    /// datagrams that hold no frame pass unchanged.
    pub fn tamper_from_boat(&self, f: Option<Tamper>) {
        self.shared.lock().tamper = f;
    }

    /// The address the bridge last sent from (its socket for this boat), once it has sent.
    #[must_use]
    pub fn bridge_addr(&self) -> Option<SocketAddr> {
        self.shared.lock().client
    }

    /// The counters so far.
    #[must_use]
    pub fn stats(&self) -> RelayStats {
        let g = self.shared.lock();
        RelayStats {
            to_boat: g.stats[TO_BOAT],
            from_boat: g.stats[FROM_BOAT],
        }
    }
}

impl Drop for FaultRelay {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.shared.wake.notify_all();
    }
}

fn receive(sh: &Shared, sock: &UdpSocket, dir: usize) {
    let mut buf = vec![0u8; 65_536];
    while !sh.stop.load(Ordering::Relaxed) {
        let Ok((n, from)) = sock.recv_from(&mut buf) else {
            continue;
        };
        let now = Instant::now();
        let mut g = sh.lock();
        if dir == TO_BOAT {
            g.client = Some(from);
        }
        g.arrive(dir, buf[..n].to_vec(), now);
        drop(g);
        sh.wake.notify_all();
    }
}

/// Sends queued datagrams when due; `sockets[dir]` sends in direction `dir`.
fn send_loop(sh: &Shared, sockets: &[UdpSocket; 2]) {
    let mut g = sh.lock();
    while !sh.stop.load(Ordering::Relaxed) {
        let now = Instant::now();
        // A datagram held for reordering that no other followed goes alone.
        for dir in [TO_BOAT, FROM_BOAT] {
            if g.held[dir]
                .as_ref()
                .is_some_and(|(t, _)| now.duration_since(*t) >= REORDER_MAX_HOLD)
            {
                let (_, b) = g.held[dir].take().expect("held");
                g.push(now, dir, b, false);
            }
        }
        let next_due = g.queue.peek().map(|Reverse(q)| q.due);
        match next_due {
            Some(due) if due <= now => {
                let Reverse(q) = g.queue.pop().expect("peeked");
                let to = if q.dir == TO_BOAT {
                    Some(g.boat)
                } else {
                    g.client
                };
                let cut = g.is_cut(q.dir, now);
                match to {
                    Some(to) if !cut => {
                        let st = &mut g.stats[q.dir];
                        st.sent += 1;
                        st.reordered += u64::from(q.reordered);
                        // Sending outside the lock would reorder against the next one.
                        let _ = sockets[q.dir].send_to(&q.bytes, to);
                    }
                    _ => g.stats[q.dir].dropped += 1,
                }
            }
            _ => {
                let held_soon = g
                    .held
                    .iter()
                    .flatten()
                    .map(|(t, _)| *t + REORDER_MAX_HOLD)
                    .min();
                let wake = [next_due, held_soon]
                    .into_iter()
                    .flatten()
                    .min()
                    .map_or(POLL * 5, |t| t.saturating_duration_since(now));
                g = sh
                    .wake
                    .wait_timeout(g, wake.max(Duration::from_micros(50)))
                    .unwrap_or_else(std::sync::PoisonError::into_inner)
                    .0;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A boat stand-in that echoes nothing, and a bridge stand-in: send `n` numbered datagrams
    /// through the relay towards the boat and collect them there with their arrival times.
    fn pump(relay_faults: Faults, n: u32, seed: u64) -> (Vec<(u32, Instant)>, Instant, RelayStats) {
        let boat = UdpSocket::bind("127.0.0.1:0").unwrap();
        boat.set_read_timeout(Some(Duration::from_millis(300)))
            .unwrap();
        let relay = FaultRelay::new(
            boat.local_addr().unwrap(),
            relay_faults,
            Faults::default(),
            seed,
        );
        let bridge = UdpSocket::bind("127.0.0.1:0").unwrap();
        let start = Instant::now();
        let rx = std::thread::spawn(move || {
            let mut got = Vec::new();
            let mut buf = [0u8; 16];
            while let Ok((k, _)) = boat.recv_from(&mut buf) {
                got.push((
                    u32::from_le_bytes(buf[..4].try_into().unwrap()),
                    Instant::now(),
                ));
                assert_eq!(k, 4);
            }
            got
        });
        let mut sent_at = Vec::new();
        for k in 0..n {
            bridge.send_to(&k.to_le_bytes(), relay.addr).unwrap();
            sent_at.push(Instant::now());
            // Paced like telemetry so that the socket buffers never overflow.
            std::thread::sleep(Duration::from_micros(200));
        }
        let got = rx.join().unwrap();
        (got, start, relay.stats())
    }

    #[test]
    fn loss_fraction_within_binomial_bounds() {
        let n = 4000;
        let p = 0.2;
        let (got, _, st) = pump(
            Faults {
                loss: p,
                ..Faults::default()
            },
            n,
            7,
        );
        let lost = f64::from(n) - got.len() as f64;
        let sd = (f64::from(n) * p * (1.0 - p)).sqrt();
        // 4 standard deviations: a fair coin leaves this band once in ~16,000 seeds.
        assert!(
            (lost - f64::from(n) * p).abs() < 4.0 * sd,
            "lost {lost} of {n} at p = {p} (sd {sd:.1})"
        );
        assert_eq!(st.to_boat.received, u64::from(n));
        assert_eq!(st.to_boat.dropped as f64, lost);
        assert_eq!(st.to_boat.sent as usize, got.len());
    }

    #[test]
    fn same_seed_same_losses() {
        let f = Faults {
            loss: 0.3,
            ..Faults::default()
        };
        let a: Vec<u32> = pump(f, 500, 42).0.into_iter().map(|g| g.0).collect();
        let b: Vec<u32> = pump(f, 500, 42).0.into_iter().map(|g| g.0).collect();
        assert_eq!(a, b);
    }

    #[test]
    fn delay_is_measured_and_order_kept_without_reorder() {
        let boat = UdpSocket::bind("127.0.0.1:0").unwrap();
        boat.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
        let delay = Duration::from_millis(100);
        let relay = FaultRelay::new(
            boat.local_addr().unwrap(),
            Faults {
                delay,
                ..Faults::default()
            },
            Faults::default(),
            1,
        );
        let bridge = UdpSocket::bind("127.0.0.1:0").unwrap();
        let mut worst_extra = Duration::ZERO;
        let mut order = Vec::new();
        for k in 0..20u32 {
            let t0 = Instant::now();
            bridge.send_to(&k.to_le_bytes(), relay.addr).unwrap();
            let mut buf = [0u8; 4];
            boat.recv_from(&mut buf).expect("delayed datagram arrives");
            let dt = t0.elapsed();
            assert!(dt >= delay, "datagram {k} after {dt:?} < {delay:?}");
            worst_extra = worst_extra.max(dt - delay);
            order.push(u32::from_le_bytes(buf));
        }
        // Loopback and a condvar wake-up: a few ms at most even on a loaded 2-core machine.
        assert!(worst_extra < Duration::from_millis(30), "{worst_extra:?}");
        assert_eq!(order, (0..20).collect::<Vec<_>>());
        // A burst with delay and no jitter keeps its order.
        let (got, _, st) = pump(
            Faults {
                delay: Duration::from_millis(20),
                loss: 0.1,
                ..Faults::default()
            },
            1000,
            3,
        );
        let ids: Vec<u32> = got.iter().map(|g| g.0).collect();
        assert!(ids.windows(2).all(|w| w[0] < w[1]), "order broken");
        assert_eq!(st.to_boat.reordered, 0);
    }

    #[test]
    fn duplicates_and_reorders_are_counted() {
        let n = 2000;
        let (got, _, st) = pump(
            Faults {
                duplicate: 0.1,
                reorder: 0.1,
                ..Faults::default()
            },
            n,
            11,
        );
        let ids: Vec<u32> = got.iter().map(|g| g.0).collect();
        let dups = ids.len() - {
            let mut u = ids.clone();
            u.sort_unstable();
            u.dedup();
            u.len()
        };
        assert_eq!(dups as u64, st.to_boat.duplicated);
        assert_eq!(ids.len() as u64, st.to_boat.sent);
        assert_eq!(st.to_boat.sent, u64::from(n) + st.to_boat.duplicated);
        let sd = (f64::from(n) * 0.1 * 0.9).sqrt();
        assert!(
            (st.to_boat.duplicated as f64 - 200.0).abs() < 4.0 * sd,
            "{st:?}"
        );
        // A reorder needs a datagram not already held: about p (1 - p) n of them.
        assert!(st.to_boat.reordered > 100, "{st:?}");
        // Every reordered datagram arrives after a later-numbered one.
        let inversions = ids.windows(2).filter(|w| w[0] > w[1]).count() as u64;
        assert_eq!(inversions, st.to_boat.reordered, "{st:?}");
    }

    #[test]
    fn cut_for_drops_both_ways_then_forwards_again() {
        let boat = UdpSocket::bind("127.0.0.1:0").unwrap();
        boat.set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let relay = FaultRelay::new(
            boat.local_addr().unwrap(),
            Faults::default(),
            Faults::default(),
            1,
        );
        let bridge = UdpSocket::bind("127.0.0.1:0").unwrap();
        bridge
            .set_read_timeout(Some(Duration::from_millis(100)))
            .unwrap();
        let mut buf = [0u8; 8];
        bridge.send_to(b"a", relay.addr).unwrap();
        let (_, relay_back) = boat.recv_from(&mut buf).expect("forwarded");
        relay.cut_for(Duration::from_millis(300));
        bridge.send_to(b"b", relay.addr).unwrap();
        boat.send_to(b"c", relay_back).unwrap();
        assert!(boat.recv_from(&mut buf).is_err(), "to boat during the cut");
        assert!(
            bridge.recv_from(&mut buf).is_err(),
            "from boat during the cut"
        );
        let deadline = Instant::now() + Duration::from_secs(2);
        let mut back = false;
        while Instant::now() < deadline && !back {
            boat.send_to(b"d", relay_back).unwrap();
            back = bridge.recv_from(&mut buf).is_ok();
        }
        assert!(back, "forwarding again after the cut");
        let st = relay.stats();
        assert_eq!(st.to_boat.dropped, 1);
        assert!(st.from_boat.dropped >= 1);
    }

    #[test]
    fn tamper_rewrites_and_drops_boat_frames() {
        use mavlink::dialects::ardupilotmega::{ATTITUDE_DATA, HEARTBEAT_DATA};
        let boat = UdpSocket::bind("127.0.0.1:0").unwrap();
        let relay = FaultRelay::new(
            boat.local_addr().unwrap(),
            Faults::default(),
            Faults::default(),
            1,
        );
        relay.tamper_from_boat(Some(Box::new(|m: &mut MavMessage| match m {
            MavMessage::ATTITUDE(a) => {
                a.yaw = f32::NAN;
                true
            }
            MavMessage::HEARTBEAT(_) => false,
            _ => true,
        })));
        let mut bridge = crate::Gcs::new(relay.addr, 255);
        bridge.heartbeat();
        let mut buf = [0u8; 300];
        boat.set_read_timeout(Some(Duration::from_secs(1))).unwrap();
        let (_, relay_back) = boat.recv_from(&mut buf).expect("heartbeat forwarded");
        for msg in [
            MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()),
            MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms: 5,
                yaw: 1.0,
                ..ATTITUDE_DATA::default()
            }),
        ] {
            let mut raw = MAVLinkV2MessageRaw::new();
            raw.serialize_message(
                MavHeader {
                    system_id: 3,
                    component_id: 1,
                    sequence: 77,
                },
                &msg,
            );
            boat.send_to(raw.raw_bytes(), relay_back).unwrap();
        }
        let got = bridge.recv_for(Duration::from_millis(300));
        assert_eq!(got.len(), 1, "the heartbeat is dropped: {got:?}");
        assert_eq!((got[0].sysid, got[0].compid), (3, 1));
        match &got[0].msg {
            Some(MavMessage::ATTITUDE(a)) => {
                assert!(a.yaw.is_nan());
                assert_eq!(a.time_boot_ms, 5);
            }
            m => panic!("{m:?}"),
        }
        assert_eq!(relay.stats().from_boat.tampered, 2);
        assert_eq!(relay.stats().from_boat.dropped, 1);
    }
}
