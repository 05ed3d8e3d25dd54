//! gril-sim as ArduPilot's JSON physics backend: real ArduCopter SITL (`arducopter --model
//! JSON:127.0.0.1`) flies our quadrotor in our world.
//!
//! Per servo frame from SITL ([`protocol::ServoPacket`], UDP): the four motor outputs become
//! normalized thrusts through ArduCopter's own output curve ([`protocol::MotorCurve`]), the
//! episode takes one 400 Hz physics step with them (our airframe, wind, terrain; collisions
//! and the truck end the episode as in every other flight), and the reply is the vehicle state
//! SITL synthesises its IMU, GPS, barometer and compass from ([`protocol::FdmState`]). The camera
//! is rendered from that state at `camera_hz` of physics time and served as MJPEG, exactly as
//! `gril-sim serve` does. The pilot talks MAVLink to ArduCopter, not to us.
//!
//! Time: SITL's clock is the physics timestamp we send, paced by its own `--speedup`. While
//! the motors are disarmed that may run fast (the EKF's 24-42 s of readiness pass in a few
//! seconds); with [`JsonBackendOptions::realtime_when_armed`] the backend holds each reply
//! until the wall clock catches up from the moment of arming, so the pilot, which runs on the
//! wall clock, flies in real time.
//!
//! The episode (its time limit, the moving truck, the trajectory) starts when the motors arm;
//! before that the vehicle sits on its start pad while SITL boots.
//!
//! After the outcome the world does not end SITL's time: a crashed vehicle's motors are dead
//! (it falls and comes to rest on the ground); after `reached` or `timeout` the physics goes on
//! without outcome rules, so ArduCopter can still land when the pilot commands it. The camera
//! goes on serving frames either way.

pub mod expert;
pub mod process;
pub mod protocol;

use std::net::{SocketAddr, UdpSocket};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use nalgebra::Vector3;

use crate::camera_server::{CameraServer, EncodedFrame, JpegEncoder};
use crate::episode::{Episode, EpisodeConfig};
use crate::render::{CameraConfig, Renderer};
use crate::server::{EpisodeReport, ServeError, ServeStats, ServedEpisode, StartRef, Wind};
use crate::vehicle::PHYSICS_HZ;
use crate::world::{HitKind, Outcome, StartPoint, Task, World};
use protocol::{specific_force_body, FdmState, MotorCurve, ServoPacket};

/// Options of one episode flown by ArduCopter SITL through the JSON backend.
#[derive(Debug, Clone)]
pub struct JsonBackendOptions {
    /// Stationary or moving truck.
    pub task: Task,
    /// Start point.
    pub start: StartRef,
    /// Initial heading override, radians (default: the start's seeded heading).
    pub heading_rad: Option<f64>,
    /// UDP address SITL sends servo packets to (ArduPilot: 9002 + 10 × instance).
    pub fdm_addr: String,
    /// MJPEG HTTP address. Port 0 picks a free port.
    pub camera_addr: String,
    /// Camera frame rate, Hz of physics time (default 15).
    pub camera_hz: f64,
    /// Camera geometry.
    pub camera: CameraConfig,
    /// JPEG quality of served frames, 1-100.
    pub jpeg_quality: u8,
    /// Episode rules (default: a touchdown below 1 m/s is a landing, as ArduCopter's LAND is
    /// not visible here).
    pub episode: EpisodeConfig,
    /// Steady wind, if any.
    pub wind: Option<Wind>,
    /// Hold replies to real time from the moment the motors arm (default true).
    pub realtime_when_armed: bool,
    /// ArduCopter's motor output stage (its MOT_* parameters).
    pub curve: MotorCurve,
    /// Model a downward rangefinder as `rng_1` (m; up to this range, default 20 m; 0: off).
    pub rangefinder_max_m: f64,
    /// Stop this long (wall seconds) after the outcome; `None`: run until stopped.
    pub linger_s: Option<f64>,
    /// Stop when the motors, once armed, have been disarmed for a second of physics time (the
    /// flight is over: landed, or disarmed in the air). Default false.
    pub stop_on_disarm: bool,
    /// Give up when no servo packet has come within this many wall seconds.
    pub sitl_wait_s: f64,
    /// Set at the outcome (the pilot's `mission_done`: it lands).
    pub outcome_flag: Option<Arc<AtomicBool>>,
    /// Fault injection: the vehicle collides (with nothing; outcome `collision:tree`) this many
    /// physics seconds after arming, if the episode has not ended before. The wreck's motors die
    /// as after any collision. `None` (default): off.
    pub crash_after_s: Option<f64>,
}

impl Default for JsonBackendOptions {
    fn default() -> Self {
        JsonBackendOptions {
            task: Task::Stationary,
            start: StartRef::Eval(0),
            heading_rad: None,
            fdm_addr: "127.0.0.1:9002".into(),
            camera_addr: "127.0.0.1:5600".into(),
            camera_hz: 15.0,
            camera: CameraConfig::default(),
            jpeg_quality: 90,
            episode: EpisodeConfig { touchdown_ok_mps: 1.0, ..EpisodeConfig::default() },
            wind: None,
            realtime_when_armed: true,
            curve: MotorCurve::default(),
            rangefinder_max_m: 20.0,
            linger_s: None,
            stop_on_disarm: false,
            sitl_wait_s: 180.0,
            outcome_flag: None,
            crash_after_s: None,
        }
    }
}

/// Roll of a wreck at rest on the ground: on its side (80 deg; a frame lies on two arms).
pub const WRECK_REST_ROLL_RAD: f64 = 80.0 * std::f64::consts::PI / 180.0;

/// Counters of the exchange with SITL.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ExchangeStats {
    /// Servo frames stepped.
    pub frames: u64,
    /// Resent frames (same count: answered, not stepped).
    pub resent: u64,
    /// Frames missing in the count (lost datagrams; stepped over by the next one).
    pub lost: u64,
    /// Datagrams that were not servo packets (logged, ignored).
    pub bad_packets: u64,
    /// SITL restarts seen (the count went back).
    pub restarts: u64,
}

/// What one JSON-backend episode gave.
#[derive(Debug, Clone)]
pub struct JsonEpisode {
    /// Outcome, trajectory and counters, as a served episode's.
    pub served: ServedEpisode,
    /// The exchange with SITL.
    pub exchange: ExchangeStats,
    /// SITL's physics time when the motors first armed, s (the episode's time 0).
    pub armed_at_s: Option<f64>,
    /// SITL's physics time when they were disarmed again, s.
    pub disarmed_at_s: Option<f64>,
}

/// A bound JSON backend: the UDP and camera sockets exist, SITL and the pilot can start.
pub struct JsonBackend {
    opts: JsonBackendOptions,
    world: Arc<World>,
    renderer: Renderer,
    sock: UdpSocket,
    camera: CameraServer,
    start: StartPoint,
}

impl JsonBackend {
    /// Binds the servo socket at `opts.fdm_addr` and the camera.
    pub fn bind(world: Arc<World>, opts: JsonBackendOptions) -> Result<JsonBackend, ServeError> {
        let sock = UdpSocket::bind(&opts.fdm_addr).map_err(|source| ServeError::Bind {
            what: "JSON backend",
            addr: opts.fdm_addr.clone(),
            source,
        })?;
        Self::with_socket(world, opts, sock)
    }

    /// As [`JsonBackend::bind`], on a socket already bound (e.g. by
    /// [`process::InstancePorts::claim`]).
    pub fn with_socket(world: Arc<World>, opts: JsonBackendOptions, sock: UdpSocket) -> Result<JsonBackend, ServeError> {
        let start = opts.start.resolve(&world)?;
        let camera = CameraServer::bind(&opts.camera_addr).map_err(|source| ServeError::Bind {
            what: "camera",
            addr: opts.camera_addr.clone(),
            source,
        })?;
        let renderer = Renderer::new(world.clone(), opts.camera.clone());
        Ok(JsonBackend { opts, world, renderer, sock, camera, start })
    }

    /// Where SITL sends servo packets.
    pub fn fdm_addr(&self) -> SocketAddr {
        self.sock.local_addr().expect("bound socket has an address")
    }

    /// The camera server address (`http://ADDR/stream`).
    pub fn camera_addr(&self) -> SocketAddr {
        self.camera.local_addr()
    }

    /// Serves SITL frame by frame until `stop` (or `linger_s` after the outcome, or no SITL
    /// within `sitl_wait_s`).
    pub fn run(self, stop: &AtomicBool) -> JsonEpisode {
        self.run_with_expert(stop, None)
    }

    /// As [`JsonBackend::run`], with the built-in expert as ArduCopter's companion computer
    /// (already connected to SERIAL0): it sets GUIDED_NOGPS and arms, flies from the true state
    /// at every camera frame from arming, and commands LAND at the outcome.
    pub fn run_with_expert(self, stop: &AtomicBool, expert: Option<expert::SitlExpert>) -> JsonEpisode {
        let mut run = BackendRun::new(self);
        run.expert = expert;
        run.serve(stop);
        run.finish()
    }
}

/// One JSON-backend episode in progress.
struct BackendRun {
    b: JsonBackend,
    ep: Episode,
    origin_ned: Vector3<f64>,
    rgb: Vec<u8>,
    encoder: JpegEncoder,
    json: String,
    stats: ServeStats,
    exchange: ExchangeStats,
    wall0: Instant,
    next_frame_s: f64,
    frame_period_s: f64,
    seq: u64,
    last_count: Option<u32>,
    /// Physics time, s (goes on after the outcome, unlike the episode's).
    t_s: f64,
    armed_at: Option<(f64, Instant)>,
    disarmed_at_s: Option<f64>,
    ended_at: Option<Instant>,
    motors: [f64; 4],
    expert: Option<expert::SitlExpert>,
}

impl BackendRun {
    fn new(b: JsonBackend) -> BackendRun {
        let o = &b.opts;
        let heading = o.heading_rad.unwrap_or(b.start.heading_rad);
        let mut ep = Episode::new(b.world.clone(), o.task, &b.start, heading, o.episode.clone());
        if let Some(w) = &o.wind {
            w.apply(&mut ep);
        }
        let origin_ned = ep.state().pos_ned;
        let (w, h) = (o.camera.width_px, o.camera.height_px);
        BackendRun {
            rgb: vec![0u8; (w * h * 3) as usize],
            encoder: JpegEncoder::new(o.jpeg_quality),
            json: String::with_capacity(512),
            stats: ServeStats::default(),
            exchange: ExchangeStats::default(),
            wall0: Instant::now(),
            next_frame_s: 0.0,
            frame_period_s: 1.0 / o.camera_hz.max(0.1),
            seq: 0,
            last_count: None,
            t_s: 0.0,
            armed_at: None,
            disarmed_at_s: None,
            ended_at: None,
            motors: [0.0; 4],
            expert: None,
            origin_ned,
            ep,
            b,
        }
    }

    fn serve(&mut self, stop: &AtomicBool) {
        let _ = self.b.sock.set_read_timeout(Some(Duration::from_millis(50)));
        let mut buf = [0u8; 512];
        let mut last_rx = Instant::now();
        self.serve_frame();
        while !stop.load(Ordering::Relaxed) {
            if let (Some(t), Some(l)) = (self.ended_at, self.b.opts.linger_s) {
                if t.elapsed().as_secs_f64() >= l {
                    break;
                }
            }
            let (n, from) = match self.b.sock.recv_from(&mut buf) {
                Ok(x) => x,
                Err(e) if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) => {
                    if self.last_count.is_none() && last_rx.elapsed().as_secs_f64() > self.b.opts.sitl_wait_s {
                        log::warn!("JSON backend: no servo packet from SITL within {} s", self.b.opts.sitl_wait_s);
                        break;
                    }
                    continue;
                }
                Err(e) => {
                    log::error!("JSON backend: receive failed: {e}");
                    break;
                }
            };
            last_rx = Instant::now();
            let pkt = match ServoPacket::parse(&buf[..n]) {
                Ok(p) => p,
                Err(e) => {
                    self.exchange.bad_packets += 1;
                    if self.exchange.bad_packets <= 3 {
                        log::warn!("JSON backend: datagram from {from} ignored: {e}");
                    }
                    continue;
                }
            };
            self.on_packet(&pkt);
            if let Some(e) = self.expert.as_mut() {
                e.preflight();
            }
            self.pace();
            self.reply(from);
            if self.b.opts.stop_on_disarm && self.disarmed_at_s.is_some_and(|t| self.t_s - t >= 1.0) {
                log::info!("JSON backend: motors disarmed at {:.2} s: flight over", self.disarmed_at_s.unwrap_or(0.0));
                break;
            }
        }
    }

    /// Steps the physics for a new frame (a resend is answered without a step).
    fn on_packet(&mut self, pkt: &ServoPacket) {
        match self.last_count {
            Some(c) if pkt.frame_count == c => {
                self.exchange.resent += 1;
                return;
            }
            Some(c) if pkt.frame_count < c => {
                self.exchange.restarts += 1;
                log::warn!("JSON backend: SITL restarted (frame {} after {c}); the episode goes on", pkt.frame_count);
            }
            Some(c) => self.exchange.lost += u64::from(pkt.frame_count - c - 1),
            None => log::info!("JSON backend: first servo frame, {} Hz, {} channels", pkt.frame_rate_hz, pkt.channels),
        }
        self.last_count = Some(pkt.frame_count);
        self.exchange.frames += 1;
        let curve = self.b.opts.curve;
        for i in 0..4 {
            self.motors[i] = curve.thrust_fraction(pkt.pwm_us[i]);
        }
        if self.armed_at.is_none() && curve.armed(pkt) {
            self.armed_at = Some((self.t_s, Instant::now()));
            // The episode starts now, one step per SITL frame, with a camera frame at its t = 0.
            self.next_frame_s = 0.0;
            let hz = f64::from(pkt.frame_rate_hz);
            if !self.ep.set_step_hz(hz) {
                log::warn!("JSON backend: SITL frame rate {hz} Hz unusable; stepping at {PHYSICS_HZ} Hz");
            }
            log::info!("JSON backend: motors armed at {:.2} s; episode steps at {hz} Hz", self.t_s);
        }
        if self.armed_at.is_some() {
            match (curve.armed(pkt), self.disarmed_at_s) {
                (false, None) => self.disarmed_at_s = Some(self.t_s),
                (true, Some(_)) => self.disarmed_at_s = None,
                _ => {}
            }
        }
        let rate = f64::from(pkt.frame_rate_hz);
        let dt = if (50.0..=20_000.0).contains(&rate) { 1.0 / rate } else { 1.0 / PHYSICS_HZ };
        self.physics_step(dt);
        // Camera frames at camera_hz of the time since arming (SITL's before arming; after the
        // outcome the episode's clock stops, the camera does not: the pilot still flies).
        let t_cam = self.armed_at.map_or(self.t_s, |(t_arm, _)| self.t_s - t_arm);
        if t_cam + 1e-9 >= self.next_frame_s {
            self.serve_frame();
        }
    }

    /// One step of `dt` (SITL's frame): each frame is one physics step, so SITL's IMU runs at
    /// its own rate (ArduCopter refuses to arm with a gyro slower than 1.8x its loop rate).
    fn physics_step(&mut self, dt: f64) {
        self.t_s += dt;
        let world = Arc::clone(&self.b.world);
        let m = self.motors;
        if self.armed_at.is_none() {
            // SITL booting (EKF readiness, pre-arm checks): the vehicle sits on the pad and the
            // episode's clock (time limit, moving truck) has not started.
            self.ep.flight_stack_mut().step_external(&m, &*world, self.t_s, dt);
            return;
        }
        match self.ep.outcome() {
            None => {
                self.ep.step_motors(&self.motors);
                if self.b.opts.crash_after_s.is_some_and(|c| self.ep.t_s() >= c) {
                    self.ep.end_with(Outcome::Collision(HitKind::Tree));
                }
                if self.ep.outcome().is_some() {
                    self.ended_at = Some(Instant::now());
                    if let Some(f) = &self.b.opts.outcome_flag {
                        f.store(true, Ordering::SeqCst);
                    }
                    if let Some(e) = self.expert.as_mut() {
                        e.land();
                    }
                    log::info!("JSON backend: outcome {:?} at {:.2} s", self.ep.outcome(), self.ep.t_s());
                }
            }
            Some(Outcome::Collision(_)) => {
                // A wreck: its motors are dead, it falls and comes to rest on its side on the
                // ground. (Resting level, it ignored every attitude command: ArduCopter's LAND
                // then never saw it landed nor crashed, and kept it armed for good. Tipped
                // over, ArduCopter's crash check disarms it.)
                let fc = self.ep.flight_stack_mut();
                fc.vehicle_mut().state.rest_roll_rad = WRECK_REST_ROLL_RAD;
                fc.step_external(&[0.0; 4], &*world, self.t_s, dt);
            }
            Some(_) => {
                // Reached or timed out: the vehicle flies on (the pilot lands it), no more rules.
                self.ep.flight_stack_mut().step_external(&m, &*world, self.t_s, dt);
            }
        }
    }

    /// Holds the reply until the wall clock has caught up with physics time since arming.
    fn pace(&mut self) {
        let (Some((t_arm, wall_arm)), true) = (self.armed_at, self.b.opts.realtime_when_armed) else {
            return;
        };
        let ahead = (self.t_s - t_arm) - wall_arm.elapsed().as_secs_f64();
        if ahead > 0.0005 {
            std::thread::sleep(Duration::from_secs_f64(ahead.min(0.1)));
        }
    }

    fn state(&self) -> FdmState {
        let q = self.ep.flight_stack().vehicle();
        let s = &q.state;
        let accel_ned = q.last_step().map_or(Vector3::zeros(), |info| info.accel_ned_mps2);
        let max = self.b.opts.rangefinder_max_m;
        let rangefinder_m = (max > 0.0).then(|| {
            let ground = self.b.world.ground_height_m(s.pos_ned.x, s.pos_ned.y);
            let cos_tilt = s.att.to_rotation_matrix()[(2, 2)];
            let agl = (-s.pos_ned.z - ground).max(0.0);
            if cos_tilt > 0.5 { (agl / cos_tilt).min(max) } else { max }
        });
        FdmState {
            timestamp_s: self.t_s,
            gyro_rads: s.rates_body_rads,
            accel_body_mps2: specific_force_body(&s.att, &accel_ned),
            position_ned_m: s.pos_ned - self.origin_ned,
            velocity_ned_mps: s.vel_ned,
            attitude: s.att,
            rangefinder_m,
        }
    }

    fn reply(&mut self, to: SocketAddr) {
        let st = self.state();
        st.write_json(&mut self.json);
        if let Err(e) = self.b.sock.send_to(self.json.as_bytes(), to) {
            log::warn!("JSON backend: reply to {to} failed: {e}");
        }
    }

    fn serve_frame(&mut self) {
        let o = &self.b.opts;
        let (w, h) = (o.camera.width_px, o.camera.height_px);
        let st = self.ep.state();
        // The world's clock (the moving truck) is the episode's; the stamp is SITL's.
        self.b.renderer.render(&st.pos_ned, &st.att, o.task, self.ep.t_s(), &mut self.rgb);
        let mut jpeg = Vec::with_capacity(24 * 1024);
        if let Err(e) = self.encoder.encode(&self.rgb, w, h, &mut jpeg) {
            log::error!("JPEG encode failed: {e}");
        } else {
            let t_ms = crate::fc::FlightStack::time_boot_ms(self.t_s);
            self.b.camera.publish(EncodedFrame { seq: self.seq, t_s: t_ms as f64 / 1000.0, jpeg });
            self.seq += 1;
            self.stats.frames += 1;
        }
        if let (Some(e), Some(_)) = (self.expert.as_mut(), self.armed_at) {
            e.on_frame(&self.b.world, &self.b.renderer, o.task, self.ep.t_s(), self.ep.state());
        }
        self.next_frame_s += self.frame_period_s;
    }

    fn finish(mut self) -> JsonEpisode {
        self.stats.wall_s = self.wall0.elapsed().as_secs_f64();
        self.stats.sim_s = self.ep.t_s();
        let armed_at_s = self.armed_at.map(|(t, _)| t);
        // The episode's clock starts at arming: its flight time is all of it.
        let report = EpisodeReport::from_episode(&self.ep, self.b.opts.start, armed_at_s.map(|_| 0.0));
        JsonEpisode {
            served: ServedEpisode { report, stats: self.stats, snapshots: Vec::new(), shadow: None },
            exchange: self.exchange,
            armed_at_s,
            disarmed_at_s: self.disarmed_at_s,
        }
    }
}

#[cfg(test)]
mod tests;
