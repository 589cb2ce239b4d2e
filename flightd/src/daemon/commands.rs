//! The ground station's commands and the flight they act on: what the daemon knows of the
//! controller it started (from what it started and what the controller reports), and for
//! each command the answer, what to do and what to tell the ground station. Pure: the
//! supervisor loop in `mod.rs` carries the actions out.

use mavlink::dialects::common::{MavCmd, MavResult, MavSeverity};

/// The controller the daemon started, as far as the daemon knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum FlightState {
    /// No controller.
    Idle,
    /// Started by ARM, not yet reporting `PHASE_ARMED` (taking the plan, arming): it cannot
    /// take commands yet.
    Arming,
    /// Armed on the ground, waiting for START or DISARM.
    ArmedOnGround,
    /// START sent to the armed controller; not yet reported off the ground.
    Starting,
    /// DISARM sent to the armed controller; it is about to exit.
    Disarming,
    /// Taking off, racing or landing (started with `--fly` or by MISSION_START, or reported
    /// a flight phase).
    Flying,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Flight {
    pub state: FlightState,
    /// Whether the controller reported a flight phase (it left, or began to leave, the
    /// ground): its exit then ends a flight, not a wait on the ground.
    pub left_ground: bool,
}

impl Flight {
    pub const IDLE: Flight = Flight {
        state: FlightState::Idle,
        left_ground: false,
    };

    /// A controller was started: waiting on the ground for START, or taking off at once.
    pub fn started(wait_for_start: bool) -> Flight {
        Flight {
            state: if wait_for_start {
                FlightState::Arming
            } else {
                FlightState::Flying
            },
            left_ground: false,
        }
    }

    /// The running controller reported `phase`.
    pub fn on_status(&mut self, phase: Option<ipc::Phase>) {
        if phase == Some(ipc::Phase::Armed) {
            if self.state == FlightState::Arming {
                self.state = FlightState::ArmedOnGround;
            }
        } else {
            self.left_ground = true;
            if self.state != FlightState::Disarming {
                self.state = FlightState::Flying;
            }
        }
    }

    /// The vehicle is (or is about to be) in the air: replans continue the flown plan.
    pub fn in_air(&self) -> bool {
        self.left_ground || matches!(self.state, FlightState::Flying | FlightState::Starting)
    }
}

/// What the daemon knows besides the flight.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Context {
    /// The planner worker is up (its first heartbeat arrived).
    pub ready: bool,
    /// The newest plan result was a failure (its id): there is nothing to start a race with.
    pub failed_plan: Option<u64>,
    /// The plan a start flies (the newest that succeeded), for the ground station's text.
    pub ready_plan: Option<u64>,
}

/// What a command asks the supervisor to do.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Action {
    /// Start the controller: armed and waiting on the ground, or taking off at once.
    StartController { wait_for_start: bool },
    /// Send this command to the running controller.
    Send(ipc::GroundCommand),
    /// Stop a controller that is still arming (waiting for a plan or for the flight
    /// controller's heartbeat, where it reads no commands): a DISARM or LAND then must not
    /// wait out its timeouts.
    CancelArming,
    /// Plan: the rest of the flown plan from the state ahead (`in_air`), else a fresh plan.
    Plan {
        in_air: bool,
        overrides: ReplanOverrides,
    },
}

#[derive(Clone, Debug, PartialEq)]
pub struct Decision {
    pub result: MavResult,
    pub action: Option<Action>,
    pub text: Option<(MavSeverity, String)>,
}

fn answer(result: MavResult) -> Decision {
    Decision {
        result,
        action: None,
        text: None,
    }
}

fn act(action: Action, severity: MavSeverity, text: &str) -> Decision {
    Decision {
        result: MavResult::MAV_RESULT_ACCEPTED,
        action: Some(action),
        text: Some((severity, text.to_string())),
    }
}

fn refuse(result: MavResult, text: String) -> Decision {
    Decision {
        result,
        action: None,
        text: Some((MavSeverity::MAV_SEVERITY_WARNING, text)),
    }
}

/// The answer to a ground station's COMMAND_LONG (from an allowed system id).
pub fn decide(cmd: MavCmd, param1: f32, param2: f32, f: &Flight, c: &Context) -> Decision {
    use FlightState::*;
    use MavResult::*;
    let info = MavSeverity::MAV_SEVERITY_INFO;
    let no_plan = |id: u64| {
        refuse(
            MAV_RESULT_DENIED,
            format!("no plan to fly: plan {id} failed; replan first"),
        )
    };
    match cmd {
        // ARM (param1 = 1): a controller that arms and holds the vehicle on the ground.
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM if param1 == 1.0 => match f.state {
            Idle if !c.ready => answer(MAV_RESULT_TEMPORARILY_REJECTED),
            Idle => match c.failed_plan {
                Some(id) => no_plan(id),
                None => act(
                    Action::StartController {
                        wait_for_start: true,
                    },
                    info,
                    &format!(
                        "arming{}: the race starts on MISSION_START",
                        c.ready_plan
                            .map(|id| format!(" with plan {id}"))
                            .unwrap_or_default()
                    ),
                ),
            },
            ArmedOnGround | Starting | Flying => answer(MAV_RESULT_ACCEPTED),
            Arming | Disarming => answer(MAV_RESULT_TEMPORARILY_REJECTED),
        },
        // DISARM (param1 = 0): on the ground only.
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM if param1 == 0.0 => match f.state {
            Idle | Disarming => answer(MAV_RESULT_ACCEPTED),
            ArmedOnGround => act(Action::Send(ipc::GroundCommand::Disarm), info, "disarming"),
            Arming => act(Action::CancelArming, info, "arming cancelled"),
            Starting | Flying => refuse(
                MAV_RESULT_DENIED,
                "disarm refused in flight: land first".into(),
            ),
        },
        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => refuse(
            MAV_RESULT_DENIED,
            format!("arm/disarm: param1 must be 1 or 0, not {param1}"),
        ),
        // Start the race: the armed controller takes off; without one, a controller that
        // arms, takes off and races at once.
        MavCmd::MAV_CMD_MISSION_START => match f.state {
            ArmedOnGround => act(
                Action::Send(ipc::GroundCommand::Start),
                info,
                "race started",
            ),
            Idle if c.ready => match c.failed_plan {
                Some(id) => no_plan(id),
                None => act(
                    Action::StartController {
                        wait_for_start: false,
                    },
                    info,
                    "race started",
                ),
            },
            _ => answer(MAV_RESULT_TEMPORARILY_REJECTED),
        },
        // Replan. A controller armed on the ground holds the plan it took: disarm first.
        MavCmd::MAV_CMD_USER_1 if !c.ready => answer(MAV_RESULT_TEMPORARILY_REJECTED),
        MavCmd::MAV_CMD_USER_1 => match (f.state, ReplanOverrides::from_params(param1, param2)) {
            (_, Err(why)) => refuse(MAV_RESULT_DENIED, format!("replan refused: {why}")),
            (Arming | ArmedOnGround | Disarming, _) if !f.left_ground => refuse(
                MAV_RESULT_TEMPORARILY_REJECTED,
                "replan refused: armed on the ground with its plan; disarm first".into(),
            ),
            (_, Ok(overrides)) => act(
                Action::Plan {
                    in_air: f.in_air(),
                    overrides,
                },
                info,
                "replanning",
            ),
        },
        // Land: in the air the controller ends the race where the vehicle is and hands over
        // to the flight controller's landing; armed on the ground it disarms.
        MavCmd::MAV_CMD_NAV_LAND => match f.state {
            Starting | Flying => act(
                Action::Send(ipc::GroundCommand::Land),
                MavSeverity::MAV_SEVERITY_WARNING,
                "landing on command",
            ),
            ArmedOnGround => act(Action::Send(ipc::GroundCommand::Disarm), info, "disarming"),
            Arming => act(Action::CancelArming, info, "arming cancelled"),
            Idle | Disarming => answer(MAV_RESULT_TEMPORARILY_REJECTED),
        },
        _ => answer(MAV_RESULT_UNSUPPORTED),
    }
}

/// The state after the supervisor carried out `action`.
pub fn after(f: &Flight, action: &Action) -> Flight {
    match action {
        Action::StartController { wait_for_start } => Flight::started(*wait_for_start),
        Action::Send(ipc::GroundCommand::Start) if f.state == FlightState::ArmedOnGround => {
            Flight {
                state: FlightState::Starting,
                ..*f
            }
        }
        Action::Send(ipc::GroundCommand::Disarm) if f.state == FlightState::ArmedOnGround => {
            Flight {
                state: FlightState::Disarming,
                ..*f
            }
        }
        Action::CancelArming => Flight {
            state: FlightState::Disarming,
            ..*f
        },
        _ => *f,
    }
}

/// What a ground station's replan (MAV_CMD_USER_1) may change: param1 the thrust margin in
/// (0, 0.9), param2 the gate clearance in (0, 2] m. 0 or NaN (what ground stations send for
/// "unchanged") keeps the configured one; anything else outside the range, negative or
/// infinite included, is refused (DENIED, with the reason).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ReplanOverrides {
    pub margin: Option<f64>,
    pub gate_clearance: Option<f64>,
}

impl ReplanOverrides {
    pub fn from_params(param1: f32, param2: f32) -> Result<ReplanOverrides, String> {
        let given = |p: f32| (!p.is_nan() && p != 0.0).then_some(f64::from(p));
        let (margin, gate_clearance) = (given(param1), given(param2));
        if let Some(m) = margin
            && !(0.0..0.9).contains(&m)
        {
            return Err(format!("margin {m} is not in (0, 0.9)"));
        }
        if let Some(c) = gate_clearance
            && !(0.0..=2.0).contains(&c)
        {
            return Err(format!("gate clearance {c} m is not in (0, 2]"));
        }
        Ok(ReplanOverrides {
            margin,
            gate_clearance,
        })
    }

    pub fn apply(&self, request: &mut ipc::PlanRequest) {
        if let Some(m) = self.margin {
            request.margin = m;
        }
        if let Some(c) = self.gate_clearance {
            request.gate_clearance = c;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use FlightState::*;
    use MavResult::*;

    const READY: Context = Context {
        ready: true,
        failed_plan: None,
        ready_plan: Some(2),
    };
    const ARM: MavCmd = MavCmd::MAV_CMD_COMPONENT_ARM_DISARM;

    fn flight(state: FlightState) -> Flight {
        Flight {
            state,
            left_ground: state == Flying,
        }
    }

    fn result(cmd: MavCmd, param1: f32, state: FlightState, c: &Context) -> MavResult {
        decide(cmd, param1, 0.0, &flight(state), c).result
    }

    #[test]
    fn arm_then_start_walks_the_controller_from_the_ground_into_the_air() {
        let mut f = Flight::IDLE;
        let d = decide(ARM, 1.0, 0.0, &f, &READY);
        assert_eq!(d.result, MAV_RESULT_ACCEPTED);
        assert!(
            d.text.unwrap().1.contains("with plan 2"),
            "says which plan is armed"
        );
        f = after(&f, &d.action.unwrap());
        assert_eq!(f.state, Arming);
        // Not reachable yet: START waits.
        let start = MavCmd::MAV_CMD_MISSION_START;
        assert_eq!(
            decide(start, 0.0, 0.0, &f, &READY).result,
            MAV_RESULT_TEMPORARILY_REJECTED
        );
        f.on_status(Some(ipc::Phase::Armed));
        assert_eq!(f.state, ArmedOnGround);
        let d = decide(start, 0.0, 0.0, &f, &READY);
        assert_eq!(d.action, Some(Action::Send(ipc::GroundCommand::Start)));
        f = after(&f, &d.action.unwrap());
        assert_eq!(f.state, Starting);
        assert!(f.in_air() && !f.left_ground);
        f.on_status(Some(ipc::Phase::Takeoff));
        assert_eq!((f.state, f.left_ground), (Flying, true));
    }

    #[test]
    fn disarm_is_obeyed_on_the_ground_only() {
        assert_eq!(result(ARM, 0.0, Idle, &READY), MAV_RESULT_ACCEPTED);
        assert_eq!(
            decide(ARM, 0.0, 0.0, &flight(ArmedOnGround), &READY).action,
            Some(Action::Send(ipc::GroundCommand::Disarm))
        );
        // Arming (no plan yet, or no flight controller): cancelled at once.
        let d = decide(ARM, 0.0, 0.0, &flight(Arming), &READY);
        assert_eq!(d.action, Some(Action::CancelArming));
        assert_eq!(
            after(&flight(Arming), &Action::CancelArming).state,
            Disarming
        );
        assert_eq!(
            result(ARM, 0.0, Disarming, &READY),
            MAV_RESULT_ACCEPTED,
            "a retry"
        );
        assert_eq!(result(ARM, 0.0, Starting, &READY), MAV_RESULT_DENIED);
        assert_eq!(result(ARM, 0.0, Flying, &READY), MAV_RESULT_DENIED);
        assert_eq!(result(ARM, f32::NAN, Idle, &READY), MAV_RESULT_DENIED);
        assert_eq!(result(ARM, 0.7, Idle, &READY), MAV_RESULT_DENIED);
    }

    #[test]
    fn nothing_starts_without_the_worker_or_after_a_failed_plan() {
        let start = MavCmd::MAV_CMD_MISSION_START;
        let waiting = Context::default();
        assert_eq!(
            result(ARM, 1.0, Idle, &waiting),
            MAV_RESULT_TEMPORARILY_REJECTED
        );
        assert_eq!(
            result(start, 0.0, Idle, &waiting),
            MAV_RESULT_TEMPORARILY_REJECTED
        );
        let failed = Context {
            ready: true,
            failed_plan: Some(3),
            ready_plan: None,
        };
        let d = decide(ARM, 1.0, 0.0, &Flight::IDLE, &failed);
        assert_eq!(d.result, MAV_RESULT_DENIED);
        assert!(d.text.unwrap().1.contains("plan 3 failed"));
        assert_eq!(result(start, 0.0, Idle, &failed), MAV_RESULT_DENIED);
        // Starting without ARM: a controller that takes off at once.
        let d = decide(start, 0.0, 0.0, &Flight::IDLE, &READY);
        assert_eq!(
            d.action,
            Some(Action::StartController {
                wait_for_start: false
            })
        );
    }

    #[test]
    fn land_ends_a_flight_and_disarms_a_vehicle_on_the_ground() {
        let land = MavCmd::MAV_CMD_NAV_LAND;
        let d = |s| decide(land, 0.0, 0.0, &flight(s), &READY);
        assert_eq!(
            d(Flying).action,
            Some(Action::Send(ipc::GroundCommand::Land))
        );
        assert_eq!(
            d(ArmedOnGround).action,
            Some(Action::Send(ipc::GroundCommand::Disarm))
        );
        assert_eq!(d(Idle).result, MAV_RESULT_TEMPORARILY_REJECTED);
        assert_eq!(d(Arming).action, Some(Action::CancelArming));
    }

    #[test]
    fn a_replan_continues_the_flight_in_the_air_and_waits_for_a_disarm_on_the_ground() {
        let user = MavCmd::MAV_CMD_USER_1;
        let d = |s| decide(user, 0.0, 0.0, &flight(s), &READY);
        assert!(matches!(
            d(Flying).action,
            Some(Action::Plan { in_air: true, .. })
        ));
        assert!(matches!(
            d(Idle).action,
            Some(Action::Plan { in_air: false, .. })
        ));
        assert_eq!(d(ArmedOnGround).result, MAV_RESULT_TEMPORARILY_REJECTED);
        assert_eq!(
            decide(user, 0.95, 0.0, &flight(Flying), &READY).result,
            MAV_RESULT_DENIED
        );
        assert_eq!(
            result(user, 0.0, Idle, &Context::default()),
            MAV_RESULT_TEMPORARILY_REJECTED
        );
        assert_eq!(
            result(MavCmd::MAV_CMD_DO_FLIGHTTERMINATION, 0.0, Flying, &READY),
            MAV_RESULT_UNSUPPORTED
        );
    }

    #[test]
    fn replan_parameters_override_only_what_they_give_and_nonsense_is_refused() {
        assert_eq!(
            ReplanOverrides::from_params(0.0, f32::NAN),
            Ok(ReplanOverrides::default())
        );
        let o = ReplanOverrides::from_params(0.2, 0.0).unwrap();
        assert_eq!(
            (o.margin, o.gate_clearance),
            (Some(f64::from(0.2f32)), None)
        );
        let mut r =
            ipc::PlanRequest::new(1, model::spec::Mode::Togt, ipc::Profile::Fast, 0.08, 0.1);
        ReplanOverrides::from_params(0.0, 0.5)
            .unwrap()
            .apply(&mut r);
        assert_eq!((r.margin, r.gate_clearance), (0.08, 0.5));
        assert!(
            ReplanOverrides::from_params(0.95, 0.0)
                .unwrap_err()
                .contains("margin")
        );
        // One rule, as docs/features.md states it: 0 and NaN keep, the rest must be in range.
        assert_eq!(
            ReplanOverrides::from_params(f32::NAN, 0.0),
            Ok(ReplanOverrides::default())
        );
        for bad in [-0.1, -1.0, f32::INFINITY, f32::NEG_INFINITY] {
            assert!(ReplanOverrides::from_params(bad, 0.0).is_err(), "{bad}");
            assert!(ReplanOverrides::from_params(0.0, bad).is_err(), "{bad}");
        }
        assert!(
            ReplanOverrides::from_params(0.0, 3.0)
                .unwrap_err()
                .contains("clearance")
        );
    }
}
