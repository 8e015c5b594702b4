//! `flotilla-sim`: simulated Cybership II boats.
//!
//! [`physics`] is the vessel model alone (it knows nothing of any controller or protocol).
//! The MAVLink vehicle that wraps it lives beside it and shares no code with the bridge:
//! [`codec`] turns datagrams into frames and back, [`vehicle`] is one boat as a pure state
//! machine with time as an argument (ArduPilot Rover's behaviour on the wire), [`params`] its
//! parameter table, [`config`] the scenario, [`signing`] MAVLink 2 signing as ArduPilot applies
//! it, [`link`] the datagram handler (bytes in, frames out) and [`runtime`] the thin tokio UDP
//! layer.

pub mod codec;
pub mod config;
pub mod link;
pub mod params;
pub mod physics;
pub mod runtime;
pub mod signing;
pub mod vehicle;
