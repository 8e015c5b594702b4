//! The MAVLink runtime around the control core: `flotilla run` and `flotilla demo`.
//!
//! - [`wire`]: datagram -> frames (rust-mavlink's parser), message -> frame, endpoint strings.
//! - [`stream`]: TCP and serial links (byte streams, reconnecting).
//! - [`signing`]: MAVLink 2 signing: the bridge's key, the receive check, the signer.
//! - [`route`]: the pure routing function between boat links and ground stations.
//! - [`geo`]: GLOBAL_POSITION_INT / ATTITUDE to the local NED frame (geodesy crate).
//! - [`output`]: the output profiles (force -> RC_CHANNELS_OVERRIDE / MANUAL_CONTROL, or the
//!   kinematic law's velocity -> SET_POSITION_TARGET_LOCAL_NED).
//! - [`boat`]: one task per boat owning its state and its [`crate::control::Controller`]
//!   (Eqs. 22-51), neighbours' nu_hat shared over `watch` (Eq. 47).
//! - [`bridge`]: links, router, coordinator (heartbeat, ground-station commands, Ctrl-C).
//! - [`peer`]: distributed mode (`--boat K`): the other boats' instances over a shared link
//!   (ODOMETRY, start agreement, TIMESYNC, stale neighbours).
//! - [`tlog`]: the `.tlog` writer. [`demo`]: `flotilla demo`. [`cli`]: arguments.
//!
//! docs/architecture.md has the tasks and the data flow from a datagram to a force.

pub mod boat;
pub mod bridge;
pub mod cli;
pub mod demo;
pub mod geo;
pub mod latency;
pub mod output;
pub mod peer;
pub mod predict;
pub mod rejoin;
pub mod route;
pub mod settings;
pub mod signing;
pub mod stream;
pub mod telemetry_check;
pub mod tlog;
pub mod wire;
