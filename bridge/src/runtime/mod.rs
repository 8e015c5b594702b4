//! The MAVLink runtime.
