//! Flotilla: a MAVLink guidance bridge that drives a swarm of autopilot boats in formation
//! with the controller of Xia, Sun and Xia (J. Mar. Sci. Eng. 2022).
//!
//! - [`control`]: the pure control core (no tokio, sockets, clock or MAVLink types).
//! - [`config`]: the one TOML configuration that drives every command.
//! - [`scenario`]: the paper's scenario in process (`flotilla simulate`), metrics and plots.
//! - [`runtime`]: the MAVLink bridge around the core (`flotilla run`, `flotilla demo`).
//! - [`scale`]: lattice swarms of N boats for the scale measurements (`flotilla scale-config`).

pub mod config;
pub mod control;
pub mod runtime;
pub mod scale;
pub mod scenario;
