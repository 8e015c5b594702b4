//! A boat reached over TCP (`tcp:HOST:PORT`), as through mavlink-router or SITL's tcp:5760:
//! six flotilla-sim boats in lockstep, boat 3 behind a TCP-to-UDP forwarder that writes the
//! boat's datagrams to the bridge in 7-byte pieces (so the bridge's reads split frames). The
//! bridge must arm it, put it in MANUAL, drive it with RC overrides and bring it into its slot.

use std::time::Duration;

use flotilla_tests::{
    config_for, read_tlog, repo_root, scratch_dir, start_bridge, start_sim, tlog_seq_gaps, Gcs,
    MavMessage, TcpForwarder,
};
use mavlink::dialects::ardupilotmega::MavModeFlag;

#[test]
fn boat_over_tcp_is_armed_driven_and_reaches_its_slot() {
    let dir = scratch_dir("tcp");
    let text = std::fs::read_to_string(repo_root().join("config/sim-swarm.toml")).unwrap();
    let sim_cfg = dir.join("sim.toml");
    std::fs::write(&sim_cfg, &text).unwrap();
    let sim = start_sim(
        6,
        &[
            "--lockstep",
            "--lockstep-step-ms",
            "5",
            "--config",
            sim_cfg.to_str().unwrap(),
        ],
    );
    let fwd = TcpForwarder::new(sim.boats[2]);
    let tlog = dir.join("run.tlog");
    let cfg = dir.join("run.toml");
    let udp3 = format!("endpoint = \"udpout:{}\"", sim.boats[2]);
    let run = config_for(&text, &sim.boats, &["udpin:127.0.0.1:0"], Some(&tlog));
    assert!(run.contains(&udp3));
    let run = run.replace(&udp3, &format!("endpoint = \"tcp:{}\"", fwd.addr));
    std::fs::write(&cfg, run).unwrap();
    let mut bridge = start_bridge(
        &cfg,
        1,
        &["--arm", "--lockstep", "--set-param", "MOT_SLEWRATE=0"],
    );
    let mut gcs = Gcs::new(bridge.gcs[0], 255);

    // Boat 3's own heartbeat, forwarded from the TCP link: MANUAL (0) and armed.
    let hb = gcs.recv_until(Duration::from_secs(60), |rx| {
        matches!(&rx.msg, Some(MavMessage::HEARTBEAT(h))
            if rx.sysid == 3 && rx.compid == 1 && h.custom_mode == 0
                && h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED))
    });
    assert!(
        hb.is_some(),
        "boat 3 (over TCP) armed in MANUAL within 60 s"
    );

    // Driven into its slot: the bridge's own tracking error for boat 3 below 5 cm (the UDP
    // e2e runs settle within 5 cm in 6-9 s of vehicle time), and its barrier never near 1.
    let mut blf_max = 0.0_f32;
    let mut err_last = f32::NAN;
    let settled = gcs.recv_until(Duration::from_secs(90), |rx| {
        let Some(MavMessage::NAMED_VALUE_FLOAT(v)) = &rx.msg else {
            return false;
        };
        match v.name.to_str().unwrap_or("") {
            "b3_blf" => blf_max = blf_max.max(v.value),
            "b3_err" => err_last = v.value,
            _ => {}
        }
        err_last < 0.05
    });
    assert!(
        settled.is_some(),
        "boat 3 within 5 cm of its slot within 90 s (last error {err_last} m)"
    );
    assert!(blf_max < 1.0, "boat 3's barrier ratio reached {blf_max}");
    drop(gcs);
    bridge.proc.interrupt();
    bridge.proc.wait_timeout(Duration::from_secs(5));

    let log = read_tlog(&tlog);
    let driving = log
        .iter()
        .filter(|(_, _, _, m)| {
            matches!(m, Some(MavMessage::RC_CHANNELS_OVERRIDE(rc))
                if rc.target_system == 3 && [rc.chan1_raw, rc.chan3_raw, rc.chan4_raw] != [1500; 3])
        })
        .count();
    assert!(driving > 100, "non-neutral overrides to boat 3: {driving}");
    let poses = |sysid: u8| {
        log.iter()
            .filter(|(_, s, _, m)| {
                *s == sysid && matches!(m, Some(MavMessage::LOCAL_POSITION_NED(_)))
            })
            .count()
    };
    // Every frame split across reads must be reassembled, not dropped: no gap in boat 3's
    // sequence numbers in the tlog (what the bridge received over TCP, 7-byte pieces).
    let (tcp, udp) = (poses(3), poses(2));
    let gaps = tlog_seq_gaps(&tlog);
    let (frames3, lost3) = gaps.get(&(3, 1)).copied().unwrap_or((0, 0));
    eprintln!(
        "boat 3 over TCP: {frames3} frames, {lost3} missing by seq, {tcp} poses (boat 2 over \
         UDP: {udp}); non-neutral overrides to boat 3: {driving}; boat 3 blf max {blf_max}"
    );
    assert!(tcp > 100, "boat 3 poses received over TCP: {tcp}");
    assert_eq!(
        lost3, 0,
        "frames from boat 3 lost on the TCP link ({frames3} received)"
    );
    let accepted = fwd.accepted.load(std::sync::atomic::Ordering::Relaxed);
    assert_eq!(
        accepted, 1,
        "TCP connections (a reconnect means the link dropped)"
    );
}
