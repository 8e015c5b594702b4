//! The runtime's typed settings, built from the shared [`crate::config::Config`] with the
//! run-only rules (system ids, endpoints, output profiles) checked here, all at once.

use std::path::PathBuf;

use super::geo::Origin;
use super::output::Profile;
use super::wire::Endpoint;
use crate::control::{BoatLinks, ControllerParams, ReferencePath, Vec3};

/// What the other boats do when one is held by a failsafe.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum OnBoatLost {
    /// The others carry on per the graph (the held boat's neighbours use its slot).
    Continue,
    /// Every boat is held.
    Stop,
}

/// One boat as the runtime drives it.
#[derive(Debug, Clone)]
pub struct BoatSettings {
    /// 0-based index.
    pub index: usize,
    /// Display name.
    pub name: String,
    /// MAVLink system id of the autopilot.
    pub sysid: u8,
    /// Where to reach it.
    pub endpoint: Endpoint,
    /// How to command it.
    pub profile: Profile,
    /// The per-boat law's parameters (gains, M_bar, tau_max, ...).
    pub params: ControllerParams,
    /// This boat's row of the graph.
    pub links: BoatLinks,
    /// Formation offset mu (m, m, rad).
    pub mu: Vec3,
}

/// Everything `flotilla run` needs.
#[derive(Debug, Clone)]
pub struct RunSettings {
    /// The bridge's own system id (every boat's SYSID_MYGCS).
    pub bridge_sysid: u8,
    /// The common local frame's origin.
    pub origin: Origin,
    /// GLOBAL_POSITION_INT and ATTITUDE rate requested from each boat.
    pub telemetry_rate_hz: f64,
    /// Wall-clock age after which a boat's position is stale.
    pub position_timeout_s: f64,
    /// Loop delay the law compensates (s; `[bridge] loop_delay_s`, 0 = off).
    pub loop_delay_s: f64,
    /// What the others do when one boat is held.
    pub on_boat_lost: OnBoatLost,
    /// Ground-station endpoints.
    pub gcs: Vec<Endpoint>,
    /// `.tlog` of every frame in and out.
    pub tlog: Option<PathBuf>,
    /// CSV of the controllers' states.
    pub states_csv: Option<PathBuf>,
    /// The leader's path.
    pub leader: ReferencePath,
    /// Leader time waits this long after the start (vehicle time).
    pub start_delay_s: f64,
    /// The boats.
    pub boats: Vec<BoatSettings>,
    /// Engage (MANUAL/GUIDED + arm) and start the leader once every boat is ready, without
    /// waiting for a ground-station command.
    pub arm: bool,
    /// NAMED_VALUE_FLOAT publication rate (wall clock) per boat.
    pub named_value_rate_hz: f64,
    /// The boats are a lockstep simulator (`flotilla-sim --lockstep`): each setpoint advances
    /// a boat's clock by one telemetry period.
    pub lockstep: bool,
    /// Parameters to set on every boat at connect (`--set-param NAME=VALUE`), before the checks.
    pub set_params: Vec<(String, f32)>,
    /// Stop by itself once the leader's time passes this (vehicle time).
    pub stop_after_s: Option<f64>,
    /// Telemetry checks and rejoin limits (`[bridge] max_position_jump_m`,
    /// `bad_samples_to_hold`, `rejoin_speed_mps`, `rejoin_yaw_rate_radps`).
    pub safety: super::telemetry_check::BoatSafety,
    /// Distributed mode (`flotilla run --boat K`): this instance drives boat K only and
    /// exchanges state with the other instances ([`super::peer`], docs/distributed.md).
    pub distributed: Option<DistributedSettings>,
    /// MAVLink 2 signing key: when set, every frame sent is signed and every frame received
    /// on any link must be signed with it ([`super::signing`]).
    pub signing_key: Option<super::signing::SigningKey>,
}

/// What a boat does with a neighbour whose data is older than `neighbour_max_age_s`
/// (docs/control-law.md, "Stale neighbours").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StaleNeighbour {
    /// Keep its last pose and nu_hat, and move the pose on with them over the data's age.
    Extrapolate,
    /// Treat it as lost: hold this boat.
    Stop,
}

/// `[distributed]` plus `--boat K`.
#[derive(Debug, Clone)]
pub struct DistributedSettings {
    /// 0-based index of the boat this instance drives.
    pub boat: usize,
    /// The shared link (a hub, `udpout:HOST:PORT`).
    pub link: std::net::SocketAddr,
    /// Neighbour data older than this (s, by its common-time stamp) is stale.
    pub neighbour_max_age_s: f64,
    /// What to do with a stale neighbour.
    pub stale_neighbour: StaleNeighbour,
    /// Start time = start command + this (s).
    pub start_lead_s: f64,
    /// Added to this instance's clock (us): tests of the TIMESYNC offset estimate only.
    pub clock_offset_us: i64,
}

/// One problem with the run-only part of a config.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Problem {
    /// Dotted key, e.g. `boat[2].sysid`.
    pub key: String,
    /// The rule it breaks.
    pub rule: String,
}

/// The config cannot drive `flotilla run`.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{origin}: {}", problems.iter().map(|p| format!("{}: {}", p.key, p.rule)).collect::<Vec<_>>().join("; "))]
pub struct SettingsError {
    /// The config's file name.
    pub origin: String,
    /// Every problem found.
    pub problems: Vec<Problem>,
}
