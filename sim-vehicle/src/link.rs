//! One boat's datagram handler: the bytes a socket received in, the frames to send out.
//!
//! [`BoatLink::datagram`] is the whole path from the network to the vehicle, with no socket and
//! no clock (both are arguments), so tests, the proptest and the `cargo fuzz` target drive the
//! same code the runtime runs: [`crate::codec`] splits the datagram into frames, frames echoed
//! from our own system id are skipped, [`crate::signing`] rejects what a key forbids (counted by
//! reason, the vehicle untouched), SETUP_SIGNING sets or clears the key as ArduPilot does, and
//! everything else goes to [`BoatVehicle::handle`]. Replies are encoded, and signed when a key
//! is set. [`crate::runtime`] only moves bytes and logs the [`Event`]s.

use std::collections::HashMap;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::{MavMessage, MavSeverity, SETUP_SIGNING_DATA};
use mavlink::MavHeader;

use crate::codec::{decode_datagram, encode, encode_command_ack, Dropped, Frame};
use crate::signing::{Rejected, Rejections, Signing};
use crate::vehicle::{BoatVehicle, Ignored, Outgoing};

/// What happened to a datagram, for the log. Never carries key material.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// Bytes dropped by the decoder.
    Dropped(Dropped),
    /// A frame the signing policy rejected; `count` is the running count for `reason`.
    Rejected {
        /// Why.
        reason: Rejected,
        /// Sender's system id.
        sysid: u8,
        /// Sender's component id.
        compid: u8,
        /// Message id.
        msgid: u32,
        /// Rejections for this reason so far.
        count: u64,
    },
    /// SETUP_SIGNING was applied: signing is now on (a key) or off (all zeros).
    SigningSetup {
        /// Sender's system id.
        sysid: u8,
        /// Sender's component id.
        compid: u8,
        /// Whether a key is now set.
        enabled: bool,
    },
    /// SETUP_SIGNING refused because the boat is armed (ArduPilot 4.5 and later).
    SigningSetupRefused {
        /// Sender's system id.
        sysid: u8,
    },
    /// The vehicle's ignore counters changed.
    Ignored(Ignored),
}

/// The outcome of one datagram.
#[derive(Debug, Default, Clone, PartialEq)]
pub struct Handled {
    /// Frames to send to every peer, in order.
    pub send: Vec<Vec<u8>>,
    /// What to log.
    pub events: Vec<Event>,
}

/// Running counts of one boat's link.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct LinkCounters {
    /// Decoder drops by reason.
    pub dropped: HashMap<Dropped, u64>,
    /// Signing rejections by reason.
    pub rejected: Rejections,
    /// Frames that passed the signing check with a key set and a signature.
    pub signed_accepted: u64,
    /// SETUP_SIGNING messages applied.
    pub signing_setups: u64,
}

/// One boat, its signing state and its outgoing sequence number.
#[derive(Debug, Clone)]
pub struct BoatLink {
    vehicle: BoatVehicle,
    signing: Signing,
    lockstep: Option<Duration>,
    lockstep_target: Duration,
    seq: u8,
    counters: LinkCounters,
}

/// A frame's message id from its raw bytes (the decoder checked the header is there).
fn raw_msgid(raw: &[u8]) -> u32 {
    match raw {
        [0xFD, _, _, _, _, _, _, a, b, c, ..] => u32::from_le_bytes([*a, *b, *c, 0]),
        [0xFE, _, _, _, _, id, ..] => u32::from(*id),
        _ => u32::MAX,
    }
}

impl BoatLink {
    /// A boat with `signing` (off or with a key) and, in lockstep, the vehicle time each
    /// setpoint from SYSID_MYGCS advances.
    pub fn new(vehicle: BoatVehicle, signing: Signing, lockstep: Option<Duration>) -> Self {
        Self {
            vehicle,
            signing,
            lockstep,
            lockstep_target: Duration::ZERO,
            seq: 0,
            counters: LinkCounters::default(),
        }
    }

    /// The vehicle.
    pub fn vehicle(&self) -> &BoatVehicle {
        &self.vehicle
    }

    /// The signing state.
    pub fn signing(&self) -> &Signing {
        &self.signing
    }

    /// Counts so far.
    pub fn counters(&self) -> &LinkCounters {
        &self.counters
    }

    /// Vehicle time for a clock reading (`clock`: wall time since start times speedup); in
    /// lockstep the clock is ignored and time is what the setpoints advanced it to.
    pub fn vehicle_now(&self, clock: Duration) -> Duration {
        match self.lockstep {
            Some(_) => self.lockstep_target,
            None => clock,
        }
    }

    /// Advance the vehicle to the clock and encode the telemetry that fell due. `unix_us` is
    /// the Unix time (us) for signatures.
    pub fn tick(&mut self, clock: Duration, unix_us: u64) -> Vec<Vec<u8>> {
        let now = self.vehicle_now(clock);
        let out = self.vehicle.tick(now);
        self.encode_all(out, unix_us)
    }

    /// Vehicle time of the next telemetry due on the clock (None in lockstep, where setpoints
    /// move time, or when nothing streams); see [`BoatVehicle::next_due`].
    pub fn next_due(&self) -> Option<Duration> {
        match self.lockstep {
            Some(_) => None,
            None => self.vehicle.next_due(),
        }
    }

    /// The HEARTBEAT, encoded (lockstep sends it on wall time).
    pub fn heartbeat(&mut self, unix_us: u64) -> Vec<Vec<u8>> {
        let hb = self.vehicle.heartbeat();
        self.encode_all(vec![Outgoing::Msg(hb)], unix_us)
    }

    /// Handle one datagram at clock reading `clock` and Unix time `unix_us`. Never panics: any
    /// bytes are either frames handled or counted drops and rejections.
    pub fn datagram(&mut self, bytes: &[u8], clock: Duration, unix_us: u64) -> Handled {
        let decoded = decode_datagram(bytes);
        let mut h = Handled::default();
        for d in decoded.dropped {
            *self.counters.dropped.entry(d).or_insert(0) += 1;
            h.events.push(Event::Dropped(d));
        }
        let ignored_before = self.vehicle.ignored();
        for (frame, span) in decoded.frames.into_iter().zip(decoded.spans) {
            let pre = self.tick(clock, unix_us);
            h.send.extend(pre);
            let raw = bytes.get(span).unwrap_or_default();
            let header = match &frame {
                Frame::Message(header, _) | Frame::UnknownCommand { header, .. } => *header,
            };
            if header.system_id == u32::from(self.vehicle.sysid()) {
                // Our own frames echoed back (a loop in the network): ignore.
                continue;
            }
            let msgid = raw_msgid(raw);
            if let Err(reason) = self.signing.check(raw, msgid, unix_us) {
                let count = self.counters.rejected.add(reason);
                h.events.push(Event::Rejected {
                    reason,
                    sysid: header.system_id as u8,
                    compid: header.component_id,
                    msgid,
                    count,
                });
                continue;
            }
            if self.signing.enabled() && raw.get(2).is_some_and(|f| f & 1 != 0) {
                self.counters.signed_accepted += 1;
            }
            let out = match frame {
                Frame::Message(header, MavMessage::SETUP_SIGNING(s)) => {
                    self.setup_signing(&header, &s, &mut h.events)
                }
                Frame::Message(header, msg) => {
                    let advance =
                        self.lockstep.is_some() && self.vehicle.is_lockstep_setpoint(&header, &msg);
                    let mut out = self.vehicle.handle(&header, &msg);
                    if let (true, Some(q)) = (advance, self.lockstep) {
                        self.lockstep_target += q;
                        out.extend(self.vehicle.tick(self.lockstep_target));
                    }
                    out
                }
                Frame::UnknownCommand {
                    header,
                    command,
                    target_system,
                    ..
                } => self
                    .vehicle
                    .handle_unknown_command(&header, command, target_system),
            };
            let frames = self.encode_all(out, unix_us);
            h.send.extend(frames);
        }
        let ignored = self.vehicle.ignored();
        if ignored != ignored_before {
            h.events.push(Event::Ignored(ignored));
        }
        h
    }

    /// SETUP_SIGNING (ArduPilot `GCS_MAVLINK::handle_setup_signing`): for this boat only,
    /// refused while armed, otherwise the key and initial timestamp take effect at once. No
    /// reply (ArduPilot sends none).
    fn setup_signing(
        &mut self,
        from: &MavHeader,
        s: &SETUP_SIGNING_DATA,
        events: &mut Vec<Event>,
    ) -> Vec<Outgoing> {
        let for_me = s.target_system == 0 || s.target_system == self.vehicle.sysid();
        let comp_ok = s.target_component == 0 || s.target_component == 1;
        if !for_me || !comp_ok {
            return Vec::new();
        }
        if self.vehicle.armed() {
            events.push(Event::SigningSetupRefused {
                sysid: from.system_id as u8,
            });
            return vec![Outgoing::Msg(MavMessage::STATUSTEXT(
                mavlink::dialects::ardupilotmega::STATUSTEXT_DATA {
                    severity: MavSeverity::MAV_SEVERITY_WARNING,
                    text: "ERROR: Won't setup signing when armed".into(),
                },
            ))];
        }
        self.signing.setup(s.secret_key, s.initial_timestamp);
        self.counters.signing_setups += 1;
        events.push(Event::SigningSetup {
            sysid: from.system_id as u8,
            compid: from.component_id,
            enabled: self.signing.enabled(),
        });
        Vec::new()
    }

    /// Encode (and sign, with a key) every outgoing message from (sysid, compid 1).
    fn encode_all(&mut self, out: Vec<Outgoing>, unix_us: u64) -> Vec<Vec<u8>> {
        let mut frames = Vec::with_capacity(out.len());
        for o in out {
            let header = MavHeader {
                system_id: u32::from(self.vehicle.sysid()),
                component_id: 1,
                sequence: self.seq,
            };
            self.seq = self.seq.wrapping_add(1);
            let bytes = match &o {
                Outgoing::Msg(m) => encode(header, m),
                Outgoing::Ack {
                    command,
                    result,
                    target_system,
                    target_component,
                } => {
                    encode_command_ack(header, *command, *result, *target_system, *target_component)
                }
            };
            frames.push(self.signing.sign(bytes, unix_us));
        }
        frames
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::SimConfig;
    use crate::signing::SigningKey;
    use crate::vehicle::{BoatSetup, Home};
    use mavlink::dialects::ardupilotmega::{MavCmd, MavResult, COMMAND_LONG_DATA};

    /// 2026-01-01T00:00:00Z in Unix microseconds.
    const NOW_US: u64 = 1_767_225_600_000_000;
    const GCS: MavHeader = MavHeader {
        system_id: 255,
        component_id: 190,
        sequence: 0,
    };

    fn boat(key: Option<SigningKey>) -> BoatLink {
        let c = SimConfig::paper();
        let setup = BoatSetup {
            sysid: 1,
            gcs_sysid: 255,
            home: Home {
                lat_deg: c.home_lat_deg,
                lon_deg: c.home_lon_deg,
                alt_m: c.home_alt_m,
            },
            vessel: c.vessel,
            initial: [0.0, 0.0, 0.0],
            gps_delay: Duration::ZERO,
            boot_unix_us: NOW_US,
            external_heartbeat: false,
        };
        BoatLink::new(BoatVehicle::new(setup), Signing::new(key), None)
    }

    fn arm(arm: bool) -> MavMessage {
        MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            target_system: 1,
            target_component: 1,
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            param1: if arm { 1.0 } else { 0.0 },
            ..Default::default()
        })
    }

    /// The COMMAND_ACK results in `frames` (signed or not).
    fn acks(frames: &[Vec<u8>]) -> Vec<MavResult> {
        frames
            .iter()
            .flat_map(|f| decode_datagram(f).frames)
            .filter_map(|f| match f {
                Frame::Message(_, MavMessage::COMMAND_ACK(a)) => Some(a.result),
                _ => None,
            })
            .collect()
    }

    const CLOCK: Duration = Duration::from_millis(100);

    #[test]
    fn a_signed_arm_is_accepted_and_the_reply_is_signed() {
        let k = SigningKey::new([9; 32]);
        let mut b = boat(Some(k.clone()));
        let mut peer = Signing::new(Some(k));
        let f = peer.sign(encode(GCS, &arm(true)), NOW_US);
        let h = b.datagram(&f, CLOCK, NOW_US);
        assert!(b.vehicle().armed());
        assert_eq!(acks(&h.send), vec![MavResult::MAV_RESULT_ACCEPTED]);
        assert!(h.send.iter().all(|f| f[2] & 1 == 1), "every reply signed");
        // The peer's check accepts the boat's replies: same key, fresh timestamps.
        for f in &h.send {
            assert_eq!(peer.check(f, 0, NOW_US), Ok(()));
        }
        assert_eq!(b.counters().signed_accepted, 1);
        assert_eq!(b.counters().rejected.total(), 0);
    }

    fn assert_rejected(b: &mut BoatLink, f: &[u8], reason: Rejected) {
        let before = b.counters().rejected;
        let h = b.datagram(f, CLOCK, NOW_US);
        assert!(!b.vehicle().armed(), "state changed");
        assert!(acks(&h.send).is_empty(), "no ACK for a rejected command");
        assert!(h
            .events
            .iter()
            .any(|e| matches!(e, Event::Rejected { reason: r, sysid: 255, .. } if *r == reason)));
        let mut want = before;
        want.add(reason);
        assert_eq!(b.counters().rejected, want);
    }

    #[test]
    fn unsigned_is_rejected_with_a_key() {
        let mut b = boat(Some(SigningKey::new([9; 32])));
        assert_rejected(&mut b, &encode(GCS, &arm(true)), Rejected::Unsigned);
    }

    #[test]
    fn another_key_is_rejected() {
        let mut b = boat(Some(SigningKey::new([9; 32])));
        let mut other = Signing::new(Some(SigningKey::new([8; 32])));
        let f = other.sign(encode(GCS, &arm(true)), NOW_US);
        assert_rejected(&mut b, &f, Rejected::BadSignature);
    }

    #[test]
    fn a_replayed_arm_is_rejected_after_a_disarm() {
        let k = SigningKey::new([9; 32]);
        let mut b = boat(Some(k.clone()));
        let mut peer = Signing::new(Some(k));
        let armf = peer.sign(encode(GCS, &arm(true)), NOW_US);
        b.datagram(&armf, CLOCK, NOW_US);
        assert!(b.vehicle().armed());
        let disarm = peer.sign(encode(GCS, &arm(false)), NOW_US);
        b.datagram(&disarm, CLOCK, NOW_US);
        assert!(!b.vehicle().armed());
        assert_rejected(&mut b, &armf, Rejected::Replay);
    }

    #[test]
    fn without_a_key_unsigned_and_signed_both_work() {
        let mut b = boat(None);
        b.datagram(&encode(GCS, &arm(true)), CLOCK, NOW_US);
        assert!(b.vehicle().armed());
        let mut peer = Signing::new(Some(SigningKey::new([3; 32])));
        let f = peer.sign(encode(GCS, &arm(false)), NOW_US);
        let h = b.datagram(&f, CLOCK, NOW_US);
        assert!(!b.vehicle().armed());
        assert!(h.send.iter().all(|f| f[2] == 0), "no key: replies unsigned");
    }

    fn setup_signing(key: [u8; 32], ts: u64) -> MavMessage {
        MavMessage::SETUP_SIGNING(SETUP_SIGNING_DATA {
            initial_timestamp: ts,
            target_system: 1,
            target_component: 1,
            secret_key: key,
        })
    }

    #[test]
    fn setup_signing_unsigned_works_only_while_no_key_is_set() {
        let mut b = boat(None);
        b.datagram(&encode(GCS, &setup_signing([4; 32], 0)), CLOCK, NOW_US);
        assert!(b.signing().enabled());
        // Now an unsigned SETUP_SIGNING (an attacker's key) is just another unsigned frame.
        let h = b.datagram(&encode(GCS, &setup_signing([5; 32], 0)), CLOCK, NOW_US);
        assert!(matches!(
            h.events[..],
            [Event::Rejected {
                reason: Rejected::Unsigned,
                ..
            }]
        ));
        // Key 4 still works, key 5 does not.
        let mut four = Signing::new(Some(SigningKey::new([4; 32])));
        let f = four.sign(encode(GCS, &arm(true)), NOW_US);
        b.datagram(&f, CLOCK, NOW_US);
        assert!(b.vehicle().armed());
        let mut five = Signing::new(Some(SigningKey::new([5; 32])));
        let f = five.sign(encode(GCS, &arm(false)), NOW_US);
        b.datagram(&f, CLOCK, NOW_US);
        assert!(b.vehicle().armed());
        assert_eq!(b.counters().rejected.bad_signature, 1);
    }

    #[test]
    fn setup_signing_signed_changes_or_clears_the_key_but_not_when_armed() {
        let k = SigningKey::new([9; 32]);
        let mut b = boat(Some(k.clone()));
        let mut peer = Signing::new(Some(k));
        // Armed: refused with ArduPilot's STATUSTEXT.
        b.datagram(&peer.sign(encode(GCS, &arm(true)), NOW_US), CLOCK, NOW_US);
        let h = b.datagram(
            &peer.sign(encode(GCS, &setup_signing([0; 32], 0)), NOW_US),
            CLOCK,
            NOW_US,
        );
        assert!(b.signing().enabled());
        let text = h
            .send
            .iter()
            .flat_map(|f| decode_datagram(f).frames)
            .find_map(|f| match f {
                Frame::Message(_, MavMessage::STATUSTEXT(t)) => {
                    Some(t.text.to_str().unwrap_or("").to_owned())
                }
                _ => None,
            });
        assert_eq!(
            text.as_deref(),
            Some("ERROR: Won't setup signing when armed")
        );
        // Disarmed: all zeros and timestamp 0 switch signing off; unsigned then works.
        b.datagram(&peer.sign(encode(GCS, &arm(false)), NOW_US), CLOCK, NOW_US);
        b.datagram(
            &peer.sign(encode(GCS, &setup_signing([0; 32], 0)), NOW_US),
            CLOCK,
            NOW_US,
        );
        assert!(!b.signing().enabled());
        b.datagram(&encode(GCS, &arm(true)), CLOCK, NOW_US);
        assert!(b.vehicle().armed());
        assert_eq!(b.counters().signing_setups, 1);
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(2000))]
        /// The datagram handler returns for any bytes, with or without a key; garbage never
        /// arms the boat.
        #[test]
        fn any_datagram_is_handled_without_panic(
            bytes in proptest::collection::vec(proptest::num::u8::ANY, 0..700),
            signed in proptest::bool::ANY,
        ) {
            let key = signed.then(|| SigningKey::new([9; 32]));
            let mut b = boat(key);
            let h = b.datagram(&bytes, CLOCK, NOW_US);
            proptest::prop_assert!(h.send.len() < 4096);
            proptest::prop_assert!(!b.vehicle().armed());
        }

        /// Valid frames with bytes flipped: still no panic.
        #[test]
        fn mutated_signed_frames_are_handled_without_panic(
            flips in proptest::collection::vec((0usize..64, proptest::num::u8::ANY), 1..6),
        ) {
            let k = SigningKey::new([9; 32]);
            let mut peer = Signing::new(Some(k.clone()));
            let mut f = peer.sign(encode(GCS, &arm(true)), NOW_US);
            for (i, x) in flips {
                let n = f.len();
                f[i % n] ^= x;
            }
            let mut b = boat(Some(k));
            b.datagram(&f, CLOCK, NOW_US);
        }
    }
}
