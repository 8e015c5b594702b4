//! End to end: MAVLink 2 signing on the bridge (docs/mavlink.md, "Signing (bridge)").
//!
//! Frames are signed and checked here with rust-mavlink's own `SigningData` (the crate's
//! implementation, reading the system clock), not with the bridge's code: if the bridge's
//! signing were wrong in a way its own checker shares, these tests would still see it.

use std::net::{SocketAddr, UdpSocket};
use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

use flotilla_tests::{
    config_for, flotilla_bin, read_tlog, repo_root, scratch_dir, start_bridge, MavMessage, Proc,
};
use mavlink::dialects::ardupilotmega::{
    MavAutopilot, MavCmd, MavModeFlag, MavResult, MavState, MavType, COMMAND_LONG_DATA,
    HEARTBEAT_DATA,
};
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, MavlinkReader, Message};
use mavlink::{SigningConfig, SigningData};

const KEY: [u8; 32] = *b"flotilla-e2e-signing-key-32bytes";
const OTHER_KEY: [u8; 32] = [0x5a; 32];
const BRIDGE_SYSID: u8 = 200;

fn key_file(dir: &Path) -> std::path::PathBuf {
    let p = dir.join("swarm.key");
    // The hex form with a newline, as `xxd -p -c 32` writes it.
    let hex: String = KEY.iter().map(|b| format!("{b:02x}")).collect();
    std::fs::write(&p, format!("{hex}\n")).expect("key file");
    p
}

fn signer(key: [u8; 32], link_id: u8) -> SigningData {
    SigningData::from_config(SigningConfig::new(key, link_id, true, false))
}

fn frame(sysid: u8, compid: u8, seq: u8, msg: &MavMessage, sign: Option<&SigningData>) -> Vec<u8> {
    let mut raw = MAVLinkV2MessageRaw::new();
    let header = MavHeader {
        system_id: u32::from(sysid),
        component_id: compid,
        sequence: seq,
    };
    match sign {
        Some(s) => {
            raw.serialize_message_for_signing(header, msg);
            s.sign_message(&mut raw);
        }
        None => raw.serialize_message(header, msg),
    }
    raw.raw_bytes().to_vec()
}

fn gcs_heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_GCS,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

fn arm_bridge() -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        target_system: BRIDGE_SYSID,
        target_component: 191,
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        confirmation: 0,
        param1: 1.0,
        param2: 0.0,
        param3: 0.0,
        param4: 0.0,
        param5: 0.0,
        param6: 0.0,
        param7: 0.0,
    })
}

/// One received frame: whether it is signed, whether rust-mavlink's verifier (with the key)
/// accepts it, its link id, and the message.
struct Got {
    signed: bool,
    verified: bool,
    link_id: u8,
    sysid: u8,
    msg: Option<MavMessage>,
}

fn receive(sock: &UdpSocket, verifier: &SigningData, buf: &mut [u8]) -> Vec<Got> {
    let Ok((n, _)) = sock.recv_from(buf) else {
        return Vec::new();
    };
    let mut r = MavlinkReader::new(&buf[..n]);
    let mut out = Vec::new();
    while let Ok(raw) = r.read_any_raw_message::<MavMessage>() {
        let msg = MavMessage::parse(raw.version(), raw.message_id(), raw.payload()).ok();
        let sysid = u8::try_from(raw.system_id()).unwrap_or(0);
        out.push(match &raw {
            MAVLinkMessageRaw::V2(m) => Got {
                signed: m.incompatibility_flags() & 1 != 0,
                verified: verifier.verify_signature(m),
                link_id: m.signature_link_id(),
                sysid,
                msg,
            },
            MAVLinkMessageRaw::V1(_) => Got {
                signed: false,
                verified: false,
                link_id: 0,
                sysid,
                msg,
            },
        });
    }
    out
}

/// Latest values of the bridge's `sig_*` NAMED_VALUE_FLOATs.
#[derive(Debug, Default, Clone, Copy, PartialEq)]
struct Counters {
    rej: f32,
    uns: f32,
    bad: f32,
    rpl: f32,
}

/// A ground station sends the bridge unsigned, wrong-key and replayed frames (and an unsigned
/// ARM addressed to it): each is dropped and counted by reason, nothing is engaged, and every
/// frame the bridge sends (to the ground station and to the boats) is signed and passes
/// rust-mavlink's verifier. A signed ARM then works.
#[test]
fn bridge_drops_unsigned_wrong_key_and_replayed_frames_from_a_gcs() {
    let dir = scratch_dir("signing-gcs");
    let key = key_file(&dir);
    // Six silent boats: sockets that only listen (the bridge must still sign what it sends).
    let boats: Vec<UdpSocket> = (0..6)
        .map(|_| {
            let s = UdpSocket::bind("127.0.0.1:0").expect("bind");
            s.set_read_timeout(Some(Duration::from_millis(20)))
                .expect("timeout");
            s
        })
        .collect();
    let addrs: Vec<SocketAddr> = boats.iter().map(|s| s.local_addr().unwrap()).collect();
    let text = std::fs::read_to_string(repo_root().join("config/sim-swarm.toml")).unwrap();
    let cfg = dir.join("swarm.toml");
    std::fs::write(
        &cfg,
        config_for(&text, &addrs, &["udpin:127.0.0.1:0"], None),
    )
    .unwrap();
    let bridge = start_bridge(&cfg, 1, &["--signing-key", key.to_str().unwrap()]);
    let gcs_addr = bridge.gcs[0];

    let gcs = UdpSocket::bind("127.0.0.1:0").expect("bind");
    gcs.set_read_timeout(Some(Duration::from_millis(20)))
        .expect("timeout");
    let good = signer(KEY, 7);
    let wrong = signer(OTHER_KEY, 7);
    let verifier = SigningData::from_config(SigningConfig::new(KEY, 0, false, false));
    let mut buf = vec![0u8; 65536];
    let mut seq = 0u8;
    let send = |bytes: &[u8]| {
        gcs.send_to(bytes, gcs_addr).expect("send");
    };

    // A signed heartbeat makes the ground station known; keep its bytes to replay them.
    let first_hb = frame(255, 190, seq, &gcs_heartbeat(), Some(&good));
    send(&first_hb);
    seq += 1;
    let mut from_bridge = Vec::new();
    let deadline = Instant::now() + Duration::from_secs(10);
    while from_bridge.is_empty() && Instant::now() < deadline {
        from_bridge.extend(receive(&gcs, &verifier, &mut buf));
    }
    assert!(
        !from_bridge.is_empty(),
        "nothing from the bridge within 10 s"
    );

    let (n_unsigned, n_wrong, n_replay) = (3u8, 2u8, 4u8);
    for _ in 0..n_unsigned {
        send(&frame(255, 190, seq, &gcs_heartbeat(), None));
        seq += 1;
    }
    for _ in 0..n_wrong {
        send(&frame(255, 190, seq, &gcs_heartbeat(), Some(&wrong)));
        seq += 1;
    }
    for _ in 0..n_replay {
        send(&first_hb);
    }
    // An unsigned ARM addressed to the bridge: no ACK, no "engaging".
    send(&frame(255, 190, seq, &arm_bridge(), None));
    seq += 1;
    let want = Counters {
        rej: f32::from(n_unsigned + 1 + n_wrong + n_replay),
        uns: f32::from(n_unsigned + 1),
        bad: f32::from(n_wrong),
        rpl: f32::from(n_replay),
    };
    let mut c = Counters::default();
    let mut acked = false;
    let deadline = Instant::now() + Duration::from_secs(10);
    while c != want && Instant::now() < deadline {
        for g in receive(&gcs, &verifier, &mut buf) {
            match &g.msg {
                Some(MavMessage::NAMED_VALUE_FLOAT(v)) => {
                    let name = String::from_utf8_lossy(&<[u8; 10]>::from(v.name)).into_owned();
                    match name.trim_end_matches('\0') {
                        "sig_rej" => c.rej = v.value,
                        "sig_uns" => c.uns = v.value,
                        "sig_bad" => c.bad = v.value,
                        "sig_rpl" => c.rpl = v.value,
                        _ => {}
                    }
                }
                Some(MavMessage::COMMAND_ACK(_)) => acked = true,
                Some(MavMessage::STATUSTEXT(t)) => {
                    let text = String::from_utf8_lossy(&<[u8; 50]>::from(t.text)).into_owned();
                    assert!(!text.contains("engaging"), "unsigned ARM engaged: {text}");
                }
                _ => {}
            }
            from_bridge.push(g);
        }
    }
    assert_eq!(c, want, "the bridge's counters vs what was sent");
    assert!(!acked, "the unsigned ARM was acknowledged");

    // A signed ARM is taken.
    send(&frame(255, 190, seq, &arm_bridge(), Some(&good)));
    let deadline = Instant::now() + Duration::from_secs(10);
    let mut result = None;
    while result.is_none() && Instant::now() < deadline {
        for g in receive(&gcs, &verifier, &mut buf) {
            if let Some(MavMessage::COMMAND_ACK(a)) = &g.msg {
                if a.command == MavCmd::MAV_CMD_COMPONENT_ARM_DISARM {
                    result = Some(a.result);
                }
            }
            from_bridge.push(g);
        }
    }
    assert_eq!(result, Some(MavResult::MAV_RESULT_ACCEPTED), "signed ARM");

    // Everything the bridge sent the ground station is its own, signed, and verifies; its
    // link id is the ground-station link's index (after the six boat links).
    assert!(from_bridge.len() > 10, "{} frames", from_bridge.len());
    for g in &from_bridge {
        assert_eq!(g.sysid, BRIDGE_SYSID);
        assert!(
            g.signed && g.verified,
            "unsigned or unverifiable frame to the GCS"
        );
        assert_eq!(g.link_id, 6);
    }
    // And to the boats: the bridge's own frames carry the boat link's index as link id; the
    // ground station's broadcast heartbeat is forwarded with its own signature (link id 7).
    for (k, s) in boats.iter().enumerate() {
        let v = SigningData::from_config(SigningConfig::new(KEY, 0, false, false));
        let mut got = Vec::new();
        let deadline = Instant::now() + Duration::from_secs(5);
        while got.len() < 3 && Instant::now() < deadline {
            got.extend(receive(s, &v, &mut buf));
        }
        assert!(got.len() >= 3, "boat {k}: {} frames", got.len());
        for g in &got {
            assert!(g.signed && g.verified, "boat {k}: unsigned or unverifiable");
            let want = if g.sysid == BRIDGE_SYSID { k } else { 7 };
            assert_eq!(
                usize::from(g.link_id),
                want,
                "boat {k}: link id (sysid {})",
                g.sysid
            );
        }
    }
    drop(bridge);
}

/// A key file that is not a key is refused before anything is sent, naming the flag's file
/// and the rule.
#[test]
fn a_bad_key_file_is_refused_before_any_packet() {
    let dir = scratch_dir("signing-badkey");
    let bad = dir.join("short.key");
    std::fs::write(&bad, "0123456789abcdef").unwrap();
    let boat = UdpSocket::bind("127.0.0.1:0").expect("bind");
    boat.set_read_timeout(Some(Duration::from_millis(500)))
        .unwrap();
    let text = std::fs::read_to_string(repo_root().join("config/sim-swarm.toml")).unwrap();
    let addr = boat.local_addr().unwrap();
    let cfg = dir.join("swarm.toml");
    std::fs::write(&cfg, config_for(&text, &[addr; 6], &[], None)).unwrap();
    let out = Command::new(flotilla_bin())
        .args(["run", "--arm", "--config"])
        .arg(&cfg)
        .arg("--signing-key")
        .arg(&bad)
        .output()
        .expect("flotilla run");
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("short.key") && err.contains("32 raw bytes or 64 hex digits"),
        "{err}"
    );
    assert!(
        !err.contains("0123456789abcdef"),
        "the key file's content leaked: {err}"
    );
    let mut buf = [0u8; 512];
    assert!(boat.recv_from(&mut buf).is_err(), "a packet was sent");
}

/// `flotilla demo --signing-key`: simulator and bridge both signed, the formation holds as
/// unsigned (the same bounds as e2e_demo over 60 s), and the bridge dropped nothing.
#[test]
fn paper_signed_demo_keeps_formation() {
    let out = scratch_dir("signing-demo");
    let key = key_file(&out);
    let mut cmd = Command::new(flotilla_bin());
    cmd.args([
        "demo",
        "--boats",
        "6",
        "--duration-s",
        "60",
        "--signing-key",
    ])
    .arg(&key)
    .arg("--out")
    .arg(&out);
    let mut p = Proc::spawn(cmd);
    let status = p
        .wait_timeout(Duration::from_secs(240))
        .expect("the 60 s demo finishes within 240 s of wall time");
    assert!(status.success(), "flotilla demo failed: {status}");
    let dropped = p
        .line_matching(Duration::from_secs(1), |l| {
            l.starts_with("demo: signing on")
        })
        .expect("the demo reports its signing counters");
    assert!(
        dropped.ends_with("unsigned=0 bad_signature=0 replay=0 stale=0 too_many_streams=0"),
        "{dropped}"
    );

    let m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("metrics.json")).unwrap()).unwrap();
    let f = |k: &str| {
        m[k].as_f64()
            .unwrap_or_else(|| panic!("metrics.json {k}: {}", m[k]))
    };
    assert_eq!(m["completed"], true, "{m}");
    assert!(f("sim_time_s") >= 59.9, "sim_time_s {}", f("sim_time_s"));
    let blf = f("blf_ratio_max");
    assert!(blf < 1.0, "barrier broken: blf_ratio_max {blf}");
    for l in 0..3 {
        let applied = m["tau_abs_max"][l].as_f64().unwrap();
        let limit = m["tau_limit"][l].as_f64().unwrap();
        assert!(
            applied <= limit + 1e-9,
            "axis {l}: |tau| {applied} > limit {limit}"
        );
    }
    let err = f("pos_err_after_50s_max_m");
    assert!(err < 0.02, "position error after 50 s: {err} m");

    // Every frame in the .tlog, in (the boats') and out (the bridge's), is signed.
    let raw = std::fs::read(out.join("demo.tlog")).expect("demo.tlog");
    let (mut i, mut n_signed) = (0usize, 0usize);
    while i + 8 + 3 <= raw.len() {
        let f = &raw[i + 8..];
        assert_eq!(f[0], 0xFD, "a MAVLink 1 frame or a desync at byte {i}");
        assert!(
            f[2] & 1 != 0,
            "unsigned frame from sysid {} in the tlog",
            f[5]
        );
        n_signed += 1;
        i += 8 + 12 + usize::from(f[1]) + 13;
    }
    assert_eq!(i, raw.len(), "the tlog ends mid-frame");
    // At least 60 s at 50 Hz of each boat's LOCAL_POSITION_NED and ATTITUDE and of the
    // bridge's RC_CHANNELS_OVERRIDE: 6 x 3000 x 3. How many more depends on the wall clock:
    // in lockstep the simulated boats run on past 60 s while the demo shuts down (81,822 to
    // 167,043 frames seen on one machine), so a bound above the 60 s is a bound on speed.
    assert!(n_signed >= 6 * 3_000 * 3, "{n_signed} frames");
    // The .tlog holds only frames that passed the check: every boat's positions are there,
    // 60 s at 50 Hz.
    let log = read_tlog(&out.join("demo.tlog"));
    for sysid in 1..=6u8 {
        let n = log
            .iter()
            .filter(|(_, s, _, m)| {
                *s == sysid && matches!(m, Some(MavMessage::LOCAL_POSITION_NED(_)))
            })
            .count();
        assert!(
            n >= 3_000,
            "boat {sysid}: {n} LOCAL_POSITION_NED in the tlog"
        );
    }
}
