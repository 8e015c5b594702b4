//! The UDP layer in-process: every peer is answered, garbage never stops a boat, messages for
//! another system are ignored, and shutdown is clean.

use std::time::Duration;

use flotilla_sim::codec::{decode_datagram, encode, Frame};
use flotilla_sim::config::SimConfig;
use flotilla_sim::runtime::{Bound, RunOptions};
use mavlink::dialects::ardupilotmega::*;
use mavlink::MavHeader;
use tokio::net::UdpSocket;
use tokio::time::{timeout, Instant};

fn opts(boats: usize) -> RunOptions {
    RunOptions {
        config: SimConfig::paper(),
        boats,
        listen: "127.0.0.1:0".parse().unwrap(),
        speedup: 1.0,
        lockstep: false,
        lockstep_step: Duration::from_millis(20),
        outs: Vec::new(),
        peer_timeout: Duration::from_secs(10),
        boot_spread: Duration::ZERO,
    }
}

const GCS: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};

/// Wait for the first message from `sysid` that `pick` accepts.
async fn wait_for<T>(
    sock: &UdpSocket,
    sysid: u32,
    deadline: Duration,
    mut pick: impl FnMut(&MavMessage) -> Option<T>,
) -> Option<T> {
    let end = Instant::now() + deadline;
    let mut buf = vec![0u8; 2048];
    while Instant::now() < end {
        let Ok(Ok((n, _))) = timeout(end - Instant::now(), sock.recv_from(&mut buf)).await else {
            break;
        };
        for f in decode_datagram(&buf[..n]).frames {
            if let Frame::Message(h, m) = f {
                if h.system_id == sysid {
                    if let Some(t) = pick(&m) {
                        return Some(t);
                    }
                }
            }
        }
    }
    None
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_is_dropped_every_peer_is_answered_and_shutdown_is_clean() {
    let bound = Bound::bind(opts(2)).await.unwrap();
    let addrs = bound.addrs();
    assert_eq!(bound.sysids(), vec![1, 2]);
    let (tx, rx) = tokio::sync::watch::channel(false);
    let server = tokio::spawn(bound.serve(rx));

    let a = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let b = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let boat1 = addrs[0];

    let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        ..Default::default()
    });
    // Garbage first: junk bytes, a truncated frame, a bad CRC, an unknown message id.
    let good = encode(GCS, &hb);
    let mut bad_crc = good.clone();
    let last = bad_crc.len() - 1;
    bad_crc[last] ^= 0x55;
    let unknown = [0xFD, 1, 0, 0, 0, 255, 190, 0xDE, 0xBC, 0x0A, 5, 0, 0];
    for d in [
        &b"hello"[..],
        &good[..5],
        &bad_crc[..],
        &unknown[..],
        &[0xFD][..],
        &[][..],
    ] {
        a.send_to(d, boat1).await.unwrap();
    }
    // An arm command for boat 2 sent to boat 1's port: not for boat 1.
    let arm2 = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        target_system: 2,
        target_component: 1,
        param1: 1.0,
        ..Default::default()
    });
    a.send_to(&encode(GCS, &arm2), boat1).await.unwrap();
    b.send_to(&good, boat1).await.unwrap();

    // Still alive: answers a parameter read, to both peers' traffic.
    let read = MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA {
        param_index: -1,
        target_system: 1,
        target_component: 1,
        param_id: "SYSID_THISMAV".into(),
    });
    a.send_to(&encode(GCS, &read), boat1).await.unwrap();
    let v = wait_for(&a, 1, Duration::from_secs(5), |m| match m {
        MavMessage::PARAM_VALUE(p) if p.param_id.to_str() == Ok("SYSID_THISMAV") => {
            Some(p.param_value)
        }
        _ => None,
    })
    .await;
    assert_eq!(v, Some(1.0));
    // Both peers get boat 1's heartbeat, and boat 1 is not armed.
    for sock in [&a, &b] {
        let base = wait_for(sock, 1, Duration::from_secs(3), |m| match m {
            MavMessage::HEARTBEAT(h) => Some(h.base_mode),
            _ => None,
        })
        .await
        .expect("heartbeat to every peer");
        assert!(!base.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
    }
    // Boat 2 has its own port and sysid.
    a.send_to(&good, addrs[1]).await.unwrap();
    let got = wait_for(&a, 2, Duration::from_secs(3), |m| {
        matches!(m, MavMessage::HEARTBEAT(_)).then_some(())
    })
    .await;
    assert!(got.is_some());

    tx.send(true).unwrap();
    timeout(Duration::from_secs(5), server)
        .await
        .expect("stops in time")
        .unwrap();
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn out_addresses_get_frames_without_asking() {
    let listener = UdpSocket::bind("127.0.0.1:0").await.unwrap();
    let mut o = opts(1);
    o.outs = vec![listener.local_addr().unwrap()];
    let bound = Bound::bind(o).await.unwrap();
    let (tx, rx) = tokio::sync::watch::channel(false);
    let server = tokio::spawn(bound.serve(rx));
    let got = wait_for(&listener, 1, Duration::from_secs(3), |m| {
        matches!(m, MavMessage::HEARTBEAT(_)).then_some(())
    })
    .await;
    assert!(got.is_some(), "no HEARTBEAT pushed to --out");
    tx.send(true).unwrap();
    timeout(Duration::from_secs(5), server)
        .await
        .expect("stops in time")
        .unwrap();
}
