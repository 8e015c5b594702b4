//! A boat that would silently ignore the bridge is refused, with the parameter to set, and
//! never commanded: flotilla-sim boats whose SYSID_MYGCS is ArduPilot's default 255.

use std::time::Duration;

use flotilla_tests::{
    config_for, read_tlog, repo_root, scratch_dir, start_bridge, start_sim, Gcs, MavMessage,
};

#[test]
fn boat_with_wrong_sysid_mygcs_is_refused_naming_the_parameter() {
    let dir = scratch_dir("refusal");
    let text = std::fs::read_to_string(repo_root().join("config/sim-swarm.toml")).unwrap();
    // The simulator takes SYSID_MYGCS from [bridge] sysid: without it, it keeps 255.
    let sim_text = text.replace("sysid = 200 ", "# sysid = 200 ");
    assert_ne!(sim_text, text);
    let sim_cfg = dir.join("sim.toml");
    std::fs::write(&sim_cfg, &sim_text).unwrap();
    let sim = start_sim(2, &["--config", sim_cfg.to_str().unwrap()]);
    // A two-boat bridge config: the first two boats of the swarm.
    let two = {
        let starts: Vec<usize> = text.match_indices("\n[[boat]]").map(|(i, _)| i).collect();
        let bridge = text.find("\n[bridge]").unwrap();
        format!("{}{}", &text[..starts[2]], &text[bridge..])
    };
    let tlog = dir.join("run.tlog");
    let cfg = dir.join("run.toml");
    std::fs::write(
        &cfg,
        config_for(&two, &sim.boats, &["udpin:127.0.0.1:0"], Some(&tlog)),
    )
    .unwrap();
    let mut bridge = start_bridge(&cfg, 1, &["--arm"]);
    let mut gcs = Gcs::new(bridge.gcs[0], 255);
    let refused = gcs
        .recv_until(Duration::from_secs(20), |rx| match &rx.msg {
            Some(MavMessage::STATUSTEXT(s)) => s.text.to_str().unwrap_or("").contains("refused"),
            _ => false,
        })
        .expect("a STATUSTEXT saying the boat is refused");
    let Some(MavMessage::STATUSTEXT(s)) = &refused.msg else {
        unreachable!()
    };
    let text = s.text.to_str().unwrap_or("").to_owned();
    assert!(text.contains("SYSID_MYGCS"), "{text}");
    // Two more seconds: still nothing sent that would drive or arm a boat.
    let _ = gcs.recv_for(Duration::from_secs(2));
    bridge.proc.interrupt();
    bridge.proc.wait_timeout(Duration::from_secs(5));
    let log = read_tlog(&tlog);
    let driving = log.iter().filter(|(_, s, _, m)| {
        *s == 200
            && matches!(
                m,
                Some(MavMessage::RC_CHANNELS_OVERRIDE(_) | MavMessage::MANUAL_CONTROL(_))
            )
    });
    assert_eq!(driving.count(), 0, "overrides sent to a refused boat");
    let arming = log.iter().filter(|(_, s, _, m)| {
        *s == 200
            && matches!(m, Some(MavMessage::COMMAND_LONG(c))
                if c.command == mavlink::dialects::ardupilotmega::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM)
    });
    assert_eq!(arming.count(), 0, "a refused boat was armed");
}
