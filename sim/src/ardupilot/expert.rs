//! The built-in expert as ArduCopter's companion computer: the same demonstrator that flies the
//! built-in stack in process (`expert::run`), here a MAVLink client of real ArduCopter SITL on
//! SERIAL0, fed the true state by the JSON backend at every camera frame. So the table's
//! ceiling row can be flown on both stacks.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::{MavConnection, MavHeader};

use crate::expert::pilot::{ExpertPilot, VehicleView, EXPERT_COMPID, EXPERT_SYSID};
use crate::fc::{FlightStack, COMPONENT_ID};
use crate::render::Renderer;
use crate::vehicle::VehicleState;
use crate::world::{Task, World};

/// ArduCopter's system id (copter.parm's SYSID_THISMAV).
const FC_SYSID: u8 = 1;
/// ArduCopter's LAND mode.
const LAND: f32 = 9.0;

/// The expert flying ArduCopter over MAVLink.
pub struct SitlExpert {
    pilot: ExpertPilot,
    conn: Arc<mavlink::Connection<MavMessage>>,
    armed: Arc<AtomicBool>,
    last_try: Option<Instant>,
    seq: u8,
    landing: bool,
    /// Setpoints sent.
    pub setpoints: u64,
    /// Mode + arm attempts before ArduCopter armed.
    pub arm_attempts: u32,
}

impl SitlExpert {
    /// Connects to `url` (e.g. `tcpout:127.0.0.1:5760`; retried for `wait` while SITL starts)
    /// and starts a reader that tracks ArduCopter's armed flag from its heartbeats.
    pub fn connect(url: &str, pilot: ExpertPilot, wait: Duration) -> std::io::Result<SitlExpert> {
        let t0 = Instant::now();
        let conn = loop {
            match mavlink::connect::<MavMessage>(url) {
                Ok(c) => break c,
                Err(e) if t0.elapsed() < wait => {
                    log::debug!("expert: {url}: {e}; retrying");
                    std::thread::sleep(Duration::from_millis(200));
                }
                Err(e) => return Err(e),
            }
        };
        let conn = Arc::new(conn);
        let armed = Arc::new(AtomicBool::new(false));
        let (c2, a2) = (Arc::clone(&conn), Arc::clone(&armed));
        std::thread::Builder::new().name("expert-mavlink".into()).spawn(move || {
            loop {
                let (hdr, msg) = match c2.recv() {
                    Ok(x) => x,
                    // A frame it cannot parse (another dialect's message, a bad CRC): skip it.
                    Err(mavlink::error::MessageReadError::Parse(_)) => continue,
                    // The crate's TCP reader times out every 100 ms when nothing comes.
                    Err(mavlink::error::MessageReadError::Io(e))
                        if matches!(e.kind(), std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut) =>
                    {
                        continue
                    }
                    Err(e) => {
                        log::warn!("expert: link to ArduCopter closed: {e}");
                        break;
                    }
                };
                if let MavMessage::HEARTBEAT(h) = &msg {
                    log::trace!("expert: heartbeat from {}/{}: {:?}", hdr.system_id, hdr.component_id, h.base_mode);
                }
                match msg {
                    MavMessage::HEARTBEAT(h) if hdr.system_id == u32::from(FC_SYSID) && hdr.component_id == COMPONENT_ID => {
                        a2.store(h.base_mode.contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED), Ordering::SeqCst);
                    }
                    MavMessage::STATUSTEXT(t) => log::debug!("expert: FC says {:?}", t.text.to_str().unwrap_or("?")),
                    _ => {}
                }
            }
        })?;
        Ok(SitlExpert { pilot, conn, armed, last_try: None, seq: 0, landing: false, setpoints: 0, arm_attempts: 0 })
    }

    fn send(&mut self, msg: &MavMessage) {
        self.seq = self.seq.wrapping_add(1);
        let hdr = MavHeader { system_id: u32::from(EXPERT_SYSID), component_id: EXPERT_COMPID, sequence: self.seq };
        if let Err(e) = self.conn.send(&hdr, msg) {
            log::warn!("expert: send failed: {e}");
        }
    }

    /// Whether ArduCopter reports itself armed.
    pub fn armed(&self) -> bool {
        self.armed.load(Ordering::SeqCst)
    }

    /// Before arming: GUIDED_NOGPS and arm, once a second (ArduCopter refuses until its EKF and
    /// pre-arm checks pass), as the expert's pre-flight does on the built-in stack.
    pub fn preflight(&mut self) {
        if self.armed() || self.last_try.is_some_and(|t| t.elapsed() < Duration::from_secs(1)) {
            return;
        }
        self.last_try = Some(Instant::now());
        self.arm_attempts += 1;
        for m in ExpertPilot::preflight_messages(FC_SYSID, COMPONENT_ID) {
            self.send(&m);
        }
    }

    /// One camera frame at episode time `t_s`: the expert's setpoint from the true state.
    pub fn on_frame(&mut self, world: &World, renderer: &Renderer, task: Task, t_s: f64, s: &VehicleState) {
        if self.landing || !self.armed() {
            return;
        }
        let view = VehicleView { pos_ned: s.pos_ned, vel_ned: s.vel_ned, att: s.att, landed: s.landed };
        let tick = self.pilot.tick(world, renderer, task, t_s, &view);
        let msg = tick.setpoint.to_mavlink(FlightStack::time_boot_ms(t_s), FC_SYSID, COMPONENT_ID);
        if self.setpoints % 15 == 0 {
            if let MavMessage::SET_ATTITUDE_TARGET(sp) = &msg {
                log::debug!("expert: t {t_s:.2} s setpoint thrust {:.3} yaw rate {:.3}, height {:.2} m", sp.thrust, sp.body_yaw_rate, -s.pos_ned.z);
            }
        }
        self.send(&msg);
        self.setpoints += 1;
    }

    /// The episode is over: LAND (ArduCopter lands and disarms).
    pub fn land(&mut self) {
        if self.landing {
            return;
        }
        self.landing = true;
        let m = MavMessage::COMMAND_LONG(apm::COMMAND_LONG_DATA {
            param1: 1.0,
            param2: LAND,
            command: apm::MavCmd::MAV_CMD_DO_SET_MODE,
            target_system: FC_SYSID,
            target_component: COMPONENT_ID,
            ..Default::default()
        });
        self.send(&m);
    }
}
