//! Helpers for the cross-process tests in `tests/tests/`: spawning the built binaries on
//! free loopback ports and waiting on deadlines.
