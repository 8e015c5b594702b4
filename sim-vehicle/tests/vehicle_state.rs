//! The boat state machine without sockets: modes, arming gates, RC mapping signs (NED),
//! timeouts, the GCS failsafe, GUIDED type_masks, parameters and stream intervals.

use std::time::Duration;

use flotilla_sim::config::SimConfig;
use flotilla_sim::vehicle::{BoatSetup, BoatVehicle, Home, Mode, Outgoing};
use mavlink::dialects::ardupilotmega::*;
use mavlink::MavHeader;

const GCS: MavHeader = MavHeader {
    system_id: 255,
    component_id: 190,
    sequence: 0,
};
const OTHER: MavHeader = MavHeader {
    system_id: 254,
    component_id: 190,
    sequence: 0,
};

fn setup(gps_delay_s: f64) -> BoatSetup {
    let c = SimConfig::paper();
    BoatSetup {
        sysid: 1,
        gcs_sysid: 255,
        home: Home {
            lat_deg: c.home_lat_deg,
            lon_deg: c.home_lon_deg,
            alt_m: c.home_alt_m,
        },
        vessel: c.vessel,
        initial: [0.0, 0.0, 0.0],
        gps_delay: Duration::from_secs_f64(gps_delay_s),
        boot_unix_us: 1_700_000_000_000_000,
        external_heartbeat: false,
    }
}

fn s(x: f64) -> Duration {
    Duration::from_secs_f64(x)
}

fn cmd(v: &mut BoatVehicle, command: MavCmd, p1: f32, p2: f32) -> Vec<Outgoing> {
    v.handle(
        &GCS,
        &MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command,
            target_system: 1,
            target_component: 1,
            param1: p1,
            param2: p2,
            ..Default::default()
        }),
    )
}

fn ack(out: &[Outgoing]) -> Option<(u16, MavResult)> {
    out.iter().find_map(|o| match o {
        Outgoing::Ack {
            command, result, ..
        } => Some((*command, *result)),
        _ => None,
    })
}

fn texts(out: &[Outgoing]) -> Vec<String> {
    out.iter()
        .filter_map(|o| match o {
            Outgoing::Msg(MavMessage::STATUSTEXT(t)) => {
                Some(t.text.to_str().unwrap_or("").to_owned())
            }
            _ => None,
        })
        .collect()
}

fn set_param(v: &mut BoatVehicle, name: &str, value: f32) -> Vec<Outgoing> {
    v.handle(
        &GCS,
        &MavMessage::PARAM_SET(PARAM_SET_DATA {
            param_value: value,
            target_system: 1,
            target_component: 1,
            param_id: name.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        }),
    )
}

fn rc(v: &mut BoatVehicle, from: &MavHeader, ch1: u16, ch3: u16, ch4: u16) {
    v.handle(
        from,
        &MavMessage::RC_CHANNELS_OVERRIDE(RC_CHANNELS_OVERRIDE_DATA {
            chan1_raw: ch1,
            chan2_raw: u16::MAX,
            chan3_raw: ch3,
            chan4_raw: ch4,
            chan5_raw: u16::MAX,
            chan6_raw: u16::MAX,
            chan7_raw: u16::MAX,
            chan8_raw: u16::MAX,
            target_system: 1,
            target_component: 1,
        }),
    );
}

fn armed_manual() -> BoatVehicle {
    let mut v = BoatVehicle::new(setup(0.0));
    v.tick(s(0.01));
    assert_eq!(
        ack(&cmd(&mut v, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0)),
        Some((400, MavResult::MAV_RESULT_ACCEPTED))
    );
    v
}

#[test]
fn boots_manual_disarmed_as_an_ardupilot_boat() {
    let v = BoatVehicle::new(setup(0.0));
    let MavMessage::HEARTBEAT(h) = v.heartbeat() else {
        panic!()
    };
    assert_eq!(h.mavtype, MavType::MAV_TYPE_SURFACE_BOAT);
    assert_eq!(h.autopilot, MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA);
    assert_eq!(h.custom_mode, 0);
    assert!(h
        .base_mode
        .contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED));
    assert!(!h
        .base_mode
        .contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED));
    assert_eq!(h.system_status, MavState::MAV_STATE_ACTIVE);
}

#[test]
fn modes_by_command_and_set_mode_others_denied() {
    let mut v = BoatVehicle::new(setup(0.0));
    let out = cmd(&mut v, MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 15.0);
    assert_eq!(ack(&out), Some((176, MavResult::MAV_RESULT_ACCEPTED)));
    assert!(matches!(
        out[..],
        [Outgoing::Ack {
            target_system: 255,
            target_component: 190,
            ..
        }]
    ));
    assert_eq!(v.mode(), Mode::Guided);
    #[allow(deprecated)]
    let out = v.handle(
        &GCS,
        &MavMessage::SET_MODE(SET_MODE_DATA {
            custom_mode: 4,
            target_system: 1,
            base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        }),
    );
    assert_eq!(ack(&out), Some((11, MavResult::MAV_RESULT_ACCEPTED)));
    assert_eq!(v.mode(), Mode::Hold);
    let MavMessage::HEARTBEAT(h) = v.heartbeat() else {
        panic!()
    };
    assert_eq!(
        (h.custom_mode, h.system_status),
        (4, MavState::MAV_STATE_STANDBY)
    );
    let out = cmd(&mut v, MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 10.0); // AUTO
    assert_eq!(ack(&out), Some((176, MavResult::MAV_RESULT_DENIED)));
    assert!(texts(&out)[0].contains("Auto"), "{:?}", texts(&out));
    assert_eq!(v.mode(), Mode::Hold);
}

#[test]
fn arming_refused_without_position_then_accepted() {
    let mut v = BoatVehicle::new(setup(2.0));
    v.tick(s(1.0));
    let out = cmd(&mut v, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0);
    assert_eq!(ack(&out), Some((400, MavResult::MAV_RESULT_FAILED)));
    assert!(texts(&out)[0].starts_with("PreArm"), "{:?}", texts(&out));
    assert!(!v.armed());
    v.tick(s(2.5));
    let out = cmd(&mut v, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0);
    assert_eq!(ack(&out), Some((400, MavResult::MAV_RESULT_ACCEPTED)));
    assert!(v.armed());
    let out = cmd(&mut v, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 0.0);
    assert_eq!(ack(&out), Some((400, MavResult::MAV_RESULT_ACCEPTED)));
    assert!(!v.armed());
    // Forced arming (2989) skips the checks.
    let mut w = BoatVehicle::new(setup(2.0));
    cmd(&mut w, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 2989.0);
    assert!(w.armed());
}

#[test]
fn rc_override_signs_in_ned() {
    // ch3 high: forward (+u, north at heading 0)
    let mut v = armed_manual();
    rc(&mut v, &GCS, 0, 1900, 0);
    v.tick(s(2.0));
    let st = *v.vessel().state();
    assert!(st.nu.x > 0.05 && st.eta.x > 0.02, "{st:?}");
    // ch4 high: starboard (+v, east at heading 0)
    let mut v = armed_manual();
    rc(&mut v, &GCS, 0, 0, 1900);
    v.tick(s(2.0));
    let st = *v.vessel().state();
    assert!(st.nu.y > 0.02 && st.eta.y > 0.01, "{st:?}");
    // ch1 high: clockwise (+r, heading grows)
    let mut v = armed_manual();
    rc(&mut v, &GCS, 1900, 0, 0);
    v.tick(s(1.0));
    let st = *v.vessel().state();
    assert!(st.nu.z > 0.05 && st.eta.z > 0.02, "{st:?}");
    // low values reverse each
    let mut v = armed_manual();
    rc(&mut v, &GCS, 1100, 1100, 1100);
    v.tick(s(2.0));
    let st = *v.vessel().state();
    assert!(st.nu.x < 0.0 && st.nu.z < 0.0, "{st:?}");
}

#[test]
fn rc_pwm_maps_to_force_about_trim() {
    let mut v = armed_manual();
    set_param(&mut v, "MOT_SLEWRATE", 0.0);
    rc(&mut v, &GCS, 1300, 1700, 1600);
    v.tick(s(0.1));
    let tau = v.vessel().tau_applied();
    // (1700-1500)/400 * 2 N; (1600-1500)/400 * 2 N; (1300-1500)/400 * 1.5 N m
    assert!(
        (tau.x - 1.0).abs() < 1e-9 && (tau.y - 0.5).abs() < 1e-9 && (tau.z + 0.75).abs() < 1e-9,
        "{tau}"
    );
    // RC3_TRIM moved: the same PWM is now neutral.
    set_param(&mut v, "RC3_TRIM", 1700.0);
    rc(&mut v, &GCS, 1300, 1700, 1600);
    v.tick(s(0.2));
    assert!(v.vessel().tau_applied().x.abs() < 1e-9);
    // FRAME_TYPE 0 (no lateral thruster): ch4 does nothing.
    set_param(&mut v, "FRAME_TYPE", 0.0);
    v.tick(s(0.3));
    assert_eq!(v.vessel().tau_applied().y, 0.0);
}

#[test]
fn overrides_from_another_sysid_are_ignored_until_it_is_sysid_mygcs() {
    let mut v = armed_manual();
    rc(&mut v, &OTHER, 1900, 1900, 1900);
    v.tick(s(1.0));
    // only the paper's ~1e-4 N disturbance moves it
    assert!(v.vessel().state().nu.norm() < 1e-4);
    assert_eq!(v.vessel().tau_applied().norm(), 0.0);
    assert_eq!(v.ignored().not_my_gcs, 1);
    set_param(&mut v, "SYSID_MYGCS", 254.0);
    rc(&mut v, &OTHER, 1500, 1900, 1500);
    v.tick(s(3.0));
    assert!(v.vessel().state().nu.x > 0.05, "{:?}", v.vessel().state());
}

#[test]
fn overrides_expire_after_rc_override_time() {
    let mut v = armed_manual();
    set_param(&mut v, "MOT_SLEWRATE", 0.0);
    set_param(&mut v, "RC_OVERRIDE_TIME", 1.0);
    rc(&mut v, &GCS, 1500, 1900, 1500);
    v.tick(s(0.99));
    assert!(v.vessel().tau_applied().x > 1.9);
    v.tick(s(1.02));
    assert_eq!(v.vessel().tau_applied().x, 0.0);
    // RC_OVERRIDE_TIME 0 disables overrides.
    set_param(&mut v, "RC_OVERRIDE_TIME", 0.0);
    rc(&mut v, &GCS, 1500, 1900, 1500);
    v.tick(s(1.2));
    assert_eq!(v.vessel().tau_applied().x, 0.0);
}

#[test]
fn manual_control_y_steers_z_throttles_x_r_ignored() {
    let mut v = armed_manual();
    set_param(&mut v, "MOT_SLEWRATE", 0.0);
    v.handle(
        &GCS,
        &MavMessage::MANUAL_CONTROL(MANUAL_CONTROL_DATA {
            x: 1000,
            y: 500,
            z: 1000,
            r: 1000,
            buttons: 0,
            target: 1,
        }),
    );
    v.tick(s(0.1));
    let tau = v.vessel().tau_applied();
    // z 1000 -> 1900 us -> +2 N; y 500 -> 1700 us -> +0.75 N m; no sway from x or r.
    assert!(
        (tau.x - 2.0).abs() < 1e-9 && (tau.z - 0.75).abs() < 1e-9 && tau.y == 0.0,
        "{tau}"
    );
    // a MANUAL_CONTROL for another boat is ignored
    let mut w = armed_manual();
    w.handle(
        &GCS,
        &MavMessage::MANUAL_CONTROL(MANUAL_CONTROL_DATA {
            z: 1000,
            target: 2,
            ..Default::default()
        }),
    );
    w.tick(s(0.5));
    assert_eq!(w.vessel().tau_applied().x, 0.0);
}

#[test]
fn hold_and_disarmed_give_zero_thrust() {
    let mut v = armed_manual();
    set_param(&mut v, "RC_OVERRIDE_TIME", -1.0);
    rc(&mut v, &GCS, 1900, 1900, 1900);
    cmd(&mut v, MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 4.0);
    v.tick(s(1.0));
    assert_eq!(v.vessel().tau_applied().norm(), 0.0);
    cmd(&mut v, MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 0.0);
    cmd(&mut v, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 0.0, 0.0);
    v.tick(s(2.0));
    assert_eq!(v.vessel().tau_applied().norm(), 0.0);
}

fn heartbeat_from(v: &mut BoatVehicle, from: &MavHeader) {
    v.handle(
        from,
        &MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            mavtype: MavType::MAV_TYPE_GCS,
            autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
            base_mode: MavModeFlag::empty(),
            system_status: MavState::MAV_STATE_ACTIVE,
            ..Default::default()
        }),
    );
}

#[test]
fn gcs_failsafe_switches_to_fs_action_and_says_so() {
    let mut v = armed_manual();
    set_param(&mut v, "FS_GCS_ENABLE", 1.0);
    // never seen: never triggers
    let out = v.tick(s(20.0));
    assert!(texts(&out).is_empty());
    assert_eq!(v.mode(), Mode::Manual);
    heartbeat_from(&mut v, &GCS);
    let out = v.tick(s(24.9));
    assert!(!texts(&out).iter().any(|t| t.contains("Failsafe")));
    let out = v.tick(s(25.1));
    assert!(
        texts(&out).iter().any(|t| t == "GCS Failsafe"),
        "{:?}",
        texts(&out)
    );
    assert_eq!(v.mode(), Mode::Hold);
    let MavMessage::HEARTBEAT(h) = v.heartbeat() else {
        panic!()
    };
    assert_eq!(h.system_status, MavState::MAV_STATE_CRITICAL);
    heartbeat_from(&mut v, &GCS);
    let out = v.tick(s(25.2));
    assert!(
        texts(&out).iter().any(|t| t == "GCS Failsafe Cleared"),
        "{:?}",
        texts(&out)
    );
    // a heartbeat from another sysid does not keep the link alive
    let mut w = armed_manual();
    set_param(&mut w, "FS_GCS_ENABLE", 1.0);
    set_param(&mut w, "FS_GCS_TIMEOUT", 2.0);
    heartbeat_from(&mut w, &GCS);
    w.tick(s(1.0));
    heartbeat_from(&mut w, &OTHER);
    w.tick(s(3.1));
    assert_eq!(w.mode(), Mode::Hold);
}

fn local_target(v: &mut BoatVehicle, mask: u16, vx: f32, vy: f32, frame: MavFrame) {
    v.handle(
        &OTHER, // SET_POSITION_TARGET is not gated by SYSID_MYGCS in Rover
        &MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
            vx,
            vy,
            type_mask: PositionTargetTypemask::from_bits_truncate(mask),
            target_system: 1,
            target_component: 1,
            coordinate_frame: frame,
            ..Default::default()
        }),
    );
}

#[test]
fn guided_velocity_target_drives_and_expires() {
    let mut v = armed_manual();
    cmd(&mut v, MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 15.0);
    // velocity north-east: the boat turns to face it and drives
    local_target(&mut v, 3559, 0.2, 0.2, MavFrame::MAV_FRAME_LOCAL_NED);
    v.tick(s(2.9));
    let st = *v.vessel().state();
    assert!(st.nu.x > 0.1, "{st:?}");
    assert!(
        (st.eta.z - std::f64::consts::FRAC_PI_4).abs() < 0.2,
        "{st:?}"
    );
    let out = v.tick(s(3.2));
    assert!(
        texts(&out).iter().any(|t| t.contains("stopping")),
        "{:?}",
        texts(&out)
    );
    v.tick(s(8.0));
    assert!(v.vessel().state().nu.x.abs() < 0.05);
    // an acceleration not masked off: ignored (mask without bits 6 and 7)
    let before = v.ignored().setpoint_rejected;
    local_target(
        &mut v,
        3559 & !0b1100_0000,
        0.2,
        0.0,
        MavFrame::MAV_FRAME_LOCAL_NED,
    );
    assert_eq!(v.ignored().setpoint_rejected, before + 1);
    // an unsupported frame: ignored
    local_target(&mut v, 3559, 0.2, 0.0, MavFrame::MAV_FRAME_GLOBAL);
    assert_eq!(v.ignored().setpoint_rejected, before + 2);
}

#[test]
fn guided_targets_ignored_outside_guided() {
    let mut v = armed_manual();
    local_target(&mut v, 3559, 0.3, 0.0, MavFrame::MAV_FRAME_LOCAL_NED);
    v.tick(s(2.0));
    assert_eq!(v.vessel().tau_applied().norm(), 0.0);
    assert!(v.vessel().state().nu.norm() < 1e-4);
    assert_eq!(v.ignored().setpoint_rejected, 1);
}

#[test]
fn guided_position_target_is_reached_and_held() {
    let mut v = armed_manual();
    cmd(&mut v, MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 15.0);
    set_param(&mut v, "WP_RADIUS", 0.3);
    v.handle(
        &GCS,
        &MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
            x: 3.0,
            y: 0.0,
            type_mask: PositionTargetTypemask::from_bits_truncate(3580),
            target_system: 1,
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            ..Default::default()
        }),
    );
    v.tick(s(30.0));
    let st = *v.vessel().state();
    assert!(
        (st.eta.x - 3.0).abs() < 0.6 && st.eta.y.abs() < 0.3,
        "{st:?}"
    );
}

#[test]
fn message_interval_changes_the_rate() {
    let mut v = BoatVehicle::new(setup(0.0));
    let count = |out: &[Outgoing]| {
        out.iter()
            .filter(|o| matches!(o, Outgoing::Msg(MavMessage::ATTITUDE(_))))
            .count()
    };
    let mut n = 0;
    for k in 1..=199 {
        n += count(&v.tick(s(k as f64 * 0.01)));
    }
    assert_eq!(n, 2, "1 Hz over 0.01..1.99 s");
    v.tick(s(2.0));
    let out = cmd(&mut v, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 30.0, 50_000.0);
    assert_eq!(ack(&out), Some((511, MavResult::MAV_RESULT_ACCEPTED)));
    let mut n = 0;
    for k in 201..=400 {
        n += count(&v.tick(s(k as f64 * 0.01)));
    }
    assert!((39..=41).contains(&n), "20 Hz over 2 s gave {n}");
    cmd(&mut v, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, 30.0, -1.0);
    let mut n = 0;
    for k in 401..=500 {
        n += count(&v.tick(s(k as f64 * 0.01)));
    }
    assert_eq!(n, 0);
}

#[test]
fn request_message_and_unknown_commands() {
    let mut v = BoatVehicle::new(setup(0.0));
    v.tick(s(0.01));
    let out = cmd(&mut v, MavCmd::MAV_CMD_REQUEST_MESSAGE, 148.0, 0.0);
    assert_eq!(ack(&out), Some((512, MavResult::MAV_RESULT_ACCEPTED)));
    let caps = out.iter().find_map(|o| match o {
        Outgoing::Msg(MavMessage::AUTOPILOT_VERSION(a)) => Some(a.capabilities),
        _ => None,
    });
    let caps = caps.expect("AUTOPILOT_VERSION sent");
    assert!(caps.contains(MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2));
    assert!(
        caps.contains(MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
    );
    let out = cmd(&mut v, MavCmd::MAV_CMD_REQUEST_MESSAGE, 242.0, 0.0);
    assert!(out
        .iter()
        .any(|o| matches!(o, Outgoing::Msg(MavMessage::HOME_POSITION(_)))));
    let out = cmd(&mut v, MavCmd::MAV_CMD_DO_FLIGHTTERMINATION, 1.0, 0.0);
    assert_eq!(ack(&out), Some((185, MavResult::MAV_RESULT_UNSUPPORTED)));
    assert_eq!(
        v.handle_unknown_command(&GCS, 65000, 1),
        vec![Outgoing::Ack {
            command: 65000,
            result: MavResult::MAV_RESULT_UNSUPPORTED,
            target_system: 255,
            target_component: 190,
        }]
    );
    // a command for boat 2 is not for this boat
    let out = v.handle(
        &GCS,
        &MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
            target_system: 2,
            param1: 1.0,
            ..Default::default()
        }),
    );
    assert!(out.is_empty() && !v.armed());
    assert_eq!(v.ignored().other_target, 1);
}

#[test]
fn params_list_read_set_and_effects() {
    let mut v = BoatVehicle::new(setup(0.0));
    let out = v.handle(
        &GCS,
        &MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
        }),
    );
    let names: Vec<String> = out
        .iter()
        .filter_map(|o| match o {
            Outgoing::Msg(MavMessage::PARAM_VALUE(p)) => {
                Some(p.param_id.to_str().unwrap().to_owned())
            }
            _ => None,
        })
        .collect();
    for n in [
        "SYSID_THISMAV",
        "SYSID_MYGCS",
        "FRAME_CLASS",
        "FRAME_TYPE",
        "RC_OVERRIDE_TIME",
        "FS_GCS_ENABLE",
        "FS_GCS_TIMEOUT",
        "FS_ACTION",
        "GUID_TIMEOUT",
        "RC1_MIN",
        "RC3_MAX",
        "RC4_TRIM",
        "SIM_TAU_MAX_X",
    ] {
        assert!(names.iter().any(|x| x == n), "{n} missing from {names:?}");
    }
    let out = set_param(&mut v, "FS_GCS_TIMEOUT", 7.5);
    match &out[..] {
        [Outgoing::Msg(MavMessage::PARAM_VALUE(p))] => assert_eq!(p.param_value, 7.5),
        other => panic!("{other:?}"),
    }
    assert!(set_param(&mut v, "NOT_A_PARAM", 1.0).is_empty());
    // SIM_TAU_MAX_X halves the force a full stick gives
    let mut w = armed_manual();
    set_param(&mut w, "MOT_SLEWRATE", 0.0);
    set_param(&mut w, "SIM_TAU_MAX_X", 1.0);
    rc(&mut w, &GCS, 1500, 1900, 1500);
    w.tick(s(0.5));
    assert!((w.vessel().tau_applied().x - 1.0).abs() < 1e-9);
    // FRAME_CLASS 1: a rover
    set_param(&mut w, "FRAME_CLASS", 1.0);
    let MavMessage::HEARTBEAT(h) = w.heartbeat() else {
        panic!()
    };
    assert_eq!(h.mavtype, MavType::MAV_TYPE_GROUND_ROVER);
}

#[test]
fn empty_mission() {
    let mut v = BoatVehicle::new(setup(0.0));
    let out = v.handle(
        &GCS,
        &MavMessage::MISSION_REQUEST_LIST(MISSION_REQUEST_LIST_DATA {
            target_system: 1,
            target_component: 1,
        }),
    );
    match &out[..] {
        [Outgoing::Msg(MavMessage::MISSION_COUNT(c))] => {
            assert_eq!((c.count, c.target_system), (0, 255))
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn position_is_wgs84_about_home() {
    let mut c = setup(0.0);
    c.initial = [100.0, 50.0, 0.0];
    let home = c.home;
    let v = BoatVehicle::new(c);
    let (lat, lon, _) = v.geodetic();
    // 100 m north ~ 9.0e-4 deg; 50 m east at -35.36 deg ~ 5.5e-4 deg.
    let dlat_m = (lat - home.lat_deg).to_radians() * 6_356_752.0;
    let dlon_m = (lon - home.lon_deg).to_radians() * 6_378_137.0 * home.lat_deg.to_radians().cos();
    assert!((dlat_m - 100.0).abs() < 0.7, "{dlat_m}");
    assert!((dlon_m - 50.0).abs() < 0.3, "{dlon_m}");
}

#[test]
fn set_attitude_target_thrust_is_speed_and_quaternion_is_heading() {
    let mut v = armed_manual();
    cmd(&mut v, MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 15.0);
    // heading east (yaw pi/2): q = [cos(pi/4), 0, 0, sin(pi/4)]; thrust 0.1 x WP_SPEED 2 = 0.2 m/s
    let h = std::f32::consts::FRAC_PI_4;
    let msg = |mask: u8, rate: f32| {
        MavMessage::SET_ATTITUDE_TARGET(SET_ATTITUDE_TARGET_DATA {
            q: [h.cos(), 0.0, 0.0, h.sin()],
            body_yaw_rate: rate,
            thrust: 0.1,
            target_system: 1,
            target_component: 1,
            type_mask: AttitudeTargetTypemask::from_bits_truncate(mask),
            ..Default::default()
        })
    };
    // resent every second, as a controller does within GUID_TIMEOUT
    for k in 0..5 {
        v.handle(&GCS, &msg(4, 0.0));
        v.tick(s(1.0 + k as f64));
    }
    let st = *v.vessel().state();
    assert!(
        (st.eta.z - std::f64::consts::FRAC_PI_2).abs() < 0.15,
        "{st:?}"
    );
    assert!(st.nu.x > 0.1, "{st:?}");
    // THROTTLE_IGNORE set: not taken
    let before = v.ignored().setpoint_rejected;
    v.handle(&GCS, &msg(4 | 64, 0.0));
    assert_eq!(v.ignored().setpoint_rejected, before + 1);
    // yaw-rate bit clear: body_yaw_rate is the turn-rate target
    v.handle(&GCS, &msg(0, -0.3));
    v.tick(s(6.5));
    assert!(v.vessel().state().nu.z < -0.2, "{:?}", v.vessel().state());
}

#[test]
fn global_int_position_target_goes_there() {
    let mut v = armed_manual();
    cmd(&mut v, MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 15.0);
    set_param(&mut v, "WP_RADIUS", 0.3);
    // 3 m east of home
    let home = setup(0.0).home;
    let lon =
        home.lon_deg + (3.0f64 / (6_378_137.0 * home.lat_deg.to_radians().cos())).to_degrees();
    v.handle(
        &GCS,
        &MavMessage::SET_POSITION_TARGET_GLOBAL_INT(SET_POSITION_TARGET_GLOBAL_INT_DATA {
            lat_int: (home.lat_deg * 1e7).round() as i32,
            lon_int: (lon * 1e7).round() as i32,
            type_mask: PositionTargetTypemask::from_bits_truncate(3580),
            target_system: 1,
            coordinate_frame: MavFrame::MAV_FRAME_GLOBAL,
            ..Default::default()
        }),
    );
    v.tick(s(30.0));
    let st = *v.vessel().state();
    assert!(
        (st.eta.y - 3.0).abs() < 0.6 && st.eta.x.abs() < 0.3,
        "{st:?}"
    );
}
