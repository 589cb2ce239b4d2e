//! The PX4 parameters the simulated flight controller models, served by the MAVLink
//! parameter protocol as PX4 serves them: PARAM_REQUEST_LIST streams every PARAM_VALUE with
//! its index and the count, PARAM_REQUEST_READ answers by name or index, PARAM_SET stores and
//! echoes the new value. Integer parameters travel "bytewise" (the int32's bytes in the float
//! field, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE), as PX4 sends them.
//!
//! Names, types and defaults are PX4's (`src/modules/commander/commander_params.c`,
//! `src/modules/mc_pos_control/*params.c`, `src/modules/navigator/mission_params.c`, 1.14).
//! Those that change what the simulator does are read through [`Params::get`].

use mavlink::dialects::common::{MavParamType, PARAM_VALUE_DATA};

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Value {
    Float(f32),
    Int(i32),
}

impl Value {
    pub fn as_f64(self) -> f64 {
        match self {
            Value::Float(v) => f64::from(v),
            Value::Int(v) => f64::from(v),
        }
    }
}

/// One parameter: its PX4 name and value (its type is the value's).
#[derive(Clone, Debug, PartialEq)]
pub struct Param {
    pub name: &'static str,
    pub value: Value,
}

/// Why a PARAM_SET was not applied.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SetError {
    Unknown,
    /// The value is not finite or has the wrong type for the parameter.
    BadValue,
}

#[derive(Clone, Debug)]
pub struct Params {
    list: Vec<Param>,
}

impl Params {
    /// PX4's defaults; `offboard_loss_s` (COM_OF_LOSS_T) and `disarm_preflight_s`
    /// (COM_DISARM_PRFLT) come from the simulator's settings.
    pub fn px4_defaults(offboard_loss_s: f64, disarm_preflight_s: f64, system_id: u8) -> Params {
        use Value::{Float, Int};
        let list = [
            // Offboard loss: after COM_OF_LOSS_T without setpoints, COM_OBL_RC_ACT
            // (0 position, 1 altitude, 2 manual, 3 return, 4 land, 5 hold, 6 terminate, 7 disarm).
            ("COM_OF_LOSS_T", Float(offboard_loss_s as f32)),
            ("COM_OBL_RC_ACT", Int(0)),
            // Disarm an armed vehicle that has not taken off after this long [s] (< 0: never).
            ("COM_DISARM_PRFLT", Float(disarm_preflight_s as f32)),
            // Disarm this long after landing [s].
            ("COM_DISARM_LAND", Float(2.0)),
            // 0 RC only, 1 MAVLink only, 2 either, 3 either (first kept), 4 none needed.
            ("COM_RC_IN_MODE", Int(3)),
            ("COM_ARM_WO_GPS", Int(1)),
            ("NAV_DLL_ACT", Int(0)),
            ("NAV_RCL_ACT", Int(2)),
            ("MIS_TAKEOFF_ALT", Float(2.5)),
            ("MPC_TKO_SPEED", Float(1.5)),
            ("MPC_LAND_SPEED", Float(0.7)),
            ("MPC_XY_VEL_MAX", Float(12.0)),
            ("MPC_Z_VEL_MAX_UP", Float(3.0)),
            ("MPC_Z_VEL_MAX_DN", Float(1.5)),
            ("MPC_THR_HOVER", Float(0.5)),
            ("THR_MDL_FAC", Float(0.0)),
            ("MAV_SYS_ID", Int(i32::from(system_id))),
            ("MAV_COMP_ID", Int(1)),
            ("MAV_TYPE", Int(2)),
            ("SYS_AUTOSTART", Int(4001)),
            ("SYS_HITL", Int(0)),
        ]
        .into_iter()
        .map(|(name, value)| Param { name, value })
        .collect();
        Params { list }
    }

    pub fn len(&self) -> usize {
        self.list.len()
    }

    pub fn is_empty(&self) -> bool {
        self.list.is_empty()
    }

    /// A modelled parameter's value as a number (`None` if we do not model it).
    pub fn get(&self, name: &str) -> Option<f64> {
        self.list
            .iter()
            .find(|p| p.name == name)
            .map(|p| p.value.as_f64())
    }

    /// The index of a parameter named by a PARAM_* message's 16-character id.
    pub fn index_of(&self, id: &[u8]) -> Option<usize> {
        let name = param_name(id);
        self.list.iter().position(|p| p.name == name)
    }

    /// PARAM_SET: store `raw` (bytewise for integers) under the type the parameter has.
    pub fn set(&mut self, id: &[u8], raw: f32, kind: MavParamType) -> Result<usize, SetError> {
        let i = self.index_of(id).ok_or(SetError::Unknown)?;
        let p = &mut self.list[i];
        p.value = match (p.value, kind) {
            (Value::Float(_), MavParamType::MAV_PARAM_TYPE_REAL32) if raw.is_finite() => {
                Value::Float(raw)
            }
            (Value::Int(_), MavParamType::MAV_PARAM_TYPE_INT32) => {
                Value::Int(i32::from_le_bytes(raw.to_le_bytes()))
            }
            _ => return Err(SetError::BadValue),
        };
        Ok(i)
    }

    /// PARAM_VALUE for the parameter at `index`.
    pub fn value_message(&self, index: usize) -> Option<PARAM_VALUE_DATA> {
        let p = self.list.get(index)?;
        let (param_value, param_type) = match p.value {
            Value::Float(v) => (v, MavParamType::MAV_PARAM_TYPE_REAL32),
            Value::Int(v) => (
                f32::from_le_bytes(v.to_le_bytes()),
                MavParamType::MAV_PARAM_TYPE_INT32,
            ),
        };
        let mut param_id = [0u8; 16];
        param_id[..p.name.len()].copy_from_slice(p.name.as_bytes());
        Some(PARAM_VALUE_DATA {
            param_value,
            param_count: self.list.len() as u16,
            param_index: index as u16,
            param_id: param_id.into(),
            param_type,
        })
    }
}

/// The name in a 16-byte, NUL-padded (not necessarily terminated) parameter id.
fn param_name(id: &[u8]) -> &str {
    let end = id.iter().position(|b| *b == 0).unwrap_or(id.len());
    std::str::from_utf8(&id[..end]).unwrap_or("")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn id(name: &str) -> [u8; 16] {
        let mut b = [0u8; 16];
        b[..name.len()].copy_from_slice(name.as_bytes());
        b
    }

    #[test]
    fn integers_travel_bytewise_and_floats_as_floats() {
        let mut p = Params::px4_defaults(1.0, 10.0, 1);
        let i = p.index_of(&id("COM_OBL_RC_ACT")).unwrap();
        let raw = f32::from_le_bytes(4i32.to_le_bytes());
        assert_eq!(
            p.set(
                &id("COM_OBL_RC_ACT"),
                raw,
                MavParamType::MAV_PARAM_TYPE_INT32
            ),
            Ok(i)
        );
        assert_eq!(p.get("COM_OBL_RC_ACT"), Some(4.0));
        let msg = p.value_message(i).unwrap();
        assert_eq!(msg.param_value.to_le_bytes(), 4i32.to_le_bytes());
        assert_eq!(msg.param_count as usize, p.len());
        assert_eq!(p.get("COM_OF_LOSS_T"), Some(1.0));
    }

    #[test]
    fn unknown_names_wrong_types_and_nan_are_refused() {
        let mut p = Params::px4_defaults(1.0, 10.0, 1);
        let before = p.clone().list;
        assert_eq!(
            p.set(&id("NO_SUCH"), 1.0, MavParamType::MAV_PARAM_TYPE_REAL32),
            Err(SetError::Unknown)
        );
        assert_eq!(
            p.set(
                &id("COM_OF_LOSS_T"),
                f32::NAN,
                MavParamType::MAV_PARAM_TYPE_REAL32
            ),
            Err(SetError::BadValue)
        );
        assert_eq!(
            p.set(
                &id("COM_OF_LOSS_T"),
                1.0,
                MavParamType::MAV_PARAM_TYPE_INT32
            ),
            Err(SetError::BadValue)
        );
        assert_eq!(p.list, before);
        // A 16-character name fills the id with no terminator.
        assert_eq!(param_name(b"ABCDEFGHIJKLMNOP"), "ABCDEFGHIJKLMNOP");
    }
}
