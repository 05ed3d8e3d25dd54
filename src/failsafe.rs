//! The failsafe state machine: decides each tick whether the policy flies, the vehicle hovers
//! level, lands, or the pilot stops commanding altogether. Pure: no IO, no clock, no allocation.
//!
//! ```text
//!  Startup ──engage──► Nominal ──stale frame / N overruns / NaN──► Hold ──hover_s over──► Land ──disarmed──► Done
//!     │                 │  ▲                                         │ │
//!     │                 │  └────── cause cleared within hover_s ─────┘ │ (frame/NaN/overrun only,
//!     │                 │          (at most max_recoveries times)      │  at most max_recoveries)
//!     │                 ├──FC link lost─────► LinkLost ──link back──► Hold(LinkLost) ──► Land
//!     │                 ├──mission end──► Land
//!     └─────────────────┴──mode changed / disarmed by someone else──► PilotOverride (forever)
//! ```
//!
//! Policy decisions (what a drone engineer expects):
//! - **Glitches recover, briefly.** A stale frame, an inference overrun streak or a non-finite
//!   output puts the vehicle in a level hover (`Hold`). If the cause clears before `hover_s`
//!   runs out, the policy flies again, at most `max_recoveries` times per flight; otherwise LAND.
//! - **Link loss never returns to the policy.** While nothing arrives from the FC for
//!   `fc_heartbeat_timeout_s` (no heartbeat and no telemetry: `LinkLost`) the
//!   pilot keeps streaming *level* setpoints: if only the downlink died the FC still gets them,
//!   and if the uplink died too ArduPilot's GUID_TIMEOUT levels the vehicle itself. Nothing
//!   else can be done without a link, so the state waits. When heartbeats return (and the mode is
//!   still ours) the pilot hovers level for `hover_s` (`Hold` with reason `LinkLost`) and then
//!   lands.
//! - **Someone else's mode change is final.** If the FC reports a mode other than the one the
//!   pilot commanded (a pilot took over, or the FC's own failsafe), or the vehicle is disarmed
//!   by someone else, the pilot stops commanding at once (`Command::Stop`: no setpoint, no mode
//!   change, ever again). Only the pilot's own LAND is expected to change the mode; in `Land`
//!   mode changes are ignored because the pilot is no longer commanding.
//! - **LAND is sent once.** The tick entering `Land` returns `Command::Land` (the link sends
//!   DO_SET_MODE LAND and retries until COMMAND_ACK); every later tick returns `Command::Stop`.
//! - **Mission end** (`mission_done`, or `mission_max_s` elapsed) lands directly.
//!
//! Every transition carries a STATUSTEXT-ready text of at most 50 characters.

use crate::config::FailsafeConfig;
use std::fmt::Write as _;

/// Why a transition happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reason {
    /// Start-up sequence complete, the policy takes over.
    Engaged,
    /// Newest frame older than `stale_frame_s`, or no frame at all.
    StaleFrame,
    /// `overrun_count` consecutive inferences slower than `inference_overrun_s`.
    InferenceOverrun,
    /// The model produced NaN or infinity.
    NonFiniteOutput,
    /// Nothing from the FC (heartbeat or telemetry) for `fc_heartbeat_timeout_s`.
    LinkLost,
    /// FC heartbeats are back after a link loss.
    LinkRestored,
    /// The FC is in a mode the pilot did not command.
    ModeChangedByOther,
    /// The vehicle was disarmed while the pilot was commanding.
    Disarmed,
    /// The mission is over.
    MissionEnd,
    /// A Hold's cause cleared in time: back to the policy.
    Recovered,
    /// Disarmed after LAND: finished.
    Landed,
}

impl Reason {
    /// Short lower-case name (logs, CSV).
    pub fn as_str(self) -> &'static str {
        match self {
            Reason::Engaged => "engaged",
            Reason::StaleFrame => "stale_frame",
            Reason::InferenceOverrun => "inference_overrun",
            Reason::NonFiniteOutput => "nonfinite_output",
            Reason::LinkLost => "link_lost",
            Reason::LinkRestored => "link_restored",
            Reason::ModeChangedByOther => "mode_changed_by_other",
            Reason::Disarmed => "disarmed",
            Reason::MissionEnd => "mission_end",
            Reason::Recovered => "recovered",
            Reason::Landed => "landed",
        }
    }

    /// Human text (STATUSTEXT fragments).
    fn text(self) -> &'static str {
        match self {
            Reason::Engaged => "engaged",
            Reason::StaleFrame => "stale frame",
            Reason::InferenceOverrun => "inference overrun",
            Reason::NonFiniteOutput => "NaN model output",
            Reason::LinkLost => "FC link lost",
            Reason::LinkRestored => "FC link back",
            Reason::ModeChangedByOther => "mode changed by other",
            Reason::Disarmed => "disarmed by other",
            Reason::MissionEnd => "mission end",
            Reason::Recovered => "recovered",
            Reason::Landed => "landed",
        }
    }

    /// Causes that may return to the policy if they clear within `hover_s`.
    pub fn is_recoverable(self) -> bool {
        matches!(
            self,
            Reason::StaleFrame | Reason::InferenceOverrun | Reason::NonFiniteOutput
        )
    }
}

/// Failsafe state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum State {
    /// Before the pilot engages (handshake, mode, arm, take-off run by the loop).
    Startup,
    /// The policy flies.
    Nominal,
    /// Level hover, hold altitude, since `since_s`; LAND after `hover_s`.
    Hold {
        /// Cause.
        reason: Reason,
        /// Entered at (clock seconds).
        since_s: f64,
    },
    /// Nothing from the FC since `since_s`; level setpoints keep going out.
    LinkLost {
        /// Entered at (clock seconds).
        since_s: f64,
    },
    /// LAND commanded.
    Land {
        /// Cause.
        reason: Reason,
    },
    /// Someone else has the vehicle: never command again.
    PilotOverride {
        /// `ModeChangedByOther` or `Disarmed`.
        reason: Reason,
    },
    /// Finished (landed and disarmed, or mission over on the ground).
    Done,
}

impl State {
    /// Upper-case name (logs, CSV).
    pub fn name(&self) -> &'static str {
        match self {
            State::Startup => "STARTUP",
            State::Nominal => "NOMINAL",
            State::Hold { .. } => "HOLD",
            State::LinkLost { .. } => "LINK_LOST",
            State::Land { .. } => "LAND",
            State::PilotOverride { .. } => "PILOT_OVERRIDE",
            State::Done => "DONE",
        }
    }

    /// The state's cause, if it has one.
    pub fn reason(&self) -> Option<Reason> {
        match self {
            State::Hold { reason, .. }
            | State::Land { reason }
            | State::PilotOverride { reason } => Some(*reason),
            State::LinkLost { .. } => Some(Reason::LinkLost),
            _ => None,
        }
    }

    /// No way out (PilotOverride, Done).
    pub fn is_terminal(&self) -> bool {
        matches!(self, State::PilotOverride { .. } | State::Done)
    }
}

/// What the loop does this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Command {
    /// Send the policy's gated setpoint.
    Policy,
    /// Send a level, zero-yaw-rate, hold-altitude setpoint (through the safety gate).
    Level,
    /// Send DO_SET_MODE LAND (returned once, on entering `Land`).
    Land,
    /// Send no setpoint and no mode command.
    Stop,
}

impl Command {
    /// Upper-case name (logs, CSV).
    pub fn as_str(self) -> &'static str {
        match self {
            Command::Policy => "POLICY",
            Command::Level => "LEVEL",
            Command::Land => "LAND",
            Command::Stop => "STOP",
        }
    }
}

/// A state change, for the log and a STATUSTEXT.
#[derive(Debug, Clone, PartialEq)]
pub struct Transition {
    /// When (clock seconds).
    pub t_s: f64,
    /// State before.
    pub from: State,
    /// State after.
    pub to: State,
    /// Why.
    pub reason: Reason,
    /// Human text, at most 50 bytes (fits STATUSTEXT.text).
    pub text: heapless::String<50>,
}

impl Transition {
    /// MAV_SEVERITY value for the STATUSTEXT: 2 CRITICAL (link lost, override), 4 WARNING
    /// (hold, land for a fault), 6 INFO (engaged, recovered, mission end, done).
    pub fn mav_severity(&self) -> u8 {
        match (self.to, self.reason) {
            (State::LinkLost { .. }, _) | (State::PilotOverride { .. }, _) => 2,
            (
                State::Land {
                    reason: Reason::MissionEnd,
                },
                _,
            ) => 6,
            (State::Hold { .. }, _) | (State::Land { .. }, _) => 4,
            _ => 6,
        }
    }
}

/// Per-tick inputs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FailsafeInputs {
    /// Clock now, s.
    pub now_s: f64,
    /// The loop's start-up sequence is complete (mode set, armed, at take-off height): the policy
    /// may fly. Only read in `Startup`.
    pub engage: bool,
    /// Age of the newest frame, s; `None` = no frame yet.
    pub frame_age_s: Option<f64>,
    /// Duration of the inference that finished this tick, s; `None` = none finished.
    pub inference_s: Option<f64>,
    /// The newest model output is finite.
    pub output_finite: bool,
    /// Age of the newest frame from the FC, any message (heartbeat or telemetry), s
    /// (`f64::INFINITY` before the first heartbeat).
    pub fc_link_age_s: f64,
    /// FC custom_mode from its newest heartbeat.
    pub fc_mode: Option<u32>,
    /// The custom_mode the pilot commanded (e.g. 20 = GUIDED_NOGPS), once commanded.
    pub commanded_mode: Option<u32>,
    /// FC reports armed (newest heartbeat).
    pub armed: bool,
    /// Seconds since engaging (for `mission_max_s`).
    pub mission_elapsed_s: f64,
    /// The mission is complete (e.g. the target reached).
    pub mission_done: bool,
}

/// This tick's decision.
#[derive(Debug, Clone, PartialEq)]
pub struct FailsafeDecision {
    /// State after this tick.
    pub state: State,
    /// What to send.
    pub command: Command,
    /// The transition taken this tick, if any.
    pub transition: Option<Transition>,
}

/// The failsafe state machine. One step per loop tick.
#[derive(Debug, Clone)]
pub struct Failsafe {
    cfg: FailsafeConfig,
    state: State,
    overruns: u32,
    recoveries: u32,
    seen_commanded_mode: bool,
    seen_armed: bool,
}

/// Writes into a fixed string, dropping what does not fit.
struct Trunc<'a>(&'a mut heapless::String<50>);

impl std::fmt::Write for Trunc<'_> {
    fn write_str(&mut self, s: &str) -> std::fmt::Result {
        for c in s.chars() {
            if self.0.push(c).is_err() {
                break;
            }
        }
        Ok(())
    }
}

impl Failsafe {
    /// A machine in `Startup`.
    pub fn new(cfg: &FailsafeConfig) -> Failsafe {
        Failsafe {
            cfg: cfg.clone(),
            state: State::Startup,
            overruns: 0,
            recoveries: 0,
            seen_commanded_mode: false,
            seen_armed: false,
        }
    }

    /// Current state.
    pub fn state(&self) -> State {
        self.state
    }

    /// Consecutive inference overruns so far.
    pub fn overruns(&self) -> u32 {
        self.overruns
    }

    /// Recoveries from Hold used so far.
    pub fn recoveries(&self) -> u32 {
        self.recoveries
    }

    fn link_ok(&self, i: &FailsafeInputs) -> bool {
        i.fc_link_age_s <= self.cfg.fc_heartbeat_timeout_s
    }

    fn frame_ok(&self, i: &FailsafeInputs) -> bool {
        matches!(i.frame_age_s, Some(a) if a <= self.cfg.stale_frame_s)
    }

    fn mode_changed(i: &FailsafeInputs) -> bool {
        matches!((i.fc_mode, i.commanded_mode), (Some(f), Some(c)) if f != c)
    }

    fn mission_over(&self, i: &FailsafeInputs) -> bool {
        i.mission_done
            || (self.cfg.mission_max_s > 0.0 && i.mission_elapsed_s >= self.cfg.mission_max_s)
    }

    /// The first policy fault in this tick's inputs, if any (NaN before stale before overrun).
    fn policy_fault(&self, i: &FailsafeInputs) -> Option<Reason> {
        if !i.output_finite {
            Some(Reason::NonFiniteOutput)
        } else if !self.frame_ok(i) {
            Some(Reason::StaleFrame)
        } else if self.overruns >= self.cfg.overrun_count {
            Some(Reason::InferenceOverrun)
        } else {
            None
        }
    }

    fn text(&self, to: State, reason: Reason, i: &FailsafeInputs) -> heapless::String<50> {
        let mut s = heapless::String::new();
        let mut w = Trunc(&mut s);
        let _ = match (to, reason) {
            (State::Nominal, Reason::Engaged) => write!(w, "GRIL: engaged, policy flying"),
            (State::Nominal, _) => write!(w, "GRIL: recovered, policy flying"),
            (State::Hold { .. }, Reason::StaleFrame) => match i.frame_age_s {
                Some(a) if a.is_finite() => write!(w, "GRIL HOLD: stale frame {a:.2}s"),
                _ => write!(w, "GRIL HOLD: no camera frame"),
            },
            (State::Hold { .. }, Reason::InferenceOverrun) => match i.inference_s {
                Some(t) if t.is_finite() => write!(
                    w,
                    "GRIL HOLD: {}x inference overrun {:.0}ms",
                    self.overruns,
                    t * 1e3
                ),
                _ => write!(w, "GRIL HOLD: inference overrun"),
            },
            (State::Hold { .. }, Reason::LinkRestored) => {
                write!(w, "GRIL HOLD: FC link back, hover then LAND")
            }
            (State::Hold { .. }, r) => write!(w, "GRIL HOLD: {}", r.text()),
            (State::LinkLost { .. }, _) => {
                if i.fc_link_age_s.is_finite() {
                    write!(
                        w,
                        "GRIL: FC link lost ({:.1}s), levelling",
                        i.fc_link_age_s
                    )
                } else {
                    write!(w, "GRIL: FC link lost, levelling")
                }
            }
            (State::Land { .. }, Reason::MissionEnd) => write!(w, "GRIL LAND: mission end"),
            (State::Land { .. }, r) => write!(
                w,
                "GRIL LAND: {} after {:.1}s hover",
                r.text(),
                self.cfg.hover_s
            ),
            (State::PilotOverride { .. }, r) => write!(w, "GRIL: {}, stopped", r.text()),
            (State::Done, Reason::Landed) => write!(w, "GRIL: landed, done"),
            (State::Done, r) => write!(w, "GRIL: done ({})", r.text()),
            (State::Startup, r) => write!(w, "GRIL: startup ({})", r.text()),
        };
        s
    }

    /// One tick: updates the state from `i` and says what to send.
    pub fn step(&mut self, i: &FailsafeInputs) -> FailsafeDecision {
        // Consecutive overrun counter (a non-finite duration counts as an overrun).
        if let Some(t) = i.inference_s {
            if t <= self.cfg.inference_overrun_s {
                self.overruns = 0;
            } else {
                self.overruns = self.overruns.saturating_add(1);
            }
        }
        let link_ok = self.link_ok(i);
        let from = self.state;
        let next = match from {
            State::Startup => self.startup_rule(i, link_ok),
            State::Nominal | State::Hold { .. } => self.flying_rule(from, i, link_ok),
            State::LinkLost { .. } => Self::link_lost_rule(i, link_ok),
            State::Land { .. } => (link_ok && !i.armed).then_some((State::Done, Reason::Landed)),
            State::PilotOverride { .. } | State::Done => None,
        };
        let transition = next.map(|(to, reason)| {
            let text = self.text(to, reason, i);
            self.state = to;
            Transition {
                t_s: i.now_s,
                from,
                to,
                reason,
                text,
            }
        });
        FailsafeDecision {
            state: self.state,
            command: Self::command(self.state, transition.is_some()),
            transition,
        }
    }

    /// A takeover by someone else (mode change, disarm): the pilot never commands again.
    fn takeover(reason: Reason) -> (State, Reason) {
        (State::PilotOverride { reason }, reason)
    }

    /// STARTUP: remember the commanded mode and arming once seen (a later change is someone
    /// else's), land or finish at mission end, engage once armed in the commanded mode.
    fn startup_rule(&mut self, i: &FailsafeInputs, link_ok: bool) -> Option<(State, Reason)> {
        let in_mode = matches!((i.fc_mode, i.commanded_mode), (Some(f), Some(c)) if f == c);
        if link_ok {
            self.seen_commanded_mode |= in_mode;
            self.seen_armed |= i.armed;
        }
        if link_ok && self.seen_commanded_mode && Self::mode_changed(i) {
            Some(Self::takeover(Reason::ModeChangedByOther))
        } else if link_ok && self.seen_armed && !i.armed {
            Some(Self::takeover(Reason::Disarmed))
        } else if i.mission_done {
            Some(if i.armed {
                (State::Land { reason: Reason::MissionEnd }, Reason::MissionEnd)
            } else {
                (State::Done, Reason::MissionEnd)
            })
        } else if i.engage && link_ok && i.armed && in_mode {
            Some((State::Nominal, Reason::Engaged))
        } else {
            None
        }
    }

    /// NOMINAL and HOLD: link loss, takeover, mission end first; then HOLD lands after
    /// `hover_s` or recovers (a recoverable fault that has cleared, at most `max_recoveries`
    /// times), and NOMINAL holds on a policy fault.
    fn flying_rule(&mut self, from: State, i: &FailsafeInputs, link_ok: bool) -> Option<(State, Reason)> {
        if !link_ok {
            return Some((State::LinkLost { since_s: i.now_s }, Reason::LinkLost));
        }
        if Self::mode_changed(i) {
            return Some(Self::takeover(Reason::ModeChangedByOther));
        }
        if !i.armed {
            return Some(Self::takeover(Reason::Disarmed));
        }
        if self.mission_over(i) {
            return Some((State::Land { reason: Reason::MissionEnd }, Reason::MissionEnd));
        }
        let State::Hold { reason, since_s } = from else {
            return self.policy_fault(i).map(|r| (State::Hold { reason: r, since_s: i.now_s }, r));
        };
        let fault = self.policy_fault(i);
        // `!(elapsed < hover)` also lands on a non-finite clock.
        if !(i.now_s - since_s < self.cfg.hover_s) {
            Some((State::Land { reason }, reason))
        } else if reason.is_recoverable() && fault.is_none() && self.recoveries < self.cfg.max_recoveries {
            self.recoveries += 1;
            Some((State::Nominal, Reason::Recovered))
        } else {
            None
        }
    }

    /// LINK_LOST: stays until the link is back; then a takeover, or HOLD (level, the hover
    /// timer from now).
    fn link_lost_rule(i: &FailsafeInputs, link_ok: bool) -> Option<(State, Reason)> {
        if !link_ok {
            None
        } else if Self::mode_changed(i) {
            Some(Self::takeover(Reason::ModeChangedByOther))
        } else if !i.armed {
            Some(Self::takeover(Reason::Disarmed))
        } else {
            Some((State::Hold { reason: Reason::LinkLost, since_s: i.now_s }, Reason::LinkRestored))
        }
    }

    /// What a state sends: LAND once, on the tick it is entered.
    fn command(state: State, transitioned: bool) -> Command {
        match state {
            State::Startup => Command::Stop,
            State::Nominal => Command::Policy,
            State::Hold { .. } | State::LinkLost { .. } => Command::Level,
            State::Land { .. } if transitioned => Command::Land,
            State::Land { .. } | State::PilotOverride { .. } | State::Done => Command::Stop,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const GUIDED_NOGPS: u32 = 20;
    const LAND: u32 = 9;
    const LOITER: u32 = 5;

    fn cfg() -> FailsafeConfig {
        FailsafeConfig::default()
    }

    /// Inputs of a healthy, engaged flight at time t.
    fn ok(t: f64) -> FailsafeInputs {
        FailsafeInputs {
            now_s: t,
            engage: true,
            frame_age_s: Some(0.05),
            inference_s: Some(0.03),
            output_finite: true,
            fc_link_age_s: 0.2,
            fc_mode: Some(GUIDED_NOGPS),
            commanded_mode: Some(GUIDED_NOGPS),
            armed: true,
            mission_elapsed_s: t,
            mission_done: false,
        }
    }

    fn engaged() -> Failsafe {
        let mut f = Failsafe::new(&cfg());
        let d = f.step(&ok(0.0));
        assert_eq!(d.state, State::Nominal);
        f
    }

    fn assert_text(d: &FailsafeDecision) {
        let t = d.transition.as_ref().expect("transition");
        assert!(!t.text.is_empty() && t.text.len() <= 50, "{:?}", t.text);
        assert!(t.text.starts_with("GRIL"), "{:?}", t.text);
    }

    #[test]
    fn startup_waits_then_engages() {
        let mut f = Failsafe::new(&cfg());
        // No heartbeat, not engaged, mode not set, not armed: stays in Startup, sends nothing.
        let mut i = ok(0.0);
        i.engage = false;
        i.fc_link_age_s = f64::INFINITY;
        i.fc_mode = None;
        i.commanded_mode = None;
        i.armed = false;
        let d = f.step(&i);
        assert_eq!(
            (d.state, d.command, d.transition.is_none()),
            (State::Startup, Command::Stop, true)
        );
        i.fc_link_age_s = 0.1;
        i.fc_mode = Some(0);
        assert_eq!(f.step(&i).state, State::Startup);
        i.commanded_mode = Some(GUIDED_NOGPS);
        assert_eq!(
            f.step(&i).state,
            State::Startup,
            "mode not reached yet is not an override"
        );
        i.fc_mode = Some(GUIDED_NOGPS);
        i.armed = true;
        assert_eq!(f.step(&i).state, State::Startup, "not engaged");
        i.engage = true;
        let d = f.step(&i);
        assert_eq!((d.state, d.command), (State::Nominal, Command::Policy));
        assert_eq!(d.transition.as_ref().unwrap().reason, Reason::Engaged);
        assert_text(&d);
        assert_eq!(
            d.transition.unwrap().text.as_str(),
            "GRIL: engaged, policy flying"
        );
    }

    #[test]
    fn startup_requires_link_mode_and_arm() {
        for k in 0..3 {
            let mut f = Failsafe::new(&cfg());
            let mut i = ok(0.0);
            match k {
                0 => i.fc_link_age_s = 5.0,
                1 => i.fc_mode = Some(0),
                _ => i.armed = false,
            }
            assert_eq!(f.step(&i).state, State::Startup, "case {k}");
        }
    }

    #[test]
    fn startup_mode_change_after_reaching_mode_is_override() {
        let mut f = Failsafe::new(&cfg());
        let mut i = ok(0.0);
        i.engage = false;
        assert_eq!(f.step(&i).state, State::Startup);
        i.fc_mode = Some(LOITER);
        let d = f.step(&i);
        assert_eq!(
            (d.state, d.command),
            (
                State::PilotOverride {
                    reason: Reason::ModeChangedByOther
                },
                Command::Stop
            )
        );
        i.fc_mode = Some(GUIDED_NOGPS);
        i.engage = true;
        assert_eq!(f.step(&i).command, Command::Stop, "never re-takes control");
    }

    #[test]
    fn startup_disarm_after_arming_is_override_and_mission_done_ends() {
        let mut f = Failsafe::new(&cfg());
        let mut i = ok(0.0);
        i.engage = false;
        f.step(&i);
        i.armed = false;
        assert_eq!(
            f.step(&i).state,
            State::PilotOverride {
                reason: Reason::Disarmed
            }
        );

        let mut f = Failsafe::new(&cfg());
        let mut i = ok(0.0);
        i.engage = false;
        i.mission_done = true;
        let d = f.step(&i);
        assert_eq!(
            (d.state, d.command),
            (
                State::Land {
                    reason: Reason::MissionEnd
                },
                Command::Land
            )
        );
        let mut f = Failsafe::new(&cfg());
        i.armed = false;
        assert_eq!(f.step(&i).state, State::Done);
    }

    #[test]
    fn nominal_stays_nominal_when_healthy() {
        let mut f = engaged();
        for k in 1..500 {
            let d = f.step(&ok(k as f64 * 0.02));
            assert_eq!(
                (d.state, d.command, d.transition),
                (State::Nominal, Command::Policy, None)
            );
        }
    }

    #[test]
    fn stale_frame_holds_at_threshold() {
        let mut f = engaged();
        let mut i = ok(1.0);
        i.frame_age_s = Some(0.3);
        assert_eq!(f.step(&i).state, State::Nominal, "0.3 s is not > 0.3 s");
        i.frame_age_s = Some(0.31);
        let d = f.step(&i);
        assert_eq!(
            d.state,
            State::Hold {
                reason: Reason::StaleFrame,
                since_s: 1.0
            }
        );
        assert_eq!(d.command, Command::Level);
        assert_text(&d);
        assert_eq!(
            d.transition.unwrap().text.as_str(),
            "GRIL HOLD: stale frame 0.31s"
        );
        // No frame at all, or a non-finite age, is stale too.
        for age in [None, Some(f64::NAN), Some(f64::INFINITY)] {
            let mut f = engaged();
            let mut i = ok(1.0);
            i.frame_age_s = age;
            assert_eq!(
                f.step(&i).state.reason(),
                Some(Reason::StaleFrame),
                "{age:?}"
            );
        }
    }

    #[test]
    fn nonfinite_output_holds() {
        let mut f = engaged();
        let mut i = ok(1.0);
        i.output_finite = false;
        let d = f.step(&i);
        assert_eq!(
            d.state,
            State::Hold {
                reason: Reason::NonFiniteOutput,
                since_s: 1.0
            }
        );
        assert_eq!(d.command, Command::Level);
        assert_text(&d);
    }

    #[test]
    fn inference_overrun_needs_consecutive_count() {
        let mut f = engaged();
        let mut i = ok(1.0);
        i.inference_s = Some(0.3);
        assert_eq!(f.step(&i).state, State::Nominal);
        assert_eq!(f.step(&i).state, State::Nominal);
        // A good one resets the streak; ticks without inference do not.
        i.inference_s = Some(0.1);
        f.step(&i);
        assert_eq!(f.overruns(), 0);
        i.inference_s = Some(0.3);
        f.step(&i);
        f.step(&i);
        i.inference_s = None;
        f.step(&i);
        assert_eq!(f.overruns(), 2);
        i.inference_s = Some(f64::NAN);
        let d = f.step(&i);
        assert_eq!(d.state.reason(), Some(Reason::InferenceOverrun));
        assert_text(&d);
        let mut f = engaged();
        i.inference_s = Some(0.3);
        f.step(&i);
        f.step(&i);
        let d = f.step(&i);
        assert_eq!(
            d.transition.unwrap().text.as_str(),
            "GRIL HOLD: 3x inference overrun 300ms"
        );
    }

    #[test]
    fn hold_recovers_within_hover_s() {
        for (fault, reason) in [
            (0, Reason::StaleFrame),
            (1, Reason::NonFiniteOutput),
            (2, Reason::InferenceOverrun),
        ] {
            let mut f = engaged();
            let mut bad = ok(1.0);
            match fault {
                0 => bad.frame_age_s = Some(1.0),
                1 => bad.output_finite = false,
                _ => bad.inference_s = Some(1.0),
            }
            let mut t = 1.0;
            loop {
                bad.now_s = t;
                let d = f.step(&bad);
                if d.state != State::Nominal {
                    break;
                }
                t += 0.02;
            }
            assert_eq!(f.state().reason(), Some(reason));
            bad.now_s = t + 1.0;
            assert_eq!(
                f.step(&bad).command,
                Command::Level,
                "still faulty: hovering"
            );
            let d = f.step(&ok(t + 2.0));
            assert_eq!(
                (d.state, d.command),
                (State::Nominal, Command::Policy),
                "{reason:?}"
            );
            assert_eq!(d.transition.as_ref().unwrap().reason, Reason::Recovered);
            assert_text(&d);
            assert_eq!(f.recoveries(), 1);
        }
    }

    #[test]
    fn hold_lands_after_hover_s() {
        let mut f = engaged();
        let mut i = ok(1.0);
        i.frame_age_s = Some(1.0);
        f.step(&i);
        i.now_s = 3.99;
        assert_eq!(f.step(&i).command, Command::Level);
        i.now_s = 4.0;
        // Even if the cause clears on the very tick the hover runs out, it lands.
        i.frame_age_s = Some(0.01);
        let d = f.step(&i);
        assert_eq!(
            (d.state, d.command),
            (
                State::Land {
                    reason: Reason::StaleFrame
                },
                Command::Land
            )
        );
        assert_text(&d);
        assert_eq!(
            d.transition.unwrap().text.as_str(),
            "GRIL LAND: stale frame after 3.0s hover"
        );
        // LAND is sent once; then nothing, whatever the mode does.
        let mut i = ok(4.1);
        i.fc_mode = Some(LAND);
        for k in 0..10 {
            i.now_s = 4.1 + k as f64;
            let d = f.step(&i);
            assert_eq!(
                (d.state, d.command),
                (
                    State::Land {
                        reason: Reason::StaleFrame
                    },
                    Command::Stop
                )
            );
        }
        i.armed = false;
        let d = f.step(&i);
        assert_eq!((d.state, d.command), (State::Done, Command::Stop));
        assert_eq!(d.transition.as_ref().unwrap().reason, Reason::Landed);
        assert_text(&d);
        for _ in 0..5 {
            assert_eq!(f.step(&ok(20.0)).command, Command::Stop, "Done is terminal");
        }
    }

    #[test]
    fn recoveries_are_limited() {
        let c = FailsafeConfig {
            max_recoveries: 2,
            ..cfg()
        };
        let mut f = Failsafe::new(&c);
        f.step(&ok(0.0));
        let mut t = 0.0;
        let stale = |f: &mut Failsafe, t: f64| {
            let mut i = ok(t);
            i.frame_age_s = Some(1.0);
            f.step(&i)
        };
        for _ in 0..2 {
            t += 1.0;
            assert_eq!(stale(&mut f, t).state.name(), "HOLD");
            t += 0.5;
            assert_eq!(f.step(&ok(t)).state, State::Nominal);
        }
        t += 1.0;
        stale(&mut f, t);
        t += 0.5;
        assert_eq!(
            f.step(&ok(t)).state.name(),
            "HOLD",
            "third fault does not recover"
        );
        t += 3.0;
        assert_eq!(
            f.step(&ok(t)).state,
            State::Land {
                reason: Reason::StaleFrame
            }
        );

        // max_recoveries = 0: every fault lands.
        let mut f = Failsafe::new(&FailsafeConfig {
            max_recoveries: 0,
            ..cfg()
        });
        f.step(&ok(0.0));
        stale(&mut f, 1.0);
        assert_eq!(f.step(&ok(1.5)).state.name(), "HOLD");
    }

    #[test]
    fn hover_zero_lands_next_tick() {
        let mut f = Failsafe::new(&FailsafeConfig {
            hover_s: 0.0,
            ..cfg()
        });
        f.step(&ok(0.0));
        let mut i = ok(1.0);
        i.output_finite = false;
        assert_eq!(f.step(&i).command, Command::Level);
        assert_eq!(f.step(&i).command, Command::Land);
    }

    #[test]
    fn link_lost_levels_then_hold_then_land_never_policy() {
        let mut f = engaged();
        let mut i = ok(1.0);
        i.fc_link_age_s = 2.0;
        assert_eq!(f.step(&i).state, State::Nominal, "2.0 s is not > 2.0 s");
        i.fc_link_age_s = 2.1;
        let d = f.step(&i);
        assert_eq!(
            (d.state, d.command),
            (State::LinkLost { since_s: 1.0 }, Command::Level)
        );
        assert_text(&d);
        assert_eq!(d.transition.as_ref().unwrap().mav_severity(), 2);
        // While lost: level, whatever the other (stale) inputs say.
        for k in 0..100 {
            i.now_s = 1.0 + k as f64 * 0.1;
            i.fc_link_age_s = 2.1 + k as f64 * 0.1;
            i.fc_mode = Some(LOITER); // old heartbeat data means nothing
            i.armed = k % 2 == 0;
            i.mission_done = true;
            let d = f.step(&i);
            assert_eq!((d.state.name(), d.command), ("LINK_LOST", Command::Level));
        }
        // Link back, mode still ours: hover, then LAND; a healthy policy does not take over.
        let d = f.step(&ok(20.0));
        assert_eq!(
            d.state,
            State::Hold {
                reason: Reason::LinkLost,
                since_s: 20.0
            }
        );
        assert_eq!(d.transition.as_ref().unwrap().reason, Reason::LinkRestored);
        assert_text(&d);
        assert_eq!(f.step(&ok(21.0)).command, Command::Level);
        assert_eq!(f.step(&ok(22.9)).command, Command::Level);
        let d = f.step(&ok(23.0));
        assert_eq!(
            (d.state, d.command),
            (
                State::Land {
                    reason: Reason::LinkLost
                },
                Command::Land
            )
        );
    }

    #[test]
    fn link_back_in_other_mode_or_disarmed_is_override() {
        let mut f = engaged();
        let mut i = ok(1.0);
        i.fc_link_age_s = f64::INFINITY;
        f.step(&i);
        let mut back = ok(5.0);
        back.fc_mode = Some(LOITER);
        assert_eq!(
            f.step(&back).state,
            State::PilotOverride {
                reason: Reason::ModeChangedByOther
            }
        );

        let mut f = engaged();
        i.fc_link_age_s = f64::NAN;
        assert_eq!(f.step(&i).state.name(), "LINK_LOST", "NaN age is lost");
        let mut back = ok(5.0);
        back.armed = false;
        assert_eq!(
            f.step(&back).state,
            State::PilotOverride {
                reason: Reason::Disarmed
            }
        );
    }

    #[test]
    fn link_lost_from_hold() {
        let mut f = engaged();
        let mut i = ok(1.0);
        i.output_finite = false;
        f.step(&i);
        i.fc_link_age_s = 3.0;
        assert_eq!(f.step(&i).state.name(), "LINK_LOST");
        assert_eq!(
            f.step(&ok(2.0)).state,
            State::Hold {
                reason: Reason::LinkLost,
                since_s: 2.0
            }
        );
        // Hold(LinkLost) is not recoverable even with max_recoveries left.
        assert_eq!(f.step(&ok(2.5)).command, Command::Level);
        assert_eq!(f.recoveries(), 0);
    }

    /// The core promise: once someone else changes the mode, the pilot never sends another
    /// setpoint or mode command, whatever happens next.
    #[test]
    fn never_retakes_control_after_override() {
        let entry: [fn(&mut Failsafe) -> FailsafeInputs; 3] = [
            |_f| ok(1.0), // from Nominal
            |f| {
                let mut i = ok(1.0);
                i.output_finite = false;
                f.step(&i);
                ok(1.1)
            }, // from Hold
            |f| {
                let mut i = ok(1.0);
                i.fc_link_age_s = 9.0;
                f.step(&i);
                ok(1.1)
            }, // from LinkLost
        ];
        for (k, setup) in entry.iter().enumerate() {
            let mut f = engaged();
            let mut i = setup(&mut f);
            i.fc_mode = Some(LOITER);
            let d = f.step(&i);
            assert_eq!(
                (d.state, d.command),
                (
                    State::PilotOverride {
                        reason: Reason::ModeChangedByOther
                    },
                    Command::Stop
                ),
                "entry {k}"
            );
            assert_text(&d);
            assert_eq!(
                d.transition.as_ref().unwrap().text.as_str(),
                "GRIL: mode changed by other, stopped"
            );
            assert!(d.state.is_terminal());
            // Everything afterwards: back to our mode, faults, link loss, mission end, engage...
            let mut t = 2.0;
            for variant in 0..8 {
                let mut j = ok(t);
                match variant {
                    0 => {}
                    1 => j.fc_mode = Some(GUIDED_NOGPS),
                    2 => j.frame_age_s = None,
                    3 => j.output_finite = false,
                    4 => j.fc_link_age_s = 100.0,
                    5 => j.mission_done = true,
                    6 => j.armed = false,
                    _ => j.inference_s = Some(9.0),
                }
                for _ in 0..50 {
                    j.now_s = t;
                    let d = f.step(&j);
                    assert_eq!(d.command, Command::Stop, "entry {k} variant {variant}");
                    assert!(d.transition.is_none());
                    t += 0.1;
                }
            }
        }
    }

    #[test]
    fn disarm_while_commanding_is_override() {
        let mut f = engaged();
        let mut i = ok(1.0);
        i.armed = false;
        let d = f.step(&i);
        assert_eq!(
            (d.state, d.command),
            (
                State::PilotOverride {
                    reason: Reason::Disarmed
                },
                Command::Stop
            )
        );
        assert_eq!(
            d.transition.unwrap().text.as_str(),
            "GRIL: disarmed by other, stopped"
        );
    }

    #[test]
    fn mission_end_lands() {
        let mut f = engaged();
        let mut i = ok(1.0);
        i.mission_done = true;
        let d = f.step(&i);
        assert_eq!(
            (d.state, d.command),
            (
                State::Land {
                    reason: Reason::MissionEnd
                },
                Command::Land
            )
        );
        assert_eq!(d.transition.as_ref().unwrap().mav_severity(), 6);
        assert_text(&d);
        // Time limit, also from Hold.
        let c = FailsafeConfig {
            mission_max_s: 60.0,
            ..cfg()
        };
        let mut f = Failsafe::new(&c);
        f.step(&ok(0.0));
        let mut i = ok(59.9);
        assert_eq!(f.step(&i).state, State::Nominal);
        i.output_finite = false;
        f.step(&i);
        i.now_s = 60.0;
        i.mission_elapsed_s = 60.0;
        assert_eq!(
            f.step(&i).state,
            State::Land {
                reason: Reason::MissionEnd
            }
        );
        // mission_max_s = 0: no limit.
        let mut f = engaged();
        let mut i = ok(1e6);
        i.mission_elapsed_s = 1e6;
        assert_eq!(f.step(&i).state, State::Nominal);
    }

    #[test]
    fn priorities_on_simultaneous_faults() {
        // Link loss beats everything; then mode change; then disarm; then mission end; then
        // policy faults (NaN before stale before overrun).
        let mut f = engaged();
        let mut i = ok(1.0);
        i.fc_link_age_s = 9.0;
        i.fc_mode = Some(LOITER);
        i.output_finite = false;
        assert_eq!(f.step(&i).state.name(), "LINK_LOST");
        let mut f = engaged();
        i.fc_link_age_s = 0.1;
        i.armed = false;
        assert_eq!(f.step(&i).state.reason(), Some(Reason::ModeChangedByOther));
        let mut f = engaged();
        i.fc_mode = Some(GUIDED_NOGPS);
        i.mission_done = true;
        assert_eq!(f.step(&i).state.reason(), Some(Reason::Disarmed));
        let mut f = engaged();
        i.armed = true;
        assert_eq!(f.step(&i).state.reason(), Some(Reason::MissionEnd));
        let mut f = engaged();
        i.mission_done = false;
        i.frame_age_s = None;
        assert_eq!(f.step(&i).state.reason(), Some(Reason::NonFiniteOutput));
    }

    #[test]
    fn every_text_fits_statustext() {
        let long = FailsafeConfig {
            hover_s: 59.9,
            ..cfg()
        };
        let f = Failsafe::new(&long);
        let mut i = ok(1.0);
        i.frame_age_s = Some(123456.789);
        i.inference_s = Some(99999.0);
        i.fc_link_age_s = 1e9;
        let reasons = [
            Reason::Engaged,
            Reason::StaleFrame,
            Reason::InferenceOverrun,
            Reason::NonFiniteOutput,
            Reason::LinkLost,
            Reason::LinkRestored,
            Reason::ModeChangedByOther,
            Reason::Disarmed,
            Reason::MissionEnd,
            Reason::Recovered,
            Reason::Landed,
        ];
        let states = |r| {
            [
                State::Startup,
                State::Nominal,
                State::Hold {
                    reason: r,
                    since_s: 0.0,
                },
                State::LinkLost { since_s: 0.0 },
                State::Land { reason: r },
                State::PilotOverride { reason: r },
                State::Done,
            ]
        };
        for r in reasons {
            for s in states(r) {
                let t = f.text(s, r, &i);
                assert!(
                    !t.is_empty() && t.len() <= 50 && t.is_ascii(),
                    "{s:?} {r:?}: {t:?}"
                );
            }
        }
    }
}
