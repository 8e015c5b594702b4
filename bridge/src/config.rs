//! The one TOML configuration (see config/paper.toml).
