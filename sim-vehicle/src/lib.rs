//! `flotilla-sim`: simulated Cybership II boats.
//!
//! [`physics`] is the vessel model alone (it knows nothing of any controller or protocol).
//! The MAVLink vehicle that wraps it lives beside it and shares no code with the bridge.

pub mod physics;
