//! The per-tick core: pure (no IO, no allocation); failsafe step, mapping, safety gate, yaw integration, take-off climb, LAND bookkeeping.

use super::*;


/// Start-up phase of the [`TickCore`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Phase {
    /// Waiting for a person to select the commanded mode and arm (nothing is sent).
    WaitOperator,
    /// Climbing to the take-off height (level setpoints with a climb), since `started_s`.
    Takeoff {
        /// Clock time the climb started.
        started_s: f64,
    },
    /// The failsafe machine decides (policy, level, land, stop).
    Engaged,
}

/// Notable events of a tick, besides failsafe transitions.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum CoreEvent {
    /// Take-off height reached (height above take-off, m): the policy engages.
    TakeoffComplete {
        /// Height reached.
        height_m: f64,
    },
    /// Take-off height not reached in time: LAND.
    TakeoffTimeout {
        /// Height at the timeout (NaN if unknown).
        height_m: f64,
    },
    /// The FC reports the commanded mode and armed: the policy engages.
    OperatorEngaged,
}

/// This tick's model output, if an inference finished this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickInference {
    /// Raw action (NaN when the inference failed).
    pub action: [f32; 4],
    /// Gaze, if the model has one.
    pub gaze: Option<[f32; 2]>,
    /// Every output finite (false when the inference failed).
    pub finite: bool,
    /// Duration for the overrun check, s (`None` = not checked, e.g. lockstep).
    pub duration_s: Option<f64>,
}

impl TickInference {
    /// From a successful inference.
    pub fn from_inference(inf: &Inference, duration_s: Option<f64>) -> TickInference {
        TickInference {
            action: inf.action,
            gaze: inf.gaze,
            finite: inf.is_finite(),
            duration_s,
        }
    }

    /// A failed inference: counts as a non-finite output.
    pub fn failed(duration_s: Option<f64>) -> TickInference {
        TickInference {
            action: [f32::NAN; 4],
            gaze: None,
            finite: false,
            duration_s,
        }
    }
}

/// Everything one tick needs to decide (all measured by the caller on the loop's clock).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickInputs {
    /// Clock now, s.
    pub now_s: f64,
    /// Age of the newest frame, s (`None` = no frame yet).
    pub frame_age_s: Option<f64>,
    /// Inference that finished this tick.
    pub inference: Option<TickInference>,
    /// Age of the newest frame from the FC (any message: heartbeat or telemetry), s (infinite
    /// before the first heartbeat). The failsafe's link-lost test: on a lossy radio a heartbeat
    /// (1 Hz) can be lost twice in a row while the 20 Hz telemetry keeps arriving.
    pub fc_link_age_s: f64,
    /// FC custom_mode (`None` before the first heartbeat).
    pub fc_mode: Option<u32>,
    /// FC armed.
    pub armed: bool,
    /// Measured yaw, rad (ATTITUDE), if known.
    pub yaw_rad: Option<f64>,
    /// Height above take-off and its age.
    pub altitude: AltitudeInfo,
    /// The mission is over.
    pub mission_done: bool,
    /// `time_boot_ms` for a setpoint sent this tick (newest frame's capture time).
    pub stamp_ms: u32,
}

/// What the loop must do after a tick.
#[derive(Debug, Clone, PartialEq)]
pub struct TickOutput {
    /// The failsafe's decision (state, command, transition).
    pub decision: FailsafeDecision,
    /// What the loop actually does this tick (Level during take-off or while LAND is pending).
    pub effective: Command,
    /// Setpoint to post, with the gated command and yaw target it came from.
    pub setpoint: Option<(Setpoint, LoggedSetpoint)>,
    /// Safety-gate report of that setpoint (clean when none).
    pub gate: GateReport,
    /// Command LAND now (then report with [`TickCore::land_result`]).
    pub land: bool,
    /// Latch the setpoint stream off (no setpoint ever again).
    pub stop_setpoints: bool,
    /// Take-off / engage event.
    pub event: Option<CoreEvent>,
}

/// Per-tick decision logic of the loop: failsafe, take-off, mapping, safety gate, yaw target,
/// LAND bookkeeping. Pure and allocation-free; [`fly`] feeds it and carries out its output.
#[derive(Debug, Clone)]
pub struct TickCore {
    profile: Profile,
    commanded_mode: u32,
    takeoff_alt_m: f64,
    takeoff_timeout_s: f64,
    takeoff_throttle: f64,
    mapper: Mapper,
    gate: SafetyGate,
    yaw: YawIntegrator,
    failsafe: Failsafe,
    phase: Phase,
    /// The FC has confirmed the pilot's own arming (auto_arm). Until then its mode and armed
    /// state belong to the arming sequence: a flight controller that reverts the mode after a
    /// refused arm (ArduCopter leaves GUIDED_NOGPS for STABILIZE while its EKF is not ready)
    /// is not a takeover; the arm retry sets the mode again.
    arm_confirmed: bool,
    output_finite: bool,
    last_gate_s: Option<f64>,
    commanding: bool,
    abort_land: bool,
    land_pending: bool,
    last_land_try_s: Option<f64>,
    engaged_at_s: Option<f64>,
}

impl TickCore {
    /// A core in [`Phase::WaitOperator`] for a validated config and the resolved thrust
    /// semantics.
    pub fn new(cfg: &PilotConfig, vertical: VerticalMode) -> Result<TickCore, PilotError> {
        let commanded_mode = cfg.commanded_mode().ok_or_else(|| {
            PilotError::Startup(format!(
                "link.mode {:?} has no mode number for profile {}",
                cfg.link.mode,
                cfg.mapping.profile.as_str()
            ))
        })?;
        Ok(TickCore {
            profile: cfg.mapping.profile,
            commanded_mode,
            takeoff_alt_m: cfg.link.takeoff_alt_m,
            takeoff_timeout_s: takeoff_timeout_s(cfg.link.takeoff_alt_m),
            takeoff_throttle: match vertical {
                VerticalMode::ClimbRate => TAKEOFF_CLIMB_THROTTLE,
                VerticalMode::Thrust => TAKEOFF_THRUST_THROTTLE,
            },
            mapper: Mapper::new(&cfg.mapping, vertical),
            gate: SafetyGate::new(SafetyLimits::from_config(cfg)),
            yaw: YawIntegrator::new(),
            failsafe: Failsafe::new(&cfg.failsafe),
            phase: Phase::WaitOperator,
            arm_confirmed: false,
            output_finite: true,
            last_gate_s: None,
            commanding: false,
            abort_land: false,
            land_pending: false,
            last_land_try_s: None,
            engaged_at_s: None,
        })
    }

    /// The vehicle is armed in the commanded mode by the pilot: climb from now.
    pub fn begin_takeoff(&mut self, now_s: f64) {
        self.phase = Phase::Takeoff { started_s: now_s };
    }

    /// The flight controller has confirmed arming (perhaps after refusals and retries): the
    /// take-off's time limit counts from now.
    pub fn armed_at(&mut self, now_s: f64) {
        self.arm_confirmed = true;
        if let Phase::Takeoff { .. } = self.phase {
            self.phase = Phase::Takeoff { started_s: now_s };
        }
    }

    /// Current phase.
    pub fn phase(&self) -> Phase {
        self.phase
    }

    /// Failsafe state.
    pub fn state(&self) -> State {
        self.failsafe.state()
    }

    /// The custom mode the pilot commands in.
    pub fn commanded_mode(&self) -> u32 {
        self.commanded_mode
    }

    /// Clock time the policy engaged.
    pub fn engaged_at_s(&self) -> Option<f64> {
        self.engaged_at_s
    }

    /// Whether LAND was decided but not yet confirmed by the FC.
    pub fn land_pending(&self) -> bool {
        self.land_pending
    }

    /// Whether the pilot is commanding (posting setpoints) as of the last tick.
    pub fn commanding(&self) -> bool {
        self.commanding
    }

    /// Reports the outcome of a LAND command issued for [`TickOutput::land`].
    pub fn land_result(&mut self, now_s: f64, confirmed: bool) {
        self.last_land_try_s = Some(now_s);
        if confirmed {
            self.land_pending = false;
        }
    }

    /// Forces a LAND at the next tick (e.g. a stop request while commanding).
    pub fn request_land(&mut self) {
        self.abort_land = true;
    }

    fn gated(
        &mut self,
        cmd: &AttitudeCommand,
        i: &TickInputs,
    ) -> ((Setpoint, LoggedSetpoint), GateReport) {
        if !self.commanding {
            // Commanding (re)starts: slew from level, yaw target from the measured yaw.
            self.gate.reset();
            self.last_gate_s = None;
            if let Some(y) = i.yaw_rad {
                self.yaw.anchor(y);
            }
        } else if !self.yaw.is_anchored() {
            if let Some(y) = i.yaw_rad {
                self.yaw.anchor(y);
            }
        }
        let dt = match self.last_gate_s {
            Some(t) => i.now_s - t,
            None => 0.0,
        };
        self.last_gate_s = Some(i.now_s);
        let (out, report) = self.gate.apply(cmd, &i.altitude, dt);
        let yaw_target = self
            .yaw
            .step(out.yaw_rate_rads, SafetyGate::effective_dt(dt));
        let sp = to_setpoint(&out, yaw_target, self.profile, i.stamp_ms);
        ((sp, LoggedSetpoint::from_command(&out, yaw_target)), report)
    }

    /// One tick.
    pub fn tick(&mut self, i: &TickInputs) -> TickOutput {
        if let Some(inf) = &i.inference {
            self.output_finite = inf.finite;
        }
        let mut event = None;
        // What the failsafe sees of the vehicle: before an operator engages, nothing (their
        // arming and mode changes are theirs).
        let fc_engaged = i.armed && i.fc_mode == Some(self.commanded_mode);
        let (engage, masked) = match self.phase {
            Phase::WaitOperator => (fc_engaged, !fc_engaged),
            Phase::Takeoff { .. } if !self.arm_confirmed => (false, true),
            Phase::Takeoff { started_s } => {
                let h = i.altitude.height_m;
                let reached =
                    i.altitude.age_s.is_finite() && h.is_finite() && h >= self.takeoff_alt_m;
                // The climb's time limit runs once the FC has armed (arming may be refused and
                // retried first; see `armed_at`).
                if !reached
                    && !self.abort_land
                    && i.armed
                    && self.failsafe.state() == State::Startup
                    && !(i.now_s - started_s < self.takeoff_timeout_s)
                {
                    self.abort_land = true;
                    event = Some(CoreEvent::TakeoffTimeout { height_m: h });
                }
                (reached, false)
            }
            Phase::Engaged => (true, false),
        };
        let inputs = FailsafeInputs {
            now_s: i.now_s,
            engage: engage && !self.abort_land,
            frame_age_s: i.frame_age_s,
            inference_s: i.inference.and_then(|x| x.duration_s),
            output_finite: self.output_finite,
            fc_link_age_s: i.fc_link_age_s,
            fc_mode: if masked { None } else { i.fc_mode },
            commanded_mode: Some(self.commanded_mode),
            armed: !masked && i.armed,
            mission_elapsed_s: self.engaged_at_s.map_or(0.0, |t| i.now_s - t),
            mission_done: i.mission_done || self.abort_land,
        };
        let decision = self.failsafe.step(&inputs);
        if let Some(t) = &decision.transition {
            if t.to == State::Nominal && self.engaged_at_s.is_none() {
                self.engaged_at_s = Some(i.now_s);
                event = match self.phase {
                    Phase::Takeoff { .. } => Some(CoreEvent::TakeoffComplete {
                        height_m: i.altitude.height_m,
                    }),
                    _ => Some(CoreEvent::OperatorEngaged),
                };
            }
            if matches!(t.to, State::Land { .. }) {
                self.land_pending = true;
                self.last_land_try_s = None;
            }
        }
        if decision.state != State::Startup {
            self.phase = Phase::Engaged;
        }

        let mut out = TickOutput {
            decision,
            effective: Command::Stop,
            setpoint: None,
            gate: GateReport::default(),
            land: false,
            stop_setpoints: false,
            event,
        };
        let state = out.decision.state;
        let command = out.decision.command;
        match (state, command) {
            (State::Startup, _) => {
                if let Phase::Takeoff { .. } = self.phase {
                    let climb = AttitudeCommand {
                        thrust: throttle_to_thrust(
                            self.mapper.vertical(),
                            self.mapper.hover_thrust(),
                            self.takeoff_throttle,
                        ),
                        ..self.mapper.level()
                    };
                    let (sp, g) = self.gated(&climb, i);
                    out.setpoint = Some(sp);
                    out.gate = g;
                    out.effective = Command::Level;
                }
            }
            (_, Command::Policy) => {
                out.effective = Command::Policy;
                if let Some(inf) = i.inference.filter(|x| x.finite) {
                    let cmd = self.mapper.map(&Action::from_array(inf.action));
                    let (sp, g) = self.gated(&cmd, i);
                    out.setpoint = Some(sp);
                    out.gate = g;
                }
            }
            (_, Command::Level) => {
                out.effective = Command::Level;
                let (sp, g) = self.gated(&self.mapper.level(), i);
                out.setpoint = Some(sp);
                out.gate = g;
            }
            (State::Land { .. }, _) if self.land_pending => {
                // LAND decided, not confirmed: hold level meanwhile, (re)try at LAND_RETRY_S.
                out.effective = Command::Level;
                let (sp, g) = self.gated(&self.mapper.level(), i);
                out.setpoint = Some(sp);
                out.gate = g;
                out.land = match self.last_land_try_s {
                    None => true,
                    Some(t) => !(i.now_s - t < LAND_RETRY_S),
                };
                if out.land {
                    out.effective = Command::Land;
                }
            }
            (State::Land { .. } | State::PilotOverride { .. } | State::Done, _) => {
                out.effective = Command::Stop;
                out.stop_setpoints = true;
            }
            (_, Command::Land | Command::Stop) => {
                out.effective = Command::Stop;
            }
        }
        self.commanding = out.setpoint.is_some() || (self.commanding && !out.stop_setpoints);
        if out.stop_setpoints {
            self.commanding = false;
        }
        out
    }
}

