//! The IO shell around [`TickCore`]: one flight through its stages, each a named step of
//! [`fly`]:
//!
//! 1. **load and verify** (`Loaded::load`): the model (contract, sha256), the flight log, the
//!    camera capture;
//! 2. **connect and handshake** (`Loaded::connect`): the clock, the link, the FC's heartbeat, the
//!    telemetry request;
//! 3. **configure** (`Connected::configure`): the thrust semantics (GUID_OPTIONS, the vehicle's
//!    MOT_THST_HOVER), the first ATTITUDE, the tick core;
//! 4. **engage** (`Flight::prepare_engage`): auto-arm (readiness, mode; the arming itself runs
//!    beside the ticks) or the operator's cue;
//! 5. **run ticks** (`Flight::run`, one `Ticker` step per tick): frame, inference, the core's
//!    decision, setpoint, STATUSTEXT, LAND and arm helpers, flight log, exit condition;
//! 6. **land and summarize** (`Flight::finish`): stop the camera and the link, the summary.
//!
//! Everything a tick needs is allocated before stage 5 (`Ticker`); the loop itself allocates
//! nothing (`tests/alloc_steady_state.rs`).

use super::*;
use super::frame_gate::{self, RateMonitor, Verdict};
use crate::camera::{CaptureHandle, LatestFrame};

/// Arms, retrying a refusal (the FC's reason logged each time) every `retry_s` until `ready_s`
/// have passed or `stop` is set; a link failure (no ACK, lost link) is not retried. Each retry
/// sets `mode` again first: ArduCopter leaves GUIDED_NOGPS after a refused arm while its EKF
/// is not ready (seen without GPS).
fn arm_with_retries(link: &Link, mode: u32, ready_s: f64, retry_s: f64, stop: &AtomicBool) -> Result<(), LinkError> {
    let t0 = Instant::now();
    let mut attempt = 1u32;
    loop {
        if attempt > 1 && link.telemetry().custom_mode != mode {
            if let Err(e) = link.set_mode(mode) {
                log::warn!("auto_arm: setting the mode again before attempt {attempt}: {e}");
            }
        }
        match link.arm() {
            Ok(()) => return Ok(()),
            Err(e @ (LinkError::CommandRejected { .. } | LinkError::ArmNotConfirmed { .. }))
                if t0.elapsed().as_secs_f64() + retry_s < ready_s && !stop.load(Ordering::SeqCst) =>
            {
                log::warn!("auto_arm: attempt {attempt} refused: {e}; retrying in {retry_s} s");
                attempt += 1;
                std::thread::sleep(Duration::from_secs_f64(retry_s));
            }
            Err(e) => return Err(e),
        }
    }
}

/// Adapts the link's packet copies to the shared flight log's `.tlog`.
/// Copies every link frame into the flight log; a failed write is counted by the log
/// ([`FlightLog::write_errors`]) and reported once by the loop (`Ticker::log_tick`).
struct TlogSink {
    log: Arc<Mutex<FlightLog>>,
}

fn lock_log(log: &Mutex<FlightLog>) -> MutexGuard<'_, FlightLog> {
    log.lock().unwrap_or_else(|e| e.into_inner())
}

impl PacketSink for TlogSink {
    fn on_packet(&mut self, _direction: PacketDirection, _mono_s: f64, bytes: &[u8]) {
        let _ = lock_log(&self.log).log_raw(bytes);
    }
}

/// Rate-limited warning: at most one per second of wall time.
struct Throttle {
    last: Option<Instant>,
    suppressed: u64,
}

impl Throttle {
    fn new() -> Self {
        Throttle {
            last: None,
            suppressed: 0,
        }
    }
    fn ready(&mut self) -> Option<u64> {
        let now = Instant::now();
        if self
            .last
            .is_none_or(|t| now.duration_since(t) >= Duration::from_secs(1))
        {
            self.last = Some(now);
            let s = self.suppressed;
            self.suppressed = 0;
            Some(s)
        } else {
            self.suppressed += 1;
            None
        }
    }
}

fn severity_of(mav: u8) -> Severity {
    match mav {
        0 => Severity::Emergency,
        1 => Severity::Alert,
        2 => Severity::Critical,
        3 => Severity::Error,
        4 => Severity::Warning,
        5 => Severity::Notice,
        6 => Severity::Info,
        _ => Severity::Debug,
    }
}

/// The loop's clock and the ages it derives from telemetry.
struct Timebase {
    clock: Arc<dyn Clock>,
    lockstep: bool,
}

impl Timebase {
    fn now_s(&self) -> f64 {
        self.clock.now_s()
    }

    /// Age of the newest frame from the FC (`FailsafeInputs::fc_link_age_s`): on the link's
    /// monotonic clock, and in lockstep on the simulator's (the newest FC time stamp), whichever
    /// is older beyond the wall-clock slack.
    fn link_age_s(&self, tel: &Telemetry, link_mono_s: f64) -> f64 {
        let wall = tel.fc_frame_age_s(link_mono_s);
        if !self.lockstep {
            return wall;
        }
        let sim = match (tel.fc_heartbeat_boot_ms, tel.last_time_boot_ms) {
            (Some(_), Some(ms)) => (self.now_s() - f64::from(ms) * 1e-3).max(0.0),
            _ => wall,
        };
        sim.max(wall - LOCKSTEP_WALL_SLACK_S)
    }

    /// Age of a sample stamped `time_boot_ms` that arrived at `rx_mono_s`.
    fn sample_age_s(&self, time_boot_ms: u32, rx_mono_s: f64, link_mono_s: f64) -> f64 {
        if self.lockstep {
            (self.now_s() - f64::from(time_boot_ms) * 1e-3).max(0.0)
        } else {
            (link_mono_s - rx_mono_s).max(0.0)
        }
    }

    /// The FC's horizontal velocity estimate (LOCAL_POSITION_NED vx, vy, m/s) and the heading
    /// (ATTITUDE yaw) for a `body_velocity` context; `None` when either is missing or older than
    /// `stale_s`.
    fn velocity(&self, tel: &Telemetry, link_mono_s: f64, stale_s: f64) -> Option<(f32, f32, f32)> {
        let lp = tel.local_position?;
        let att = tel.attitude?;
        let fresh = |boot_ms, rx| self.sample_age_s(boot_ms, rx, link_mono_s) <= stale_s;
        (fresh(lp.time_boot_ms, lp.rx_mono_s) && fresh(att.time_boot_ms, att.rx_mono_s))
            .then_some((lp.vx_mps, lp.vy_mps, att.yaw_rad))
    }

    /// The height above take-off from `source` (see [`HeightSource`]); `stale_s` decides when
    /// `auto` falls back from LOCAL_POSITION_NED to GLOBAL_POSITION_INT.relative_alt.
    fn altitude(&self, tel: &Telemetry, link_mono_s: f64, source: HeightSource, stale_s: f64) -> AltitudeInfo {
        let local = tel.local_position.map(|lp| {
            AltitudeInfo::new(-f64::from(lp.z_m), self.sample_age_s(lp.time_boot_ms, lp.rx_mono_s, link_mono_s))
                .with_climb(-f64::from(lp.vz_mps))
        });
        let global = tel.global_position.map(|g| {
            AltitudeInfo::new(f64::from(g.relative_alt_m), self.sample_age_s(g.time_boot_ms, g.rx_mono_s, link_mono_s))
                .with_climb(-f64::from(g.vz_mps))
        });
        let pick = match source {
            HeightSource::LocalPosition => local,
            HeightSource::RelativeAlt => global,
            HeightSource::Auto => match local {
                Some(l) if l.is_fresh(stale_s) => Some(l),
                _ => global.or(local),
            },
        };
        pick.unwrap_or_else(AltitudeInfo::unknown)
    }

    /// Age of the newest image: from its capture stamp in lockstep, from its first arrival here
    /// otherwise (the stamp is on the sender's clock).
    fn frame_age_s(&self, capture_s: f64, first_rx_mono_s: f64) -> f64 {
        if self.lockstep {
            (self.now_s() - capture_s).max(0.0)
        } else {
            (mono_now_s() - first_rx_mono_s).max(0.0)
        }
    }
}

/// Flies one flight with `cfg` (see the module docs for the sequence and behaviour).
pub fn fly(cfg: &PilotConfig, opts: FlyOptions) -> Result<FlightSummary, PilotError> {
    cfg.validate()?;
    let loaded = Loaded::load(cfg, &opts)?;
    let connected = loaded.connect(cfg, &opts)?;
    let mut flight = connected.configure(cfg, &opts)?;
    flight.prepare_engage(&opts)?;
    let exit = flight.run(&opts)?;
    Ok(flight.finish(exit))
}

/// Stage 1: the verified model, the flight log and the running camera.
struct Loaded {
    policy: Policy,
    /// A body-velocity context model gets the FC's velocity before each inference.
    feeds_velocity: bool,
    flog: Arc<Mutex<FlightLog>>,
    tlog_path: PathBuf,
    ticks_path: Option<PathBuf>,
    capture: CaptureHandle,
    latest: LatestFrame,
}

impl Loaded {
    /// Loads the model (refusing to fly on any contract or hash error), opens the flight log and
    /// starts the camera capture.
    fn load(cfg: &PilotConfig, opts: &FlyOptions) -> Result<Loaded, PilotError> {
        let policy = load_or_reuse_policy(
            &cfg.model,
            opts.model_path.as_deref(),
            opts.model_sha256.as_deref(),
            opts.preloaded.as_ref(),
        )?;
        let (in_h, in_w) = policy.input_hw();
        let feeds_velocity = policy.context_spec().is_some_and(|c| c.kind.needs_velocity());
        log::info!(
            "model {} ({} {}, input {}x{}, context {}, sha256 {}) loaded in {:.0} ms",
            policy.path().display(),
            policy.method().as_str(),
            policy.quantization().as_str(),
            in_w,
            in_h,
            policy.context_spec().map_or_else(|| "none".to_string(), |c| c.to_string()),
            policy.sha256(),
            policy.load_time_s() * 1e3
        );
        // The flight log is shared with the link's packet sink.
        let flog = FlightLog::create_with(&cfg.log.dir, &opts.log_prefix, cfg.log.tick_records)?;
        let tlog_path = flog.tlog_path().to_path_buf();
        let ticks_path = flog.ticks_path().map(Path::to_path_buf);
        log::info!("flight log {}", tlog_path.display());
        let flog = Arc::new(Mutex::new(flog));
        let source = open_camera(&cfg.camera, in_w, in_h).map_err(|e| PilotError::Camera(e.to_string()))?;
        let capture = spawn_capture(source, in_w, in_h).map_err(|e| PilotError::Camera(e.to_string()))?;
        log::info!("camera {} started", capture.name());
        let latest = capture.latest().clone();
        Ok(Loaded { policy, feeds_velocity, flog, tlog_path, ticks_path, capture, latest })
    }

    /// Stage 2: the clock, the link (its packet copies into the .tlog), the FC's first heartbeat
    /// and the telemetry request.
    fn connect(self, cfg: &PilotConfig, opts: &FlyOptions) -> Result<Connected, PilotError> {
        let (timebase, time_cb): (Timebase, Option<crate::link::TimeCallback>) = match &opts.clock {
            ClockChoice::Monotonic => (Timebase { clock: Arc::new(MonotonicClock::new()), lockstep: false }, None),
            ClockChoice::Lockstep(sim) => {
                let feed = Arc::clone(sim);
                (
                    Timebase { clock: Arc::clone(sim) as Arc<dyn Clock>, lockstep: true },
                    Some(Box::new(move |ms: u32| feed.advance_to_ms(ms)) as crate::link::TimeCallback),
                )
            }
        };
        let url = LinkUrl::parse(&cfg.link.url).map_err(|e| link_err("parse link.url")(LinkError::Url(e)))?;
        let signing = cfg
            .link
            .signing_key()
            .map_err(|e| PilotError::Startup(e.to_string()))?
            .map(|key| SigningOptions { key, link_id: cfg.link.signing_link_id, require_signed: cfg.link.require_signed });
        let link_opts = LinkOptions {
            fc_sysid: cfg.link.fc_sysid,
            fc_compid: cfg.link.fc_compid,
            own_compid: cfg.link.own_compid,
            setpoint_rate_hz: cfg.link.setpoint_rate_hz,
            telemetry_rate_hz: cfg.link.telemetry_rate_hz,
            fc_heartbeat_timeout_s: cfg.failsafe.fc_heartbeat_timeout_s,
            connect_timeout_s: cfg.link.connect_timeout_s,
            command_timeout_s: cfg.link.command_ack_timeout_s,
            command_retries: cfg.link.command_retries,
            global_position: cfg.safety.height_source != HeightSource::LocalPosition,
            on_time_boot_ms: time_cb,
            abort: Some(Arc::clone(&opts.stop)),
            signing,
            attention_rate_hz: cfg.link.attention_rate_hz,
            ..LinkOptions::default()
        };
        let sink = TlogSink { log: Arc::clone(&self.flog) };
        let link = match Link::start(&url, link_opts, Some(Box::new(sink))) {
            Ok(l) => l,
            Err(LinkError::Aborted { .. }) => return Err(PilotError::Interrupted("while connecting to the FC")),
            Err(e) => return Err(link_err("open")(e)),
        };
        if stopped(opts) {
            return Err(PilotError::Interrupted("after opening the link"));
        }
        let tel = wait_first_heartbeat(&link, cfg.link.connect_timeout_s, opts)?;
        log::info!(
            "FC heartbeat: type {} autopilot {} mode {} {}",
            tel.mav_type,
            tel.autopilot,
            tel.custom_mode,
            if tel.armed { "ARMED" } else { "disarmed" }
        );
        link.request_telemetry().map_err(link_err("request telemetry"))?;
        Ok(Connected { loaded: self, timebase, link })
    }
}

/// Waits up to `timeout_s` for the FC's first heartbeat, in short slices so that a stop request
/// (SIGINT, SIGTERM) ends the wait at once instead of after the whole timeout.
fn wait_first_heartbeat(link: &Link, timeout_s: f64, opts: &FlyOptions) -> Result<Telemetry, PilotError> {
    let deadline = Instant::now() + Duration::from_secs_f64(timeout_s);
    loop {
        if stopped(opts) {
            return Err(PilotError::Interrupted("while waiting for the FC's first heartbeat"));
        }
        let left = deadline.saturating_duration_since(Instant::now());
        let slice = left.min(Duration::from_millis(200));
        match link.wait_heartbeat(slice) {
            Ok(tel) => return Ok(tel),
            Err(_) if left > slice => {}
            Err(LinkError::NoHeartbeat { sysid, compid, .. }) => {
                let e = match link.signing_diagnosis() {
                    Some(reason) => LinkError::SignatureRejected { timeout_s, reason },
                    None => LinkError::NoHeartbeat { sysid, compid, timeout_s },
                };
                return Err(link_err("wait for FC heartbeat")(e));
            }
            Err(e) => return Err(link_err("wait for FC heartbeat")(e)),
        }
    }
}

/// Stage 2's output: stage 1's plus the clock and a link to a flight controller that answers.
struct Connected {
    loaded: Loaded,
    timebase: Timebase,
    link: Link,
}

impl Connected {
    /// Stage 3: the thrust semantics (ArduPilot's GUID_OPTIONS; in raw-thrust mode "hold" is the
    /// vehicle's own MOT_THST_HOVER, never the config's), the first ATTITUDE, the tick core.
    fn configure(self, cfg: &PilotConfig, opts: &FlyOptions) -> Result<Flight, PilotError> {
        let link = &self.link;
        let guid_options = match cfg.mapping.profile {
            Profile::Ardupilot => match link.read_param("GUID_OPTIONS") {
                Ok(p) => p.as_i64().and_then(|v| u32::try_from(v).ok()),
                Err(e) => {
                    log::warn!("GUID_OPTIONS: {e}");
                    None
                }
            },
            Profile::Px4 => None,
        };
        let vertical = resolve_vertical(&cfg.mapping, guid_options)?;
        let fc_hover = match (cfg.mapping.profile, vertical) {
            (Profile::Ardupilot, VerticalMode::Thrust) => {
                link.read_param("MOT_THST_HOVER").map_err(|e| e.to_string()).map(|p| f64::from(p.value))
            }
            _ => Err("not read".to_string()),
        };
        let hover_thrust =
            resolve_hover_thrust(&cfg.mapping, vertical, fc_hover, (cfg.safety.thrust_min, cfg.safety.thrust_max))?;
        log::info!(
            "thrust field = {} (GUID_OPTIONS {:?}, mapping.vertical {:?}, hover thrust {hover_thrust:.3}); height from {}",
            vertical.as_str(),
            guid_options,
            cfg.mapping.vertical,
            cfg.safety.height_source.as_str(),
        );
        // The config as flown: the hover thrust resolved above.
        let mut cfg = cfg.clone();
        cfg.mapping.hover_thrust = hover_thrust;
        let t0 = Instant::now();
        while link.telemetry().attitude.is_none() {
            if t0.elapsed().as_secs_f64() > TELEMETRY_WAIT_S {
                return Err(PilotError::Startup(format!(
                    "no ATTITUDE from the FC within {TELEMETRY_WAIT_S} s of requesting it"
                )));
            }
            if stopped(opts) {
                return Err(PilotError::Interrupted("waiting for telemetry"));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        let core = TickCore::new(&cfg, vertical)?;
        let commanded_mode = core.commanded_mode();
        let (in_h, in_w) = self.loaded.policy.input_hw();
        let stale_frame_s = cfg.failsafe.stale_frame_s;
        Ok(Flight {
            cfg,
            loaded: self.loaded,
            timebase: self.timebase,
            link: self.link,
            vertical,
            guid_options,
            core,
            commanded_mode,
            ticker: Ticker::new(in_w, in_h, stale_frame_s),
        })
    }
}

/// A flight from stage 3 on: everything the ticks use.
struct Flight {
    /// The config as flown (hover thrust resolved).
    cfg: PilotConfig,
    loaded: Loaded,
    timebase: Timebase,
    link: Link,
    vertical: VerticalMode,
    guid_options: Option<u32>,
    core: TickCore,
    commanded_mode: u32,
    ticker: Ticker,
}

impl Flight {
    /// Stage 4. `auto_arm`: wait for the FC's readiness (a just-booted ArduCopter sends no height
    /// for tens of seconds; up to `link.ready_timeout_s`, said every 5 s), set the mode and begin
    /// the take-off (the arming runs beside the ticks, stage 5). Otherwise: tell the operator
    /// and send nothing until they engage.
    fn prepare_engage(&mut self, opts: &FlyOptions) -> Result<(), PilotError> {
        let (cfg, link, commanded_mode) = (&self.cfg, &self.link, self.commanded_mode);
        if !cfg.link.auto_arm {
            log::info!(
                "waiting for the operator: select {} ({commanded_mode}) and arm; the pilot sends nothing until then",
                cfg.link.mode
            );
            let _ = link.send_statustext(Severity::Info, "GRIL: ready, waiting for mode + arm");
            return Ok(());
        }
        let ready0 = Instant::now();
        let mut said = 0u64;
        let source = cfg.safety.height_source;
        let wanted = match source {
            HeightSource::LocalPosition => "LOCAL_POSITION_NED",
            HeightSource::RelativeAlt => "GLOBAL_POSITION_INT",
            HeightSource::Auto => "LOCAL_POSITION_NED or GLOBAL_POSITION_INT",
        };
        let has_height = |t: &Telemetry| match source {
            HeightSource::LocalPosition => t.local_position.is_some(),
            HeightSource::RelativeAlt => t.global_position.is_some(),
            HeightSource::Auto => t.local_position.is_some() || t.global_position.is_some(),
        };
        while !has_height(&link.telemetry()) {
            let waited = ready0.elapsed().as_secs_f64();
            if waited > cfg.link.ready_timeout_s {
                return Err(PilotError::Startup(format!(
                    "auto_arm take-off needs the height above take-off (safety.height_source = {}: {wanted}), none within link.ready_timeout_s = {} s",
                    source.as_str(),
                    cfg.link.ready_timeout_s
                )));
            }
            if waited as u64 / 5 > said {
                said = waited as u64 / 5;
                log::info!("auto_arm: waiting for the FC's {wanted} ({waited:.0} s of {} s)", cfg.link.ready_timeout_s);
            }
            if stopped(opts) {
                return Err(PilotError::Interrupted("waiting for the FC to be ready"));
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        if stopped(opts) {
            return Err(PilotError::Interrupted("before setting the mode"));
        }
        log::info!("auto_arm: setting mode {} ({commanded_mode})", cfg.link.mode);
        link.set_mode(commanded_mode).map_err(link_err("set mode"))?;
        if stopped(opts) {
            return Err(PilotError::Interrupted("before arming"));
        }
        // Arming runs on a helper thread while the loop already streams the (level, climbing)
        // take-off setpoints: a disarmed FC ignores them, and in lockstep the world only moves
        // on while frames are answered, so a blocking arm would stall its confirmation.
        log::info!("auto_arm: arming, then taking off to {:.1} m", cfg.link.takeoff_alt_m);
        self.core.begin_takeoff(self.timebase.now_s());
        Ok(())
    }

    /// Stage 5: one tick per new frame (at least every [`TICK_PERIOD_S`]) until an exit
    /// condition. Blocking link commands (arm, LAND) run on scoped helper threads so the loop
    /// keeps ticking.
    fn run(&mut self, opts: &FlyOptions) -> Result<ExitReason, PilotError> {
        let Flight { cfg, loaded, timebase, link, core, commanded_mode, ticker: t, .. } = self;
        let cfg: &PilotConfig = cfg;
        let link: &Link = link;
        t.deadline = Instant::now() + Duration::from_secs_f64(TICK_PERIOD_S);
        let io = Io {
            cfg,
            opts,
            link,
            timebase,
            latest: &loaded.latest,
            flog: &loaded.flog,
            commanded_mode: *commanded_mode,
            land_mode: cfg.land_mode(),
        };
        let policy = &mut loaded.policy;
        let feeds_velocity = loaded.feeds_velocity;
        let link_ref = link;
        let exit = std::thread::scope(|scope| -> Result<ExitReason, PilotError> {
            let mut arm_job = cfg.link.auto_arm.then(|| {
                let (ready_s, retry_s) = (cfg.link.ready_timeout_s, cfg.link.arm_retry_s);
                let stop_flag = Arc::clone(&opts.stop);
                let mode = *commanded_mode;
                scope.spawn(move || arm_with_retries(link_ref, mode, ready_s, retry_s, &stop_flag))
            });
            let mut land_job: Option<std::thread::ScopedJoinHandle<'_, Result<(), LinkError>>> = None;
            loop {
                let Some(got) = t.next_frame(&io) else {
                    continue;
                };
                let now_s = io.timebase.now_s();
                let link_mono = io.link.mono_s();
                let tel = io.link.telemetry();
                t.before_first_frame(&io, &tel);
                let (inference, infer_ms) = t.infer(&io, core, policy, feeds_velocity, got, &tel, link_mono);
                if let Some(inf) = inference.filter(|x| x.finite) {
                    io.link.post_attention(AttentionSample { time_boot_ms: t.last_stamp_ms, gaze: inf.gaze, action: inf.action });
                }
                let map0 = Instant::now();
                let inputs = TickInputs {
                    now_s,
                    frame_age_s: t.have_frame.then(|| io.timebase.frame_age_s(t.cur_capture_s, t.cur_rx_mono_s)),
                    inference,
                    fc_link_age_s: io.timebase.link_age_s(&tel, link_mono),
                    fc_mode: tel.fc_heartbeat_mono_s.map(|_| tel.custom_mode),
                    armed: tel.armed,
                    yaw_rad: tel.attitude.map(|a| f64::from(a.yaw_rad)),
                    altitude: io.timebase.altitude(&tel, link_mono, cfg.safety.height_source, cfg.safety.alt_stale_s),
                    mission_done: opts.mission_done.load(Ordering::Relaxed),
                    stamp_ms: t.last_stamp_ms,
                };
                let out = core.tick(&inputs);
                let map_ms = map0.elapsed().as_secs_f64() * 1e3;
                // Carry it out: setpoint first (so LAND goes out with a level setpoint streaming).
                let (posted, total_ms) = t.post_setpoint(&io, &out, got, map_ms);
                t.announce(&io, &out);
                let link_gone = opts.fc_gone.load(Ordering::SeqCst)
                    || tel.fc_frame_age_s(io.link.mono_s()) > cfg.failsafe.fc_heartbeat_timeout_s;
                if out.land && link_gone {
                    // A LAND command cannot get through a dead link; it goes out once heartbeats
                    // return (LAND stays pending, level setpoints keep streaming).
                    if let Some(s) = t.warn_post.ready() {
                        log::warn!("LAND pending: no FC heartbeat, cannot command it yet ({s} more not shown)");
                    }
                } else if out.land && land_job.is_none() {
                    t.land_attempts += 1;
                    log::warn!("commanding LAND (attempt {})", t.land_attempts);
                    // Marks the attempt; the result comes from the helper thread.
                    core.land_result(now_s, false);
                    // The pilot's own mode change is no takeover.
                    io.link.disarm_takeover_latch();
                    let land_mode = io.land_mode;
                    land_job = Some(scope.spawn(move || link_ref.set_mode(land_mode)));
                }
                if land_job.as_ref().is_some_and(|j| j.is_finished()) {
                    let ok = land_confirmed(land_job.take().map(|j| j.join()));
                    t.land_confirmed |= ok;
                    core.land_result(io.timebase.now_s(), ok);
                }
                if arm_job.as_ref().is_some_and(|j| j.is_finished()) {
                    t.arm_finished(&io, core, arm_job.take().map(|j| j.join()))?;
                }
                if out.stop_setpoints && !io.link.setpoints_stopped() {
                    io.link.stop_setpoints();
                }
                let latency = StageLatencies { decode_ms: None, resize_ms: None, infer_ms, map_ms: Some(map_ms), total_ms };
                t.log_tick(&io, now_s, &inputs, &out, posted, latency);
                if let Some(exit) = t.exit_condition(&io, core, &tel, link_gone, inputs.mission_done, land_job.is_none()) {
                    return Ok(exit);
                }
            }
        })?;
        Ok(exit)
    }

    /// Stage 6: stops the camera, flushes the flight log, closes the link and summarizes.
    fn finish(self, exit: ExitReason) -> FlightSummary {
        let Flight { cfg, loaded, timebase, link, vertical, guid_options, core, ticker: mut stats, .. } = self;
        let end_s = timebase.now_s();
        let camera = loaded.latest.stats();
        loaded.capture.stop();
        let link_stats = link.stats();
        if let Err(e) = lock_log(&loaded.flog).flush() {
            log::warn!("flight log flush: {e}");
        }
        // Every failed write of the flight: ticks, link frames, flushes.
        stats.log_errors = lock_log(&loaded.flog).write_errors();
        link.close();
        FlightSummary {
            exit,
            final_state: core.state(),
            ticks: stats.ticks,
            frames: stats.frames,
            duplicate_frames: stats.duplicate_frames,
            out_of_order_frames: stats.out_of_order_frames,
            camera_clock_resets: stats.camera_clock_resets,
            camera_rate_warnings: stats.rate.warnings,
            telemetry_sync_timeouts: stats.sync_timeouts,
            inferences: stats.inferences,
            inference_errors: stats.inference_errors,
            setpoints_posted: stats.setpoints_posted,
            post_errors: stats.post_errors,
            statustext_errors: stats.statustext_errors,
            land_attempts: stats.land_attempts,
            land_confirmed: stats.land_confirmed,
            log_errors: stats.log_errors,
            transitions: stats.transitions,
            transitions_dropped: stats.transitions_dropped,
            engaged_at_s: core.engaged_at_s(),
            end_s,
            vertical,
            guid_options,
            hover_thrust: cfg.mapping.hover_thrust,
            height_source: cfg.safety.height_source,
            model: loaded.policy.path().to_path_buf(),
            model_sha256: loaded.policy.sha256().to_string(),
            tlog_path: loaded.tlog_path,
            ticks_path: loaded.ticks_path,
            latency: StageSummary {
                infer: stats.h_infer.stats(),
                map: stats.h_map.stats(),
                total: stats.h_total.stats(),
                tick: stats.h_tick.stats(),
            },
            camera,
            link: link_stats,
        }
    }
}

/// What stage 5 reads and commands through, borrowed from the [`Flight`] for the loop.
struct Io<'a> {
    cfg: &'a PilotConfig,
    opts: &'a FlyOptions,
    link: &'a Link,
    timebase: &'a Timebase,
    latest: &'a LatestFrame,
    flog: &'a Mutex<FlightLog>,
    commanded_mode: u32,
    land_mode: u32,
}

/// The loop's state from tick to tick (the newest frame, counters, latency histograms, warning
/// throttles), allocated once before the first tick.
struct Ticker {
    frame: Frame,
    have_frame: bool,
    cur_seq: u64,
    cur_capture_s: f64,
    cur_rx_mono_s: f64,
    /// Stamp of the setpoints: the newest frame's capture time (ms).
    last_stamp_ms: u32,
    deadline: Instant,
    /// When this tick's work began (after the wait for a frame).
    work0: Instant,
    override_seen: bool,
    /// Lockstep telemetry waits that timed out (in all, and in a row).
    sync_timeouts: u64,
    sync_misses: u32,
    warn_infer: Throttle,
    /// The flight log's failures were reported (once per flight).
    log_failure_reported: bool,
    last_log_error: Option<String>,
    warn_post: Throttle,
    ticks: u64,
    frames: u64,
    duplicate_frames: u64,
    out_of_order_frames: u64,
    camera_clock_resets: u64,
    warn_order: Throttle,
    rate: RateMonitor,
    inferences: u64,
    inference_errors: u64,
    setpoints_posted: u64,
    post_errors: u64,
    statustext_errors: u64,
    log_errors: u64,
    land_attempts: u32,
    land_confirmed: bool,
    transitions: Vec<Transition>,
    transitions_dropped: u64,
    h_infer: LatencyHistogram,
    h_map: LatencyHistogram,
    h_total: LatencyHistogram,
    h_tick: LatencyHistogram,
}

impl Ticker {
    fn new(in_w: u32, in_h: u32, stale_frame_s: f64) -> Ticker {
        Ticker {
            frame: Frame::new(in_w, in_h),
            have_frame: false,
            cur_seq: 0,
            cur_capture_s: f64::NAN,
            cur_rx_mono_s: f64::NAN,
            last_stamp_ms: 0,
            deadline: Instant::now(),
            work0: Instant::now(),
            override_seen: false,
            sync_timeouts: 0,
            sync_misses: 0,
            warn_infer: Throttle::new(),
            log_failure_reported: false,
            last_log_error: None,
            warn_post: Throttle::new(),
            ticks: 0,
            frames: 0,
            duplicate_frames: 0,
            out_of_order_frames: 0,
            camera_clock_resets: 0,
            warn_order: Throttle::new(),
            rate: RateMonitor::new(1.0 / stale_frame_s),
            inferences: 0,
            inference_errors: 0,
            setpoints_posted: 0,
            post_errors: 0,
            statustext_errors: 0,
            log_errors: 0,
            land_attempts: 0,
            land_confirmed: false,
            transitions: Vec::with_capacity(MAX_TRANSITIONS),
            transitions_dropped: 0,
            h_infer: LatencyHistogram::new(),
            h_map: LatencyHistogram::new(),
            h_total: LatencyHistogram::new(),
            h_tick: LatencyHistogram::new(),
        }
    }

    /// Waits for the newest frame, at most until this tick's deadline. `Some(got)`: run a tick
    /// (`got`: with a new frame); `None`: lockstep, the next frame is on its way (module docs,
    /// "Time"), and a tick now would send a setpoint whose sim time depends on the host's speed.
    fn next_frame(&mut self, io: &Io<'_>) -> Option<bool> {
        let now = Instant::now();
        let mut got = io.latest.wait_newer(&mut self.frame, self.deadline.saturating_duration_since(now));
        if !got {
            // An ended source returns at once: keep the tick rate, do not spin.
            let left = self.deadline.saturating_duration_since(Instant::now());
            if !left.is_zero() {
                std::thread::sleep(left);
            }
        }
        self.work0 = Instant::now();
        self.deadline = self.work0 + Duration::from_secs_f64(TICK_PERIOD_S);
        if got && self.have_frame {
            // Judged against the last flown frame (frame_gate's module docs).
            let stale_s = io.cfg.failsafe.stale_frame_s;
            let age_s = io.timebase.frame_age_s(self.cur_capture_s, self.cur_rx_mono_s);
            match frame_gate::judge(self.cur_seq, self.cur_capture_s, self.frame.seq, self.frame.capture_time_s, age_s, stale_s) {
                Verdict::New => {}
                // The same image again (e.g. a camera server resending its last frame to a
                // reconnecting client): not new, and it must not make a frozen camera look fresh.
                Verdict::Duplicate => {
                    got = false;
                    self.duplicate_frames += 1;
                }
                Verdict::OutOfOrder { back_s } => {
                    got = false;
                    self.out_of_order_frames += 1;
                    if let Some(more) = self.warn_order.ready() {
                        log::warn!(
                            "camera: frame {} stamped {back_s:.3} s before the last flown one: not flown ({more} more not shown)",
                            self.frame.seq
                        );
                    }
                }
                Verdict::ClockReset { back_s } => {
                    self.camera_clock_resets += 1;
                    self.rate.restart();
                    log::warn!(
                        "camera: its clock ran back {back_s:.3} s, after {age_s:.2} s without a newer frame: following its new time"
                    );
                    if io.link.send_statustext(Severity::Warning, "GRIL: camera clock ran back").is_err() {
                        self.statustext_errors += 1;
                    }
                }
            }
        }
        if !got
            && io.timebase.lockstep
            && self.have_frame
            && lockstep_idle_tick_skipped(io.timebase.now_s() - self.cur_capture_s, mono_now_s() - self.cur_rx_mono_s)
            && !stopped(io.opts)
            && !io.opts.mission_done.load(Ordering::Relaxed)
        {
            return None;
        }
        self.ticks += 1;
        if got {
            self.frames += 1;
            if let Some(rate_hz) = self.rate.on_frame(io.timebase.now_s()) {
                log::warn!(
                    "camera: {rate_hz:.1} frames/s, below {:.1} (1 / failsafe.stale_frame_s): every frame goes stale before the next, so the failsafe holds",
                    self.rate.min_rate_hz()
                );
                if io.link.send_statustext(Severity::Warning, "GRIL: camera frame rate too low").is_err() {
                    self.statustext_errors += 1;
                }
            }
            self.have_frame = true;
            self.cur_seq = self.frame.seq;
            self.cur_capture_s = self.frame.capture_time_s;
            self.cur_rx_mono_s = self.frame.received_mono_s;
            if let ClockChoice::Lockstep(sim) = &io.opts.clock {
                sim.advance_to_s(self.frame.capture_time_s);
            }
            self.last_stamp_ms = stamp_ms(self.frame.capture_time_s);
            if io.timebase.lockstep {
                self.sync_telemetry(io);
            }
        }
        Some(got)
    }

    /// Lockstep: waits until the link has read everything the simulator sent up to this frame's
    /// capture time (see [`LOCKSTEP_SYNC_WAIT_S`]).
    fn sync_telemetry(&mut self, io: &Io<'_>) {
        if self.sync_misses >= LOCKSTEP_SYNC_MAX_MISSES {
            return;
        }
        if io.link.wait_frame_marker(self.last_stamp_ms, Duration::from_secs_f64(LOCKSTEP_SYNC_WAIT_S)) {
            self.sync_misses = 0;
            return;
        }
        self.sync_timeouts += 1;
        self.sync_misses += 1;
        if self.sync_misses >= LOCKSTEP_SYNC_MAX_MISSES {
            log::warn!(
                "lockstep: no telemetry stamped at the frame's capture time for {LOCKSTEP_SYNC_MAX_MISSES} frames in a row: the simulator sends no frame marker; telemetry sync off"
            );
        }
    }

    /// Before any frame the setpoints' stamp is 0 in lockstep (a telemetry stamp could answer
    /// frames this pilot never saw), otherwise the FC's own latest time.
    fn before_first_frame(&mut self, io: &Io<'_>, tel: &Telemetry) {
        if !self.have_frame {
            self.last_stamp_ms = if io.timebase.lockstep { 0 } else { tel.last_time_boot_ms.unwrap_or(0) };
        }
    }

    /// Inference on a new frame while the pilot may command; returns it and its time (ms).
    #[allow(clippy::too_many_arguments)]
    fn infer(
        &mut self,
        io: &Io<'_>,
        core: &TickCore,
        policy: &mut Policy,
        feeds_velocity: bool,
        got: bool,
        tel: &Telemetry,
        link_mono_s: f64,
    ) -> (Option<TickInference>, Option<f64>) {
        let state = core.state();
        if !got || state.is_terminal() || matches!(state, State::Land { .. }) {
            return (None, None);
        }
        if core.engaged_at_s().is_none() {
            // Until the policy engages nothing it outputs is flown: its context memory stays
            // cleared, so the first flown action starts from memory 0, as the training episodes
            // do at take-off.
            policy.reset_context();
        }
        if feeds_velocity {
            policy.set_velocity(io.timebase.velocity(tel, link_mono_s, io.cfg.safety.alt_stale_s));
        }
        let t = Instant::now();
        let r = policy.infer(&self.frame.rgb);
        let dur_s = t.elapsed().as_secs_f64();
        self.inferences += 1;
        self.h_infer.record_ms(dur_s * 1e3);
        let checked = if io.timebase.lockstep { None } else { Some(dur_s) };
        let inference = match r {
            Ok(inf) => TickInference::from_inference(&inf, checked),
            Err(e) => {
                self.inference_errors += 1;
                if let Some(s) = self.warn_infer.ready() {
                    log::warn!("inference failed ({} so far, {s} not shown): {e}", self.inference_errors);
                }
                TickInference::failed(checked)
            }
        };
        (Some(inference), Some(dur_s * 1e3))
    }

    /// Posts the tick's setpoint; returns what was posted and the frame-to-setpoint time (ms).
    fn post_setpoint(
        &mut self,
        io: &Io<'_>,
        out: &TickOutput,
        got: bool,
        map_ms: f64,
    ) -> (Option<LoggedSetpoint>, Option<f64>) {
        let mut posted = None;
        if let Some((sp, logged)) = out.setpoint {
            match io.link.post_setpoint(LinkSetpoint {
                q: sp.q,
                body_yaw_rate_rads: sp.body_yaw_rate_rads,
                thrust: sp.thrust,
                type_mask: sp.type_mask,
                time_boot_ms: sp.time_boot_ms,
            }) {
                Ok(()) => {
                    self.setpoints_posted += 1;
                    posted = Some(logged);
                }
                Err(e) => {
                    self.post_errors += 1;
                    if let Some(s) = self.warn_post.ready() {
                        log::warn!("setpoint not posted ({s} more not shown): {e}");
                    }
                }
            }
        }
        let total_ms = (got && posted.is_some()).then(|| (mono_now_s() - self.frame.received_mono_s).max(0.0) * 1e3);
        if posted.is_some() {
            self.h_map.record_ms(map_ms);
        }
        if let Some(t) = total_ms {
            self.h_total.record_ms(t);
        }
        (posted, total_ms)
    }

    /// Says the tick's failsafe transition and core event (log, STATUSTEXT; transitions kept for
    /// the summary up to [`MAX_TRANSITIONS`]).
    fn announce(&mut self, io: &Io<'_>, out: &TickOutput) {
        if let Some(t) = &out.decision.transition {
            log::warn!("failsafe {} -> {} ({}): {}", t.from.name(), t.to.name(), t.reason.as_str(), t.text.as_str());
            if io.link.send_statustext(severity_of(t.mav_severity()), t.text.as_str()).is_err() {
                self.statustext_errors += 1;
            }
            if self.transitions.len() < MAX_TRANSITIONS {
                self.transitions.push(t.clone());
            } else {
                self.transitions_dropped += 1;
            }
        }
        if let Some(ev) = out.event {
            let text = match ev {
                CoreEvent::TakeoffComplete { height_m } => {
                    log::info!("take-off complete at {height_m:.2} m: policy engaged");
                    "GRIL: take-off complete"
                }
                CoreEvent::TakeoffTimeout { height_m } => {
                    log::warn!(
                        "take-off did not reach {:.1} m within {:.0} s (height {height_m:.2} m): LAND",
                        io.cfg.link.takeoff_alt_m,
                        takeoff_timeout_s(io.cfg.link.takeoff_alt_m)
                    );
                    "GRIL: take-off timeout, LAND"
                }
                CoreEvent::OperatorEngaged => {
                    io.link.arm_takeover_latch(io.commanded_mode);
                    log::info!("operator selected {} and armed: policy engaged", io.cfg.link.mode);
                    "GRIL: operator engaged the pilot"
                }
            };
            let sev = if matches!(ev, CoreEvent::TakeoffTimeout { .. }) { Severity::Warning } else { Severity::Info };
            if io.link.send_statustext(sev, text).is_err() {
                self.statustext_errors += 1;
            }
        }
    }

    /// The arming helper has returned: armed (climb on) or a start-up error (setpoints stopped,
    /// disarmed if the FC says armed).
    fn arm_finished(
        &mut self,
        io: &Io<'_>,
        core: &mut TickCore,
        result: Option<std::thread::Result<Result<(), LinkError>>>,
    ) -> Result<(), PilotError> {
        match result {
            Some(Ok(Ok(()))) => {
                core.armed_at(io.timebase.now_s());
                io.link.arm_takeover_latch(io.commanded_mode);
                log::info!("auto_arm: armed; climbing");
                if io.link.send_statustext(Severity::Info, "GRIL: armed, taking off").is_err() {
                    self.statustext_errors += 1;
                }
                Ok(())
            }
            other => {
                io.link.stop_setpoints();
                if io.link.telemetry().armed {
                    let _ = io.link.disarm();
                }
                Err(match other {
                    Some(Ok(Err(e))) => link_err("arm")(e),
                    _ => PilotError::Startup("the arming thread failed".into()),
                })
            }
        }
    }

    /// The flight log's record of this tick, and the tick's work time.
    fn log_tick(
        &mut self,
        io: &Io<'_>,
        now_s: f64,
        inputs: &TickInputs,
        out: &TickOutput,
        posted: Option<LoggedSetpoint>,
        latency: StageLatencies,
    ) {
        let record = TickRecord {
            t_s: now_s,
            frame_seq: self.have_frame.then_some(self.cur_seq),
            frame_capture_s: self.have_frame.then_some(self.cur_capture_s),
            frame_age_s: inputs.frame_age_s,
            action: inputs.inference.map(|x| x.action),
            gaze: inputs.inference.and_then(|x| x.gaze),
            setpoint: posted,
            gate: out.gate,
            state: out.decision.state,
            command: out.effective,
            latency,
        };
        let mut log = lock_log(io.flog);
        let res = log.log_tick(&record);
        let write_errors = log.write_errors();
        drop(log);
        if let Err(e) = res {
            self.log_errors += 1;
            if self.last_log_error.is_none() {
                self.last_log_error = Some(e.to_string()); // the first one only: no allocation per tick
            }
        }
        // A full disk (or any failing write, the link's frames included) is said once, to the
        // log and to the ground station; the flight goes on, the summary counts the failures.
        if write_errors > 0 && !self.log_failure_reported {
            self.log_failure_reported = true;
            let why = self.last_log_error.as_deref().unwrap_or("a link frame could not be written");
            log::error!("flight log: writing failed ({why}); flying on, what cannot be written is lost");
            if io.link.send_statustext(Severity::Warning, "GRIL: flight log write failed, flying on").is_err() {
                self.statustext_errors += 1;
            }
        }
        self.h_tick.record_ms(self.work0.elapsed().as_secs_f64() * 1e3);
    }

    /// Whether the flight ends after this tick (module docs, "Exit"). A stop request while
    /// commanding commands LAND first, unless a LAND command is in flight (`land_idle` false).
    fn exit_condition(
        &mut self,
        io: &Io<'_>,
        core: &TickCore,
        tel: &Telemetry,
        link_gone: bool,
        mission_done: bool,
        land_idle: bool,
    ) -> Option<ExitReason> {
        let state = core.state();
        if state == State::Done {
            return Some(ExitReason::Done);
        }
        if let State::PilotOverride { .. } = state {
            if !self.override_seen {
                self.override_seen = true;
                log::warn!("pilot override: no further commands; logging until disarmed");
            }
            if !tel.armed && !link_gone {
                return Some(ExitReason::OverrideDisarmed);
            }
        }
        if mission_done && link_gone {
            return Some(ExitReason::LinkGoneAfterMission);
        }
        if !stopped(io.opts) {
            return None;
        }
        if core.commanding() && tel.armed {
            log::warn!("stop requested while commanding: LAND, then stop");
            let _ = io.link.send_statustext(Severity::Warning, "GRIL: stop requested, LAND");
            if land_idle {
                self.land_attempts += 1;
                io.link.disarm_takeover_latch();
                match io.link.set_mode(io.land_mode) {
                    Ok(()) => self.land_confirmed = true,
                    Err(e) => log::error!("LAND on stop not confirmed: {e}"),
                }
            }
        }
        if !io.link.setpoints_stopped() {
            io.link.stop_setpoints();
        }
        Some(ExitReason::StopRequested)
    }
}

/// Whether the LAND helper's command was confirmed by the FC (a refusal or a failed thread is
/// logged; the core retries after [`LAND_RETRY_S`]).
fn land_confirmed(result: Option<std::thread::Result<Result<(), LinkError>>>) -> bool {
    match result {
        Some(Ok(Ok(()))) => {
            log::info!("LAND confirmed by the FC");
            true
        }
        Some(Ok(Err(e))) => {
            log::warn!("LAND not confirmed: {e}; holding level, retrying in {LAND_RETRY_S} s");
            false
        }
        _ => {
            log::error!("LAND command thread failed; retrying in {LAND_RETRY_S} s");
            false
        }
    }
}
