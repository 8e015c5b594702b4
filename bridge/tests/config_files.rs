//! Every config under config/ parses; every bad config under tests/bad-configs/ is refused
//! with the message fragments in its `.expect` file (one fragment a line), and the message
//! names the file.

use std::path::{Path, PathBuf};

use flotilla::config::Config;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn files(dir: &Path, ext: &str) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.expect("directory entry").path())
        .filter(|p| p.extension().is_some_and(|x| x == ext))
        .collect();
    v.sort();
    v
}

#[test]
fn every_config_file_parses() {
    let configs = files(&repo().join("config"), "toml");
    assert!(
        configs.iter().any(|p| p.ends_with("paper.toml")),
        "config/paper.toml missing"
    );
    assert!(configs.iter().any(|p| p.ends_with("paper-heading.toml")));
    for path in configs {
        if let Err(e) = Config::load(&path) {
            panic!("{e}");
        }
    }
}

#[test]
fn embedded_paper_config_is_the_file_and_the_spec_scenario() {
    let file = Config::load(repo().join("config/paper.toml")).expect("paper.toml");
    let paper = Config::paper();
    assert_eq!(file.boats, paper.boats);
    assert_eq!(file.controller, paper.controller);
    assert_eq!(file.scenario, paper.scenario);
    assert_eq!(file.vessel, paper.vessel);
    // The spec's scenario: six boats, graph, offsets, heading pi/20, paper gains.
    assert_eq!(paper.boats.len(), 6);
    assert_eq!(paper.graph, flotilla::control::Graph::paper());
    assert_eq!(paper.controller.gains, flotilla::control::Gains::paper());
    assert_eq!(
        paper.controller.rbf,
        flotilla::control::RbfParams::default()
    );
    for b in &paper.boats {
        let psi0 = b.initial.expect("initial").z;
        assert!((psi0 - std::f64::consts::PI / 20.0).abs() < 1e-15);
    }
    assert_eq!(
        paper.boats[5].offset,
        nalgebra::Vector3::new(0.6, -1.2, 0.0)
    );
    assert!(!paper.vessel.coriolis);
    assert_eq!(paper.vessel.tau_max, [2.0, 2.0, 1.5]);
    assert_eq!(
        (paper.scenario.duration_s, paper.scenario.step_s),
        (400.0, 0.001)
    );
}

#[test]
fn heading_variant_differs_only_in_heading_and_its_barrier() {
    let paper = Config::paper();
    let heading =
        Config::load(repo().join("config/paper-heading.toml")).expect("paper-heading.toml");
    assert_eq!(
        heading.controller.gains.k_b,
        nalgebra::Vector3::new(0.6, 0.6, 0.8)
    );
    for (a, b) in paper.boats.iter().zip(&heading.boats) {
        let (ia, ib) = (a.initial.expect("initial"), b.initial.expect("initial"));
        assert_eq!(ia.xy(), ib.xy());
        assert!((ib.z - std::f64::consts::PI / 5.0).abs() < 1e-15);
        assert_eq!(a.offset, b.offset);
    }
}

#[test]
fn every_bad_config_is_refused_with_its_message() {
    let dir = repo().join("tests/bad-configs");
    let bad = files(&dir, "toml");
    assert!(bad.len() >= 20, "only {} bad configs", bad.len());
    for expect in files(&dir, "expect") {
        assert!(
            expect.with_extension("toml").exists(),
            "{} has no .toml",
            expect.display()
        );
    }
    let mut failures = Vec::new();
    for path in &bad {
        let expect_path = path.with_extension("expect");
        let expect = std::fs::read_to_string(&expect_path)
            .unwrap_or_else(|e| panic!("{}: {e}", expect_path.display()));
        let fragments: Vec<&str> = expect.lines().filter(|l| !l.trim().is_empty()).collect();
        assert!(!fragments.is_empty(), "{} is empty", expect_path.display());
        match Config::load(path) {
            Ok(_) => failures.push(format!("{}: accepted", path.display())),
            Err(e) => {
                let msg = e.to_string();
                if !msg.contains(&path.display().to_string()) {
                    failures.push(format!(
                        "{}: message does not name the file:\n{msg}",
                        path.display()
                    ));
                }
                for f in fragments {
                    if !msg.contains(f) {
                        failures.push(format!("{}: message lacks \"{f}\":\n{msg}", path.display()));
                    }
                }
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n\n"));
}

#[test]
fn validate_reports_every_problem_at_once() {
    let path = repo().join("tests/bad-configs/many-problems.toml");
    let err = Config::load(&path).expect_err("refused");
    assert_eq!(err.problems.len(), 5, "{err}");
}

#[test]
fn a_missing_file_is_refused_with_its_name() {
    let err = Config::load("no/such/config.toml").expect_err("refused");
    assert!(err.to_string().contains("no/such/config.toml"), "{err}");
}
