//! The simulator's datagram handler, `BoatLink::datagram`: the code the runtime runs on every
//! UDP datagram (decode, signing policy, SETUP_SIGNING, the vehicle), not only the frame parser.
//!
//! Input: a flags byte, a clock byte, then datagrams, each prefixed by its length (one byte).
//! Flags: bit 0 a signing key is set; bit 1 each datagram is signed with that key first (so
//! the fuzzer reaches the vehicle behind the signature check: `Signing::sign` signs only a
//! datagram that is exactly one unsigned MAVLink 2 frame); bit 2 lockstep.
#![no_main]

use std::time::Duration;

use flotilla_sim::config::SimConfig;
use flotilla_sim::link::BoatLink;
use flotilla_sim::signing::{Signing, SigningKey};
use flotilla_sim::vehicle::{BoatSetup, BoatVehicle, Home};
use libfuzzer_sys::fuzz_target;

/// 2026-01-01T00:00:00Z in Unix microseconds.
const NOW_US: u64 = 1_767_225_600_000_000;
const KEY: [u8; 32] = [9; 32];

fn boat(flags: u8) -> BoatLink {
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
        external_heartbeat: flags & 4 != 0,
    };
    let key = (flags & 1 != 0).then(|| SigningKey::new(KEY));
    let lockstep = (flags & 4 != 0).then_some(Duration::from_millis(20));
    BoatLink::new(BoatVehicle::new(setup), Signing::new(key), lockstep)
}

fuzz_target!(|data: &[u8]| {
    let [flags, clock, rest @ ..] = data else {
        return;
    };
    let mut link = boat(*flags);
    let mut signer = Signing::new(Some(SigningKey::new(KEY)));
    let mut clock_ms = u64::from(*clock);
    let mut rest = rest;
    let mut t_us = NOW_US;
    while let [len, tail @ ..] = rest {
        let n = usize::from(*len).min(tail.len());
        let (dgram, next) = tail.split_at(n);
        rest = next;
        let bytes = if flags & 2 != 0 {
            signer.sign(dgram.to_vec(), t_us)
        } else {
            dgram.to_vec()
        };
        let handled = link.datagram(&bytes, Duration::from_millis(clock_ms), t_us);
        for f in &handled.send {
            assert!(
                f.len() <= 280,
                "an outgoing frame longer than MAVLink 2 allows"
            );
        }
        clock_ms += 7;
        t_us += 1_000;
    }
});
