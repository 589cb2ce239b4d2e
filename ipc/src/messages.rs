//! Payloads. Field order puts 8-byte fields first so `#[repr(C)]` adds no hidden padding
//! that would differ between compilers.

use iceoryx2::prelude::ZeroCopySend;
use model::spec::{Mode, Objectives, Stage};
use model::state::{NU, NX};
use model::trajectory::{Trajectory, TrajectorySample};

/// Bumped whenever a payload's layout or meaning changes.
pub const PROTOCOL_VERSION: u32 = 10;

// The layouts every process relies on (8-byte fields first, no padding): a field added,
// removed or moved changes a size here, and `PROTOCOL_VERSION` must change with it.
const _: () = assert!(std::mem::size_of::<PlanRequest>() == 88);
const _: () = assert!(std::mem::size_of::<ControllerStatus>() == 232);

/// Samples one trajectory message holds: 60 s at the controller's 100 Hz (several laps).
pub const MAX_SAMPLES: usize = 6000;

/// Values per sample: t, the 17 states, the 4 inputs.
pub const SAMPLE_WIDTH: usize = 1 + NX + NU;

/// Bytes of a text field (error messages, track names), NUL-padded UTF-8.
pub const TEXT: usize = 256;

/// Planner effort on the wire, in [`PlanRequest::profile`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Profile {
    /// The planner's default settings (a plan from the track's start).
    Quality = 0,
    /// Fewer iterations (replans in flight).
    Fast = 1,
}

impl TryFrom<u8> for Profile {
    type Error = MessageError;
    fn try_from(v: u8) -> Result<Profile, MessageError> {
        match v {
            0 => Ok(Profile::Quality),
            1 => Ok(Profile::Fast),
            _ => Err(MessageError::Unknown {
                field: "profile",
                value: u32::from(v),
            }),
        }
    }
}

/// Ask the planner worker for a trajectory through the configured track.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("flightd::PlanRequest")]
#[repr(C)]
pub struct PlanRequest {
    /// Increasing per request; a newer request supersedes an older one still being planned.
    pub id: u64,
    /// Fraction of the thrust and rate limits kept in reserve for the controller.
    pub margin: f64,
    /// Clearance [m] beyond the collision radius kept from gate frames.
    pub gate_clearance: f64,
    /// Output sample spacing [s].
    pub dt: f64,
    /// 0: plan the track from its start. Otherwise replan the rest of this earlier plan from
    /// its state at `from_time_s` (its own clock).
    pub replan_of: u64,
    pub from_time_s: f64,
    /// The vehicle's mass to plan for [kg]; 0: the configured vehicle's. A replan for the
    /// mass the controller measured in flight (within half to twice the configured one).
    pub mass_kg: f64,
    /// Stage 3's wall-clock budget [s] in a time-only plan and in a perception plan (`[flightd]
    /// stage3_time_limit_s`, `perception_time_limit_s`); past it stage 2's plan is flown.
    pub stage3_time_limit_s: f64,
    pub perception_time_limit_s: f64,
    /// A replan's full-model budget [s] (`[flightd.planner] replan_time_limit_s`, raised
    /// where the switch lies further ahead: `flightd::mass_check::replan_request`); past it
    /// the stage-2 replan planned beside it is flown.
    pub replan_time_limit_s: f64,
    pub version: u32,
    /// `model::spec::Mode` (towp 0, togt 1): read with [`PlanRequest::mode`].
    pub mode: u8,
    /// [`Profile`]: read with [`PlanRequest::profile`].
    pub profile: u8,
    /// Perception objectives (bits: LA 1, FOV 2, PUM 4). Zero: the time-optimal stage-2
    /// plan; otherwise stage 3 with those costs (falling back to stage 2, and saying so).
    pub perception: u8,
    /// 1: plan with stage 3 even without perception objectives (time-optimal on the full
    /// model); 0: stage 2 unless objectives ask for stage 3.
    pub full_model: u8,
}

/// Outcome of a plan request.
pub const PLAN_OK: u32 = 0;
pub const PLAN_FAILED: u32 = 1;

/// A planned trajectory (or why there is none).
#[derive(Debug, Clone, Copy, ZeroCopySend)]
#[type_name("flightd::PlanResult")]
#[repr(C)]
pub struct PlanResult {
    /// The request this answers.
    pub id: u64,
    pub total_time_s: f64,
    pub compute_time_s: f64,
    pub dt: f64,
    /// For a replan: the plan it continues and the time on that plan's clock at which this
    /// one's t = 0 is (0 and 0 for a plan from the track's start).
    pub replan_of: u64,
    pub switch_at_s: f64,
    pub samples: [[f64; SAMPLE_WIDTH]; MAX_SAMPLES],
    pub version: u32,
    pub status: u32,
    pub sample_count: u32,
    /// Which planner made the trajectory: 2 (stages 1–2, polynomial) or 3 (stage 3, the
    /// full model); 0 on failure.
    pub stage: u32,
    /// On failure: what went wrong (names the gate where the planner does).
    pub error: [u8; TEXT],
}

/// Which process a heartbeat comes from.
/// The controller's exit code when no flight controller's heartbeat came while arming.
pub const EXIT_NO_FLIGHT_CONTROLLER: i32 = 4;
/// The controller's exit code when no plan came from the planner worker while arming.
pub const EXIT_NO_PLAN: i32 = 5;

pub const PROCESS_PLANNER_WORKER: u32 = 1;
pub const PROCESS_CONTROLLER: u32 = 2;

/// "Still alive and working", from every supervised process (10 Hz). The supervisor restarts
/// a process whose heartbeats stop.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("flightd::Heartbeat")]
#[repr(C)]
pub struct Heartbeat {
    /// Increments with every beat.
    pub counter: u64,
    /// Seconds since the process started.
    pub uptime_s: f64,
    pub version: u32,
    pub process: u32,
    pub pid: u32,
    /// Process-specific state (planner worker: 1 while planning).
    pub busy: u32,
}

impl Heartbeat {
    pub fn new(process: u32, counter: u64, uptime_s: f64, busy: bool) -> Heartbeat {
        Heartbeat {
            counter,
            uptime_s,
            version: PROTOCOL_VERSION,
            process,
            pid: std::process::id(),
            busy: u32::from(busy),
        }
    }
}

/// What the daemon asks of the flight process, in [`ControllerCommand::command`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum GroundCommand {
    /// End the race where the vehicle is and hand over to the flight controller's landing.
    Land = 1,
    /// Take off and race (to a controller armed and waiting on the ground).
    Start = 2,
    /// Disarm (a controller armed and waiting on the ground; refused by flightd in flight).
    Disarm = 3,
}

impl TryFrom<u32> for GroundCommand {
    type Error = MessageError;
    fn try_from(v: u32) -> Result<GroundCommand, MessageError> {
        Ok(match v {
            1 => GroundCommand::Land,
            2 => GroundCommand::Start,
            3 => GroundCommand::Disarm,
            _ => {
                return Err(MessageError::Unknown {
                    field: "command",
                    value: v,
                });
            }
        })
    }
}

/// A command from the daemon to the flight process, from the ground station: LAND (end the
/// race where the vehicle is and hand over to the flight controller's landing), and for a
/// controller armed on the ground, START and DISARM.
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("flightd::ControllerCommand")]
#[repr(C)]
pub struct ControllerCommand {
    /// Increasing per command.
    pub id: u64,
    pub version: u32,
    pub command: u32,
}

impl ControllerCommand {
    /// `command` with this id.
    pub fn new(id: u64, command: GroundCommand) -> ControllerCommand {
        ControllerCommand {
            id,
            version: PROTOCOL_VERSION,
            command: command as u32,
        }
    }

    pub fn land(id: u64) -> ControllerCommand {
        ControllerCommand::new(id, GroundCommand::Land)
    }

    pub fn start(id: u64) -> ControllerCommand {
        ControllerCommand::new(id, GroundCommand::Start)
    }

    pub fn disarm(id: u64) -> ControllerCommand {
        ControllerCommand::new(id, GroundCommand::Disarm)
    }

    /// The command of this protocol, or `None` for a foreign version or an unknown command.
    pub fn kind(&self) -> Option<GroundCommand> {
        if self.version != PROTOCOL_VERSION {
            return None;
        }
        GroundCommand::try_from(self.command).ok()
    }

    /// Whether this is a land command of this protocol.
    pub fn is_land(&self) -> bool {
        self.kind() == Some(GroundCommand::Land)
    }
}

/// What the flight process is doing, in [`ControllerStatus::phase`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u32)]
pub enum Phase {
    /// Climbing to the race's first state, and the hover before the start.
    Takeoff = 0,
    Race = 1,
    /// Handed over to the flight controller's landing.
    Landing = 2,
    /// Armed on the ground, waiting for the ground station's race start (or disarm).
    Armed = 3,
}

impl TryFrom<u32> for Phase {
    type Error = MessageError;
    fn try_from(v: u32) -> Result<Phase, MessageError> {
        Ok(match v {
            0 => Phase::Takeoff,
            1 => Phase::Race,
            2 => Phase::Landing,
            3 => Phase::Armed,
            _ => {
                return Err(MessageError::Unknown {
                    field: "phase",
                    value: v,
                });
            }
        })
    }
}

impl From<Phase> for u32 {
    fn from(p: Phase) -> u32 {
        p as u32
    }
}

impl ControllerStatus {
    /// The phase, or `None` for a value this build does not know.
    pub fn phase(&self) -> Option<Phase> {
        Phase::try_from(self.phase).ok()
    }
}

/// The codes of [`ControllerStatus::estimate_health`].
pub mod estimate_health {
    /// No estimate of the controller's: it flies on the flight controller's odometry.
    pub const NONE: u32 = 0;
    pub const GOOD: u32 = 1;
    pub const DEGRADED: u32 = 2;
    pub const LOST: u32 = 3;
}

/// What the controller is doing, at 10 Hz, for the daemon and the ground station.
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("flightd::ControllerStatus")]
#[repr(C)]
pub struct ControllerStatus {
    /// Reference time of the flight [s].
    pub time_s: f64,
    /// State estimate: world position (z up), attitude [w, x, y, z], velocity.
    pub position: [f64; 3],
    pub attitude: [f64; 4],
    pub velocity: [f64; 3],
    pub contour_error_m: f64,
    pub lag_error_m: f64,
    /// Computation of the last tick [ms].
    pub solve_ms: f64,
    pub ticks: u64,
    pub deadline_misses: u64,
    pub held_commands: u64,
    /// The plan being flown and the time on its own clock (what a replan request names).
    pub plan_id: u64,
    pub plan_time_s: f64,
    /// The vehicle's mass as the controller's online estimate has it [kg] (NaN before the
    /// controller flies; `controller::estimator`).
    pub estimated_mass_kg: f64,
    pub version: u32,
    pub phase: u32,
    pub pid: u32,
    /// Replans the control loop refused for arriving after their switch time (it flies on
    /// with the plan it has; `controller::control_loop::LoopSettings::max_switch_delay`).
    pub refused_replans: u32,
    /// The onboard visual-inertial estimate, when the controller flies on it: its health
    /// (0: none, the flight controller's odometry is flown; 1 good, 2 degraded, 3 lost), the
    /// position's σ [m], the time since the last camera fix taken [s] (NaN without one), and
    /// the fixes taken and refused by its outlier gate, and the corners refused as false
    /// detections.
    pub estimate_sigma_m: f64,
    pub estimate_blind_s: f64,
    pub estimate_health: u32,
    pub fixes_taken: u32,
    pub fixes_rejected: u32,
    pub corners_refused: u32,
    /// The link to the flight controller as the controller measures it: the fraction of
    /// its frames lost and the one-way latency by TIMESYNC [ms] (NaN until measured), the
    /// states that arrived out of order, and 1 once it has stayed worse than its bounds
    /// and ended the race.
    pub link_loss: f64,
    pub link_latency_ms: f64,
    pub link_out_of_order: u32,
    pub link_degraded: u32,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MessageError {
    #[error(
        "protocol version {got}, this build speaks {PROTOCOL_VERSION}: rebuild all processes together"
    )]
    Version { got: u32 },
    #[error("the trajectory has {0} samples, a message holds at most {MAX_SAMPLES}")]
    TooLong(usize),
    #[error("the trajectory message is inconsistent: {0}")]
    Malformed(&'static str),
    #[error("planning failed: {0}")]
    PlanFailed(String),
    #[error(
        "unknown {field} {value} (this build knows another set: rebuild all processes together)"
    )]
    Unknown { field: &'static str, value: u32 },
    #[error(transparent)]
    Spec(#[from] model::spec::SpecError),
}

/// Copy text into a fixed field (cut at a character boundary).
pub fn write_text(field: &mut [u8; TEXT], text: &str) {
    *field = [0; TEXT];
    let mut end = text.len().min(TEXT - 1);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    field[..end].copy_from_slice(&text.as_bytes()[..end]);
}

pub fn read_text(field: &[u8; TEXT]) -> String {
    let end = field.iter().position(|&b| b == 0).unwrap_or(TEXT);
    String::from_utf8_lossy(&field[..end]).into_owned()
}

impl PlanRequest {
    /// A time-only stage-2 plan from the track's start.
    pub fn new(
        id: u64,
        mode: Mode,
        profile: Profile,
        margin: f64,
        gate_clearance: f64,
    ) -> PlanRequest {
        PlanRequest {
            id,
            margin,
            gate_clearance,
            dt: 0.01,
            replan_of: 0,
            from_time_s: 0.0,
            mass_kg: 0.0,
            stage3_time_limit_s: model::spec::DEFAULT_FLIGHT_STAGE3_TIME_LIMIT_S,
            perception_time_limit_s: model::spec::DEFAULT_PERCEPTION_TIME_LIMIT_S,
            replan_time_limit_s: model::spec::DEFAULT_REPLAN_TIME_LIMIT_S,
            version: PROTOCOL_VERSION,
            mode: mode.to_u8(),
            profile: profile as u8,
            perception: 0,
            full_model: 0,
        }
    }

    /// The same request planned with `stage` and `objectives` (objectives need stage 3).
    pub fn planning(self, stage: Stage, objectives: Objectives) -> PlanRequest {
        PlanRequest {
            perception: objectives.bits() as u8,
            full_model: u8::from(stage == Stage::Full),
            ..self
        }
    }

    /// The same request with stage 3's time limits [s] (time-only, perception, a replan's).
    pub fn with_time_limits(self, stage3_s: f64, perception_s: f64, replan_s: f64) -> PlanRequest {
        PlanRequest {
            stage3_time_limit_s: stage3_s,
            perception_time_limit_s: perception_s,
            replan_time_limit_s: replan_s,
            ..self
        }
    }

    /// A replan of plan `of` from its time `from`, as this request otherwise (replans
    /// plan with the fast profile, and with stage 2 whatever this one asked).
    pub fn replan_from(&self, id: u64, of: u64, from: f64) -> PlanRequest {
        PlanRequest {
            id,
            replan_of: of,
            from_time_s: from,
            profile: Profile::Fast as u8,
            ..*self
        }
    }

    pub fn mode(&self) -> Result<Mode, MessageError> {
        Ok(Mode::try_from(self.mode)?)
    }

    pub fn profile(&self) -> Result<Profile, MessageError> {
        Profile::try_from(self.profile)
    }

    pub fn objectives(&self) -> Result<Objectives, MessageError> {
        Ok(Objectives::try_from_bits(u32::from(self.perception))?)
    }

    /// The stage asked for (objectives plan with stage 3 whatever this says).
    pub fn stage(&self) -> Result<Stage, MessageError> {
        match self.full_model {
            0 => Ok(Stage::Poly),
            1 => Ok(Stage::Full),
            v => Err(MessageError::Unknown {
                field: "full_model",
                value: u32::from(v),
            }),
        }
    }

    pub fn check(&self) -> Result<(), MessageError> {
        if self.version != PROTOCOL_VERSION {
            return Err(MessageError::Version { got: self.version });
        }
        self.mode()?;
        self.profile()?;
        self.objectives()?;
        self.stage()?;
        let in_range = (0.0..0.9).contains(&self.margin)
            && (0.0..f64::INFINITY).contains(&self.gate_clearance)
            && self.dt > 0.0
            && self.dt <= 1.0
            && self.from_time_s.is_finite()
            && (0.0..f64::INFINITY).contains(&self.mass_kg)
            && self.stage3_time_limit_s > 0.0
            && self.stage3_time_limit_s.is_finite()
            && self.perception_time_limit_s > 0.0
            && self.perception_time_limit_s.is_finite()
            && self.replan_time_limit_s > 0.0
            && self.replan_time_limit_s.is_finite();
        if !in_range {
            return Err(MessageError::Malformed(
                "margin, clearance, dt, mass or time limits out of range",
            ));
        }
        Ok(())
    }
}

impl PlanResult {
    /// Fill a result in place. `out` must point at writable memory for one `PlanResult`
    /// (a loaned iceoryx2 sample); it is zeroed first, so every field is initialised.
    ///
    /// # Safety
    /// `out` must be valid for writes of `size_of::<PlanResult>()` bytes and aligned.
    pub unsafe fn write_into(
        out: *mut PlanResult,
        id: u64,
        outcome: Result<(&Trajectory, f64, f64), &str>,
    ) -> Result<(), MessageError> {
        // SAFETY (caller): `out` is valid and aligned; all-zero bytes are a valid PlanResult.
        let r = unsafe {
            std::ptr::write_bytes(out, 0, 1);
            &mut *out
        };
        r.version = PROTOCOL_VERSION;
        r.id = id;
        match outcome {
            Ok((traj, total_time, compute_time)) => {
                if traj.samples.len() > MAX_SAMPLES {
                    r.status = PLAN_FAILED;
                    let e = MessageError::TooLong(traj.samples.len());
                    write_text(&mut r.error, &e.to_string());
                    return Err(e);
                }
                r.status = PLAN_OK;
                r.total_time_s = total_time;
                r.compute_time_s = compute_time;
                r.dt = traj.dt;
                r.sample_count = traj.samples.len() as u32;
                for (row, s) in r.samples.iter_mut().zip(&traj.samples) {
                    row[0] = s.t;
                    let x = s.state.to_vector();
                    row[1..=NX].copy_from_slice(x.as_slice());
                    row[1 + NX..].copy_from_slice(s.input.as_slice());
                }
            }
            Err(why) => {
                r.status = PLAN_FAILED;
                write_text(&mut r.error, why);
            }
        }
        Ok(())
    }

    /// The trajectory this message carries (allocates: done once per plan, off the
    /// control path).
    pub fn to_trajectory(&self) -> Result<Trajectory, MessageError> {
        if self.version != PROTOCOL_VERSION {
            return Err(MessageError::Version { got: self.version });
        }
        if self.status != PLAN_OK {
            return Err(MessageError::PlanFailed(read_text(&self.error)));
        }
        let n = self.sample_count as usize;
        if !((2..=MAX_SAMPLES).contains(&n) && self.dt > 0.0 && self.dt.is_finite()) {
            return Err(MessageError::Malformed("sample count or spacing"));
        }
        let samples: Vec<TrajectorySample> = self.samples[..n]
            .iter()
            .map(|row| {
                let x = model::dynamics::StateVector::from_column_slice(&row[1..=NX]);
                TrajectorySample {
                    t: row[0],
                    state: model::State::from_vector(&x),
                    input: model::dynamics::Input::from_column_slice(&row[1 + NX..]),
                }
            })
            .collect();
        if samples
            .iter()
            .any(|s| !s.t.is_finite() || !s.state.to_vector().iter().all(|v| v.is_finite()))
        {
            return Err(MessageError::Malformed("non-finite sample"));
        }
        Ok(Trajectory {
            samples,
            dt: self.dt,
            ..Trajectory::default()
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use model::dynamics::Input;
    use model::state::State;
    use nalgebra::{Vector3, Vector4};

    fn traj(n: usize) -> Trajectory {
        Trajectory {
            samples: (0..n)
                .map(|k| {
                    let mut s = State::at_rest(
                        Vector3::new(k as f64, 1.0, 2.0),
                        Vector4::new(1.0, 2.0, 3.0, 4.0),
                    );
                    s.v.x = 0.5;
                    TrajectorySample {
                        t: k as f64 * 0.01,
                        state: s,
                        input: Input::new(1.0, -1.0, 0.5, 0.0),
                    }
                })
                .collect(),
            dt: 0.01,
            ..Trajectory::default()
        }
    }

    #[test]
    fn a_trajectory_survives_the_round_trip_through_a_message() {
        let t = traj(300);
        let mut msg = Box::<PlanResult>::new_uninit();
        unsafe { PlanResult::write_into(msg.as_mut_ptr(), 7, Ok((&t, 3.0, 0.5))).unwrap() };
        let msg = unsafe { msg.assume_init() };
        assert_eq!(msg.id, 7);
        let back = msg.to_trajectory().unwrap();
        assert_eq!(back.samples, t.samples);
        assert_eq!(back.dt, 0.01);
    }

    #[test]
    fn failures_versions_and_overlong_trajectories_are_named() {
        let mut msg = Box::<PlanResult>::new_uninit();
        unsafe { PlanResult::write_into(msg.as_mut_ptr(), 1, Err("gate g3: too tight")).unwrap() };
        let mut msg = unsafe { msg.assume_init() };
        assert_eq!(
            msg.to_trajectory().unwrap_err(),
            MessageError::PlanFailed("gate g3: too tight".into())
        );
        msg.version = 99;
        assert!(matches!(
            msg.to_trajectory(),
            Err(MessageError::Version { got: 99 })
        ));
        let mut big = Box::<PlanResult>::new_uninit();
        let long = traj(MAX_SAMPLES + 1);
        let r = unsafe { PlanResult::write_into(big.as_mut_ptr(), 2, Ok((&long, 1.0, 1.0))) };
        assert_eq!(r, Err(MessageError::TooLong(MAX_SAMPLES + 1)));
        let big = unsafe { big.assume_init() };
        assert_eq!(big.status, PLAN_FAILED);
    }

    #[test]
    fn requests_out_of_range_are_rejected() {
        assert!(
            PlanRequest::new(1, Mode::Togt, Profile::Quality, 0.08, 0.1)
                .check()
                .is_ok()
        );
        let mut r = PlanRequest::new(1, Mode::Togt, Profile::Quality, 0.08, 0.1);
        r.mode = 5;
        assert!(r.check().unwrap_err().to_string().contains("mode 5"));
        r.mode = Mode::Towp.to_u8();
        r.perception = 9;
        assert!(r.check().is_err());
        r.perception = 0;
        r.margin = f64::NAN;
        assert!(r.check().is_err());
        r.margin = 0.1;
        r.version = 0;
        assert!(matches!(r.check(), Err(MessageError::Version { got: 0 })));
    }

    #[test]
    fn text_fields_cut_at_character_boundaries() {
        let mut f = [0u8; TEXT];
        let long = "é".repeat(200);
        write_text(&mut f, &long);
        let back = read_text(&f);
        assert!(back.len() < TEXT && back.chars().all(|c| c == 'é'));
    }
}
