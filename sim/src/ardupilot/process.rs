//! Real ArduCopter SITL (ArduPilot's own `arducopter` build) as a child process flying in our
//! world through the JSON backend: where the build is, the parameters that make it fly our
//! airframe, the instance's ports, start and stop.

use std::net::{TcpListener, UdpSocket};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use super::protocol::MotorCurve;
use crate::vehicle::AirframeParams;

/// Environment variable naming the folder with `arducopter` and `copter.parm`.
pub const SITL_DIR_ENV: &str = "GRIL_ARDUPILOT_SITL";

/// Errors starting ArduCopter SITL.
#[derive(Debug, thiserror::Error)]
pub enum SitlProcessError {
    /// No SITL build found.
    #[error("ArduCopter SITL not found: {0}")]
    NotFound(String),
    /// No free instance (ports) among those tried.
    #[error("no free ArduCopter SITL instance: ports 5760+10*I and 9002+10*I are taken for I in {0:?}")]
    NoInstance(std::ops::Range<u16>),
    /// File or process error.
    #[error("{what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// Cause.
        source: std::io::Error,
    },
    /// SITL exited or never listened.
    #[error("ArduCopter SITL {0}")]
    Failed(String),
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> SitlProcessError {
    let what = what.into();
    move |source| SitlProcessError::Io { what, source }
}

/// The folder holding ArduPilot's SITL build: `explicit`, else `$GRIL_ARDUPILOT_SITL`, else the
/// workplace's `../shared/peers/ardupilot-sitl` next to this checkout. It must contain an
/// executable `arducopter` and `copter.parm` (ArduPilot's default copter parameters).
pub fn locate(explicit: Option<&Path>) -> Result<PathBuf, SitlProcessError> {
    let candidates: Vec<(PathBuf, &str)> = match explicit {
        Some(p) => vec![(p.to_path_buf(), "--ardupilot")],
        None => {
            let mut v = Vec::new();
            if let Some(p) = std::env::var_os(SITL_DIR_ENV) {
                v.push((PathBuf::from(p), SITL_DIR_ENV));
            }
            v.push((
                Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/peers/ardupilot-sitl"),
                "the checkout's ../shared/peers/ardupilot-sitl",
            ));
            v
        }
    };
    let mut tried = Vec::new();
    for (dir, from) in candidates {
        let bin = dir.join("arducopter");
        if bin.is_file() && dir.join("copter.parm").is_file() {
            return dir.canonicalize().map_err(io(format!("resolving {}", dir.display())));
        }
        tried.push(format!("{} ({from})", dir.display()));
    }
    Err(SitlProcessError::NotFound(format!(
        "no arducopter + copter.parm in {}; build ArduPilot's SITL (./waf configure --board sitl && ./waf copter) and set {SITL_DIR_ENV} to its folder",
        tried.join(", ")
    )))
}

/// Parameters (on top of ArduPilot's copter.parm) that make ArduCopter fly gril-sim's
/// airframe through the JSON backend: a Quad-X frame in ArduPilot's motor order, the motor
/// output stage that [`MotorCurve`] inverts, and
/// the hover thrust of our airframe as the starting MOT_THST_HOVER (in ArduCopter's linearised
/// thrust units, before the expo curve; ArduCopter still learns it).
pub fn backend_params(airframe: &AirframeParams, curve: &MotorCurve) -> Vec<(&'static str, f64)> {
    vec![
        ("FRAME_CLASS", 1.0),
        ("FRAME_TYPE", 1.0),
        ("MOT_PWM_MIN", curve.pwm_min_us),
        ("MOT_PWM_MAX", curve.pwm_max_us),
        ("MOT_SPIN_MIN", curve.spin_min),
        ("MOT_SPIN_MAX", curve.spin_max),
        ("MOT_THST_EXPO", curve.thrust_expo),
        ("MOT_THST_HOVER", airframe.hover_thrust_fraction()),
        // Yaw tuned for this airframe: its yaw authority (reaction torque 0.016 N m per N of
        // thrust, I_zz 0.037 kg m^2) is about 8 rad/s^2 per unit of ArduCopter's yaw output, so
        // the default rate P of 0.18 is a 0.7 s loop; with it and the 2.5 Hz error filter the
        // yaw rate lagged the pilot's command by 225-325 ms and overshot (measured, eval:8).
        // These gave 175 ms, correlation 0.91 (the built-in stack: 75 ms, 0.95).
        ("ATC_RAT_YAW_P", 0.8),
        ("ATC_RAT_YAW_I", 0.08),
        ("ATC_RAT_YAW_FLTE", 10.0),
        ("ATC_ACCEL_Y_MAX", 40000.0),
    ]
}

/// Ports of SITL instance `i` (`-I i`): MAVLink SERIAL0/1/2 on TCP, the JSON backend on UDP.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct InstancePorts {
    /// The instance.
    pub instance: u16,
    /// SERIAL0, the pilot's link (TCP 5760 + 10 i).
    pub serial0: u16,
    /// SERIAL1 (5762 + 10 i).
    pub serial1: u16,
    /// SERIAL2 (5763 + 10 i): a second ground station, a third party.
    pub serial2: u16,
    /// Where SITL sends servo packets and the backend listens (UDP 9002 + 10 i).
    pub fdm: u16,
}

impl InstancePorts {
    /// The ports of instance `i`.
    pub fn of(i: u16) -> InstancePorts {
        InstancePorts { instance: i, serial0: 5760 + 10 * i, serial1: 5762 + 10 * i, serial2: 5763 + 10 * i, fdm: 9002 + 10 * i }
    }

    /// A free instance in `range`, with its JSON backend socket already bound (so two runs on
    /// one machine do not pick the same one). Successive claims in one process start from the
    /// next instance each time: a SITL that was just stopped leaves its TCP ports in TIME_WAIT
    /// for a minute, which SITL's own bind refuses, and this check (std's listener sets
    /// SO_REUSEADDR) cannot see.
    pub fn claim(range: std::ops::Range<u16>) -> Result<(InstancePorts, UdpSocket), SitlProcessError> {
        static NEXT: std::sync::atomic::AtomicU16 = std::sync::atomic::AtomicU16::new(0);
        let len = range.end.saturating_sub(range.start).max(1);
        let first = NEXT.fetch_add(1, std::sync::atomic::Ordering::Relaxed) % len;
        for k in 0..len {
            let i = range.start + (first + k) % len;
            let p = InstancePorts::of(i);
            let Ok(sock) = UdpSocket::bind(("127.0.0.1", p.fdm)) else { continue };
            let tcp_free = [p.serial0, p.serial1, p.serial2, p.serial2 + 1]
                .iter()
                .all(|&port| TcpListener::bind(("127.0.0.1", port)).is_ok());
            // SITL's own UDP input port (9003 + 10 i) must be free too.
            if tcp_free && UdpSocket::bind(("127.0.0.1", p.fdm + 1)).is_ok() {
                return Ok((p, sock));
            }
        }
        Err(SitlProcessError::NoInstance(range))
    }
}

/// A running `arducopter --model JSON` (killed when dropped).
pub struct ArduCopterSitl {
    child: Child,
    /// Its scratch folder (eeprom.bin, logs/, arducopter.log, gril-backend.parm).
    pub work_dir: PathBuf,
    /// Its ports.
    pub ports: InstancePorts,
}

/// How to start ArduCopter SITL.
#[derive(Debug, Clone)]
pub struct SitlProcessOptions {
    /// Folder with `arducopter` and `copter.parm` ([`locate`]).
    pub sitl_dir: PathBuf,
    /// Scratch folder, created if missing (a fresh one per flight: no learned state carries over).
    pub work_dir: PathBuf,
    /// `--speedup`: SITL's clock against the wall clock (the backend slows it to real time once
    /// armed when asked to).
    pub speedup: f64,
    /// Extra parameters after copter.parm and [`backend_params`] (e.g. GUID_OPTIONS, BATT_ARM_VOLT).
    pub params: Vec<(String, f64)>,
}

impl ArduCopterSitl {
    /// Writes the parameter file and starts SITL as instance `ports.instance`, flying through
    /// the JSON backend at 127.0.0.1. It then waits for a MAVLink client on SERIAL0 before its
    /// clock runs (ArduPilot's `-I` start), so the backend sees no servo packet before that.
    pub fn spawn(
        opts: &SitlProcessOptions,
        ports: InstancePorts,
        airframe: &AirframeParams,
        curve: &MotorCurve,
    ) -> Result<ArduCopterSitl, SitlProcessError> {
        std::fs::create_dir_all(&opts.work_dir).map_err(io(format!("creating {}", opts.work_dir.display())))?;
        let parm = opts.work_dir.join("gril-backend.parm");
        let mut text = String::from("# written by gril-sim: ArduCopter flying gril-sim's airframe through the JSON backend\n");
        for (k, v) in backend_params(airframe, curve) {
            text.push_str(&format!("{k} {v}\n"));
        }
        for (k, v) in &opts.params {
            text.push_str(&format!("{k} {v}\n"));
        }
        std::fs::write(&parm, text).map_err(io(format!("writing {}", parm.display())))?;
        let log_path = opts.work_dir.join("arducopter.log");
        let log = std::fs::File::create(&log_path).map_err(io(format!("creating {}", log_path.display())))?;
        let log2 = log.try_clone().map_err(io("log file"))?;
        let defaults = format!("{},{}", opts.sitl_dir.join("copter.parm").display(), parm.display());
        let child = Command::new(opts.sitl_dir.join("arducopter"))
            .args(["--model", "JSON:127.0.0.1", "--speedup"])
            .arg(format!("{}", opts.speedup))
            .args(["--defaults", &defaults, "-I"])
            .arg(ports.instance.to_string())
            .current_dir(&opts.work_dir)
            .stdin(Stdio::null())
            .stdout(log)
            .stderr(log2)
            .spawn()
            .map_err(io(format!("starting {}", opts.sitl_dir.join("arducopter").display())))?;
        log::info!(
            "ArduCopter SITL instance {} (pid {}) in {}: MAVLink tcp:127.0.0.1:{}, JSON udp {}",
            ports.instance,
            child.id(),
            opts.work_dir.display(),
            ports.serial0,
            ports.fdm
        );
        Ok(ArduCopterSitl { child, work_dir: opts.work_dir.clone(), ports })
    }

    /// The pilot's link URL (SERIAL0).
    pub fn mavlink_url(&self) -> String {
        format!("tcp:127.0.0.1:{}", self.ports.serial0)
    }

    /// Waits until SERIAL0 accepts connections (SITL has loaded its parameters and listens).
    /// Probes by connecting, which SITL takes as its client: call it only when the real client
    /// connects right after, or not at all (the pilot's link retries by itself).
    pub fn wait_listening(&mut self, timeout: Duration) -> Result<(), SitlProcessError> {
        let t0 = Instant::now();
        loop {
            if let Some(st) = self.child.try_wait().map_err(io("SITL status"))? {
                return Err(SitlProcessError::Failed(format!(
                    "exited with {st} before listening; see {}",
                    self.work_dir.join("arducopter.log").display()
                )));
            }
            // A listening port refuses a bind.
            if TcpListener::bind(("127.0.0.1", self.ports.serial0)).is_err() {
                return Ok(());
            }
            if t0.elapsed() > timeout {
                return Err(SitlProcessError::Failed(format!(
                    "not listening on {} after {:.0} s",
                    self.ports.serial0,
                    timeout.as_secs_f64()
                )));
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// The process id.
    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Whether it is still running.
    pub fn running(&mut self) -> bool {
        matches!(self.child.try_wait(), Ok(None))
    }

    /// Stops it (SIGKILL; SITL ignores a closed client) and reaps it.
    pub fn stop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for ArduCopterSitl {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn instance_ports_follow_ardupilots_offsets() {
        let p = InstancePorts::of(3);
        assert_eq!((p.serial0, p.serial1, p.serial2, p.fdm), (5790, 5792, 5793, 9032));
    }

    #[test]
    fn successive_claims_take_successive_instances() {
        let (a, sa) = InstancePorts::claim(40..50).unwrap();
        drop(sa);
        let (b, sb) = InstancePorts::claim(40..50).unwrap();
        drop(sb);
        assert_ne!(a.instance, b.instance, "a just-stopped instance is not reused at once");
    }

    #[test]
    fn backend_params_give_our_hover_throttle() {
        let a = AirframeParams::default();
        let c = MotorCurve::default();
        let p = backend_params(&a, &c);
        let hover = p.iter().find(|(k, _)| *k == "MOT_THST_HOVER").unwrap().1;
        // ArduCopter outputs the hover thrust through its expo curve and spin range; the curve
        // gives back the thrust that holds our 1.5 kg airframe.
        let a_out = c.spin_min + c.throttle_for_thrust(hover) * (c.spin_max - c.spin_min);
        let t = c.thrust_fraction((1000.0 + 1000.0 * a_out).round() as u16);
        assert!((t - a.hover_thrust_fraction()).abs() < 3e-3, "{hover} {t}");
        assert!(p.iter().any(|&(k, v)| k == "FRAME_TYPE" && v == 1.0), "Quad-X, ArduPilot's motor order");
    }

    #[test]
    fn a_missing_build_is_a_clear_error() {
        let e = locate(Some(Path::new("/nonexistent/sitl"))).unwrap_err().to_string();
        assert!(e.contains("arducopter") && e.contains(SITL_DIR_ENV), "{e}");
    }
}
