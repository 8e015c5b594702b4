//! The scale scenario generator (`flotilla scale-config`, bridge/src/scale.rs): every generated
//! config passes the config's own validation (A1, A5) and the run-only rules, and, checked here
//! independently, its graph is reachable from the leader with in-degree <= D, its boats start
//! inside half the barrier, and (endpoint, sysid) tells every boat apart.

use std::collections::{BTreeSet, VecDeque};

use flotilla::config::{first_errors, Config};
use flotilla::control::Vec3;
use flotilla::runtime::cli::settings_from_config;
use flotilla::scale::{
    config_text, lattice, max_in_degree, LeaderAccess, ScaleError, ScaleParams, SYSID_CYCLE,
};

/// Only the first row hearing the leader: the graph the checks below find hardest (the
/// default, every boat hearing it, is checked in `scale_every_boat_hears_the_leader_by_default`).
fn params(boats: usize, degree: usize) -> ScaleParams {
    ScaleParams {
        boats,
        degree,
        leader: LeaderAccess::FirstRow,
        ..ScaleParams::default()
    }
}

fn generated(boats: usize, degree: usize) -> Config {
    generated_with(&params(boats, degree))
}

fn generated_with(p: &ScaleParams) -> Config {
    let text = config_text(p).expect("generated");
    Config::from_toml_str(&text, "scale")
        .unwrap_or_else(|e| panic!("N={} D={}: {e}", p.boats, p.degree))
}

/// Every boat's z1 at t = 0 is inside half its barrier (A5).
fn assert_initial_inside_half_the_barrier(cfg: &Config) {
    let etas: Vec<Vec3> = cfg
        .boats
        .iter()
        .map(|b| b.initial.expect("initial"))
        .collect();
    let offsets: Vec<Vec3> = cfg.boats.iter().map(|b| b.offset).collect();
    let eta_d = cfg.leader.sample(0.0).eta_d;
    let k_b = cfg.controller.gains.k_b;
    for (i, z1) in first_errors(&cfg.graph, &etas, &offsets, &eta_d)
        .iter()
        .enumerate()
    {
        for l in 0..3 {
            assert!(
                z1[l].abs() < 0.5 * k_b[l],
                "N={} boat {i} axis {l}: |z1| = {} >= k_b / 2 = {}",
                cfg.boats.len(),
                z1[l].abs(),
                0.5 * k_b[l]
            );
        }
    }
}

/// Boats reached from the leader along "i hears j" edges (information flows j -> i).
fn reached(cfg: &Config) -> Vec<bool> {
    let n = cfg.boats.len();
    let mut seen: Vec<bool> = cfg.boats.iter().map(|b| b.hears_leader).collect();
    let mut queue: VecDeque<usize> = (0..n).filter(|i| seen[*i]).collect();
    while let Some(j) = queue.pop_front() {
        for (i, b) in cfg.boats.iter().enumerate() {
            if !seen[i] && b.hears.contains(&j) {
                seen[i] = true;
                queue.push_back(i);
            }
        }
    }
    seen
}

#[test]
fn scale_graph_is_reachable_from_the_leader_with_bounded_in_degree() {
    for &n in &[1usize, 2, 7, 10, 50, 100, 257, 1000] {
        for &d in &[1usize, 2, 4, 12] {
            let cfg = generated(n, d);
            assert_eq!(cfg.boats.len(), n);
            assert!(
                reached(&cfg).iter().all(|r| *r),
                "N={n} D={d}: unreachable boat"
            );
            assert!(max_in_degree(&cfg.graph) <= d, "N={n} D={d}");
            for (i, b) in cfg.boats.iter().enumerate() {
                // Edges point back in lattice order (acyclic), no repeats.
                assert!(
                    b.hears.iter().all(|j| *j < i),
                    "boat {i} hears a later boat"
                );
                let distinct: BTreeSet<_> = b.hears.iter().collect();
                assert_eq!(distinct.len(), b.hears.len());
                // Past the first boat everybody hears another boat; past the first row and
                // off the border columns, the four nearest (ahead, left, both diagonals) are
                // all earlier, so D <= 4 is reached exactly.
                if i > 0 {
                    assert!(!b.hears.is_empty(), "N={n} D={d} boat {i} hears no boat");
                }
                let w = (1..=n).find(|w| w * w >= n).expect("width");
                let (row, col) = (i / w, i % w);
                if row > 0 && col > 0 && col + 1 < w {
                    assert!(
                        b.hears.len() >= d.min(4),
                        "N={n} D={d} boat {i}: {:?}",
                        b.hears
                    );
                }
            }
        }
    }
}

#[test]
fn scale_degree_is_used_when_the_lattice_allows_it() {
    let cfg = generated(1000, 4);
    assert_eq!(max_in_degree(&cfg.graph), 4);
    let edges: usize = cfg.boats.iter().map(|b| b.hears.len()).sum();
    // 32 rows x 32 columns minus the edges the first row and the border columns lack.
    assert!(edges > 1000 * 4 * 9 / 10, "{edges} edges");
    let leaders = cfg.boats.iter().filter(|b| b.hears_leader).count();
    assert_eq!(
        leaders, 32,
        "the first row of a 32-wide lattice hears the leader"
    );
}

#[test]
fn scale_initial_state_is_inside_half_the_barrier() {
    for &(n, d) in &[(10usize, 1usize), (100, 2), (1000, 4), (200, 12)] {
        let cfg = generated(n, d);
        assert_initial_inside_half_the_barrier(&cfg);
        let k_b = cfg.controller.gains.k_b;
        // Slots are farther apart than the barrier and the paper's 1.2 m.
        let s = lattice(&params(n, d), [k_b.x, k_b.y, k_b.z], [0.0; 3]).expect("lattice");
        for i in 1..n.min(50) {
            let (a, b) = (s.offsets[i - 1], s.offsets[i]);
            let dist = ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt();
            assert!(dist > 1.2 && dist > k_b.x, "slots {i}: {dist} m");
        }
    }
}

#[test]
fn scale_sysids_repeat_only_on_distinct_endpoints_and_the_bridge_accepts_them() {
    let cfg = generated(1000, 2);
    let keys: BTreeSet<(String, u8)> = cfg
        .boats
        .iter()
        .map(|b| {
            (
                b.endpoint.clone().expect("endpoint"),
                b.sysid.expect("sysid"),
            )
        })
        .collect();
    assert_eq!(keys.len(), 1000);
    let endpoints: BTreeSet<&str> = cfg
        .boats
        .iter()
        .filter_map(|b| b.endpoint.as_deref())
        .collect();
    assert_eq!(endpoints.len(), 1000, "one endpoint per boat");
    let ids: BTreeSet<u8> = cfg.boats.iter().filter_map(|b| b.sysid).collect();
    assert_eq!(ids.len(), SYSID_CYCLE);
    let bridge = cfg.bridge.as_ref().expect("[bridge]");
    assert!(!ids.contains(&bridge.sysid));
    let s = settings_from_config(&cfg).expect("run settings");
    assert_eq!(s.boats.len(), 1000);
    assert_eq!(s.telemetry_rate_hz, 20.0);
}

#[test]
fn scale_same_sysid_on_one_endpoint_is_still_refused() {
    let text = config_text(&params(3, 1)).expect("generated");
    // Put boat 2 on boat 1's endpoint: ids 1 and 2 differ, accepted; then give it id 1.
    let text = text.replacen("udpout:127.0.0.1:14561", "udpout:127.0.0.1:14560", 1);
    Config::from_toml_str(&text, "shared").expect("shared endpoint, distinct ids");
    let text = text.replacen("sysid = 2\n", "sysid = 1\n", 1);
    let e = Config::from_toml_str(&text, "dup").expect_err("same id on one endpoint");
    assert!(e.to_string().contains("duplicate sysid 1"), "{e}");
}

#[test]
fn scale_bad_parameters_are_refused() {
    assert_eq!(
        config_text(&params(0, 2)),
        Err(ScaleError::NoBoats { boats: 0 })
    );
    assert!(matches!(
        config_text(&params(10, 0)),
        Err(ScaleError::Degree { degree: 0, .. })
    ));
    let mut p = params(10, 1);
    p.sim_port = 65530;
    assert!(matches!(config_text(&p), Err(ScaleError::Ports { .. })));
    let mut p = params(10, 1);
    p.telemetry_hz = 0.0;
    assert!(matches!(
        config_text(&p),
        Err(ScaleError::NotPositive { .. })
    ));
}

#[test]
fn scale_relay_boats_point_at_the_relay() {
    let mut p = params(5, 1);
    p.relay_first = 2;
    p.relay_port = 30000;
    let cfg = Config::from_toml_str(&config_text(&p).expect("text"), "relay").expect("valid");
    let eps: Vec<&str> = cfg
        .boats
        .iter()
        .filter_map(|b| b.endpoint.as_deref())
        .collect();
    assert_eq!(
        eps,
        [
            "udpout:127.0.0.1:30000",
            "udpout:127.0.0.1:30001",
            "udpout:127.0.0.1:14562",
            "udpout:127.0.0.1:14563",
            "udpout:127.0.0.1:14564"
        ]
    );
}

#[test]
fn scale_every_boat_hears_the_leader_by_default() {
    let cfg = generated_with(&ScaleParams {
        boats: 1000,
        degree: 2,
        ..ScaleParams::default()
    });
    assert!(cfg.boats.iter().all(|b| b.hears_leader));
    assert_eq!(
        max_in_degree(&cfg.graph),
        2,
        "boats still hear up to D boats"
    );
    // With the leader term the initial z1 is still inside half the barrier (A5).
    assert_initial_inside_half_the_barrier(&cfg);
}
