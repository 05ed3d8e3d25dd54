//! Episodes flown by real ArduCopter SITL (ArduPilot's own `arducopter`) through gril-sim's
//! JSON physics backend ([`gril_sim::ardupilot`]): the pilot talks MAVLink to ArduCopter's
//! SERIAL0 exactly as to a flight controller, ArduCopter flies our quadrotor in our world, and
//! the camera comes from the backend. Real time only (ArduCopter has no lockstep with the
//! pilot); SITL boots at `speedup` and the backend holds it to real time from arming.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

use gril_sim::ardupilot::process::{self, ArduCopterSitl, InstancePorts, SitlProcessOptions};
use gril_sim::ardupilot::{JsonBackend, JsonBackendOptions, JsonEpisode};
use gril_sim::vehicle::AirframeParams;
use gril_sim::world::World;

use super::EvalError;
use crate::config::{CameraSource, PilotConfig};
use crate::pilot::{self, ClockChoice, FlightSummary, FlyOptions, PilotError};

/// Real ArduCopter SITL as the flight stack.
#[derive(Debug, Clone)]
pub struct ArduPilotStack {
    /// Folder with `arducopter` and `copter.parm` ([`process::locate`]).
    pub sitl_dir: PathBuf,
    /// SITL's `--speedup` while it boots (its EKF needs 24-42 s of its time before it flies;
    /// from arming the backend holds it to real time). Default 5.
    pub boot_speedup: f64,
    /// Parameters on top of copter.parm and the backend's (e.g. GUID_OPTIONS=8).
    pub params: Vec<(String, f64)>,
    /// Keep each flight's SITL folder (eeprom, dataflash logs, arducopter.log) under here.
    pub keep_dir: Option<PathBuf>,
}

impl ArduPilotStack {
    /// The stack found by [`process::locate`] (`explicit`, `$GRIL_ARDUPILOT_SITL`, or the
    /// checkout's `../shared/peers/ardupilot-sitl`).
    pub fn locate(explicit: Option<&std::path::Path>) -> Result<ArduPilotStack, EvalError> {
        let sitl_dir = process::locate(explicit).map_err(|e| EvalError::BadOptions(e.to_string()))?;
        Ok(ArduPilotStack { sitl_dir, boot_speedup: 5.0, params: Vec::new(), keep_dir: None })
    }

    /// Starts `arducopter` for instance `ports` in a fresh `work_dir`, at the boot speed-up,
    /// with this stack's extra parameters.
    fn spawn(&self, work_dir: &std::path::Path, ports: InstancePorts, airframe: &AirframeParams, curve: &gril_sim::ardupilot::protocol::MotorCurve) -> Result<ArduCopterSitl, EvalError> {
        let _ = std::fs::remove_dir_all(work_dir);
        let opts = SitlProcessOptions {
            sitl_dir: self.sitl_dir.clone(),
            work_dir: work_dir.to_path_buf(),
            speedup: self.boot_speedup,
            params: self.params.clone(),
        };
        ArduCopterSitl::spawn(&opts, ports, airframe, curve).map_err(|e| EvalError::BadOptions(e.to_string()))
    }
}

/// Flies one episode on ArduCopter SITL: claims a free SITL instance (its ports), binds the
/// backend on the instance's JSON port and a camera on an ephemeral one, starts `arducopter`,
/// points a copy of `cfg` at it (link = SERIAL0, camera = the backend's MJPEG, `auto_arm`), runs
/// the backend in a thread and [`pilot::fly`] in this one. The backend sets `mission_done` at
/// the outcome (the pilot lands) and ends when the motors are disarmed or the pilot returns.
pub fn fly_episode_ardupilot(
    cfg: &PilotConfig,
    world: Arc<World>,
    mut backend: JsonBackendOptions,
    stack: &ArduPilotStack,
    mut fly: FlyOptions,
) -> Result<(Result<FlightSummary, PilotError>, JsonEpisode), EvalError> {
    let (ports, sock) = InstancePorts::claim(1..60).map_err(|e| EvalError::BadOptions(e.to_string()))?;
    backend.camera_addr = "127.0.0.1:0".into();
    backend.outcome_flag = Some(Arc::clone(&fly.mission_done));
    backend.stop_on_disarm = true;
    backend.linger_s = None;
    let airframe = AirframeParams::default();
    let curve = backend.curve;
    let b = JsonBackend::with_socket(world, backend, sock)?;
    let work_dir = match &stack.keep_dir {
        Some(d) => d.join(format!("{}_I{}", fly.log_prefix, ports.instance)),
        None => std::env::temp_dir().join(format!("gril-ardupilot-{}-I{}", std::process::id(), ports.instance)),
    };
    let mut sitl = stack.spawn(&work_dir, ports, &airframe, &curve)?;
    let mut cfg = cfg.clone();
    cfg.link.url = sitl.mavlink_url();
    cfg.link.auto_arm = true;
    cfg.camera.source = CameraSource::Mjpeg;
    cfg.camera.url = format!("http://{}/stream", b.camera_addr());
    log::info!("ArduPilot episode: SITL pid {} MAVLink {} camera {}", sitl.pid(), cfg.link.url, cfg.camera.url);

    let stop = Arc::new(AtomicBool::new(false));
    let stop2 = Arc::clone(&stop);
    let th = std::thread::Builder::new()
        .name("ardupilot-backend".into())
        .spawn(move || b.run(&stop2))
        .map_err(EvalError::Thread)?;
    fly.clock = ClockChoice::Monotonic;
    let flown = pilot::fly(&cfg, fly);
    stop.store(true, Ordering::SeqCst);
    let ep = th.join().map_err(|_| EvalError::WorldPanicked)?;
    sitl.stop();
    if stack.keep_dir.is_none() {
        let _ = std::fs::remove_dir_all(&work_dir);
    }
    Ok((flown, ep))
}

/// The built-in expert (clean: no disturbances, its route map) flying ArduCopter SITL as its
/// companion computer ([`gril_sim::ardupilot::expert::SitlExpert`]): the table's ceiling row on
/// the real firmware. Returns the backend's episode; `Err` when SITL or the link could not start.
pub fn fly_expert_ardupilot(
    world: Arc<World>,
    mut backend: JsonBackendOptions,
    stack: &ArduPilotStack,
    seed: u64,
    stop: &Arc<AtomicBool>,
) -> Result<JsonEpisode, EvalError> {
    use gril_sim::ardupilot::expert::SitlExpert;
    use gril_sim::expert::{DisturbanceConfig, ExpertPilot, ExpertSettings};
    let (ports, sock) = InstancePorts::claim(1..60).map_err(|e| EvalError::BadOptions(e.to_string()))?;
    backend.camera_addr = "127.0.0.1:0".into();
    backend.stop_on_disarm = true;
    // A wreck may never disarm: the episode is over 20 s of wall time after its outcome.
    backend.linger_s = Some(20.0);
    let mut settings = ExpertSettings::default().for_camera(&backend.camera);
    settings.disturbance = DisturbanceConfig::none();
    let route = Arc::new(ExpertPilot::route_map(&world, &settings));
    let pilot = ExpertPilot::new(settings, seed).with_route_map(route);
    let curve = backend.curve;
    let b = JsonBackend::with_socket(world, backend, sock)?;
    let work_dir = std::env::temp_dir().join(format!("gril-ardupilot-expert-{}-I{}", std::process::id(), ports.instance));
    let mut sitl = stack.spawn(&work_dir, ports, &AirframeParams::default(), &curve)?;
    let expert = SitlExpert::connect(&sitl.mavlink_url().replace("tcp:", "tcpout:"), pilot, std::time::Duration::from_secs(60))
        .map_err(|e| EvalError::BadOptions(format!("expert link to ArduCopter SITL: {e}")))?;
    let ep = b.run_with_expert(stop, Some(expert));
    sitl.stop();
    let _ = std::fs::remove_dir_all(&work_dir);
    Ok(ep)
}
