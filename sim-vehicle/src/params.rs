//! The boat's parameter table: the ArduPilot Rover parameters this simulator reads, plus the
//! model's thrust limits (`SIM_TAU_MAX_*`, named after ArduPilot's SITL `SIM_` group).
//!
//! Values are stored as `f32` and sent as PARAM_VALUE with the ArduPilot type of each
//! parameter (C-cast float encoding, `MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT`). Integer
//! parameters are rounded on set, and every value is clamped to its range, as ArduPilot does
//! for the ranges it enforces.

use mavlink::dialects::ardupilotmega::MavParamType;
use thiserror::Error;

/// One parameter's definition.
#[derive(Debug, Clone, Copy)]
pub struct ParamDef {
    /// Name (at most 16 characters).
    pub name: &'static str,
    /// Wire type.
    pub kind: MavParamType,
    /// Lowest accepted value.
    pub min: f32,
    /// Highest accepted value.
    pub max: f32,
}

const fn def(name: &'static str, kind: MavParamType, min: f32, max: f32) -> ParamDef {
    ParamDef {
        name,
        kind,
        min,
        max,
    }
}

use MavParamType::{
    MAV_PARAM_TYPE_INT16 as I16, MAV_PARAM_TYPE_INT32 as I32, MAV_PARAM_TYPE_INT8 as I8,
    MAV_PARAM_TYPE_REAL32 as F32,
};

/// Every parameter, in PARAM_REQUEST_LIST order.
pub const DEFS: &[ParamDef] = &[
    def("SYSID_THISMAV", I16, 1.0, 255.0),
    def("SYSID_MYGCS", I16, 1.0, 255.0),
    def("FRAME_CLASS", I8, 0.0, 3.0),
    def("FRAME_TYPE", I8, 0.0, 3.0),
    def("ARMING_CHECK", I32, 0.0, 1.0e6),
    def("RC_OVERRIDE_TIME", F32, -1.0, 120.0),
    def("RC_OPTIONS", I32, 0.0, 1.0e6),
    def("FS_GCS_ENABLE", I8, 0.0, 2.0),
    def("FS_GCS_TIMEOUT", F32, 2.0, 120.0),
    def("FS_ACTION", I8, 0.0, 5.0),
    def("GUID_TIMEOUT", F32, 0.1, 120.0),
    def("WP_SPEED", F32, 0.0, 100.0),
    def("WP_RADIUS", F32, 0.0, 1000.0),
    def("MOT_SLEWRATE", I16, 0.0, 1000.0),
    def("RC1_MIN", I16, 800.0, 2200.0),
    def("RC1_MAX", I16, 800.0, 2200.0),
    def("RC1_TRIM", I16, 800.0, 2200.0),
    def("RC3_MIN", I16, 800.0, 2200.0),
    def("RC3_MAX", I16, 800.0, 2200.0),
    def("RC3_TRIM", I16, 800.0, 2200.0),
    def("RC4_MIN", I16, 800.0, 2200.0),
    def("RC4_MAX", I16, 800.0, 2200.0),
    def("RC4_TRIM", I16, 800.0, 2200.0),
    def("SIM_TAU_MAX_X", F32, 0.0, 1000.0),
    def("SIM_TAU_MAX_Y", F32, 0.0, 1000.0),
    def("SIM_TAU_MAX_N", F32, 0.0, 1000.0),
];

/// A PARAM_SET that cannot be applied.
#[derive(Debug, Error, PartialEq)]
pub enum ParamError {
    /// No parameter by that name (ArduPilot stays silent; so does the simulator).
    #[error("no parameter named {name:?}")]
    Unknown {
        /// The name asked for.
        name: String,
    },
    /// NaN or infinite value.
    #[error("parameter {name} cannot be {value}")]
    NotFinite {
        /// Parameter name.
        name: &'static str,
        /// The value sent.
        value: f32,
    },
}

/// Current values, index-aligned with [`DEFS`].
#[derive(Debug, Clone)]
pub struct Params {
    values: Vec<f32>,
}

/// Index of a parameter name in [`DEFS`].
pub fn index_of(name: &str) -> Option<usize> {
    DEFS.iter().position(|d| d.name == name)
}

impl Params {
    /// Defaults: ArduPilot Rover's, with FRAME_CLASS 2 (boat), FRAME_TYPE 1 (omni), the given
    /// system ids and the model's thrust limits.
    pub fn new(sysid: u8, gcs_sysid: u8, tau_max: [f64; 3]) -> Self {
        let mut p = Self {
            values: vec![0.0; DEFS.len()],
        };
        let init: &[(&str, f32)] = &[
            ("SYSID_THISMAV", f32::from(sysid)),
            ("SYSID_MYGCS", f32::from(gcs_sysid)),
            ("FRAME_CLASS", 2.0),
            ("FRAME_TYPE", 1.0),
            ("ARMING_CHECK", 1.0),
            ("RC_OVERRIDE_TIME", 3.0),
            ("RC_OPTIONS", 0.0),
            ("FS_GCS_ENABLE", 0.0),
            ("FS_GCS_TIMEOUT", 5.0),
            ("FS_ACTION", 2.0),
            ("GUID_TIMEOUT", 3.0),
            ("WP_SPEED", 2.0),
            ("WP_RADIUS", 2.0),
            ("MOT_SLEWRATE", 100.0),
            ("RC1_MIN", 1100.0),
            ("RC1_MAX", 1900.0),
            ("RC1_TRIM", 1500.0),
            ("RC3_MIN", 1100.0),
            ("RC3_MAX", 1900.0),
            ("RC3_TRIM", 1500.0),
            ("RC4_MIN", 1100.0),
            ("RC4_MAX", 1900.0),
            ("RC4_TRIM", 1500.0),
            ("SIM_TAU_MAX_X", tau_max[0] as f32),
            ("SIM_TAU_MAX_Y", tau_max[1] as f32),
            ("SIM_TAU_MAX_N", tau_max[2] as f32),
        ];
        for (name, v) in init {
            let i = index_of(name).expect("every default names a defined parameter");
            p.values[i] = *v;
        }
        p
    }

    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.values.len()
    }

    /// Whether the table is empty (never).
    pub fn is_empty(&self) -> bool {
        self.values.is_empty()
    }

    /// Value by name.
    ///
    /// # Panics
    /// If `name` is not in [`DEFS`] (a programming error: names are compile-time constants).
    pub fn get(&self, name: &str) -> f32 {
        self.values[index_of(name).unwrap_or_else(|| panic!("parameter {name} is not defined"))]
    }

    /// Value and definition by index.
    pub fn at(&self, index: usize) -> Option<(&'static ParamDef, f32)> {
        Some((DEFS.get(index)?, *self.values.get(index)?))
    }

    /// Set by name; returns the index and the value actually stored (rounded, clamped).
    ///
    /// # Errors
    /// [`ParamError`] if the name is unknown or the value not finite; nothing changes then.
    pub fn set(&mut self, name: &str, value: f32) -> Result<(usize, f32), ParamError> {
        let i = index_of(name).ok_or_else(|| ParamError::Unknown {
            name: name.to_owned(),
        })?;
        let d = &DEFS[i];
        if !value.is_finite() {
            return Err(ParamError::NotFinite {
                name: d.name,
                value,
            });
        }
        let mut v = value.clamp(d.min, d.max);
        if d.kind != F32 {
            v = v.round();
        }
        self.values[i] = v;
        Ok((i, v))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_fit_param_id_and_are_unique() {
        for (i, d) in DEFS.iter().enumerate() {
            assert!(d.name.len() <= 16, "{}", d.name);
            assert_eq!(index_of(d.name), Some(i), "{} twice", d.name);
        }
    }

    #[test]
    fn set_rounds_integers_clamps_and_rejects_unknown() {
        let mut p = Params::new(1, 255, [2.0, 2.0, 1.5]);
        assert_eq!(p.set("SYSID_MYGCS", 190.6).unwrap().1, 191.0);
        assert_eq!(p.get("SYSID_MYGCS"), 191.0);
        assert_eq!(p.set("RC_OVERRIDE_TIME", 0.25).unwrap().1, 0.25);
        assert_eq!(p.set("FS_GCS_TIMEOUT", 0.5).unwrap().1, 2.0);
        assert!(matches!(
            p.set("NOPE", 1.0),
            Err(ParamError::Unknown { .. })
        ));
        assert!(p.set("WP_SPEED", f32::NAN).is_err());
        assert_eq!(p.get("WP_SPEED"), 2.0);
        assert_eq!(p.get("SIM_TAU_MAX_N"), 1.5);
    }
}
