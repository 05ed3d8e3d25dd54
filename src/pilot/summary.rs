//! What a flight returns: why it ended, its counters and latency statistics, printed as the flight summary.

use super::*;


/// Why [`fly`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ExitReason {
    /// LAND completed and the vehicle disarmed (or the mission ended on the ground): DONE.
    Done,
    /// Someone else took over (a mode change or a disarm the pilot did not command: an operator,
    /// or the flight controller's own crash check) and the vehicle is disarmed.
    OverrideDisarmed,
    /// Stop requested (SIGINT/SIGTERM).
    StopRequested,
    /// The FC link was gone after the mission ended.
    LinkGoneAfterMission,
}

impl ExitReason {
    /// Short description.
    pub fn as_str(self) -> &'static str {
        match self {
            ExitReason::Done => "done (landed and disarmed, or mission over on the ground)",
            ExitReason::OverrideDisarmed => "taken over, then disarmed (by an operator or by the flight controller itself, e.g. its crash check)",
            ExitReason::StopRequested => "stop requested",
            ExitReason::LinkGoneAfterMission => "flight-controller link gone after mission end",
        }
    }
}

/// What happened in one [`fly`].
#[derive(Debug, Clone)]
pub struct FlightSummary {
    /// Why the loop ended.
    pub exit: ExitReason,
    /// Final failsafe state.
    pub final_state: State,
    /// Loop ticks.
    pub ticks: u64,
    /// New frames processed.
    pub frames: u64,
    /// Frames received again with the same sequence number and stamp (ignored).
    pub duplicate_frames: u64,
    /// Frames stamped earlier than the last flown one while it was fresh (not flown;
    /// [`crate::pilot::frame_gate`]).
    pub out_of_order_frames: u64,
    /// Times the camera's clock ran back and the loop followed its new time.
    pub camera_clock_resets: u64,
    /// Warnings that the camera's frame rate was below `1 / failsafe.stale_frame_s`.
    pub camera_rate_warnings: u64,
    /// Lockstep: new frames whose telemetry up to their capture time did not arrive within
    /// [`LOCKSTEP_SYNC_WAIT_S`] (0 in a deterministic lockstep flight).
    pub telemetry_sync_timeouts: u64,
    /// Inferences run.
    pub inferences: u64,
    /// Inferences that failed (counted as non-finite outputs).
    pub inference_errors: u64,
    /// Setpoints posted to the link.
    pub setpoints_posted: u64,
    /// Setpoints the link refused (stopped stream).
    pub post_errors: u64,
    /// STATUSTEXTs that could not be sent.
    pub statustext_errors: u64,
    /// LAND commands sent (attempts) and whether one was confirmed.
    pub land_attempts: u32,
    /// Whether the FC confirmed LAND.
    pub land_confirmed: bool,
    /// Flight-log write errors.
    pub log_errors: u64,
    /// Failsafe transitions, in order (at most [`MAX_TRANSITIONS`]).
    pub transitions: Vec<Transition>,
    /// Transitions beyond [`MAX_TRANSITIONS`], not kept.
    pub transitions_dropped: u64,
    /// Clock time the policy engaged, s.
    pub engaged_at_s: Option<f64>,
    /// Clock time the loop ended, s.
    pub end_s: f64,
    /// Thrust semantics flown.
    pub vertical: VerticalMode,
    /// GUID_OPTIONS read from the FC.
    pub guid_options: Option<u32>,
    /// Hover thrust the mapping and the gate used (raw-thrust mode: the FC's MOT_THST_HOVER).
    pub hover_thrust: f64,
    /// Where the height above take-off came from (`safety.height_source`).
    pub height_source: HeightSource,
    /// Model file flown and its sha256.
    pub model: PathBuf,
    /// sha256 of the model.
    pub model_sha256: String,
    /// The `.tlog`.
    pub tlog_path: PathBuf,
    /// The tick CSV.
    pub ticks_path: Option<PathBuf>,
    /// Per-stage latency.
    pub latency: StageSummary,
    /// Camera counters.
    pub camera: CameraStats,
    /// Link counters.
    pub link: LinkStats,
}

fn write_stats(f: &mut fmt::Formatter<'_>, name: &str, s: &LatencyStats) -> fmt::Result {
    writeln!(
        f,
        "  {:<10} {:>7} {:>9.3} {:>9.3} {:>9.3} {:>9.3} {:>9.3}",
        name, s.count, s.mean_ms, s.p50_ms, s.p90_ms, s.p99_ms, s.max_ms
    )
}

impl fmt::Display for FlightSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "gril-pilot flight summary")?;
        writeln!(f, "  exit       {}", self.exit.as_str())?;
        writeln!(f, "  state      {}", self.final_state.name())?;
        writeln!(
            f,
            "  model      {} (sha256 {})",
            self.model.display(),
            self.model_sha256
        )?;
        writeln!(
            f,
            "  thrust     {} (GUID_OPTIONS {}{})",
            self.vertical.as_str(),
            self.guid_options
                .map_or("not read".to_string(), |v| v.to_string()),
            match self.vertical {
                VerticalMode::Thrust => format!(", hover thrust {:.3}", self.hover_thrust),
                VerticalMode::ClimbRate => String::new(),
            }
        )?;
        writeln!(f, "  height     {}", self.height_source.as_str())?;
        match self.engaged_at_s {
            Some(t) => writeln!(
                f,
                "  engaged    at {:.2} s, loop ended at {:.2} s",
                t, self.end_s
            )?,
            None => writeln!(f, "  engaged    never (loop ended at {:.2} s)", self.end_s)?,
        }
        writeln!(
            f,
            "  ticks      {} ticks, {} frames ({} duplicates ignored, {} telemetry sync timeouts), {} inferences ({} failed), {} setpoints posted ({} refused)",
            self.ticks,
            self.frames,
            self.duplicate_frames,
            self.telemetry_sync_timeouts,
            self.inferences,
            self.inference_errors,
            self.setpoints_posted,
            self.post_errors
        )?;
        writeln!(
            f,
            "  camera     {} received, {} superseded, {} decode errors, {} stream errors{}",
            self.camera.frames_received,
            self.camera.frames_superseded,
            self.camera.decode_errors,
            self.camera.stream_errors,
            if self.camera.ended { ", ended" } else { "" }
        )?;
        writeln!(
            f,
            "  frames     {} out of order (not flown), {} camera clock resets, {} low-rate warnings",
            self.out_of_order_frames, self.camera_clock_resets, self.camera_rate_warnings
        )?;
        writeln!(
            f,
            "  link       {} sent ({} setpoints, {} errors), {} received, {} foreign dropped, {} garbage, {} reconnects",
            self.link.sent,
            self.link.setpoints_sent,
            self.link.send_errors,
            self.link.received,
            self.link.dropped_foreign,
            self.link.garbage,
            self.link.reconnects
        )?;
        let l = &self.link;
        if l.signed_ok + l.unsigned + l.bad_signature + l.replayed > 0 {
            writeln!(
                f,
                "  signing    {} validly signed; {} unsigned, {} bad signature, {} replayed",
                l.signed_ok, l.unsigned, l.bad_signature, l.replayed
            )?;
        }
        if l.attention_sent > 0 {
            writeln!(f, "  attention  {} NAMED_VALUE_FLOAT sent (gaze, raw action)", l.attention_sent)?;
        }
        if self.land_attempts > 0 {
            writeln!(
                f,
                "  land       {} attempt(s), {}",
                self.land_attempts,
                if self.land_confirmed {
                    "confirmed"
                } else {
                    "NOT confirmed"
                }
            )?;
        }
        if self.log_errors > 0 || self.statustext_errors > 0 {
            writeln!(
                f,
                "  errors     {} flight-log, {} STATUSTEXT",
                self.log_errors, self.statustext_errors
            )?;
        }
        writeln!(
            f,
            "  transitions ({}):",
            self.transitions.len() as u64 + self.transitions_dropped
        )?;
        for t in &self.transitions {
            writeln!(
                f,
                "    {:>9.3} s  {:<14} -> {:<14} {}",
                t.t_s,
                t.from.name(),
                t.to.name(),
                t.text.as_str()
            )?;
        }
        if self.transitions_dropped > 0 {
            writeln!(f, "    ... {} more", self.transitions_dropped)?;
        }
        writeln!(
            f,
            "  {:<10} {:>7} {:>9} {:>9} {:>9} {:>9} {:>9}",
            "stage [ms]", "n", "mean", "p50", "p90", "p99", "max"
        )?;
        write_stats(f, "infer", &self.latency.infer)?;
        write_stats(f, "map+gate", &self.latency.map)?;
        write_stats(f, "frame->sp", &self.latency.total)?;
        write_stats(f, "tick work", &self.latency.tick)?;
        write!(f, "  flight log {}", self.tlog_path.display())?;
        if let Some(p) = &self.ticks_path {
            write!(f, "\n  tick log   {}", p.display())?;
        }
        Ok(())
    }
}

