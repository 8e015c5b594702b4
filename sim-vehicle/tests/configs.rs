//! Every file under config/ (the project's shared format) drives the simulator too.

use std::path::Path;

use flotilla_sim::config::SimConfig;

#[test]
fn every_project_config_loads() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).expect("config/ exists") {
        let path = entry.expect("readable entry").path();
        if path.extension().is_some_and(|e| e == "toml") {
            let c = SimConfig::load(&path).unwrap_or_else(|e| panic!("{e}"));
            assert!(!c.boats.is_empty(), "{}: no boats", path.display());
            n += 1;
        }
    }
    assert!(n > 0, "no config files in {}", dir.display());
}

#[test]
fn paper_config_matches_the_built_in_scenario_and_names_the_bridge() {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/paper.toml");
    if !path.exists() {
        return; // written by another part of the project; the test above covers what exists
    }
    let c = SimConfig::load(&path).unwrap();
    let p = SimConfig::paper();
    assert_eq!(c.boats.len(), 6);
    for (a, b) in c.boats.iter().zip(&p.boats) {
        assert_eq!(a.sysid, b.sysid);
        for k in 0..3 {
            assert!(
                (a.initial[k] - b.initial[k]).abs() < 1e-12,
                "{a:?} vs {b:?}"
            );
        }
    }
    assert_ne!(c.gcs_sysid, 255, "[bridge] sysid becomes SYSID_MYGCS");
}
