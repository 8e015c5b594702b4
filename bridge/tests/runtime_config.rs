//! The example configs in config/ parse into run settings, and run-only mistakes are refused
//! with the key that is wrong.

use flotilla::config::Config;
use flotilla::runtime::cli::settings_from_config;
use flotilla::runtime::output::Profile;
use flotilla::runtime::settings::OnBoatLost;
use flotilla::runtime::wire::Endpoint;

fn repo(path: &str) -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(path)
}

#[test]
fn sim_swarm_config_parses_into_six_boats() {
    let cfg = Config::load(repo("config/sim-swarm.toml")).expect("config/sim-swarm.toml is valid");
    let s = settings_from_config(&cfg).expect("run settings");
    assert_eq!(s.boats.len(), 6);
    assert_eq!(s.bridge_sysid, 200);
    for (i, b) in s.boats.iter().enumerate() {
        assert_eq!(usize::from(b.sysid), i + 1);
        assert_eq!(b.profile, Profile::RcOverride);
        let port = 14560 + u16::try_from(i).unwrap();
        assert_eq!(
            b.endpoint,
            Endpoint::UdpOut(format!("127.0.0.1:{port}").parse().unwrap())
        );
    }
    assert_eq!(
        s.gcs,
        vec![Endpoint::UdpIn("127.0.0.1:14550".parse().unwrap())]
    );
    assert_eq!(s.telemetry_rate_hz, 200.0);
}

#[test]
fn real_omni_boats_config_shares_one_radio_link() {
    let cfg = Config::load(repo("config/real-omni-boats.toml"))
        .expect("config/real-omni-boats.toml is valid");
    let s = settings_from_config(&cfg).expect("run settings");
    assert_eq!(s.boats.len(), 3);
    assert!(s.boats.iter().all(|b| b.endpoint == s.boats[0].endpoint));
    assert_eq!(s.on_boat_lost, OnBoatLost::Stop);
    assert_eq!(
        s.boats.iter().map(|b| b.sysid).collect::<Vec<_>>(),
        vec![11, 12, 13]
    );
}

#[test]
fn paper_config_without_endpoints_is_refused_naming_each_key() {
    let err = settings_from_config(&Config::paper()).expect_err("no endpoints in paper.toml");
    let keys: Vec<&str> = err.problems.iter().map(|p| p.key.as_str()).collect();
    for i in 1..=6 {
        assert!(
            keys.contains(&format!("boat[{i}].endpoint").as_str()),
            "{keys:?}"
        );
    }
}

#[test]
fn run_only_mistakes_name_their_keys() {
    let text = std::fs::read_to_string(repo("config/sim-swarm.toml")).unwrap();
    let text = text
        .replacen("output = \"rc-override\"", "output = \"thrusters\"", 1)
        .replacen(
            "endpoint = \"udpout:127.0.0.1:14561\"",
            "endpoint = \"udpout:nowhere\"",
            1,
        )
        .replace("on_boat_lost = \"continue\"", "on_boat_lost = \"panic\"");
    let problems = match Config::from_toml_str(&text, "edited") {
        // The shared config may already refuse some of these itself: fine, it names them.
        Err(e) => e.problems.into_iter().map(|p| p.key).collect::<Vec<_>>(),
        Ok(cfg) => settings_from_config(&cfg)
            .expect_err("refused")
            .problems
            .into_iter()
            .map(|p| p.key)
            .collect(),
    };
    for key in ["boat[1].output", "boat[2].endpoint", "bridge.on_boat_lost"] {
        assert!(
            problems.iter().any(|k| k == key),
            "{key} not in {problems:?}"
        );
    }
}
