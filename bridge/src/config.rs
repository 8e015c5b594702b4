//! The one TOML configuration behind `flotilla simulate`, `flotilla run` and `flotilla demo`.
//!
//! `config/paper.toml` documents every key with its unit and default. Loading is "parse, don't
//! validate": the text goes into `#[serde(deny_unknown_fields)]` raw structs section by section
//! (so an unknown key, a missing key or a wrong type in one section does not hide the problems
//! of the others), then one validation pass checks every rule and reports every problem at once
//! as a [`ConfigError`] naming the file, the dotted key (`boat[3].offset`, `controller.k_b`) and
//! the rule. Only a config without problems becomes a typed [`Config`].
//!
//! Rules beyond types: positive gains and limits, a graph that satisfies A1 (every follower
//! reachable from the leader, so every eigenvalue of `B = L + A0` has a positive real part),
//! distinct boat names, system ids and endpoints, and initial states inside the barrier set:
//! `|z1_l(0)| < k_b_l` with `z1` of Eq. 45 computed over the graph (Assumption A5).

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::path::Path;

use flotilla_sim::physics::{Damping, Disturbance, Vessel, VesselParams, VesselState};
use nalgebra::{Matrix3, Vector3};
use serde::Deserialize;

use crate::control::{
    BoatSpec, ControllerParams, Gains, Graph, GraphError, Law, RbfParams, ReferencePath,
    SwarmParams,
};

type Vec3 = Vector3<f64>;
type Mat3 = Matrix3<f64>;

/// The paper scenario, `config/paper.toml`, embedded in the binary.
pub const PAPER_TOML: &str = include_str!("../../config/paper.toml");

/// One broken rule: the dotted key and why.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// Dotted key, e.g. `boat[3].offset` (boats 1-based, as in the file's order).
    pub key: String,
    /// The rule the value breaks, with the value.
    pub rule: String,
}

/// A refused configuration: every problem found, for one file.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub struct ConfigError {
    /// The file (or the name given to [`Config::from_toml_str`]).
    pub path: String,
    /// Every problem, in file order as far as possible.
    pub problems: Vec<Problem>,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let n = self.problems.len();
        write!(
            f,
            "{}: config refused, {n} problem{}:",
            self.path,
            if n == 1 { "" } else { "s" }
        )?;
        for p in &self.problems {
            write!(f, "\n  {}: {}", p.key, p.rule)?;
        }
        Ok(())
    }
}

/// `[scenario]`: the in-process run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScenarioConfig {
    /// Simulated time (s).
    pub duration_s: f64,
    /// Plant RK4 step and controller call period (s).
    pub step_s: f64,
    /// Period of logged trajectory rows (s).
    pub log_every_s: f64,
    /// Which law.
    pub law: Law,
    /// Actuator limits on in plant and controller.
    pub saturated: bool,
    /// RBF network on.
    pub network: bool,
}

impl Default for ScenarioConfig {
    /// The paper's run: 400 s at 1 ms, logged every 10 ms, proposed law, saturated, network on.
    fn default() -> Self {
        Self {
            duration_s: 400.0,
            step_s: 0.001,
            log_every_s: 0.01,
            law: Law::Proposed,
            saturated: true,
            network: true,
        }
    }
}

/// `[controller]`: gains shared by every boat.
#[derive(Debug, Clone, PartialEq)]
pub struct ControllerConfig {
    /// Gains of Eqs. 22-51.
    pub gains: Gains,
    /// The RBF network.
    pub rbf: RbfParams,
    /// The controller's own integration step (s).
    pub internal_step_s: f64,
}

/// One `[[boat]]`, validated. Indices in `hears` are 0-based.
#[derive(Debug, Clone, PartialEq)]
pub struct BoatConfig {
    /// Name, default `boatN` (1-based).
    pub name: String,
    /// a_i0.
    pub hears_leader: bool,
    /// 0-based indices of the boats this boat hears.
    pub hears: Vec<usize>,
    /// Formation offset mu (m, m, rad).
    pub offset: Vec3,
    /// eta(0) of the simulated boat (m, m, rad), if given.
    pub initial: Option<Vec3>,
    /// Nominal inertia of the controller.
    pub mbar: Mat3,
    /// Actuator limits (N, N, N m).
    pub tau_max: Vec3,
    /// MAVLink system id (run only).
    pub sysid: Option<u8>,
    /// Endpoint string (run only), already checked by [`parse_endpoint`].
    pub endpoint: Option<String>,
    /// Output mode (run only): "rc-override" | "manual-control" | "guided-velocity".
    pub output: Option<String>,
}

/// `[bridge]` (run only), checked lightly here; the runtime applies its own rules.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeRaw {
    /// The bridge's own MAVLink system id.
    pub sysid: u8,
    /// Latitude of the local NED origin (deg).
    #[serde(default = "default_origin_lat_deg")]
    pub origin_lat_deg: f64,
    /// Longitude of the local NED origin (deg).
    #[serde(default = "default_origin_lon_deg")]
    pub origin_lon_deg: f64,
    /// Requested telemetry rate (Hz).
    #[serde(default = "default_telemetry_rate_hz")]
    pub telemetry_rate_hz: f64,
    /// A boat without a position this long is lost (s).
    #[serde(default = "default_position_timeout_s")]
    pub position_timeout_s: f64,
    /// Round trip from a pose's instant to its force acting on the boat (s): the law runs on
    /// the pose predicted that far ahead (docs/control-law.md, "Loop delay"); 0 = off.
    #[serde(default)]
    pub loop_delay_s: f64,
    /// "continue" | "stop".
    #[serde(default = "default_on_boat_lost")]
    pub on_boat_lost: String,
    /// Ground-station endpoints.
    #[serde(default)]
    pub gcs: Vec<String>,
    /// Telemetry log file.
    #[serde(default)]
    pub tlog: Option<String>,
    /// MAVLink 2 signing key file (32 raw bytes or 64 hex digits), relative to the config
    /// file's directory; [`Config::load`] resolves it and checks the file. The key itself is
    /// never in the config.
    #[serde(default)]
    pub signing_key_file: Option<String>,
    /// A pose this far (m) from the one predicted by the last pose and the observer's
    /// velocity is a GPS jump: the boat is held (docs/operations.md, "Bad telemetry").
    #[serde(default = "default_max_position_jump_m")]
    pub max_position_jump_m: f64,
    /// This many bad telemetry samples of one message in a row hold the boat (>= 1).
    #[serde(default = "default_bad_samples_to_hold")]
    pub bad_samples_to_hold: u32,
    /// Mean speed (m/s) at which a returning boat's shifted slot moves back to its slot.
    #[serde(default = "default_rejoin_speed_mps")]
    pub rejoin_speed_mps: f64,
    /// Mean heading rate (rad/s) of the same shift.
    #[serde(default = "default_rejoin_yaw_rate_radps")]
    pub rejoin_yaw_rate_radps: f64,
}

fn default_max_position_jump_m() -> f64 {
    5.0
}
fn default_bad_samples_to_hold() -> u32 {
    5
}
fn default_rejoin_speed_mps() -> f64 {
    0.1
}
fn default_rejoin_yaw_rate_radps() -> f64 {
    0.1
}

/// `[distributed]` (run only): one `flotilla run --boat K` per boat, exchanging state over a
/// shared MAVLink link (docs/distributed.md).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DistributedRaw {
    /// The shared link: `udpout:HOST:PORT` (a hub that forwards to every other instance).
    pub link: String,
    /// A neighbour's data older than this (s) is not used as fresh.
    #[serde(default = "default_neighbour_max_age_s")]
    pub neighbour_max_age_s: f64,
    /// "extrapolate" | "stop": what a boat does with a stale neighbour.
    #[serde(default = "default_stale_neighbour")]
    pub stale_neighbour: String,
    /// The start time is this long after the start command (s): time for every instance to
    /// hear and acknowledge it.
    #[serde(default = "default_start_lead_s")]
    pub start_lead_s: f64,
}

fn default_neighbour_max_age_s() -> f64 {
    0.5
}
fn default_stale_neighbour() -> String {
    "extrapolate".to_owned()
}
fn default_start_lead_s() -> f64 {
    1.0
}

fn default_origin_lat_deg() -> f64 {
    -35.363262
}
fn default_origin_lon_deg() -> f64 {
    149.165237
}
fn default_telemetry_rate_hz() -> f64 {
    50.0
}
fn default_position_timeout_s() -> f64 {
    0.5
}
fn default_on_boat_lost() -> String {
    "continue".to_owned()
}

/// A validated configuration.
#[derive(Debug, Clone)]
pub struct Config {
    /// Where it came from (file path or a given name).
    pub origin: String,
    /// `[scenario]` (defaults when the table is absent).
    pub scenario: ScenarioConfig,
    /// `[vessel]`: the simulated plant (its `saturated` follows `scenario.saturated`).
    pub vessel: VesselParams,
    /// `[controller]`.
    pub controller: ControllerConfig,
    /// The communication graph built from the boats' `hears` and `hears_leader`.
    pub graph: Graph,
    /// `[leader]` path.
    pub leader: ReferencePath,
    /// `leader.start_delay_s` (s, run only).
    pub leader_start_delay_s: f64,
    /// The followers, in order.
    pub boats: Vec<BoatConfig>,
    /// `[bridge]`, if present.
    pub bridge: Option<BridgeRaw>,
    /// `[distributed]`, if present.
    pub distributed: Option<DistributedRaw>,
}

/// A parsed MAVLink endpoint string.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Endpoint {
    /// `udpin:HOST:PORT`: listen.
    UdpIn { host: String, port: u16 },
    /// `udpout:HOST:PORT`: send to.
    UdpOut { host: String, port: u16 },
    /// `udpbcast:HOST:PORT`: broadcast.
    UdpBcast { host: String, port: u16 },
    /// `tcp:HOST:PORT` or `tcpout:HOST:PORT`: connect.
    TcpOut { host: String, port: u16 },
    /// `tcpin:HOST:PORT`: listen.
    TcpIn { host: String, port: u16 },
    /// `serial:DEVICE:BAUD`.
    Serial { device: String, baud: u32 },
}

/// Parse an endpoint string (`udpin:HOST:PORT`, `udpout:HOST:PORT`, `udpbcast:HOST:PORT`,
/// `tcp:HOST:PORT`, `tcpout:HOST:PORT`, `tcpin:HOST:PORT`, `serial:DEVICE:BAUD`).
///
/// # Errors
/// A rule text saying what is wrong.
pub fn parse_endpoint(text: &str) -> Result<Endpoint, String> {
    let (kind, rest) = text.split_once(':').ok_or_else(|| {
        format!("\"{text}\" is not KIND:ADDRESS (udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, serial:DEVICE:BAUD)")
    })?;
    let (addr, last) = rest
        .rsplit_once(':')
        .ok_or_else(|| format!("\"{text}\" has no :PORT (or :BAUD for serial)"))?;
    if addr.is_empty() {
        return Err(format!("\"{text}\" has an empty host or device"));
    }
    if kind == "serial" {
        let baud: u32 =
            last.parse().ok().filter(|b| *b > 0).ok_or_else(|| {
                format!("\"{text}\": baud rate \"{last}\" is not a positive integer")
            })?;
        return Ok(Endpoint::Serial {
            device: addr.to_owned(),
            baud,
        });
    }
    let port: u16 = last
        .parse()
        .map_err(|_| format!("\"{text}\": port \"{last}\" is not an integer 0..=65535"))?;
    let host = addr.trim_start_matches('[').trim_end_matches(']');
    let host_ok = !host.is_empty()
        && host
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '-' | ':' | '_'));
    if !host_ok {
        return Err(format!(
            "\"{text}\": \"{addr}\" is not a host name or IP address"
        ));
    }
    let host = host.to_owned();
    let listening = matches!(kind, "udpin" | "tcpin");
    if port == 0 && !listening {
        return Err(format!(
            "\"{text}\": port 0 is only meaningful for udpin/tcpin"
        ));
    }
    match kind {
        "udpin" => Ok(Endpoint::UdpIn { host, port }),
        "udpout" => Ok(Endpoint::UdpOut { host, port }),
        "udpbcast" => Ok(Endpoint::UdpBcast { host, port }),
        "tcp" | "tcpout" => Ok(Endpoint::TcpOut { host, port }),
        "tcpin" => Ok(Endpoint::TcpIn { host, port }),
        other => Err(format!(
            "\"{text}\": unknown kind \"{other}\" (udpin, udpout, udpbcast, tcp, tcpout, tcpin, serial)"
        )),
    }
}

// ---------------------------------------------------------------- raw structs (serde)

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ScenarioRaw {
    duration_s: f64,
    step_s: f64,
    #[serde(default = "default_log_every_s")]
    log_every_s: f64,
    #[serde(default)]
    law: LawRaw,
    #[serde(default = "yes")]
    saturated: bool,
    #[serde(default = "yes")]
    network: bool,
}

fn default_log_every_s() -> f64 {
    0.01
}
fn yes() -> bool {
    true
}

#[derive(Debug, Default, Clone, Copy, Deserialize)]
#[serde(rename_all = "lowercase")]
enum LawRaw {
    #[default]
    Proposed,
    Nadsc,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct VesselRaw {
    m11_kg: Option<f64>,
    m22_kg: Option<f64>,
    m23_kg_m: Option<f64>,
    m33_kg_m2: Option<f64>,
    coriolis: Option<bool>,
    tau_max: Option<[f64; 3]>,
    // Nested tables are read on their own so that their problems and the parent's all show.
    damping: Option<toml::Value>,
    disturbance: Option<toml::Value>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ControllerRaw {
    k_o1: [f64; 3],
    k_o2: [f64; 3],
    gamma: f64,
    k_w: f64,
    k1: [f64; 3],
    k2: [f64; 3],
    iota_s: f64,
    k_b: [f64; 3],
    l1: [f64; 3],
    #[serde(default = "default_internal_step_s")]
    internal_step_s: f64,
    rbf: Option<toml::Value>,
}

fn default_internal_step_s() -> f64 {
    0.001
}

#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct RbfRaw {
    nodes: Option<usize>,
    centre_min: Option<f64>,
    centre_max: Option<f64>,
    width: Option<f64>,
    delay_s: Option<f64>,
    eta_scale: Option<[f64; 3]>,
    normalised: Option<bool>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct LeaderRaw {
    path: PathKind,
    start_ned_m: Option<[f64; 2]>,
    heading_rad: Option<f64>,
    speed_mps: Option<f64>,
    ramp_s: Option<f64>,
    points_ned_m: Option<Vec<[f64; 2]>>,
    turn_radius_m: Option<f64>,
    #[serde(default)]
    start_delay_s: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
enum PathKind {
    Paper,
    Line,
    Waypoints,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct BoatRaw {
    name: Option<String>,
    #[serde(default)]
    hears_leader: bool,
    #[serde(default)]
    hears: Vec<i64>,
    offset: [f64; 3],
    initial: Option<[f64; 3]>,
    mbar: Option<[[f64; 3]; 3]>,
    tau_max: Option<[f64; 3]>,
    sysid: Option<u8>,
    endpoint: Option<String>,
    output: Option<OutputRaw>,
}

#[derive(Debug, Clone, Copy, Deserialize)]
#[serde(rename_all = "kebab-case")]
enum OutputRaw {
    RcOverride,
    ManualControl,
    GuidedVelocity,
}

impl OutputRaw {
    fn as_str(self) -> &'static str {
        match self {
            Self::RcOverride => "rc-override",
            Self::ManualControl => "manual-control",
            Self::GuidedVelocity => "guided-velocity",
        }
    }
}

const SECTIONS: [&str; 7] = [
    "scenario",
    "vessel",
    "controller",
    "leader",
    "boat",
    "bridge",
    "distributed",
];

// ---------------------------------------------------------------- loading

/// Collects problems while validating.
#[derive(Debug, Default)]
struct Problems(Vec<Problem>);

impl Problems {
    fn push(&mut self, key: impl Into<String>, rule: impl Into<String>) {
        self.0.push(Problem {
            key: key.into(),
            rule: rule.into(),
        });
    }

    fn positive(&mut self, key: &str, value: f64) {
        if !(value.is_finite() && value > 0.0) {
            self.push(key, format!("must be a finite number > 0 (got {value})"));
        }
    }

    fn non_negative(&mut self, key: &str, value: f64) {
        if !(value.is_finite() && value >= 0.0) {
            self.push(key, format!("must be a finite number >= 0 (got {value})"));
        }
    }

    fn positive3(&mut self, key: &str, value: &[f64; 3]) {
        if !value.iter().all(|v| v.is_finite() && *v > 0.0) {
            self.push(
                key,
                format!("every element must be a finite number > 0 (got {value:?})"),
            );
        }
    }

    fn finite(&mut self, key: &str, values: &[f64]) {
        if !values.iter().all(|v| v.is_finite()) {
            self.push(key, format!("must be finite (got {values:?})"));
        }
    }
}

/// Turn a serde error from one section into a problem with the best key we can name.
fn serde_problem(section: &str, err: &toml::de::Error) -> Problem {
    let text = err.to_string();
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    let message = lines.next().unwrap_or("").trim().to_owned();
    // toml appends "in `a.b`" when it knows the key that holds the bad value.
    let inner = text
        .lines()
        .find_map(|l| l.trim().strip_prefix("in `")?.strip_suffix('`'));
    let field = |prefix: &str| -> Option<String> {
        let rest = message.strip_prefix(prefix)?;
        Some(rest.split('`').next()?.to_owned())
    };
    let key = if let Some(inner) = inner {
        format!("{section}.{inner}")
    } else if let Some(f) = field("unknown field `") {
        format!("{section}.{f}")
    } else if let Some(f) = field("missing field `") {
        format!("{section}.{f}")
    } else {
        section.to_owned()
    };
    let rule = if message.starts_with("unknown field") {
        format!("unknown key ({message})")
    } else if message.starts_with("missing field") {
        format!("required key is missing ({message})")
    } else {
        message
    };
    Problem { key, rule }
}

fn section<T: serde::de::DeserializeOwned>(
    name: &str,
    value: Option<toml::Value>,
    problems: &mut Problems,
) -> Option<T> {
    let value = value?;
    if !value.is_table() {
        problems.push(
            name,
            format!("must be a table [{name}] (got a {})", value.type_str()),
        );
        return None;
    }
    match value.try_into::<T>() {
        Ok(t) => Some(t),
        Err(e) => {
            problems.0.push(serde_problem(name, &e));
            None
        }
    }
}

impl Config {
    /// The paper scenario (the embedded `config/paper.toml`).
    ///
    /// # Panics
    /// Never in a tested build: a test parses the same file.
    pub fn paper() -> Config {
        Config::from_toml_str(PAPER_TOML, "config/paper.toml (embedded)")
            .expect("the embedded config/paper.toml is valid")
    }

    /// Read and validate a config file.
    ///
    /// # Errors
    /// The file cannot be read, is not TOML, or breaks any rule: every problem at once.
    pub fn load(path: impl AsRef<Path>) -> Result<Config, ConfigError> {
        let path = path.as_ref();
        let name = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError {
            path: name.clone(),
            problems: vec![Problem {
                key: "(file)".into(),
                rule: format!("cannot be read: {e}"),
            }],
        })?;
        let mut cfg = Config::from_toml_str(&text, &name)?;
        // The signing key file is relative to the config's directory; a bad one is refused
        // here, with the config, before anything is sent.
        if let Some(br) = &mut cfg.bridge {
            if let Some(file) = &br.signing_key_file {
                let dir = path.parent().unwrap_or_else(|| Path::new(""));
                let key_path = dir.join(file);
                if let Err(e) = crate::runtime::signing::SigningKey::load(&key_path) {
                    return Err(ConfigError {
                        path: name,
                        problems: vec![Problem {
                            key: "bridge.signing_key_file".into(),
                            rule: e.to_string(),
                        }],
                    });
                }
                br.signing_key_file = Some(key_path.display().to_string());
            }
        }
        Ok(cfg)
    }

    /// Validate config text; `origin` names it in errors (a path or a label).
    ///
    /// # Errors
    /// Not TOML, or any rule broken: every problem at once.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Config, ConfigError> {
        let refuse = |problems: Vec<Problem>| ConfigError {
            path: origin.to_owned(),
            problems,
        };
        let mut table: toml::Table = text.parse().map_err(|e: toml::de::Error| {
            let msg = e.to_string();
            refuse(vec![Problem {
                key: "(syntax)".into(),
                rule: format!("not valid TOML: {}", msg.trim_end().replace('\n', "\n    ")),
            }])
        })?;
        let mut p = Problems::default();
        let unknown: Vec<String> = table
            .keys()
            .filter(|k| !SECTIONS.contains(&k.as_str()))
            .cloned()
            .collect();
        for k in unknown {
            p.push(
                k.clone(),
                format!("unknown key (top-level tables are {})", SECTIONS.join(", ")),
            );
        }

        let scenario: Option<ScenarioRaw> = section("scenario", table.remove("scenario"), &mut p);
        let scenario_present =
            scenario.is_some() || p.0.iter().any(|q| q.key.starts_with("scenario"));
        let vessel: Option<VesselRaw> = match table.remove("vessel") {
            None => Some(VesselRaw {
                m11_kg: None,
                m22_kg: None,
                m23_kg_m: None,
                m33_kg_m2: None,
                coriolis: None,
                tau_max: None,
                damping: None,
                disturbance: None,
            }),
            v => section("vessel", v, &mut p),
        };
        let controller: Option<ControllerRaw> = match table.remove("controller") {
            None => {
                p.push("controller", "required table [controller] is missing");
                None
            }
            v => section("controller", v, &mut p),
        };
        let leader: Option<LeaderRaw> = match table.remove("leader") {
            None => {
                p.push("leader", "required table [leader] is missing");
                None
            }
            v => section("leader", v, &mut p),
        };
        let mut boats_raw: Vec<Option<BoatRaw>> = Vec::new();
        match table.remove("boat") {
            None => p.push("boat", "at least one [[boat]] table is required"),
            Some(toml::Value::Array(items)) => {
                if items.is_empty() {
                    p.push("boat", "at least one [[boat]] table is required");
                }
                for (i, item) in items.into_iter().enumerate() {
                    boats_raw.push(section(&format!("boat[{}]", i + 1), Some(item), &mut p));
                }
            }
            Some(other) => p.push(
                "boat",
                format!(
                    "must be an array of tables [[boat]] (got a {})",
                    other.type_str()
                ),
            ),
        }
        let bridge: Option<BridgeRaw> = section("bridge", table.remove("bridge"), &mut p);
        let distributed: Option<DistributedRaw> =
            section("distributed", table.remove("distributed"), &mut p);

        // ---- rules per section
        let scenario = scenario.map(|s| check_scenario(&s, &mut p));
        let vessel = vessel.and_then(|v| check_vessel(v, &mut p));
        let controller = controller.and_then(|c| check_controller(c, &mut p));
        let leader = leader.and_then(|l| check_leader(&l, &mut p));
        let n = boats_raw.len();
        let boats: Vec<Option<BoatConfig>> = boats_raw
            .iter()
            .enumerate()
            .map(|(i, b)| {
                b.as_ref()
                    .and_then(|b| check_boat(i, n, b, vessel.as_ref(), &mut p))
            })
            .collect();
        check_distinct(&boats, bridge.as_ref(), &mut p);
        if let Some(b) = &bridge {
            check_bridge(b, &mut p);
        }
        if let Some(d) = &distributed {
            check_distributed(d, bridge.is_some(), &mut p);
        }

        // ---- the graph (A1) and the barrier at t = 0 (A5), when the boats are all readable
        let mut graph = None;
        if n > 0 && boats.iter().all(Option::is_some) {
            let boats: Vec<&BoatConfig> = boats.iter().flatten().collect();
            let hears: Vec<Vec<usize>> = boats.iter().map(|b| b.hears.clone()).collect();
            let leader_heard: Vec<bool> = boats.iter().map(|b| b.hears_leader).collect();
            match Graph::new(&hears, &leader_heard) {
                Ok(g) => graph = Some(g),
                Err(e) => p.push(graph_key(&e), format!("communication graph: {e}")),
            }
            if let (Some(g), Some(c), Some(l)) = (&graph, &controller, &leader) {
                check_barrier(g, &boats, &c.gains.k_b, l, &mut p);
            }
        }

        if !p.0.is_empty() {
            return Err(refuse(p.0));
        }
        let scenario_cfg = if scenario_present {
            scenario
        } else {
            Some(ScenarioConfig::default())
        };
        // Every Option below is Some: a None always came with a problem.
        let (Some(scenario), Some(mut vessel), Some(controller), Some(leader), Some(graph)) =
            (scenario_cfg, vessel, controller, leader, graph)
        else {
            return Err(refuse(vec![Problem {
                key: "(config)".into(),
                rule: "incomplete configuration".into(),
            }]));
        };
        vessel.saturated = scenario.saturated;
        let config = Config {
            origin: origin.to_owned(),
            scenario,
            vessel,
            controller,
            graph,
            leader: leader.0,
            leader_start_delay_s: leader.1,
            boats: boats.into_iter().flatten().collect(),
            bridge,
            distributed,
        };
        // The core has its own parameter rules; run them too so nothing slips through.
        let mut p = Problems::default();
        for i in 0..config.boats.len() {
            if let Err(e) = config.controller_params(i).validate() {
                p.push(format!("boat[{}] controller", i + 1), e.to_string());
            }
        }
        if !p.0.is_empty() {
            return Err(refuse(p.0));
        }
        Ok(config)
    }

    /// The controller parameters of boat `i` (0-based): shared gains, the boat's own `mbar`
    /// and limits, and the scenario's law, saturation and network switches.
    ///
    /// # Panics
    /// If `i` is not a boat.
    pub fn controller_params(&self, i: usize) -> ControllerParams {
        let b = &self.boats[i];
        ControllerParams {
            gains: self.controller.gains,
            rbf: self.controller.rbf,
            law: self.scenario.law,
            mbar: b.mbar,
            tau_max: b.tau_max,
            saturated: self.scenario.saturated,
            network: self.scenario.network,
            internal_step_s: self.controller.internal_step_s,
        }
    }

    /// Everything [`crate::control::Swarm::new`] needs.
    pub fn swarm_params(&self) -> SwarmParams {
        SwarmParams {
            graph: self.graph.clone(),
            boats: (0..self.boats.len())
                .map(|i| BoatSpec {
                    params: self.controller_params(i),
                    mu: self.boats[i].offset,
                })
                .collect(),
        }
    }

    /// The vessel parameters of boat `i`'s simulated plant (the boat's own `tau_max`).
    ///
    /// # Panics
    /// If `i` is not a boat.
    pub fn vessel_params(&self, i: usize) -> VesselParams {
        let t = self.boats[i].tau_max;
        VesselParams {
            tau_max: [t.x, t.y, t.z],
            ..self.vessel
        }
    }

    /// Boat `i`'s simulated plant, at rest at `eta`.
    ///
    /// # Panics
    /// If `i` is not a boat.
    #[must_use]
    pub fn plant_at_rest(&self, i: usize, eta: Vec3) -> Vessel {
        Vessel::new(
            self.vessel_params(i),
            VesselState {
                eta,
                nu: Vec3::zeros(),
            },
        )
    }
}

fn graph_key(e: &GraphError) -> String {
    match e {
        GraphError::SelfLoop { boat } | GraphError::UnknownNeighbour { boat, .. } => {
            format!("boat[{}].hears", boat + 1)
        }
        GraphError::DuplicateNeighbour { boat, .. } => format!("boat[{}].hears", boat + 1),
        GraphError::LeaderUnreachable { boats } if boats.len() == 1 => {
            format!("boat[{}].hears", boats[0] + 1)
        }
        _ => "boat.hears".into(),
    }
}

fn check_scenario(s: &ScenarioRaw, p: &mut Problems) -> ScenarioConfig {
    p.positive("scenario.duration_s", s.duration_s);
    p.positive("scenario.step_s", s.step_s);
    p.positive("scenario.log_every_s", s.log_every_s);
    if s.step_s > 0.0 && s.duration_s > 0.0 && s.step_s > s.duration_s {
        p.push(
            "scenario.step_s",
            format!(
                "must not exceed scenario.duration_s (got {} > {})",
                s.step_s, s.duration_s
            ),
        );
    }
    if s.log_every_s.is_finite() && s.step_s > 0.0 && s.log_every_s < s.step_s {
        p.push(
            "scenario.log_every_s",
            format!(
                "must be >= scenario.step_s (got {} < {})",
                s.log_every_s, s.step_s
            ),
        );
    }
    ScenarioConfig {
        duration_s: s.duration_s,
        step_s: s.step_s,
        log_every_s: s.log_every_s,
        law: match s.law {
            LawRaw::Proposed => Law::Proposed,
            LawRaw::Nadsc => Law::Nadsc,
        },
        saturated: s.saturated,
        network: s.network,
    }
}

fn positive_definite(m: &Mat3) -> bool {
    (m - m.transpose()).norm() <= 1e-9 * m.norm().max(1.0) && m.cholesky().is_some()
}

fn check_vessel(mut v: VesselRaw, p: &mut Problems) -> Option<VesselParams> {
    let d = VesselParams::default();
    let given = (v.damping.is_some(), v.disturbance.is_some());
    let damping: Option<Damping> = section("vessel.damping", v.damping.take(), p);
    let disturbance: Option<Disturbance> = section("vessel.disturbance", v.disturbance.take(), p);
    let nested_ok = (damping.is_some(), disturbance.is_some()) == given;
    let out = VesselParams {
        m11_kg: v.m11_kg.unwrap_or(d.m11_kg),
        m22_kg: v.m22_kg.unwrap_or(d.m22_kg),
        m23_kg_m: v.m23_kg_m.unwrap_or(d.m23_kg_m),
        m33_kg_m2: v.m33_kg_m2.unwrap_or(d.m33_kg_m2),
        damping: damping.unwrap_or(d.damping),
        coriolis: v.coriolis.unwrap_or(d.coriolis),
        tau_max: v.tau_max.unwrap_or(d.tau_max),
        saturated: true,
        disturbance: disturbance.unwrap_or(d.disturbance),
    };
    p.positive("vessel.m11_kg", out.m11_kg);
    p.positive("vessel.m22_kg", out.m22_kg);
    p.positive("vessel.m33_kg_m2", out.m33_kg_m2);
    p.finite("vessel.m23_kg_m", &[out.m23_kg_m]);
    if out.m11_kg > 0.0
        && out.m22_kg > 0.0
        && out.m33_kg_m2 > 0.0
        && !positive_definite(&out.mass_matrix())
    {
        p.push(
            "vessel.m23_kg_m",
            "the mass matrix must be positive definite (m23^2 < m22 m33)",
        );
    }
    p.positive3("vessel.tau_max", &out.tau_max);
    let dm = &out.damping;
    for (k, row) in [
        ("d11", dm.d11),
        ("d22", dm.d22),
        ("d23", dm.d23),
        ("d32", dm.d32),
        ("d33", dm.d33),
    ] {
        p.finite(&format!("vessel.damping.{k}"), &row);
    }
    let dist = &out.disturbance;
    p.positive("vessel.disturbance.time_constant_s", dist.time_constant_s);
    p.non_negative("vessel.disturbance.gain", dist.gain);
    p.non_negative("vessel.disturbance.noise_power", dist.noise_power);
    nested_ok.then_some(out)
}

fn check_controller(mut c: ControllerRaw, p: &mut Problems) -> Option<ControllerConfig> {
    let rbf_given = c.rbf.is_some();
    let rbf_raw: Option<RbfRaw> = section("controller.rbf", c.rbf.take(), p);
    for (k, v) in [
        ("k_o1", &c.k_o1),
        ("k_o2", &c.k_o2),
        ("k1", &c.k1),
        ("k2", &c.k2),
        ("k_b", &c.k_b),
        ("l1", &c.l1),
    ] {
        p.positive3(&format!("controller.{k}"), v);
    }
    p.positive("controller.gamma", c.gamma);
    p.positive("controller.k_w", c.k_w);
    p.positive("controller.iota_s", c.iota_s);
    p.positive("controller.internal_step_s", c.internal_step_s);
    if c.iota_s > 0.0 && c.internal_step_s > 2.0 * c.iota_s {
        p.push(
            "controller.internal_step_s",
            format!(
                "must be <= 2 iota_s = {} s: the tracking differentiator (speed 1/iota_s) is unstable with RK4 beyond (got {})",
                2.0 * c.iota_s,
                c.internal_step_s
            ),
        );
    }
    let d = RbfParams::default();
    let r = rbf_raw.as_ref();
    let get = |f: fn(&RbfRaw) -> Option<f64>, dv: f64| r.and_then(f).unwrap_or(dv);
    let rbf = RbfParams {
        nodes: r.and_then(|r| r.nodes).unwrap_or(d.nodes),
        centre_min: get(|r| r.centre_min, d.centre_min),
        centre_max: get(|r| r.centre_max, d.centre_max),
        width: get(|r| r.width, d.width),
        delay_s: get(|r| r.delay_s, d.delay_s),
        eta_scale: r
            .and_then(|r| r.eta_scale)
            .map(Vec3::from)
            .unwrap_or(d.eta_scale),
        normalised: r.and_then(|r| r.normalised).unwrap_or(d.normalised),
    };
    if rbf.nodes == 0 {
        p.push("controller.rbf.nodes", "must be >= 1 (got 0)");
    }
    p.finite("controller.rbf.centre_min", &[rbf.centre_min]);
    p.finite("controller.rbf.centre_max", &[rbf.centre_max]);
    if rbf.nodes > 1 && rbf.centre_max <= rbf.centre_min {
        p.push(
            "controller.rbf.centre_max",
            format!(
                "must be > centre_min (got {} <= {})",
                rbf.centre_max, rbf.centre_min
            ),
        );
    }
    p.positive("controller.rbf.width", rbf.width);
    p.positive("controller.rbf.delay_s", rbf.delay_s);
    p.positive3(
        "controller.rbf.eta_scale",
        &[rbf.eta_scale.x, rbf.eta_scale.y, rbf.eta_scale.z],
    );
    let gains = Gains {
        k_o1: Vec3::from(c.k_o1),
        k_o2: Vec3::from(c.k_o2),
        gamma: c.gamma,
        k_w: c.k_w,
        k1: Vec3::from(c.k1),
        k2: Vec3::from(c.k2),
        iota_s: c.iota_s,
        k_b: Vec3::from(c.k_b),
        l1: Vec3::from(c.l1),
    };
    (rbf_raw.is_some() || !rbf_given).then_some(ControllerConfig {
        gains,
        rbf,
        internal_step_s: c.internal_step_s,
    })
}

fn check_leader(l: &LeaderRaw, p: &mut Problems) -> Option<(ReferencePath, f64)> {
    p.non_negative("leader.start_delay_s", l.start_delay_s);
    let given: [(&str, bool); 6] = [
        ("start_ned_m", l.start_ned_m.is_some()),
        ("heading_rad", l.heading_rad.is_some()),
        ("speed_mps", l.speed_mps.is_some()),
        ("ramp_s", l.ramp_s.is_some()),
        ("points_ned_m", l.points_ned_m.is_some()),
        ("turn_radius_m", l.turn_radius_m.is_some()),
    ];
    let (kind, allowed): (&str, &[&str]) = match l.path {
        PathKind::Paper => ("paper", &[]),
        PathKind::Line => (
            "line",
            &["start_ned_m", "heading_rad", "speed_mps", "ramp_s"],
        ),
        PathKind::Waypoints => ("waypoints", &["points_ned_m", "speed_mps", "turn_radius_m"]),
    };
    let before = p.0.len();
    for (k, present) in given {
        if present && !allowed.contains(&k) {
            p.push(
                format!("leader.{k}"),
                format!("not a key of path = \"{kind}\""),
            );
        }
    }
    let need = |p: &mut Problems, k: &str, v: Option<f64>| -> f64 {
        match v {
            Some(v) => v,
            None => {
                p.push(
                    format!("leader.{k}"),
                    format!("required by path = \"{kind}\""),
                );
                f64::NAN
            }
        }
    };
    let path = match l.path {
        PathKind::Paper => ReferencePath::Paper,
        PathKind::Line => {
            let start = l.start_ned_m.unwrap_or([0.0, 0.0]);
            p.finite("leader.start_ned_m", &start);
            let heading = need(p, "heading_rad", l.heading_rad);
            let speed = need(p, "speed_mps", l.speed_mps);
            let ramp = l.ramp_s.unwrap_or(0.0);
            if heading.is_finite() || l.heading_rad.is_some() {
                p.finite("leader.heading_rad", &[heading]);
            }
            if l.speed_mps.is_some() {
                p.non_negative("leader.speed_mps", speed);
            }
            p.non_negative("leader.ramp_s", ramp);
            ReferencePath::Line {
                start_ned_m: start,
                heading_rad: heading,
                speed_mps: speed,
                ramp_s: ramp,
            }
        }
        PathKind::Waypoints => {
            let points = l.points_ned_m.clone().unwrap_or_default();
            if l.points_ned_m.is_none() {
                p.push("leader.points_ned_m", "required by path = \"waypoints\"");
            } else if points.len() < 2 {
                p.push(
                    "leader.points_ned_m",
                    format!("needs at least two points (got {})", points.len()),
                );
            }
            for (i, pt) in points.iter().enumerate() {
                p.finite(&format!("leader.points_ned_m[{}]", i + 1), pt);
            }
            let speed = need(p, "speed_mps", l.speed_mps);
            if l.speed_mps.is_some() {
                p.positive("leader.speed_mps", speed);
            }
            let radius = l.turn_radius_m.unwrap_or(0.0);
            p.non_negative("leader.turn_radius_m", radius);
            ReferencePath::Waypoints {
                points_ned_m: points,
                speed_mps: speed,
                turn_radius_m: radius,
            }
        }
    };
    if p.0.len() == before {
        // The core's own rules for the path, so nothing it would refuse gets through.
        if let Err(e) = path.validate() {
            p.push("leader", e.to_string());
        }
    }
    (p.0.len() == before).then_some((path, l.start_delay_s))
}

fn check_boat(
    i: usize,
    n: usize,
    b: &BoatRaw,
    vessel: Option<&VesselParams>,
    p: &mut Problems,
) -> Option<BoatConfig> {
    let key = |k: &str| format!("boat[{}].{k}", i + 1);
    let before = p.0.len();
    let mut hears = Vec::with_capacity(b.hears.len());
    for &j in &b.hears {
        if j < 1 || j as usize > n {
            p.push(key("hears"), format!("boat numbers run 1..={n} (got {j})"));
        } else if j as usize == i + 1 {
            p.push(key("hears"), format!("a boat cannot hear itself (got {j})"));
        } else if hears.contains(&(j as usize - 1)) {
            p.push(key("hears"), format!("boat {j} is listed twice"));
        } else {
            hears.push(j as usize - 1);
        }
    }
    p.finite(&key("offset"), &b.offset);
    if let Some(init) = &b.initial {
        p.finite(&key("initial"), init);
    }
    let default_mbar = vessel
        .map(VesselParams::mass_matrix)
        .unwrap_or_else(|| VesselParams::default().mass_matrix());
    let mbar = match &b.mbar {
        Some(rows) => {
            let m = Mat3::from_fn(|r, c| rows[r][c]);
            if !m.iter().all(|v| v.is_finite()) || !positive_definite(&m) {
                p.push(
                    key("mbar"),
                    format!("must be symmetric positive definite (got {rows:?})"),
                );
            }
            m
        }
        None => default_mbar,
    };
    let tau_max = b
        .tau_max
        .unwrap_or_else(|| vessel.map(|v| v.tau_max).unwrap_or([2.0, 2.0, 1.5]));
    if b.tau_max.is_some() {
        p.positive3(&key("tau_max"), &tau_max);
    }
    if b.sysid == Some(0) {
        p.push(key("sysid"), "must be 1..=255 (0 is the broadcast id)");
    }
    if let Some(e) = &b.endpoint {
        if let Err(rule) = parse_endpoint(e) {
            p.push(key("endpoint"), format!("cannot be parsed: {rule}"));
        }
    }
    if let Some(name) = &b.name {
        if name.trim().is_empty() {
            p.push(key("name"), "must not be empty");
        }
    }
    (p.0.len() == before).then(|| BoatConfig {
        name: b.name.clone().unwrap_or_else(|| format!("boat{}", i + 1)),
        hears_leader: b.hears_leader,
        hears,
        offset: Vec3::from(b.offset),
        initial: b.initial.map(Vec3::from),
        mbar,
        tau_max: Vec3::from(tau_max),
        sysid: b.sysid,
        endpoint: b.endpoint.clone(),
        output: b.output.map(|o| o.as_str().to_owned()),
    })
}

fn check_distinct(boats: &[Option<BoatConfig>], bridge: Option<&BridgeRaw>, p: &mut Problems) {
    let mut names: HashMap<&str, usize> = HashMap::new();
    // System ids are distinct per endpoint (boats without one count as one group): the
    // router keys boats by (link, sysid), so a swarm past 8-bit ids reuses them on other links.
    let mut sysids: BTreeMap<(Option<&str>, u8), usize> = BTreeMap::new();
    let mut endpoints: HashMap<String, (usize, Option<u8>)> = HashMap::new();
    for (i, b) in boats.iter().enumerate() {
        let Some(b) = b else { continue };
        if let Some(&j) = names.get(b.name.as_str()) {
            p.push(
                format!("boat[{}].name", i + 1),
                format!(
                    "\"{}\" is already boat {}'s name: a boat is listed twice",
                    b.name,
                    j + 1
                ),
            );
        } else {
            names.insert(&b.name, i);
        }
        if let Some(s) = b.sysid {
            if let Some(&j) = sysids.get(&(b.endpoint.as_deref(), s)) {
                p.push(
                    format!("boat[{}].sysid", i + 1),
                    format!("duplicate sysid {s}: boat {} has it already", j + 1),
                );
            } else {
                sysids.insert((b.endpoint.as_deref(), s), i);
            }
        }
        if let Some(e) = &b.endpoint {
            // Boats may share a link (one radio for several boats: the bridge routes by system
            // id), but then each must have a sysid, or the link cannot tell them apart.
            // Listening sockets on port 0 get distinct ports and are not shared.
            let ephemeral = matches!(
                parse_endpoint(e),
                Ok(Endpoint::UdpIn { port: 0, .. } | Endpoint::TcpIn { port: 0, .. })
            );
            if !ephemeral {
                match endpoints.get(e) {
                    Some(&(j, j_sysid)) if j_sysid.is_none() || b.sysid.is_none() => {
                        let who = if b.sysid.is_none() { i } else { j };
                        p.push(
                            format!("boat[{}].sysid", who + 1),
                            format!(
                                "boats {} and {} share endpoint \"{e}\": each needs its own sysid \
                                 (otherwise a boat is listed twice)",
                                j + 1,
                                i + 1
                            ),
                        );
                    }
                    Some(_) => {}
                    None => {
                        endpoints.insert(e.clone(), (i, b.sysid));
                    }
                }
            }
        }
    }
    if let Some(br) = bridge {
        let boat = sysids
            .iter()
            .find(|((_, s), _)| *s == br.sysid)
            .map(|(_, j)| *j);
        if let Some(j) = boat {
            p.push(
                "bridge.sysid",
                format!(
                    "{} is boat {}'s sysid: the bridge needs an id of its own",
                    br.sysid,
                    j + 1
                ),
            );
        }
    }
}

fn check_bridge(b: &BridgeRaw, p: &mut Problems) {
    if matches!(b.sysid, 0 | 245 | 255) {
        p.push(
            "bridge.sysid",
            format!(
                "must be 1..=254 and not 245 or 255, the usual ground-station ids (got {})",
                b.sysid
            ),
        );
    }
    if !(b.origin_lat_deg.is_finite() && b.origin_lat_deg.abs() <= 90.0) {
        p.push(
            "bridge.origin_lat_deg",
            format!("must be in [-90, 90] (got {})", b.origin_lat_deg),
        );
    }
    if !(b.origin_lon_deg.is_finite() && b.origin_lon_deg.abs() <= 180.0) {
        p.push(
            "bridge.origin_lon_deg",
            format!("must be in [-180, 180] (got {})", b.origin_lon_deg),
        );
    }
    p.positive("bridge.telemetry_rate_hz", b.telemetry_rate_hz);
    p.positive("bridge.position_timeout_s", b.position_timeout_s);
    if !(b.loop_delay_s.is_finite() && (0.0..=1.0).contains(&b.loop_delay_s)) {
        p.push(
            "bridge.loop_delay_s",
            format!("must be in [0, 1] s (got {})", b.loop_delay_s),
        );
    }
    p.positive("bridge.max_position_jump_m", b.max_position_jump_m);
    p.positive("bridge.rejoin_speed_mps", b.rejoin_speed_mps);
    p.positive("bridge.rejoin_yaw_rate_radps", b.rejoin_yaw_rate_radps);
    if b.bad_samples_to_hold == 0 {
        p.push(
            "bridge.bad_samples_to_hold",
            "must be >= 1 (0 would hold on good samples)".to_owned(),
        );
    }
    if !matches!(b.on_boat_lost.as_str(), "continue" | "stop") {
        p.push(
            "bridge.on_boat_lost",
            format!(
                "must be \"continue\" or \"stop\" (got \"{}\")",
                b.on_boat_lost
            ),
        );
    }
    for (i, g) in b.gcs.iter().enumerate() {
        if let Err(rule) = parse_endpoint(g) {
            p.push(
                format!("bridge.gcs[{}]", i + 1),
                format!("cannot be parsed: {rule}"),
            );
        }
    }
}

fn check_distributed(d: &DistributedRaw, has_bridge: bool, p: &mut Problems) {
    if !has_bridge {
        p.push(
            "distributed",
            "needs a [bridge] table (sysid, origin, rates are shared by every instance)",
        );
    }
    match parse_endpoint(&d.link) {
        Ok(Endpoint::UdpOut { .. }) => {}
        Ok(_) => p.push(
            "distributed.link",
            format!(
                "\"{}\": only udpout:HOST:PORT (a hub that forwards to every instance) is supported",
                d.link
            ),
        ),
        Err(rule) => p.push("distributed.link", format!("cannot be parsed: {rule}")),
    }
    p.positive("distributed.neighbour_max_age_s", d.neighbour_max_age_s);
    p.positive("distributed.start_lead_s", d.start_lead_s);
    if !matches!(d.stale_neighbour.as_str(), "extrapolate" | "stop") {
        p.push(
            "distributed.stale_neighbour",
            format!(
                "must be \"extrapolate\" or \"stop\" (got \"{}\")",
                d.stale_neighbour
            ),
        );
    }
}

/// Wrap an angle to (-pi, pi].
fn wrap_pi(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

/// The first error of Eq. 45 for every boat at `eta` (heading differences wrapped).
pub fn first_errors(graph: &Graph, etas: &[Vec3], offsets: &[Vec3], eta_d: &Vec3) -> Vec<Vec3> {
    let diff = |a: &Vec3, b: &Vec3| Vec3::new(a.x - b.x, a.y - b.y, wrap_pi(a.z - b.z));
    (0..etas.len())
        .map(|i| {
            let links = graph.links(i);
            let mut z1 = diff(&etas[i], &(eta_d + offsets[i])) * links.leader_weight;
            for &(j, a) in &links.neighbours {
                z1 += diff(&etas[i], &(etas[j] + offsets[i] - offsets[j])) * a;
            }
            z1
        })
        .collect()
}

fn check_barrier(
    graph: &Graph,
    boats: &[&BoatConfig],
    k_b: &Vec3,
    leader: &(ReferencePath, f64),
    p: &mut Problems,
) {
    let Some(etas) = boats
        .iter()
        .map(|b| b.initial)
        .collect::<Option<Vec<Vec3>>>()
    else {
        return;
    };
    let offsets: Vec<Vec3> = boats.iter().map(|b| b.offset).collect();
    let eta_d = leader.0.sample(0.0).eta_d;
    for (i, z1) in first_errors(graph, &etas, &offsets, &eta_d)
        .iter()
        .enumerate()
    {
        let axes = ["x", "y", "psi"];
        for l in 0..3 {
            if z1[l].abs() >= k_b[l] || z1[l].is_nan() {
                p.push(
                    format!("boat[{}].initial", i + 1),
                    format!(
                        "starts outside the barrier set: |z1_{}(0)| = {:.4} >= controller.k_b[{}] = {} (Eq. 45 over the graph, axis {})",
                        l + 1,
                        z1[l].abs(),
                        l + 1,
                        k_b[l],
                        axes[l]
                    ),
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_parse_into_their_kinds() {
        assert_eq!(
            parse_endpoint("udpin:0.0.0.0:14550"),
            Ok(Endpoint::UdpIn {
                host: "0.0.0.0".into(),
                port: 14550
            })
        );
        assert_eq!(
            parse_endpoint("udpout:127.0.0.1:14560"),
            Ok(Endpoint::UdpOut {
                host: "127.0.0.1".into(),
                port: 14560
            })
        );
        assert_eq!(
            parse_endpoint("tcp:boat.local:5760"),
            Ok(Endpoint::TcpOut {
                host: "boat.local".into(),
                port: 5760
            })
        );
        assert_eq!(
            parse_endpoint("serial:/dev/ttyUSB0:57600"),
            Ok(Endpoint::Serial {
                device: "/dev/ttyUSB0".into(),
                baud: 57600
            })
        );
        assert_eq!(
            parse_endpoint("udpin:[::1]:0"),
            Ok(Endpoint::UdpIn {
                host: "::1".into(),
                port: 0
            })
        );
        for bad in [
            "udpout:127.0.0.1",
            "udpout:127.0.0.1:0",
            "udp:127.0.0.1:1",
            "udpin::14550",
            "serial:/dev/ttyUSB0:fast",
            "tcp:127.0.0.1:65536",
            "127.0.0.1:14550",
            "udpout:bad host:1",
        ] {
            assert!(parse_endpoint(bad).is_err(), "{bad} accepted");
        }
    }

    #[test]
    fn first_errors_of_the_paper_start_reach_five_sixths_of_the_barrier() {
        let c = Config::paper();
        let etas: Vec<Vec3> = c.boats.iter().map(|b| b.initial.unwrap()).collect();
        let mus: Vec<Vec3> = c.boats.iter().map(|b| b.offset).collect();
        let z1 = first_errors(&c.graph, &etas, &mus, &Vec3::zeros());
        // Boat 6 hears 5 and 1: y error (0 - 0) + (-1.7 + 1.2) = -0.5 m.
        assert!((z1[5].y + 0.5).abs() < 1e-12, "{}", z1[5]);
        assert!((z1[5].x + 0.1).abs() < 1e-12, "{}", z1[5]);
        // Boat 1 hears only the leader: heading pi/20.
        assert!((z1[0].z - std::f64::consts::PI / 20.0).abs() < 1e-12);
    }

    #[test]
    fn a_config_without_scenario_table_gets_the_paper_run_defaults() {
        let text = PAPER_TOML.replace("[scenario]", "[ignored_scenario]");
        // An unknown table is refused ...
        assert!(Config::from_toml_str(&text, "t").is_err());
        // ... and a config that leaves [scenario] out gets the defaults.
        let start = PAPER_TOML.find("[scenario]").unwrap();
        let end = PAPER_TOML.find("[vessel]").unwrap();
        let text = format!("{}{}", &PAPER_TOML[..start], &PAPER_TOML[end..]);
        let c = Config::from_toml_str(&text, "t").unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(c.scenario, ScenarioConfig::default());
    }

    #[test]
    fn unsaturated_scenario_unsaturates_the_plant() {
        let text = PAPER_TOML.replace("saturated = true ", "saturated = false ");
        let c = Config::from_toml_str(&text, "t").unwrap_or_else(|e| panic!("{e}"));
        assert!(!c.vessel.saturated && !c.controller_params(0).saturated);
    }
}
