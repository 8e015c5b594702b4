//! The simulator's scenario: home position, vessel parameters and the boats' initial poses.
//!
//! The default is the paper scenario (Xia, Sun & Xia 2022, Sec. 5): six Cybership II boats at
//! (1.4, 0.2), (0.7, 1.0), (-0.7, 1.0), (-1.3, -0.2), (-0.5, -1.5), (0.7, -1.5) m, heading
//! pi/20, Coriolis off. A TOML file may replace it; it is the project's main config format, so
//! one file drives the bridge and the simulator. Only these keys are read, the rest ignored:
//!
//! - `[vessel]`: a [`VesselParams`] table (its own keys are checked strictly).
//! - `[[boat]]`: `initial = [x_north_m, y_east_m, heading_rad]`, optional `sysid` and
//!   `tau_max = [surge_n, sway_n, yaw_n_m]`.
//! - `[sim]`: `home_lat_deg`, `home_lon_deg`, `home_alt_m`, `gps_delay_s`.
//! - `[bridge]`: `origin_lat_deg`, `origin_lon_deg` (home, unless `[sim]` gives one) and
//!   `sysid` (the default SYSID_MYGCS of every boat).

use std::path::{Path, PathBuf};

use thiserror::Error;
use toml::Value;

use crate::physics::VesselParams;

/// One boat at start.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoatInit {
    /// MAVLink system id.
    pub sysid: u8,
    /// `[x_north_m, y_east_m, heading_rad]` in the local NED frame about home.
    pub initial: [f64; 3],
    /// This boat's actuator limits [N, N, N m], if not the vessel's.
    pub tau_max: Option<[f64; 3]>,
}

/// The scenario the simulator runs.
#[derive(Debug, Clone, PartialEq)]
pub struct SimConfig {
    /// Home (EKF origin) latitude (deg).
    pub home_lat_deg: f64,
    /// Home longitude (deg).
    pub home_lon_deg: f64,
    /// Home altitude above the ellipsoid (m).
    pub home_alt_m: f64,
    /// Vessel model shared by every boat.
    pub vessel: VesselParams,
    /// Boats, in order: boat k of `--boats` is `boats[k - 1]`.
    pub boats: Vec<BoatInit>,
    /// Default SYSID_MYGCS (ArduPilot's 255 unless the config names the bridge's id).
    pub gcs_sysid: u8,
    /// Vehicle time before the fake GPS reports a 3D fix (s); 0 = at once.
    pub gps_delay_s: f64,
}

/// A config file that cannot be used.
#[derive(Debug, Error)]
pub enum ConfigError {
    /// The file cannot be read.
    #[error("{path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Not TOML.
    #[error("{path}: {source}")]
    Toml {
        /// File.
        path: PathBuf,
        /// Cause.
        source: Box<toml::de::Error>,
    },
    /// Keys that break a rule, all of them at once.
    #[error("{path}: {}", problems.join("; "))]
    Invalid {
        /// File.
        path: PathBuf,
        /// One line per problem: key and rule.
        problems: Vec<String>,
    },
}

/// The paper's initial poses (x_north_m, y_east_m); heading pi/20 for all.
pub const PAPER_POSITIONS_M: [[f64; 2]; 6] = [
    [1.4, 0.2],
    [0.7, 1.0],
    [-0.7, 1.0],
    [-1.3, -0.2],
    [-0.5, -1.5],
    [0.7, -1.5],
];

impl Default for SimConfig {
    fn default() -> Self {
        Self::paper()
    }
}

impl SimConfig {
    /// The paper scenario at ArduPilot SITL's default home (CMAC, Canberra).
    pub fn paper() -> Self {
        let heading_rad = std::f64::consts::PI / 20.0;
        Self {
            home_lat_deg: -35.363262,
            home_lon_deg: 149.165237,
            home_alt_m: 584.0,
            vessel: VesselParams::paper(),
            boats: PAPER_POSITIONS_M
                .iter()
                .enumerate()
                .map(|(i, p)| BoatInit {
                    sysid: i as u8 + 1,
                    initial: [p[0], p[1], heading_rad],
                    tau_max: None,
                })
                .collect(),
            gcs_sysid: 255,
            gps_delay_s: 0.0,
        }
    }

    /// Read a TOML file.
    ///
    /// # Errors
    /// [`ConfigError`] naming the file and every key that breaks a rule.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::from_toml_str(&text, path)
    }

    /// Parse TOML text; `path` only names the source in errors.
    ///
    /// # Errors
    /// [`ConfigError::Toml`] for bad syntax, [`ConfigError::Invalid`] listing every problem.
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let root: Value =
            text.parse::<toml::Table>()
                .map(Value::Table)
                .map_err(|e| ConfigError::Toml {
                    path: path.to_owned(),
                    source: Box::new(e),
                })?;
        let mut cfg = Self::paper();
        let mut problems = Vec::new();

        if let Some(v) = root.get("vessel") {
            match v.clone().try_into::<VesselParams>() {
                Ok(p) => cfg.vessel = p,
                Err(e) => problems.push(format!("[vessel]: {e}")),
            }
        }
        let mut home_from_sim = false;
        if let Some(sim) = root.get("sim") {
            let mut lat = None;
            let mut lon = None;
            read_f64(sim, "sim", "home_lat_deg", &mut problems, |x| lat = Some(x));
            read_f64(sim, "sim", "home_lon_deg", &mut problems, |x| lon = Some(x));
            read_f64(sim, "sim", "home_alt_m", &mut problems, |x| {
                cfg.home_alt_m = x
            });
            read_f64(sim, "sim", "gps_delay_s", &mut problems, |x| {
                cfg.gps_delay_s = x
            });
            match (lat, lon) {
                (Some(a), Some(o)) => {
                    (cfg.home_lat_deg, cfg.home_lon_deg) = (a, o);
                    home_from_sim = true;
                }
                (None, None) => {}
                _ => problems.push("[sim]: home_lat_deg and home_lon_deg go together".into()),
            }
        }
        if let Some(bridge) = root.get("bridge") {
            let mut lat = None;
            let mut lon = None;
            read_f64(bridge, "bridge", "origin_lat_deg", &mut problems, |x| {
                lat = Some(x)
            });
            read_f64(bridge, "bridge", "origin_lon_deg", &mut problems, |x| {
                lon = Some(x)
            });
            if let (Some(a), Some(o), false) = (lat, lon, home_from_sim) {
                (cfg.home_lat_deg, cfg.home_lon_deg) = (a, o);
            }
            if let Some(s) = bridge.get("sysid") {
                match s.as_integer() {
                    Some(n @ 1..=255) => cfg.gcs_sysid = n as u8,
                    _ => problems.push(format!("[bridge] sysid = {s}: must be an integer 1..=255")),
                }
            }
        }
        if let Some(boats) = root.get("boat") {
            match boats.as_array() {
                Some(arr) => {
                    cfg.boats = arr
                        .iter()
                        .enumerate()
                        .filter_map(|(i, b)| read_boat(i, b, &mut problems))
                        .collect();
                }
                None => problems.push("boat: must be an array of tables [[boat]]".into()),
            }
        }
        if !(-90.0..=90.0).contains(&cfg.home_lat_deg)
            || !(-180.0..=180.0).contains(&cfg.home_lon_deg)
        {
            problems.push(format!(
                "home ({}, {}) deg: latitude must be in -90..=90, longitude in -180..=180",
                cfg.home_lat_deg, cfg.home_lon_deg
            ));
        }
        if cfg.gps_delay_s < 0.0 {
            problems.push("[sim] gps_delay_s: must be >= 0".into());
        }
        // System ids may repeat: every boat has its own UDP port, and a swarm of more than 255
        // boats (the bridge's scale configs) has no other way with 8-bit MAVLink ids.
        if problems.is_empty() {
            Ok(cfg)
        } else {
            Err(ConfigError::Invalid {
                path: path.to_owned(),
                problems,
            })
        }
    }

    /// The first `n` boats; past the configured ones, extra boats on a 2 m grid east of the
    /// origin with the next free system ids.
    pub fn boats_for(&self, n: usize) -> Vec<BoatInit> {
        let mut out: Vec<BoatInit> = self.boats.iter().take(n).copied().collect();
        let mut next_id = 1u8;
        while out.len() < n {
            // The next free id while there is one (at most 255 tries), then ids repeat.
            for _ in 0..255 {
                if !out.iter().any(|b| b.sysid == next_id) {
                    break;
                }
                next_id = next_id.checked_add(1).unwrap_or(1);
            }
            let k = out.len() as f64;
            out.push(BoatInit {
                sysid: next_id,
                initial: [0.0, 4.0 + 2.0 * k, 0.0],
                tau_max: None,
            });
        }
        out
    }
}

fn read_f64(
    table: &Value,
    section: &str,
    key: &str,
    problems: &mut Vec<String>,
    mut set: impl FnMut(f64),
) {
    if let Some(v) = table.get(key) {
        match v.as_float().or_else(|| v.as_integer().map(|i| i as f64)) {
            Some(x) if x.is_finite() => set(x),
            _ => problems.push(format!("[{section}] {key} = {v}: must be a finite number")),
        }
    }
}

fn triple(v: Option<&Value>) -> Option<[f64; 3]> {
    v.and_then(|v| v.as_array()).and_then(|a| {
        let xs: Vec<f64> = a
            .iter()
            .filter_map(|x| x.as_float().or_else(|| x.as_integer().map(|i| i as f64)))
            .collect();
        (xs.len() == 3 && a.len() == 3 && xs.iter().all(|x| x.is_finite()))
            .then(|| [xs[0], xs[1], xs[2]])
    })
}

fn read_boat(i: usize, b: &Value, problems: &mut Vec<String>) -> Option<BoatInit> {
    let initial = triple(b.get("initial"));
    let tau_max = match b.get("tau_max") {
        None => None,
        Some(v) => match triple(Some(v)) {
            Some(t) if t.iter().all(|x| *x >= 0.0) => Some(t),
            _ => {
                problems.push(format!(
                    "[[boat]] #{} tau_max: must be [surge_n, sway_n, yaw_n_m], each >= 0",
                    i + 1
                ));
                return None;
            }
        },
    };
    let Some(initial) = initial else {
        problems.push(format!(
            "[[boat]] #{}: initial must be [x_north_m, y_east_m, heading_rad]",
            i + 1
        ));
        return None;
    };
    let sysid = match b.get("sysid") {
        None => i as u8 + 1,
        Some(v) => match v.as_integer() {
            Some(n @ 1..=255) => n as u8,
            _ => {
                problems.push(format!(
                    "[[boat]] #{} sysid = {v}: must be an integer 1..=255",
                    i + 1
                ));
                return None;
            }
        },
    };
    Some(BoatInit {
        sysid,
        initial,
        tau_max,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_is_the_paper_scenario() {
        let c = SimConfig::paper();
        assert_eq!(c.boats.len(), 6);
        assert_eq!(c.boats[3].initial[..2], [-1.3, -0.2]);
        assert!(!c.vessel.coriolis);
        assert_eq!(c.gcs_sysid, 255);
    }

    #[test]
    fn reads_the_shared_format_and_ignores_foreign_keys() {
        let text = r#"
            [bridge]
            sysid = 200
            origin_lat_deg = 10.5
            origin_lon_deg = 20.25
            gains = { k1 = 3 }
            [controller]
            k = 1.0
            [[boat]]
            sysid = 7
            initial = [1.0, 2, 0.5]
            [[boat]]
            initial = [0.0, 0.0, 0.0]
            tau_max = [1.0, 1, 0.5]
        "#;
        let c = SimConfig::from_toml_str(text, Path::new("t.toml")).unwrap();
        assert_eq!(c.gcs_sysid, 200);
        assert_eq!((c.home_lat_deg, c.home_lon_deg), (10.5, 20.25));
        assert_eq!(
            c.boats,
            vec![
                BoatInit {
                    sysid: 7,
                    initial: [1.0, 2.0, 0.5],
                    tau_max: None,
                },
                BoatInit {
                    sysid: 2,
                    initial: [0.0, 0.0, 0.0],
                    tau_max: Some([1.0, 1.0, 0.5]),
                },
            ]
        );
        let b = c.boats_for(3);
        assert_eq!(b[2].sysid, 1);
    }

    #[test]
    fn reports_every_problem_with_its_key() {
        let text = r#"
            [sim]
            home_lat_deg = 100.0
            home_lon_deg = 0.0
            [bridge]
            sysid = 0
            [[boat]]
            initial = [1.0]
        "#;
        let e = SimConfig::from_toml_str(text, Path::new("bad.toml"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("bad.toml"), "{e}");
        assert!(e.contains("[bridge] sysid"), "{e}");
        assert!(e.contains("initial"), "{e}");
        assert!(e.contains("latitude"), "{e}");
    }
}
