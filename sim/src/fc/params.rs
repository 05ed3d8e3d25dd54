//! The flight stack's parameter table (ArduCopter names, units and types), PARAM_* semantics.

use mavlink::dialects::ardupilotmega::MavParamType;

/// One parameter: name, value, default, allowed range and the MAVLink type ArduPilot uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParamDef {
    /// Name (at most 16 characters).
    pub name: &'static str,
    /// Current value.
    pub value: f32,
    /// Default value.
    pub default: f32,
    /// Lowest accepted value.
    pub min: f32,
    /// Highest accepted value.
    pub max: f32,
    /// Wire type reported in PARAM_VALUE.
    pub ptype: MavParamType,
    /// Unit and meaning.
    pub doc: &'static str,
}

const fn def(
    name: &'static str,
    default: f32,
    min: f32,
    max: f32,
    ptype: MavParamType,
    doc: &'static str,
) -> ParamDef {
    ParamDef {
        name,
        value: default,
        default,
        min,
        max,
        ptype,
        doc,
    }
}

/// Parameter table in PARAM_REQUEST_LIST order (index = position).
#[derive(Debug, Clone, PartialEq)]
pub struct ParamTable {
    params: Vec<ParamDef>,
}

impl Default for ParamTable {
    fn default() -> Self {
        use MavParamType::*;
        Self {
            params: vec![
                def("ANGLE_MAX", 3000.0, 1000.0, 8000.0, MAV_PARAM_TYPE_INT16, "max lean angle, centidegrees"),
                def("BATT_ARM_VOLT", 0.0, 0.0, 100.0, MAV_PARAM_TYPE_REAL32, "battery voltage below which arming is refused, V (0 = no check)"),
                def("DISARM_DELAY", 10.0, 0.0, 127.0, MAV_PARAM_TYPE_INT8, "auto-disarm delay after landing, s (0 = never)"),
                def("GUID_OPTIONS", 0.0, 0.0, 16383.0, MAV_PARAM_TYPE_INT32, "guided options bitmask; bit 3 (8): SET_ATTITUDE_TARGET thrust is thrust, not climb rate"),
                def("GUID_TIMEOUT", 3.0, 0.1, 5.0, MAV_PARAM_TYPE_REAL32, "guided attitude target timeout, s"),
                def("LAND_ALT_LOW", 1000.0, 100.0, 10000.0, MAV_PARAM_TYPE_INT16, "height below which LAND descends at LAND_SPEED, cm"),
                def("LAND_SPEED", 50.0, 30.0, 200.0, MAV_PARAM_TYPE_INT16, "final descent speed in LAND, cm/s"),
                def("LAND_SPEED_HIGH", 0.0, 0.0, 500.0, MAV_PARAM_TYPE_REAL32, "descent speed above LAND_ALT_LOW, cm/s (0 = WPNAV_SPEED_DN)"),
                def("MOT_THST_HOVER", 0.35, 0.125, 0.6875, MAV_PARAM_TYPE_REAL32, "motor thrust needed to hover, 0..1 (set from the airframe at start, as ArduCopter learns it)"),
                def("SIM_ATT_NOISE", 0.0, 0.0, 10.0, MAV_PARAM_TYPE_REAL32, "sim: std-dev of noise on reported attitude, deg"),
                def("SIM_EKF_READY_S", 0.0, 0.0, 120.0, MAV_PARAM_TYPE_REAL32, "sim: seconds after boot before the position estimate is ready (ArduCopter SITL needs 24-42 s): no LOCAL_POSITION_NED before, and arming refused with \"Arm: Need Position Estimate\" (0 = ready at boot)"),
                def("SIM_GPS_DISABLE", 0.0, 0.0, 1.0, MAV_PARAM_TYPE_INT8, "sim: 1 = no GPS (no position estimate: LOCAL_POSITION_NED is not sent; GLOBAL_POSITION_INT keeps the barometric relative_alt)"),
                def("SIM_LINK_DROP", 0.0, 0.0, 1.0, MAV_PARAM_TYPE_REAL32, "sim: probability that a MAVLink message (either way) is lost"),
                def("SIM_WIND_DIR", 0.0, 0.0, 360.0, MAV_PARAM_TYPE_REAL32, "sim: direction the wind blows from, deg"),
                def("SIM_WIND_SPD", 0.0, 0.0, 30.0, MAV_PARAM_TYPE_REAL32, "sim: wind speed, m/s"),
                def("SYSID_THISMAV", 1.0, 1.0, 255.0, MAV_PARAM_TYPE_INT16, "MAVLink system id (read at start)"),
                def("WPNAV_SPEED_DN", 150.0, 10.0, 500.0, MAV_PARAM_TYPE_REAL32, "descent speed for thrust 0.0, cm/s"),
                def("WPNAV_SPEED_UP", 250.0, 10.0, 1000.0, MAV_PARAM_TYPE_REAL32, "climb speed for thrust 1.0, cm/s"),
            ],
        }
    }
}

impl ParamTable {
    /// Number of parameters.
    pub fn len(&self) -> usize {
        self.params.len()
    }

    /// True when the table is empty.
    pub fn is_empty(&self) -> bool {
        self.params.is_empty()
    }

    /// Value by name.
    pub fn get(&self, name: &str) -> Option<f32> {
        self.params.iter().find(|p| p.name == name).map(|p| p.value)
    }

    /// Definition and index by name.
    pub fn find(&self, name: &str) -> Option<(usize, &ParamDef)> {
        self.params.iter().enumerate().find(|(_, p)| p.name == name)
    }

    /// Definition by index.
    pub fn by_index(&self, index: usize) -> Option<&ParamDef> {
        self.params.get(index)
    }

    /// All definitions in index order.
    pub fn iter(&self) -> impl Iterator<Item = &ParamDef> {
        self.params.iter()
    }

    /// Set by name. Integer-typed values are rounded; values are clamped to the range.
    /// Returns the stored value and index, or an error for an unknown name or a non-finite value.
    pub fn set(&mut self, name: &str, value: f32) -> Result<(usize, f32), ParamError> {
        if !value.is_finite() {
            return Err(ParamError::NotFinite(name.to_string()));
        }
        let (i, p) = self
            .params
            .iter_mut()
            .enumerate()
            .find(|(_, p)| p.name == name)
            .ok_or_else(|| ParamError::Unknown(name.to_string()))?;
        let mut v = value.clamp(p.min, p.max);
        if p.ptype != MavParamType::MAV_PARAM_TYPE_REAL32 {
            v = v.round();
        }
        p.value = v;
        Ok((i, v))
    }
}

/// Errors from parameter writes.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParamError {
    /// No parameter by that name.
    #[error("unknown parameter {0}")]
    Unknown(String),
    /// NaN or infinite value.
    #[error("non-finite value for {0}")]
    NotFinite(String),
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_match_arducopter() {
        let t = ParamTable::default();
        assert_eq!(t.get("GUID_TIMEOUT"), Some(3.0));
        assert_eq!(t.get("WPNAV_SPEED_UP"), Some(250.0));
        assert_eq!(t.get("WPNAV_SPEED_DN"), Some(150.0));
        assert_eq!(t.get("ANGLE_MAX"), Some(3000.0));
        assert_eq!(t.get("DISARM_DELAY"), Some(10.0));
        assert!(t.iter().all(|p| p.name.len() <= 16));
    }

    #[test]
    fn set_clamps_rounds_and_rejects() {
        let mut t = ParamTable::default();
        assert_eq!(t.set("ANGLE_MAX", 2500.4).unwrap().1, 2500.0);
        assert_eq!(t.set("GUID_TIMEOUT", 99.0).unwrap().1, 5.0);
        assert_eq!(t.set("NOPE", 1.0), Err(ParamError::Unknown("NOPE".into())));
        assert!(t.set("GUID_OPTIONS", f32::NAN).is_err());
        assert_eq!(t.get("GUID_OPTIONS"), Some(0.0));
    }
}
