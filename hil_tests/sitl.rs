//! SITL tests: the real `gril-sim serve` (simulated ArduCopter-like flight stack + world +
//! MJPEG camera) and the real `gril-pilot fly` binary, as separate processes over real sockets.
//!
//! Each scenario flies a small contract-conforming model built here (no model file is shipped
//! for tests) and checks the pilot's flight log (.tlog parsed with the mavlink crate, and the
//! per-tick CSV), the episode report of the simulator and, once, the .tlog with pymavlink.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use gril_pilot::policy::testmodel::{build_test_model, TestModelSpec};
use gril_pilot::policy::{sha256_hex, Method};
use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::{MavConnection, MavHeader};

mod common;
use common::{python, relative_alts_m, banner_camera, bin, read_ticks, read_tlog, root, sigterm, spawn_sim_capture, start_pilot, tlog_record_times_us, tmpdir, wait};

struct Sim {
    child: Child,
    mav: String,
    cam: String,
    report: PathBuf,
    /// The rest of gril-sim's standard output (its summary lines), once it exits.
    rest: std::thread::JoinHandle<String>,
}

/// Starts `gril-sim serve` on free ports; returns once it printed its addresses.
fn start_sim(dir: &Path, extra: &[&str]) -> Sim {
    let report = dir.join("episode.json");
    let report_s = report.display().to_string();
    let mut args = vec!["serve", "--mavlink", "127.0.0.1:0", "--camera", "127.0.0.1:0", "--seed", "7"];
    args.extend_from_slice(extra);
    args.extend_from_slice(&["--report", &report_s]);
    let (child, line, rest) = spawn_sim_capture(&args, "warn");
    // "gril-sim: world seed 7, ...; MAVLink tcp:127.0.0.1:P camera http://127.0.0.1:Q/stream"
    let mav = line.split("MAVLink tcp:").nth(1).and_then(|s| s.split_whitespace().next()).expect(&line).to_string();
    let cam = banner_camera(&line);
    Sim { child, mav, cam, report, rest }
}

/// Writes a model and a pilot config pointing at `sim`; returns the config path.
fn pilot_config(dir: &Path, sim: &Sim, spec: &TestModelSpec, lockstep: bool) -> (PathBuf, PathBuf, String) {
    let model = dir.join("model.onnx");
    let bytes = build_test_model(spec);
    std::fs::write(&model, &bytes).unwrap();
    let sha = sha256_hex(&bytes);
    let base = std::fs::read_to_string(root().join("config/sitl.toml")).unwrap();
    let mut cfg = String::new();
    let mut section = String::new();
    for l in base.lines() {
        if l.starts_with('[') {
            section = l.to_string();
        }
        let l2 = match (section.as_str(), l.split('=').next().unwrap_or("").trim()) {
            ("[link]", "url") => format!("url = \"tcp:{}\"", sim.mav),
            ("[camera]", "url") => format!("url = \"http://{}/stream\"", sim.cam),
            ("[model]", "path") => format!("path = {:?}", model.display().to_string()),
            ("[model]", "sha256") => format!("sha256 = \"{sha}\""),
            ("[log]", "dir") => format!("dir = {:?}", dir.join("logs").display().to_string()),
            // The pilot takes its clock from a lockstep simulator, the monotonic one otherwise.
            ("[sitl]", "lockstep") => format!("lockstep = {lockstep}"),
            _ => l.to_string(),
        };
        cfg.push_str(&l2);
        cfg.push('\n');
    }
    let path = dir.join("pilot.toml");
    std::fs::write(&path, cfg).unwrap();
    (path, model, sha)
}

struct Outputs {
    pilot_status: Option<std::process::ExitStatus>,
    pilot_out: String,
    /// gril-sim's summary lines (after its banner).
    sim_out: String,
    episode: serde_json::Value,
    tlog: Vec<(bool, MavMessage)>,
    ticks: Vec<std::collections::HashMap<String, String>>,
    tlog_path: PathBuf,
}

fn collect(dir: &Path, mut sim: Sim, mut pilot: Child, limit: Duration) -> Outputs {
    let sim_status = wait(&mut sim.child, limit);
    assert!(sim_status.is_some(), "gril-sim serve did not finish within {limit:?}");
    // The episode is over; a pilot still running (e.g. link lost, no mission end) is stopped
    // the way an operator stops the service.
    std::thread::sleep(Duration::from_millis(300));
    if pilot.try_wait().ok().flatten().is_none() {
        sigterm(&pilot);
    }
    let pilot_status = wait(&mut pilot, Duration::from_secs(20));
    let mut pilot_out = String::new();
    if let Some(mut o) = pilot.stdout.take() {
        let _ = o.read_to_string(&mut pilot_out);
    }
    if let Some(mut e) = pilot.stderr.take() {
        let _ = e.read_to_string(&mut pilot_out);
    }
    let episode: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&sim.report).expect("episode report")).unwrap();
    let sim_out = sim.rest.join().unwrap_or_default();
    let logs = dir.join("logs");
    let find = |ext: &str| -> PathBuf {
        std::fs::read_dir(&logs)
            .unwrap_or_else(|e| panic!("no log dir {}: {e}\n{pilot_out}", logs.display()))
            .filter_map(|e| e.ok().map(|e| e.path()))
            .find(|p| p.to_string_lossy().ends_with(ext))
            .unwrap_or_else(|| panic!("no {ext} in {}", logs.display()))
    };
    let tlog_path = find(".tlog");
    let tlog = read_tlog(&tlog_path);
    let ticks = read_ticks(&find(".ticks.csv"));
    Outputs { pilot_status, pilot_out, sim_out, episode, tlog, ticks, tlog_path }
}

fn states(o: &Outputs) -> Vec<String> {
    let mut v: Vec<String> = Vec::new();
    for t in &o.ticks {
        let s = format!("{}:{}", t["failsafe_state"], t["failsafe_reason"]);
        if v.last() != Some(&s) {
            v.push(s);
        }
    }
    v
}

fn fc_modes(o: &Outputs) -> Vec<u32> {
    let mut v = Vec::new();
    for (from_fc, m) in &o.tlog {
        if let (true, MavMessage::HEARTBEAT(h)) = (from_fc, m) {
            if v.last() != Some(&h.custom_mode) {
                v.push(h.custom_mode);
            }
        }
    }
    v
}

fn forward_model() -> TestModelSpec {
    // Constant sticks: pitch forward 0.2 (4 deg nose down), no roll/yaw, hold altitude.
    TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.2027, 0.0, 0.0])
}

/// Scenarios run one at a time: each one is two processes in lockstep, and timing guards
/// (heartbeat backstop, lockstep guard) should not be starved by a parallel scenario.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn serial() -> std::sync::MutexGuard<'static, ()> {
    SERIAL.lock().unwrap_or_else(|p| p.into_inner())
}

#[test]
fn nominal_flight_realtime_handshake_stream_rate_and_attitude_following() {
    let _serial = serial();
    let dir = tmpdir("nominal");
    let sim = start_sim(&dir, &["--start", "eval:0", "--max-time-s", "14"]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &forward_model(), false);
    let pilot = start_pilot(&cfg);
    // A live attention viewer beside it: the flight stack forwards the pilot's telemetry to
    // its other clients (as ArduPilot's router does); the gaze is drawn on the camera stream.
    let view = dir.join("gaze_view");
    let mut viewer = Command::new(bin("gril-pilot"))
        .args(["gaze-view", "--link", &format!("tcpout:{}", sim.mav), "--camera", &format!("http://{}/stream", sim.cam)])
        .args(["--frames", "30", "--timeout-s", "40", "--out"])
        .arg(&view)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let o = collect(&dir, sim, pilot, Duration::from_secs(60));
    let viewer_ok = wait(&mut viewer, Duration::from_secs(30)).is_some_and(|s| s.success());
    let mut view_out = String::new();
    viewer.stdout.take().unwrap().read_to_string(&mut view_out).unwrap();
    assert!(viewer_ok, "gaze-view failed: {view_out}");
    let drawn: usize = view_out
        .split(" with the gaze drawn")
        .next()
        .and_then(|s| s.rsplit('(').next()?.parse().ok())
        .unwrap_or_else(|| panic!("{view_out}"));
    assert!(drawn >= 10, "gaze drawn on {drawn} of 30 live frames: {view_out}");
    assert!(view.join("strip.png").exists() && view.join("frame_0029.png").exists());
    let st = states(&o);
    assert!(st.iter().any(|s| s.starts_with("NOMINAL")), "states {st:?}\n{}", o.pilot_out);
    // Handshake: SET_MESSAGE_INTERVAL, PARAM_REQUEST_READ GUID_OPTIONS, DO_SET_MODE 20, ARM.
    let sent = |f: &dyn Fn(&MavMessage) -> bool| o.tlog.iter().filter(|(fc, m)| !fc && f(m)).count();
    assert!(sent(&|m| matches!(m, MavMessage::COMMAND_LONG(c) if c.command == apm::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL)) >= 2);
    assert!(sent(&|m| matches!(m, MavMessage::PARAM_REQUEST_READ(_))) >= 1);
    assert!(sent(&|m| matches!(m, MavMessage::COMMAND_LONG(c) if c.command == apm::MavCmd::MAV_CMD_DO_SET_MODE && c.param2 == 20.0)) >= 1);
    assert!(sent(&|m| matches!(m, MavMessage::COMMAND_LONG(c) if c.command == apm::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM && c.param1 == 1.0)) >= 1);
    assert!(fc_modes(&o).contains(&20), "FC modes {:?}", fc_modes(&o));
    // Heartbeat of the pilot: ONBOARD_CONTROLLER from compid 191.
    assert!(sent(&|m| matches!(m, MavMessage::HEARTBEAT(h) if h.mavtype == apm::MavType::MAV_TYPE_ONBOARD_CONTROLLER)) >= 5);
    // Setpoint stream: ~50 Hz over the flight (real time here).
    let n_sp = sent(&|m| matches!(m, MavMessage::SET_ATTITUDE_TARGET(_)));
    let flight_s = o.episode["flight_time_s"].as_f64().unwrap_or(0.0);
    let rate = n_sp as f64 / flight_s.max(1e-3);
    println!("setpoints: {n_sp} over {flight_s:.1} s = {rate:.1} Hz");
    assert!(rate > 35.0 && rate < 70.0, "setpoint rate {rate} Hz");
    // Take-off happened and the vehicle pitched forward as commanded (ATTITUDE while NOMINAL).
    let traj = o.episode["trajectory"].as_array().unwrap();
    let z_min = traj.iter().map(|p| p["pos_ned"][2].as_f64().unwrap()).fold(f64::INFINITY, f64::min);
    let z0 = traj[0]["pos_ned"][2].as_f64().unwrap();
    assert!(z0 - z_min > 2.0, "took off: z {z0} -> {z_min}");
    let pitches: Vec<f64> = o
        .tlog
        .iter()
        .filter_map(|(fc, m)| match (fc, m) {
            (true, MavMessage::ATTITUDE(a)) => Some(a.pitch as f64),
            _ => None,
        })
        .collect();
    let nose_down = pitches.iter().filter(|p| (**p + 4f64.to_radians()).abs() < 1.5f64.to_radians()).count();
    assert!(nose_down > pitches.len() / 4, "vehicle should follow the 4 deg nose-down command: {nose_down}/{}", pitches.len());
    assert!(o.pilot_status.is_some_and(|s| s.success()), "pilot exit {:?}\n{}", o.pilot_status, o.pilot_out);
    // The flight log opens with pymavlink (a tool nobody here wrote).
    let py = python();
    let status = Command::new(&py)
        .arg(root().join("hil_tests/check_tlog.py"))
        .arg(&o.tlog_path)
        .args(["--require", "HEARTBEAT", "--require", "SET_ATTITUDE_TARGET", "--require", "ATTITUDE"])
        .status()
        .unwrap_or_else(|e| panic!("cannot run {py}: {e} (scripts/test.sh sets GRIL_PYTHON)"));
    assert!(status.success(), "pymavlink could not read {}", o.tlog_path.display());
}

/// Runs a lockstep scenario; returns the outputs.
fn lockstep(name: &str, spec: &TestModelSpec, sim_args: &[&str]) -> Outputs {
    let _serial = serial();
    let dir = tmpdir(name);
    let mut args = vec!["--lockstep", "--start", "eval:2"];
    args.extend_from_slice(sim_args);
    let sim = start_sim(&dir, &args);
    let (cfg, _, _) = pilot_config(&dir, &sim, spec, true);
    let pilot = start_pilot(&cfg);
    collect(&dir, sim, pilot, Duration::from_secs(120))
}

fn no_panic(o: &Outputs) {
    assert!(!o.pilot_out.contains("panicked"), "pilot panicked:\n{}", o.pilot_out);
    assert!(o.pilot_status.is_some_and(|s| s.success()), "pilot exit {:?}\n{}", o.pilot_status, o.pilot_out);
}

/// One tick-log column over the ticks the policy flew (failsafe NOMINAL, an inference logged).
fn flown_column(o: &Outputs, column: &str) -> Vec<f64> {
    o.ticks
        .iter()
        .filter(|t| t["failsafe_state"] == "NOMINAL" && !t[column].is_empty())
        .map(|t| t[column].parse().unwrap())
        .collect()
}

#[test]
fn context_model_is_fed_its_own_last_yaw_from_engage_on() {
    // A turn-memory model whose yaw depends on its memory: pre-tanh yaw 0.8 + context * -1.6.
    // Memory 0 -> +0.664 (sets +1) -> tanh(-0.8) = -0.664 (sets -1) -> tanh(2.4) = +0.984 (+1)
    // -> -0.664 ... The pilot loop must feed it back every frame, and the first flown action
    // must come from a cleared memory (nothing output during the take-off is flown).
    let mut spec = forward_model();
    spec.action_bias[2] = 0.8;
    spec.context_weights = Some(vec![[0.0, 0.0, -1.6, 0.0]]);
    let o = lockstep("context", &spec, &["--max-time-s", "14"]);
    no_panic(&o);
    assert!(o.pilot_out.contains("context turn_memory"), "{}", o.pilot_out);
    let flown = flown_column(&o, "act_yaw_rate");
    assert!(flown.len() > 20, "{} flown inferences", flown.len());
    let mut memory = 0.0f64;
    for (i, yaw) in flown.iter().enumerate() {
        let want = (0.8 - 1.6 * memory).tanh();
        assert!((yaw - want).abs() < 1e-4, "inference {i}: yaw {yaw}, want {want} (memory {memory}); {flown:?}");
        if yaw.abs() > 0.25 {
            memory = yaw.signum();
        }
    }
}

#[test]
fn velocity_context_is_fed_from_the_flight_controllers_estimate() {
    // Context [memory, forward / 4, right / 4]; pitch = tanh(0.4 - 2 * forward / 4): a speed
    // regulator. Fed the FC's velocity, the pitch falls from tanh(0.4) as the vehicle speeds up
    // and settles; fed zeros it would stay at tanh(0.4).
    let mut spec = forward_model();
    spec.action_bias[1] = 0.4;
    spec.context_weights = Some(vec![[0.0; 4], [0.0, -2.0, 0.0, 0.0], [0.0; 4]]);
    let o = lockstep("velocity_context", &spec, &["--max-time-s", "14"]);
    no_panic(&o);
    assert!(o.pilot_out.contains("context turn_memory+body_velocity"), "{}", o.pilot_out);
    let pitch = flown_column(&o, "act_pitch");
    assert!(pitch.len() > 40, "{} flown inferences", pitch.len());
    let first = pitch[0];
    let last = pitch[pitch.len() - 1];
    assert!((first - 0.4f64.tanh()).abs() < 0.05, "at engage the vehicle is slow: {first}");
    assert!(last < first - 0.1, "pitch must fall as the speed builds: {first} -> {last}; {pitch:?}");
}

#[test]
fn camera_stopped_holds_level_then_lands() {
    let o = lockstep("camera_stop", &forward_model(), &["--max-time-s", "25", "--fault-camera-stop-s", "3"]);
    let st = states(&o);
    let i_hold = st.iter().position(|s| s == "HOLD:stale_frame").unwrap_or_else(|| panic!("states {st:?}"));
    assert!(st[i_hold..].iter().any(|s| s.starts_with("LAND")), "states {st:?}");
    assert!(fc_modes(&o).contains(&9), "the FC was put in LAND: {:?}", fc_modes(&o));
    assert_ne!(o.episode["outcome"], "collision", "{}", o.episode["outcome"]);
    no_panic(&o);
}

#[test]
fn nan_output_holds_level_then_lands() {
    let mut spec = forward_model();
    spec.nan_output = true;
    let o = lockstep("nan", &spec, &["--max-time-s", "25"]);
    let st = states(&o);
    assert!(st.iter().any(|s| s == "HOLD:nonfinite_output"), "states {st:?}");
    assert!(st.iter().any(|s| s.starts_with("LAND")), "states {st:?}");
    assert!(fc_modes(&o).contains(&9), "FC modes {:?}", fc_modes(&o));
    // Never a non-finite setpoint on the wire.
    for (fc, m) in &o.tlog {
        if let (false, MavMessage::SET_ATTITUDE_TARGET(s)) = (fc, m) {
            assert!(s.q.iter().all(|v| v.is_finite()) && s.thrust.is_finite() && s.body_yaw_rate.is_finite());
        }
    }
    assert_ne!(o.episode["outcome"], "collision");
    no_panic(&o);
}

#[test]
fn link_cut_is_detected_and_the_vehicle_holds_by_guid_timeout() {
    let o = lockstep("link_cut", &forward_model(), &["--max-time-s", "16", "--fault-link-cut-s", "4"]);
    let st = states(&o);
    assert!(st.iter().any(|s| s.starts_with("LINK_LOST")), "states {st:?}");
    // After the cut the flight stack's GUID_TIMEOUT levels the vehicle and holds altitude: no
    // collision, no runaway climb or descent.
    assert_ne!(o.episode["outcome"], "collision", "{}", o.episode["outcome"]);
    let traj = o.episode["trajectory"].as_array().unwrap();
    let last = traj.last().unwrap()["pos_ned"][2].as_f64().unwrap();
    let mid = traj[traj.len() * 3 / 4]["pos_ned"][2].as_f64().unwrap();
    assert!((last - mid).abs() < 1.0, "altitude held after GUID_TIMEOUT: {mid} -> {last}");
    no_panic(&o);
}

#[test]
fn garbage_bytes_on_the_link_do_not_disturb_the_flight() {
    let o = lockstep("garbage", &forward_model(), &["--max-time-s", "10", "--fault-garbage-bytes", "96"]);
    // States while the episode ran (when it ends the camera stops, which is a stale frame): by the frames' capture time, i.e. simulated time.
    let end_s = o.episode["duration_s"].as_f64().unwrap();
    let during = Outputs { ticks: o.ticks.iter().filter(|t| t["frame_capture_s"].parse::<f64>().unwrap_or(0.0) < end_s - 0.2).cloned().collect(), ..o };
    let st = states(&during);
    assert!(st.iter().any(|s| s.starts_with("NOMINAL")), "states {st:?}");
    assert!(!st.iter().any(|s| s.starts_with("HOLD") || s.starts_with("LINK_LOST")), "states {st:?}");
    no_panic(&during);
}

/// Flies a model asking for a steady climb under an 8 m ceiling with GUID_OPTIONS bit 3 (raw
/// thrust) and `params` on the flight stack; returns the pilot's output, the heights from
/// LOCAL_POSITION_NED and the thrust of every setpoint sent.
fn fly_raw_thrust(name: &str, params: &[&str]) -> (Outputs, Vec<f64>, Vec<f64>) {
    let _serial = serial();
    let dir = tmpdir(name);
    let mut args = vec!["--lockstep", "--start", "eval:2", "--max-time-s", "35", "--param", "GUID_OPTIONS=8"];
    for p in params {
        args.extend_from_slice(&["--param", p]);
    }
    let sim = start_sim(&dir, &args);
    let climb = TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.0, 0.0, 0.6]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &climb, true);
    let text = std::fs::read_to_string(&cfg).unwrap().replace("alt_ceiling_m = 30.0", "alt_ceiling_m = 8.0");
    assert!(text.contains("alt_ceiling_m = 8.0"), "config/sitl.toml no longer has alt_ceiling_m = 30.0");
    std::fs::write(&cfg, text).unwrap();
    let pilot = start_pilot(&cfg);
    let o = collect(&dir, sim, pilot, Duration::from_secs(120));
    no_panic(&o);
    let heights: Vec<f64> = o
        .tlog
        .iter()
        .filter_map(|(fc, m)| match (fc, m) {
            (true, MavMessage::LOCAL_POSITION_NED(p)) => Some(-f64::from(p.z)),
            _ => None,
        })
        .collect();
    let thrust: Vec<f64> = o
        .tlog
        .iter()
        .filter_map(|(fc, m)| match (fc, m) {
            (false, MavMessage::SET_ATTITUDE_TARGET(s)) => Some(f64::from(s.thrust)),
            _ => None,
        })
        .collect();
    assert!(heights.len() > 200 && thrust.len() > 100, "{} heights, {} setpoints", heights.len(), thrust.len());
    (o, heights, thrust)
}

/// Issue 16's high-severity defect: with GUID_OPTIONS bit 3 (raw thrust) the pilot took its
/// configured hover_thrust 0.5 as "hold" while the vehicle hovers at 0.40 (MOT_THST_HOVER), and
/// climbed through the ceiling. A model asking for a steady climb, an 8 m ceiling: the pilot
/// reads the vehicle's hover thrust and the height stays at the ceiling; and when the vehicle's
/// MOT_THST_HOVER is wrong (0.5, as the config was), the gate's fence still holds it within its
/// documented overshoot (hover error / safety.ceiling_thrust_per_m = 2 m).
#[test]
fn raw_thrust_mode_reads_the_vehicles_hover_thrust_and_the_ceiling_holds() {
    let (o, heights, thrust) = fly_raw_thrust("raw_thrust_ceiling", &[]);
    assert!(o.pilot_out.contains("hover thrust 0.400"), "the pilot did not fly on MOT_THST_HOVER:\n{}", o.pilot_out);
    let max_h = heights.iter().cloned().fold(f64::MIN, f64::max);
    assert!(max_h > 7.5, "the model's climb reached the ceiling ({max_h:.1} m), so the check means something");
    assert!(max_h < 9.0, "climbed to {max_h:.1} m through the 8 m ceiling in raw-thrust mode");
    // It stays there instead of climbing on.
    let tail = &heights[heights.len() * 2 / 3..];
    assert!(tail.iter().all(|h| (6.5..9.0).contains(h)), "heights at the end {:?}", &tail[..tail.len().min(20)]);
    // At the ceiling the setpoints hover at the vehicle's 0.40, not at the config's 0.5.
    let last = &thrust[thrust.len() * 2 / 3..];
    let mean = last.iter().sum::<f64>() / last.len() as f64;
    assert!((mean - 0.40).abs() < 0.05, "mean thrust {mean:.3} over the last third ({} setpoints)", last.len());

    // The flight controller's hover estimate is off by +0.1: the fence holds.
    let (o, heights, _) = fly_raw_thrust("raw_thrust_ceiling_wrong_hover", &["MOT_THST_HOVER=0.5"]);
    assert!(o.pilot_out.contains("hover thrust 0.500"), "{}", o.pilot_out);
    let max_h = heights.iter().cloned().fold(f64::MIN, f64::max);
    assert!(max_h > 7.5 && max_h < 8.0 + 2.0 + 1.0, "max height {max_h:.1} m with a hover estimate 0.1 too high");
}

/// Issue 16 (medium): `auto_arm` gave up at the first refused arm. A flight stack that refuses
/// arming (BATT_ARM_VOLT above the battery) until a ground station clears the check: the pilot
/// logs the FC's PreArm reason, retries, arms once it is cleared and flies; and when it never
/// clears, it gives up after `link.ready_timeout_s` with the reason, without a panic and without
/// ever having flown.
#[test]
fn refused_arming_is_retried_with_the_reason_logged_until_ready_timeout() {
    let _serial = serial();
    let dir = tmpdir("arm_retry");
    let sim = start_sim(&dir, &["--lockstep", "--start", "eval:2", "--max-time-s", "10", "--param", "BATT_ARM_VOLT=13"]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &forward_model(), true);
    let pilot = start_pilot(&cfg);
    let gcs = mavlink::connect::<MavMessage>(&format!("tcpout:{}", sim.mav)).expect("gcs connect");
    std::thread::sleep(Duration::from_secs(5));
    let mut id = [0u8; 16];
    id[..13].copy_from_slice(b"BATT_ARM_VOLT");
    let set = MavMessage::PARAM_SET(apm::PARAM_SET_DATA {
        param_value: 0.0,
        target_system: 1,
        target_component: 1,
        param_id: mavlink::types::CharArray::new(id),
        param_type: apm::MavParamType::MAV_PARAM_TYPE_REAL32,
    });
    gcs.send(&MavHeader { system_id: 255, component_id: 190, sequence: 0 }, &set).unwrap();
    std::thread::spawn(move || while gcs.recv().is_ok() {});
    let o = collect(&dir, sim, pilot, Duration::from_secs(120));
    no_panic(&o);
    assert!(o.pilot_out.contains("PreArm: Battery 1 below minimum arming voltage"), "{}", o.pilot_out);
    assert!(o.pilot_out.contains("attempt 2 refused"), "retried: {}", o.pilot_out);
    assert!(states(&o).iter().any(|s| s.starts_with("NOMINAL")), "flew once cleared: {:?}", states(&o));

    // Never cleared: gives up after ready_timeout_s (4 s here) with the reason.
    let dir = tmpdir("arm_refused");
    let mut sim = start_sim(&dir, &["--lockstep", "--start", "eval:2", "--max-time-s", "10", "--param", "BATT_ARM_VOLT=13"]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &forward_model(), true);
    let text = std::fs::read_to_string(&cfg).unwrap().replace("[link]\n", "[link]\nready_timeout_s = 4.0\n");
    std::fs::write(&cfg, text).unwrap();
    let mut pilot = start_pilot(&cfg);
    let status = wait(&mut pilot, Duration::from_secs(60));
    let _ = sim.child.kill();
    let _ = sim.child.wait();
    let mut out = String::new();
    if let Some(mut e) = pilot.stderr.take() {
        let _ = e.read_to_string(&mut out);
    }
    if let Some(mut e) = pilot.stdout.take() {
        let _ = e.read_to_string(&mut out);
    }
    assert!(status.is_some_and(|s| !s.success()), "must fail: {status:?}\n{out}");
    assert!(!out.contains("panicked"), "{out}");
    assert!(out.contains("PreArm: Battery 1 below minimum arming voltage"), "{out}");
    assert!(!out.contains("NOMINAL (engaged)"), "{out}");
}

/// Issue 16: ArduCopter needs 24-42 s after boot before its EKF gives a position and lets it
/// arm; our stack models that (`SIM_EKF_READY_S`). The pilot's auto_arm waits for the
/// estimate (LOCAL_POSITION_NED) instead of arming into a refusal, arms once it is there and flies.
#[test]
fn auto_arm_waits_for_the_position_estimate_of_the_flight_stack() {
    let _serial = serial();
    let dir = tmpdir("ekf_ready");
    let sim = start_sim(&dir, &["--start", "eval:2", "--max-time-s", "16", "--param", "SIM_EKF_READY_S=6"]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &forward_model(), true);
    let pilot = start_pilot(&cfg);
    let o = collect(&dir, sim, pilot, Duration::from_secs(90));
    no_panic(&o);
    assert!(!o.pilot_out.contains("Need Position Estimate"), "never armed into the refusal:\n{}", o.pilot_out);
    // It waited: the arm comes 5-6 s after the FC's first heartbeat (log stamps, whole seconds).
    let stamp = |needle: &str| -> i64 {
        let line = o.pilot_out.lines().find(|l| l.contains(needle)).unwrap_or_else(|| panic!("no {needle:?}:\n{}", o.pilot_out));
        let hms = &line[line.find('T').expect("a log stamp") + 1..][..8];
        hms.split(':').fold(0, |acc, v| acc * 60 + v.parse::<i64>().unwrap())
    };
    let waited = stamp("auto_arm: arming") - stamp("FC heartbeat: type");
    assert!((4..=9).contains(&waited), "armed {waited} s after the first heartbeat:\n{}", o.pilot_out);
    assert!(states(&o).iter().any(|s| s.starts_with("NOMINAL")), "flew once ready: {:?}", states(&o));
    // The first arm command comes after the first LOCAL_POSITION_NED.
    let first = |pred: &dyn Fn(&(bool, MavMessage)) -> bool| o.tlog.iter().position(|m| pred(m));
    let lpos = first(&|(fc, m)| *fc && matches!(m, MavMessage::LOCAL_POSITION_NED(_))).expect("position after readiness");
    let arm = first(&|(fc, m)| !*fc && matches!(m, MavMessage::COMMAND_LONG(c) if c.command == apm::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM))
        .expect("an arm command");
    assert!(arm > lpos, "armed only with a position estimate ({arm} vs {lpos})");
}

/// Issue 16 (design gap): without GPS ArduCopter sends no LOCAL_POSITION_NED, and the pilot
/// could neither take off (auto_arm waited for it) nor climb (every setpoint `alt_unknown`).
/// With `safety.height_source = "auto"` it falls back to GLOBAL_POSITION_INT.relative_alt
/// (barometric): a flight stack without GPS, a model asking for a climb, an 8 m ceiling: it
/// takes off, engages, and the ceiling holds on the barometric height.
#[test]
fn without_gps_the_height_comes_from_relative_alt_and_the_ceiling_holds() {
    let _serial = serial();
    let dir = tmpdir("no_gps_height");
    let sim = start_sim(&dir, &["--lockstep", "--start", "eval:2", "--max-time-s", "30", "--param", "SIM_GPS_DISABLE=1"]);
    let climb = TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.0, 0.0, 0.6]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &climb, true);
    let text = std::fs::read_to_string(&cfg)
        .unwrap()
        .replace("alt_ceiling_m = 30.0", "alt_ceiling_m = 8.0")
        .replace("[safety]\n", "[safety]\nheight_source = \"auto\"\n");
    assert!(text.contains("height_source = \"auto\"") && text.contains("alt_ceiling_m = 8.0"));
    std::fs::write(&cfg, text).unwrap();
    let pilot = start_pilot(&cfg);
    let o = collect(&dir, sim, pilot, Duration::from_secs(120));
    no_panic(&o);
    assert!(o.pilot_out.contains("height     auto"), "{}", o.pilot_out);
    assert!(
        !o.tlog.iter().any(|(fc, m)| *fc && matches!(m, MavMessage::LOCAL_POSITION_NED(_))),
        "the flight stack had no GPS"
    );
    let heights = relative_alts_m(&o.tlog);
    assert!(heights.len() > 100, "{} GLOBAL_POSITION_INT", heights.len());
    assert!(states(&o).iter().any(|s| s.starts_with("NOMINAL")), "engaged: {:?}", states(&o));
    let max_h = heights.iter().cloned().fold(f64::MIN, f64::max);
    assert!(max_h > 7.5 && max_h < 9.0, "max barometric height {max_h:.1} m under an 8 m ceiling");
    // The gate saw a fresh height on every engaged tick (no alt_unknown).
    let engaged: Vec<_> = o.ticks.iter().filter(|t| t["failsafe_state"] == "NOMINAL").collect();
    assert!(!engaged.is_empty());
    assert!(engaged.iter().all(|t| !t["gate_flags"].contains("alt_unknown")), "alt_unknown while engaged");
}

#[test]
fn mode_change_by_someone_else_stops_commanding_for_good() {
    let _serial = serial();
    let dir = tmpdir("override");
    let sim = start_sim(&dir, &["--lockstep", "--start", "eval:2", "--max-time-s", "20"]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &forward_model(), true);
    let pilot = start_pilot(&cfg);
    // A ground station (sysid 255) watches and, once the vehicle is commanded, switches to
    // ALT_HOLD: a pilot taking over.
    let gcs = mavlink::connect::<MavMessage>(&format!("tcpout:{}", sim.mav)).expect("gcs connect");
    let hdr = MavHeader { system_id: 255, component_id: 190, sequence: 0 };
    // Heartbeats come at 1 Hz of simulated time, so counting them measures time in the
    // (lockstep, faster than real time) world: take over 4 s after the pilot engaged.
    let t0 = Instant::now();
    let mut armed_guided_beats = 0;
    while t0.elapsed() < Duration::from_secs(60) && armed_guided_beats < 4 {
        if let Ok((_, MavMessage::HEARTBEAT(h))) = gcs.recv() {
            let armed = h.base_mode.contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
            if armed && h.custom_mode == 20 {
                armed_guided_beats += 1;
            }
        }
    }
    assert_eq!(armed_guided_beats, 4, "the pilot never armed in GUIDED_NOGPS");
    let set_mode = MavMessage::COMMAND_LONG(apm::COMMAND_LONG_DATA {
        target_system: 1,
        target_component: 1,
        command: apm::MavCmd::MAV_CMD_DO_SET_MODE,
        confirmation: 0,
        param1: 1.0,
        param2: 2.0,
        param3: 0.0,
        param4: 0.0,
        param5: 0.0,
        param6: 0.0,
        param7: 0.0,
    });
    gcs.send(&hdr, &set_mode).unwrap();
    std::thread::spawn(move || while gcs.recv().is_ok() {});
    let o = collect(&dir, sim, pilot, Duration::from_secs(120));
    let st = states(&o);
    assert!(st.iter().any(|s| s.starts_with("PILOT_OVERRIDE")), "states {st:?}");
    // In the pilot's own log order, after it received the first heartbeat showing ALT_HOLD: no
    // mode command ever and no setpoint at all (issue 16: the link's reader latches the stream
    // on that heartbeat itself, before logging it; it used to wait for the loop's next tick).
    let first_alt_hold = o
        .tlog
        .iter()
        .position(|(fc, m)| *fc && matches!(m, MavMessage::HEARTBEAT(h) if h.custom_mode == 2))
        .expect("heartbeat with ALT_HOLD");
    let after = &o.tlog[first_alt_hold..];
    let setpoints = after.iter().filter(|(fc, m)| !fc && matches!(m, MavMessage::SET_ATTITUDE_TARGET(_))).count();
    let mode_cmds = after
        .iter()
        .filter(|(fc, m)| !fc && matches!(m, MavMessage::COMMAND_LONG(c) if c.command == apm::MavCmd::MAV_CMD_DO_SET_MODE))
        .count();
    assert_eq!(mode_cmds, 0, "the pilot must never switch the mode back");
    assert_eq!(setpoints, 0, "setpoints after the takeover heartbeat");
    let received_after = after.iter().filter(|(fc, _)| *fc).count();
    assert!(received_after > 20, "the log goes on after the takeover ({received_after} messages), so the check means something");
    assert_eq!(*fc_modes(&o).last().unwrap(), 2, "the mode stays the pilot's: {:?}", fc_modes(&o));
    assert!(!o.pilot_out.contains("panicked"));
}

/// Runs `gril-pilot sitl --task stationary --start START` (the README's main job) from the repo
/// root, asserts it exited 0, and returns its stdout and stderr.
fn run_sitl(start: &str) -> String {
    run_sitl_with(start, &[], |_| {})
}

/// [`run_sitl`] with `extra` arguments; `on_line` sees every line the pilot writes to stderr
/// while it flies (as it writes it).
fn run_sitl_with(start: &str, extra: &[&str], mut on_line: impl FnMut(&str)) -> String {
    use std::io::BufRead;
    let mut child = Command::new(bin("gril-pilot"))
        .current_dir(root())
        .args(["sitl", "--task", "stationary", "--start", start])
        .args(extra)
        .env("RUST_LOG", "warn")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run gril-pilot sitl");
    let mut stdout = child.stdout.take().unwrap();
    let out_reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = stdout.read_to_string(&mut s);
        s
    });
    let mut err_text = String::new();
    for line in std::io::BufReader::new(child.stderr.take().unwrap()).lines().map_while(Result::ok) {
        on_line(&line);
        err_text.push_str(&line);
        err_text.push('\n');
    }
    let status = child.wait().expect("wait for gril-pilot sitl");
    let text = out_reader.join().unwrap() + &err_text;
    assert!(status.success(), "gril-pilot sitl failed:\n{text}");
    text
}

/// The first word after `name` on the line of `text` that starts with it (the sitl summary),
/// without a trailing ':' (the outcome line reads e.g. `collision: tree`).
fn summary_field(text: &str, name: &str) -> String {
    let line = text
        .lines()
        .find(|l| l.trim_start().starts_with(name))
        .unwrap_or_else(|| panic!("no {name} line:\n{text}"));
    let word = line.trim_start()[name.len()..].split_whitespace().next().unwrap_or("");
    word.trim_end_matches(':').to_string()
}

/// The README's main job: `gril-pilot sitl` flies the shipped GRIL model (config/sitl.toml, hash
/// pinned) in the built-in world and prints the outcome and the flight log.
#[test]
fn main_job_flies_the_shipped_model_and_prints_the_outcome() {
    let _serial = serial();
    let text = run_sitl("eval:0");
    let outcome = summary_field(&text, "outcome");
    assert!(
        ["reached", "collision", "timeout"].contains(&outcome.as_str()),
        "outcome must be one of the episode outcomes: {outcome}"
    );
    let path = root().join(summary_field(&text, "flight log"));
    assert!(path.exists(), "{} missing", path.display());
    assert!(!read_tlog(&path).is_empty());
}

/// The tick-log rows of the flight itself (STARTUP and NOMINAL), without the latency columns
/// (the host's, not the flight's).
fn flight_ticks(text: &str) -> Vec<String> {
    let path = root().join(summary_field(text, "tick log"));
    let csv = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut lines = csv.lines();
    let header: Vec<&str> = lines.next().expect("tick log header").split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name).unwrap_or_else(|| panic!("no {name} column"));
    let (state, first_latency) = (col("failsafe_state"), col("decode_ms"));
    lines
        .filter(|l| matches!(l.split(',').nth(state), Some("STARTUP" | "NOMINAL")))
        .map(|l| l.split(',').take(first_latency).collect::<Vec<_>>().join(","))
        .collect()
}

/// Issue 3: the shipped GRIL model (int8, hash pinned in config/sitl.toml) flies to the truck
/// from an evaluation start, in lockstep, through the main job's `sitl` path. Lockstep is
/// deterministic (docs/architecture.md "Determinism": start hold, frames answered at their capture
/// time, the frame marker, link repeats filtered), so the flight is flown twice and must be the
/// same flight, tick for tick: same images, same model outputs, same setpoints, same outcome.
#[test]
fn shipped_gril_flies_to_the_truck_from_eval_start_1_and_lockstep_repeats_it_exactly_with_the_model_file_replaced_in_flight() {
    // The shipped GRIL (`calbn` of reports/2026-12-25-conservative-labels) reaches the truck
    // from eval start 1 in the windless `sitl` flight at the default 112 px camera (24.0 s);
    // windless it reaches from 6 of the 10 eval starts there (1, 2, 3, 4, 6, 7), and 68 % of
    // Table 1's seeded-wind stationary rollouts (reports/2026-12-25-table1-calbn). The GRIL
    // shipped before it flew this test from eval start 8, which this one ends at a tree.
    let _serial = serial();
    let first = run_sitl("eval:1");
    // Issue 17: the second flight flies a copy of the shipped file, and that file is overwritten
    // with garbage as soon as the policy is engaged. The pilot verified and loaded the model at
    // startup (read once into memory, sha256 checked on those bytes), so the flight must be the
    // same flight tick for tick; the next start refuses the changed file.
    let dir = tmpdir("model_replaced");
    let model = dir.join("gril_int8.onnx");
    let shipped = root().join("models/gril_int8.onnx");
    std::fs::copy(&shipped, &model).unwrap();
    let sha = sha256_hex(&std::fs::read(&shipped).unwrap());
    let model_s = model.display().to_string();
    let args = ["--model", model_s.as_str(), "--sha256", sha.as_str()];
    let mut replaced = false;
    let second = run_sitl_with("eval:1", &args, |line| {
        if !replaced && line.contains("engaged, policy flying") {
            // In place (same inode, truncated and rewritten), the harsher case for a reader
            // that kept the file open or mapped.
            std::fs::write(&model, vec![0xA5u8; 4096]).unwrap();
            replaced = true;
        }
    });
    assert!(replaced, "the policy never engaged:\n{second}");
    let refused = Command::new(bin("gril-pilot"))
        .current_dir(root())
        .args(["sitl", "--task", "stationary", "--start", "eval:1"])
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let refused_text = String::from_utf8_lossy(&refused.stderr).into_owned();
    assert!(!refused.status.success(), "a replaced model file must not fly:\n{refused_text}");
    assert!(refused_text.contains("sha256") && refused_text.contains(&model_s), "{refused_text}");
    for text in [&first, &second] {
        let outcome = summary_field(text, "outcome");
        let closest_m: f64 = summary_field(text, "min truck dist").parse().expect("min truck dist is a number");
        assert_eq!(outcome, "reached", "closest approach {closest_m} m:\n{text}");
    }
    for text in [&first, &second] {
        // Every frame found the telemetry up to its capture time (the simulator's frame marker).
        let line = text.lines().find(|l| l.trim_start().starts_with("ticks")).expect("ticks line");
        assert!(line.contains(" 0 telemetry sync timeouts"), "{line}");
    }
    for field in ["time", "path length", "min truck dist"] {
        assert_eq!(summary_field(&first, field), summary_field(&second, field), "{field} differs");
    }
    let (a, b) = (flight_ticks(&first), flight_ticks(&second));
    // Take-off to the truck: the shipped model reaches it in 28.3 s, about 420 ticks at 15 Hz.
    assert!(a.len() > 350, "a whole flight: {} ticks", a.len());
    assert_eq!(a.len(), b.len(), "tick count differs");
    if let Some((i, (x, y))) = a.iter().zip(&b).enumerate().find(|(_, (x, y))| x != y) {
        panic!("tick {i} differs:\n{x}\n{y}");
    }
}

// ---------------------------------------------------------------------------------------------
// Issue 19: MAVLink 2 signing, source filtering, attention telemetry.

/// Sets `key = value` (TOML text) in `[section]` of the config at `path`: replaces the key's
/// line in that section, or adds it after the section's header.
fn set_cfg(path: &Path, section: &str, key: &str, value: &str) {
    let text = std::fs::read_to_string(path).unwrap();
    let header = format!("[{section}]");
    let (mut out, mut in_section, mut done) = (String::new(), false, false);
    for l in text.lines() {
        if l.starts_with('[') {
            if in_section && !done {
                out.push_str(&format!("{key} = {value}\n"));
                done = true;
            }
            in_section = l.trim() == header;
        }
        if in_section && !done && l.split('=').next().is_some_and(|k| k.trim() == key) {
            out.push_str(&format!("{key} = {value}\n"));
            done = true;
            continue;
        }
        out.push_str(l);
        out.push('\n');
    }
    if in_section && !done {
        out.push_str(&format!("{key} = {value}\n"));
        done = true;
    }
    assert!(done, "no [{section}] in {}", path.display());
    std::fs::write(path, out).unwrap();
}

/// Writes a signing key file (mode 600) holding `key`'s 64 hex digits.
fn key_file(dir: &Path, name: &str, key: [u8; 32]) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let p = dir.join(name);
    std::fs::write(&p, gril_pilot::link::SigningKey(key).to_hex()).unwrap();
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
    p
}

/// `key = value` numbers of the summary's `signing` line: validly signed, unsigned, bad
/// signature, replayed.
fn signing_counts(out: &str) -> [u64; 4] {
    let line = out.lines().find(|l| l.trim_start().starts_with("signing ")).unwrap_or_else(|| panic!("no signing line:\n{out}"));
    let nums: Vec<u64> = line.split(|c: char| !c.is_ascii_digit()).filter(|s| !s.is_empty()).filter_map(|s| s.parse().ok()).collect();
    assert_eq!(nums.len(), 4, "{line}");
    [nums[0], nums[1], nums[2], nums[3]]
}

/// A model whose gaze and action follow the image (so the attention telemetry carries values
/// that change from frame to frame).
fn image_following_model() -> TestModelSpec {
    let mut s = TestModelSpec::new(Method::Gril, 32, 32);
    s.action_weights = [[0.3, 0.0, 0.2, 0.0], [0.0, 0.0, -0.2, 0.1], [0.0, 0.0, 0.1, 0.0]];
    s.action_bias = [-0.1, 0.2, 0.0, 0.0];
    s.gaze_weights = [[0.6, -0.3], [-0.4, 0.5], [0.2, 0.2]];
    s.gaze_bias = [0.0, 0.1];
    s
}

/// `gril-pilot signing setup` gives a fresh key to gril-sim's flight stack (SETUP_SIGNING);
/// from then on the stack signs everything and ignores unsigned frames, and the pilot flies it
/// signed with `require_signed`: every frame it accepted was validly signed, none was refused.
/// The same flight checks the attention telemetry: every GAZE_X/GAZE_Y/ACT_* sample the pilot
/// sent (its .tlog, read with the viewer's reader) equals the model's outputs for the frame
/// the sample names (the tick log), at most 20 per wall second (the rate set); pymavlink finds
/// them in the .tlog; and the viewer draws the trace.
#[test]
fn signing_setup_then_a_signed_flight_with_attention_telemetry() {
    let _serial = serial();
    let dir = tmpdir("signed");
    let sim = start_sim(&dir, &["--lockstep", "--start", "eval:2", "--max-time-s", "15"]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &image_following_model(), true);
    let key = dir.join("fc.key");
    let k = Command::new(bin("gril-pilot")).args(["signing", "keygen", "--out"]).arg(&key).output().unwrap();
    assert!(k.status.success(), "{}", String::from_utf8_lossy(&k.stderr));
    {
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(std::fs::metadata(&key).unwrap().permissions().mode() & 0o777, 0o600);
    }
    let again = Command::new(bin("gril-pilot")).args(["signing", "keygen", "--out"]).arg(&key).output().unwrap();
    assert!(!again.status.success(), "keygen must not overwrite a key without --force");
    set_cfg(&cfg, "link", "signing_key_file", &format!("{:?}", key.display().to_string()));
    // 20 Hz: lockstep with this small model flies the 15 s in a few wall seconds.
    set_cfg(&cfg, "link", "attention_rate_hz", "20.0");
    let setup = Command::new(bin("gril-pilot")).args(["signing", "setup", "--config"]).arg(&cfg).env("RUST_LOG", "warn").output().unwrap();
    let setup_out = String::from_utf8_lossy(&setup.stdout).into_owned() + &String::from_utf8_lossy(&setup.stderr);
    assert!(setup.status.success(), "signing setup failed:\n{setup_out}");
    assert!(setup_out.contains("signs with the key now"), "{setup_out}");
    let pilot = start_pilot(&cfg);
    let o = collect(&dir, sim, pilot, Duration::from_secs(120));
    no_panic(&o);
    let st = states(&o);
    assert!(st.iter().any(|s| s.starts_with("NOMINAL")), "the signed pilot flew: {st:?}\n{}", o.pilot_out);
    let [ok, unsigned, bad, replayed] = signing_counts(&o.pilot_out);
    assert!(ok > 500, "{ok} validly signed frames");
    assert_eq!((unsigned, bad, replayed), (0, 0, 0), "everything the flight stack sent was signed:\n{}", o.pilot_out);
    // Attention: what went on the wire is what the model computed for that frame.
    let points = gril_pilot::attention::read_tlog(&o.tlog_path).unwrap();
    let sent: Vec<_> = points.iter().filter(|p| p.source.1 == 191).collect();
    assert!(sent.len() >= 10, "{} attention samples sent", sent.len());
    let col = |t: &std::collections::HashMap<String, String>, c: &str| t[c].parse::<f32>().ok();
    let mut matched = 0;
    for p in &sent {
        let gaze = p.gaze.expect("a GRIL model sends its gaze");
        let tick = o
            .ticks
            .iter()
            .find(|t| {
                col(t, "frame_capture_s").is_some_and(|c| ((c as f64 * 1e3).round() as i64 - i64::from(p.time_boot_ms)).abs() <= 1)
                    && col(t, "gaze_x").is_some()
            })
            .unwrap_or_else(|| panic!("no tick with the frame of sample {p:?}"));
        let want = [col(tick, "gaze_x"), col(tick, "gaze_y"), col(tick, "act_roll"), col(tick, "act_pitch"), col(tick, "act_yaw_rate"), col(tick, "act_throttle")];
        let got = [Some(gaze[0]), Some(gaze[1]), p.action[0], p.action[1], p.action[2], p.action[3]];
        for (w, g) in want.iter().zip(got) {
            assert!((w.unwrap() - g.unwrap()).abs() < 1e-4, "sample {p:?} vs tick {tick:?}");
        }
        matched += 1;
    }
    let distinct: std::collections::BTreeSet<i64> = sent.iter().map(|p| (p.gaze.unwrap()[0] * 1e4) as i64).collect();
    assert!(distinct.len() > 3, "the gaze moved with the image: {distinct:?}");
    for w in sent.windows(2) {
        let dt_s = (w[1].unix_us - w[0].unix_us) as f64 * 1e-6;
        assert!(dt_s > 0.045, "two samples {dt_s:.3} s apart: over the 20 Hz rate");
    }
    eprintln!("attention: {matched} samples checked against the tick log");
    // A tool nobody here wrote reads them from the log.
    let py = python();
    let status = Command::new(&py)
        .arg(root().join("hil_tests/check_tlog.py"))
        .arg(&o.tlog_path)
        .args(["--quiet", "--min-named", "GAZE_X=10", "--min-named", "GAZE_Y=10", "--min-named", "ACT_YAW=10"])
        .status()
        .unwrap_or_else(|e| panic!("cannot run {py}: {e} (scripts/test.sh sets GRIL_PYTHON)"));
    assert!(status.success(), "pymavlink did not find the attention telemetry in {}", o.tlog_path.display());
    // The viewer reads the same log.
    let view = dir.join("view");
    let v = Command::new(bin("gril-pilot")).args(["gaze-view", "--tlog"]).arg(&o.tlog_path).arg("--out").arg(&view).output().unwrap();
    assert!(v.status.success(), "{}", String::from_utf8_lossy(&v.stderr));
    assert!(view.join("trace.png").exists() && view.join("attention.csv").exists());
}

/// A pilot holding another key than the flight stack's refuses to fly, with an error that
/// says why and what to do.
#[test]
fn a_wrong_key_is_refused_with_a_clear_error() {
    let _serial = serial();
    let dir = tmpdir("wrong_key");
    let fc_key = key_file(&dir, "fc.key", [7; 32]);
    let sim = start_sim(&dir, &["--lockstep", "--start", "eval:2", "--max-time-s", "10", "--signing-key-file", &fc_key.display().to_string()]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &forward_model(), true);
    let ours = key_file(&dir, "pilot.key", [9; 32]);
    set_cfg(&cfg, "link", "signing_key_file", &format!("{:?}", ours.display().to_string()));
    set_cfg(&cfg, "link", "connect_timeout_s", "3.0");
    let mut pilot = start_pilot(&cfg);
    let status = wait(&mut pilot, Duration::from_secs(30)).expect("the pilot gives up");
    let mut out = String::new();
    pilot.stderr.take().unwrap().read_to_string(&mut out).unwrap();
    let mut sim = sim;
    let _ = sim.child.kill();
    let _ = sim.child.wait();
    assert!(!status.success(), "a pilot with the wrong key must not fly:\n{out}");
    assert!(out.contains("bad signature") && out.contains("another key"), "{out}");
    assert!(!out.contains("panicked"), "{out}");
    // A key file others can read is refused before anything is sent.
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(&ours, std::fs::Permissions::from_mode(0o644)).unwrap();
    let check = Command::new(bin("gril-pilot")).args(["check", "--config"]).arg(&cfg).output().unwrap();
    let text = String::from_utf8_lossy(&check.stderr);
    assert!(!check.status.success() && text.contains("link.signing_key_file") && text.contains("chmod 600"), "{text}");
}

/// What a man in the middle injects into the flight stack's stream to the pilot.
#[derive(Default, Debug, Clone, Copy)]
struct Injected {
    unsigned: u64,
    replayed: u64,
    foreign: u64,
}

/// A TCP man in the middle between the pilot and gril-sim's flight stack: forwards every
/// byte both ways, and every 20th frame to the pilot adds (a) an unsigned HEARTBEAT "from the
/// FC" in ALT_HOLD, armed (a takeover, were it believed), (b) a replay of the FC's first signed
/// HEARTBEAT (disarmed, STABILIZE), (c) a HEARTBEAT in ALT_HOLD and an ATTITUDE rolled 1 rad
/// from system 42, validly signed with the key (a second vehicle that holds it).
fn start_mitm(upstream: String, key: [u8; 32]) -> (String, std::sync::Arc<std::sync::Mutex<Injected>>) {
    use gril_pilot::link::signing::{now_timestamp, Signer};
    use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw};
    use std::io::Write;
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let stats = std::sync::Arc::new(std::sync::Mutex::new(Injected::default()));
    let st = stats.clone();
    std::thread::spawn(move || {
        let Ok((mut pilot, _)) = listener.accept() else { return };
        let fc = std::net::TcpStream::connect(&upstream).unwrap();
        let (mut p_rx, mut fc_tx) = (pilot.try_clone().unwrap(), fc.try_clone().unwrap());
        std::thread::spawn(move || {
            let _ = std::io::copy(&mut p_rx, &mut fc_tx);
        });
        let mut reader = mavlink::MavlinkReader::new(fc);
        let hb = |mode: u32, armed: bool| {
            let mut base = apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
            if armed {
                base |= apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
            }
            MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
                custom_mode: mode,
                mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
                autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
                base_mode: base,
                system_status: apm::MavState::MAV_STATE_ACTIVE,
                mavlink_version: 3,
            })
        };
        let mut signer = Signer::new(gril_pilot::link::SigningKey(key), 0);
        let mut first_hb: Option<Vec<u8>> = None;
        let mut n = 0u64;
        loop {
            let raw = match reader.read_any_raw_message::<MavMessage>() {
                Ok(MAVLinkMessageRaw::V2(r)) => r,
                Ok(_) | Err(mavlink::error::MessageReadError::Parse(_)) => continue,
                Err(_) => return,
            };
            if raw.message_id() == 0 && first_hb.is_none() {
                first_hb = Some(raw.raw_bytes().to_vec());
            }
            if pilot.write_all(raw.raw_bytes()).is_err() {
                return;
            }
            n += 1;
            if n % 20 != 0 {
                continue;
            }
            let mut out: Vec<u8> = Vec::new();
            let mut r = MAVLinkV2MessageRaw::new();
            r.serialize_message(MavHeader { system_id: 1, component_id: 1, sequence: 0 }, &hb(2, true));
            out.extend_from_slice(r.raw_bytes());
            if let Some(b) = &first_hb {
                out.extend_from_slice(b);
            }
            let h42 = MavHeader { system_id: 42, component_id: 1, sequence: 0 };
            signer.serialize_signed(&mut r, h42, &hb(2, true), now_timestamp());
            out.extend_from_slice(r.raw_bytes());
            let att = MavMessage::ATTITUDE(apm::ATTITUDE_DATA { time_boot_ms: 1, roll: 1.0, ..apm::ATTITUDE_DATA::DEFAULT });
            signer.serialize_signed(&mut r, h42, &att, now_timestamp());
            out.extend_from_slice(r.raw_bytes());
            if pilot.write_all(&out).is_err() {
                return;
            }
            let mut s = st.lock().unwrap();
            s.unsigned += 1;
            s.replayed += u64::from(first_hb.is_some());
            s.foreign += 2;
        }
    });
    (addr, stats)
}

/// Issue 19's attacks on a signed link, through a man in the middle (see [`start_mitm`]): an
/// unsigned takeover heartbeat, a replayed heartbeat of the FC and a second (validly signed)
/// system's HEARTBEAT and ATTITUDE. None changes the pilot's state: it flies its mission to
/// the end with no takeover, counts each kind, and reports them (log and STATUSTEXT). The model
/// has no gaze head (BC): its attention telemetry carries the action only.
#[test]
fn a_man_in_the_middle_cannot_steer_the_signed_pilot() {
    let _serial = serial();
    let dir = tmpdir("mitm");
    let key = [0x5a; 32];
    let fc_key = key_file(&dir, "fc.key", key);
    let mut sim = start_sim(&dir, &["--lockstep", "--start", "eval:2", "--max-time-s", "12", "--signing-key-file", &fc_key.display().to_string()]);
    let (mitm, injected) = start_mitm(sim.mav.clone(), key);
    let upstream = std::mem::replace(&mut sim.mav, mitm);
    let bc = TestModelSpec::constant_action(Method::Bc, 32, 32, [0.0, 0.2027, 0.0, 0.0]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &bc, true);
    set_cfg(&cfg, "link", "signing_key_file", &format!("{:?}", fc_key.display().to_string()));
    let pilot = start_pilot(&cfg);
    let o = collect(&dir, sim, pilot, Duration::from_secs(120));
    no_panic(&o);
    let inj = *injected.lock().unwrap();
    eprintln!("injected via {upstream}: {inj:?}");
    assert!(inj.unsigned >= 5 && inj.replayed >= 5 && inj.foreign >= 10, "{inj:?}");
    let st = states(&o);
    assert!(st.iter().any(|s| s.starts_with("NOMINAL")), "{st:?}");
    assert!(!st.iter().any(|s| s.starts_with("PILOT_OVERRIDE")), "a forged frame took the pilot over: {st:?}\n{}", o.pilot_out);
    let nominal = o.ticks.iter().filter(|t| t["failsafe_state"] == "NOMINAL").count();
    assert!(nominal > 100, "the policy flew on through the injections: {nominal} ticks");
    let [ok, unsigned, bad, replayed] = signing_counts(&o.pilot_out);
    assert!(ok > 500 && bad == 0, "{}", o.pilot_out);
    assert!(unsigned >= inj.unsigned.saturating_sub(2) && unsigned <= inj.unsigned, "unsigned {unsigned} of {inj:?}");
    assert!(replayed >= inj.replayed.saturating_sub(2) && replayed <= inj.replayed, "replayed {replayed} of {inj:?}");
    let foreign: u64 = o
        .pilot_out
        .lines()
        .find(|l| l.trim_start().starts_with("link "))
        .and_then(|l| l.split(" foreign dropped").next()?.rsplit(' ').next()?.parse().ok())
        .expect("link line");
    eprintln!("the pilot counted {ok} validly signed, {unsigned} unsigned, {replayed} replayed, {foreign} foreign dropped");
    assert!(foreign >= inj.foreign.saturating_sub(4), "{foreign} foreign dropped of {inj:?}");
    assert!(o.pilot_out.contains("ignored") && o.pilot_out.contains("replayed frames since the last report"), "{}", o.pilot_out);
    let told = o.tlog.iter().any(|(fc, m)| !fc && matches!(m, MavMessage::STATUSTEXT(t) if t.text.to_str().unwrap_or("").starts_with("GRIL ignored")));
    assert!(told, "the ground station was told (STATUSTEXT)");
    // No gaze head: actions only.
    let points = gril_pilot::attention::read_tlog(&o.tlog_path).unwrap();
    let sent: Vec<_> = points.iter().filter(|p| p.source.1 == 191).collect();
    assert!(!sent.is_empty() && sent.iter().all(|p| p.gaze.is_none() && p.action.iter().all(|a| a.is_some())), "{sent:?}");
}

// ---------------------------------------------------------------------------------------------
// Issue 17: flight-log durability.

/// The newest file with extension `ext` in `dir`.
fn newest(dir: &Path, ext: &str) -> PathBuf {
    std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(ext))
        .max()
        .unwrap_or_else(|| panic!("no {ext} in {}", dir.display()))
}

/// `kill -9` of the pilot in flight (no flush, no goodbye): the .tlog and the tick log lose at
/// most the last second (they are flushed every 0.5 s of wall time), what remains opens in
/// pymavlink, and the tick log ends where the .tlog's setpoints do.
#[test]
fn kill_9_in_flight_loses_at_most_a_second_of_the_flight_log() {
    let _serial = serial();
    let dir = tmpdir("kill9_log");
    let mut sim = start_sim(&dir, &["--start", "eval:2", "--max-time-s", "40"]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &forward_model(), false);
    let mut pilot = start_pilot(&cfg);
    // Drain the pilot's output (it must not block on a full pipe while we wait).
    let (out, err) = (pilot.stdout.take().unwrap(), pilot.stderr.take().unwrap());
    for mut r in [Box::new(out) as Box<dyn Read + Send>, Box::new(err)] {
        std::thread::spawn(move || std::io::copy(&mut r, &mut std::io::sink()));
    }
    std::thread::sleep(Duration::from_secs(12)); // take-off (~4 s), then the policy flies
    let _ = pilot.kill(); // SIGKILL
    let killed_us = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_micros() as u64;
    let _ = pilot.wait();
    let _ = sim.child.kill();
    let _ = sim.child.wait();
    let logs = dir.join("logs");
    let tlog = newest(&logs, ".tlog");
    let times = tlog_record_times_us(&tlog);
    assert!(times.len() > 500, "{} records", times.len());
    let lost_s = (killed_us - *times.last().unwrap()) as f64 * 1e-6;
    eprintln!("kill -9: the .tlog's last record is {lost_s:.3} s before the kill ({} records)", times.len());
    assert!((0.0..=1.0).contains(&lost_s), "the .tlog lost {lost_s:.3} s");
    let status = Command::new(python()).arg(root().join("hil_tests/check_tlog.py")).arg(&tlog).arg("--quiet").status().unwrap();
    assert!(status.success(), "pymavlink could not read the .tlog of a killed pilot");
    // The tick log ends within a second of the newest setpoint in the .tlog (both stamped with
    // the frame's capture time).
    let ticks = read_ticks(&newest(&logs, ".ticks.csv"));
    assert!(ticks.iter().any(|t| t["failsafe_state"] == "NOMINAL"), "the policy was flying when killed");
    let last_capture_s: f64 = ticks.iter().rev().find_map(|t| t["frame_capture_s"].parse().ok()).expect("a tick with a frame");
    let newest_sp_s = read_tlog(&tlog)
        .iter()
        .filter_map(|(fc, m)| match (fc, m) {
            (false, MavMessage::SET_ATTITUDE_TARGET(t)) => Some(f64::from(t.time_boot_ms) * 1e-3),
            _ => None,
        })
        .fold(0.0, f64::max);
    eprintln!("kill -9: tick log to {last_capture_s:.3} s, setpoints in the .tlog to {newest_sp_s:.3} s (frame time)");
    assert!((newest_sp_s - last_capture_s).abs() <= 1.0, "tick log {last_capture_s} s vs .tlog {newest_sp_s} s");
}

/// A full disk, simulated with RLIMIT_FSIZE (`ulimit -f 40`: every log file stops at 40 KiB
/// and further writes fail with EFBIG, as they would with ENOSPC; SIGXFSZ ignored, as a
/// deployment's full disk sends none): the pilot flies on to the end of its mission, says so
/// once (log line and STATUSTEXT), and counts the failed writes in its summary.
#[test]
fn a_full_disk_does_not_stop_the_flight_and_is_said_once() {
    let _serial = serial();
    let dir = tmpdir("full_disk");
    let sim = start_sim(&dir, &["--start", "eval:2", "--max-time-s", "16"]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &forward_model(), false);
    let pilot = Command::new("bash")
        .args(["-c", "trap '' XFSZ; ulimit -f 40; exec \"$0\" fly --config \"$1\""])
        .arg(bin("gril-pilot"))
        .arg(&cfg)
        .env("RUST_LOG", "info")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    let o = collect(&dir, sim, pilot, Duration::from_secs(60));
    no_panic(&o);
    let said = o.pilot_out.matches("flight log: writing failed").count();
    assert_eq!(said, 1, "said once:\n{}", o.pilot_out);
    let errors: u64 = o
        .pilot_out
        .lines()
        .find(|l| l.trim_start().starts_with("errors "))
        .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
        .unwrap_or_else(|| panic!("no errors line:\n{}", o.pilot_out));
    eprintln!("full disk: {errors} failed log writes counted, the flight went on");
    assert!(errors > 10, "{errors} failed writes counted");
    assert!(std::fs::metadata(&o.tlog_path).unwrap().len() <= 40 * 1024, "the limit held");
    // The vehicle flew the whole episode: the world saw it fly on after the log filled.
    let flight_s = o.episode["flight_time_s"].as_f64().unwrap_or(0.0);
    assert!(flight_s > 10.0, "flown {flight_s:.1} s of the 16 s episode");
    assert!(o.pilot_out.contains("engaged"), "{}", o.pilot_out);
}

// ---------------------------------------------------------------------------------------------
// Issue 17: faults the flight stack and the camera really have, in real time (as on a vehicle):
// gril-sim injects them (`gril-sim serve --help`, "Fault:"), the pilot is the shipped binary.

/// Runs a real-time scenario from eval start 2 with the constant forward model; returns the outputs.
fn realtime(name: &str, sim_args: &[&str]) -> Outputs {
    realtime_with(name, sim_args, &[])
}

/// [`realtime`] with `extra` lines appended to the pilot's `[link]` section.
fn realtime_with(name: &str, sim_args: &[&str], extra_link: &[&str]) -> Outputs {
    let _serial = serial();
    let dir = tmpdir(name);
    let mut args = vec!["--start", "eval:2"];
    args.extend_from_slice(sim_args);
    let sim = start_sim(&dir, &args);
    let (cfg, _, _) = pilot_config(&dir, &sim, &forward_model(), false);
    if !extra_link.is_empty() {
        let text = std::fs::read_to_string(&cfg).unwrap();
        let text = text.replacen("[link]\n", &format!("[link]\n{}\n", extra_link.join("\n")), 1);
        std::fs::write(&cfg, text).unwrap();
    }
    let pilot = start_pilot(&cfg);
    let o = collect(&dir, sim, pilot, Duration::from_secs(120));
    // The figures of the scenario (shown with --nocapture, and with a failure).
    let summary: Vec<&str> = o.pilot_out.lines().skip_while(|l| !l.starts_with("gril-pilot flight summary")).take_while(|l| !l.contains("tick log")).collect();
    println!("{name}:\n{}{}", o.sim_out, summary.join("\n"));
    o
}

/// The number before `label` on the summary line that starts with `line` (e.g. `frames`,
/// `out of order`).
fn summary_count(o: &Outputs, line: &str, label: &str) -> u64 {
    let l = o
        .pilot_out
        .lines()
        .find(|l| l.trim_start().starts_with(line))
        .unwrap_or_else(|| panic!("no {line} line in the summary:\n{}", o.pilot_out));
    let before = l.split(label).next().unwrap_or_else(|| panic!("no {label} in {l}"));
    assert_ne!(before.len(), l.len(), "no {label} in {l}");
    before.split(|c: char| !c.is_ascii_digit()).filter(|w| !w.is_empty()).last().unwrap().parse().unwrap()
}

/// The ticks of the episode itself (its world stops at the outcome; after that the camera
/// stops, which is a stale frame of its own): by the newest frame's capture time, i.e. the
/// simulator's clock, as in `garbage_bytes_on_the_link_do_not_disturb_the_flight`.
fn during_episode(o: &Outputs) -> Vec<std::collections::HashMap<String, String>> {
    let end_s = o.episode["duration_s"].as_f64().unwrap();
    o.ticks.iter().filter(|t| t["frame_capture_s"].parse::<f64>().unwrap_or(0.0) < end_s - 0.2).cloned().collect()
}

#[test]
fn camera_clock_running_back_costs_one_stale_hold_then_the_policy_flies_on() {
    // At 4 s the camera's clock runs back 5 s (a camera restart). Frames stamped before the
    // last flown one are not flown while it is fresh; once it is stale (0.3 s), the stale-frame
    // failsafe holds level and the pilot follows the camera's new time: the policy flies again.
    let o = realtime("cam_clock_back", &["--max-time-s", "14", "--fault-camera-clock-back-s", "4"]);
    no_panic(&o);
    let st = states(&o);
    let i = st.iter().position(|s| s == "HOLD:stale_frame").unwrap_or_else(|| panic!("states {st:?}\n{}", o.pilot_out));
    assert!(st[..i].iter().any(|s| s.starts_with("NOMINAL")), "flew before the fault: {st:?}");
    assert!(st[i + 1].starts_with("NOMINAL"), "the policy flies again after the reset: {st:?}");
    assert_eq!(summary_count(&o, "frames", "camera clock resets"), 1, "{}", o.pilot_out);
    // About stale_frame_s of frames at 15 Hz were dropped, not flown.
    let dropped = summary_count(&o, "frames", "out of order");
    assert!((2..=10).contains(&dropped), "{dropped} out-of-order frames:\n{}", o.pilot_out);
    // The clock ran back 5 s less the time the pilot waited for an in-order frame.
    let back: f64 = o.pilot_out.split("camera: its clock ran back ").nth(1).and_then(|r| r.split(' ').next()?.parse().ok()).unwrap_or_else(|| panic!("{}", o.pilot_out));
    assert!((4.5..=5.0).contains(&back), "ran back {back} s");
    assert_ne!(o.episode["outcome"], "collision", "{}", o.episode["outcome"]);
}

#[test]
fn a_camera_that_sends_every_frame_twice_flies_each_frame_once() {
    let o = realtime("cam_repeat", &["--max-time-s", "10", "--fault-camera-repeat"]);
    no_panic(&o);
    let ticks = during_episode(&o);
    let st = states(&Outputs { ticks: ticks.clone(), ..o });
    assert!(st.iter().any(|s| s.starts_with("NOMINAL")), "{st:?}");
    assert!(!st.iter().any(|s| s.starts_with("HOLD") || s.starts_with("LINK_LOST")), "{st:?}");
    // Each frame the policy flew, it flew once.
    let seqs: Vec<&String> = ticks.iter().filter(|t| !t["infer_ms"].is_empty()).map(|t| &t["frame_seq"]).collect();
    let unique: std::collections::HashSet<_> = seqs.iter().collect();
    assert!(seqs.len() > 60, "{} inferences", seqs.len());
    assert_eq!(unique.len(), seqs.len(), "a frame was flown twice");
}

#[test]
fn a_2_hz_camera_is_said_and_never_flown_stale_then_the_pilot_lands() {
    // Every frame is older than failsafe.stale_frame_s (0.3 s) before the next comes: the
    // failsafe holds level in every period, recovers max_recoveries (3) times, then lands; the
    // pilot says why.
    let o = realtime("cam_2hz", &["--max-time-s", "20", "--camera-hz", "2"]);
    no_panic(&o);
    let st = states(&o);
    assert!(st.iter().any(|s| s == "HOLD:stale_frame"), "{st:?}");
    assert!(st.iter().any(|s| s.starts_with("LAND")), "{st:?}\n{}", o.pilot_out);
    assert!(fc_modes(&o).contains(&9), "the FC was put in LAND: {:?}", fc_modes(&o));
    assert!(summary_count(&o, "frames", "low-rate warnings") >= 1, "{}", o.pilot_out);
    assert!(o.pilot_out.contains("camera: 2.0 frames/s, below 3.3"), "{}", o.pilot_out);
    for t in o.ticks.iter().filter(|t| t["failsafe_state"] == "NOMINAL" && !t["infer_ms"].is_empty()) {
        let age: f64 = t["frame_age_s"].parse().unwrap();
        assert!(age <= 0.3, "the policy flew a frame {age} s old");
    }
    assert_ne!(o.episode["outcome"], "collision", "{}", o.episode["outcome"]);
}

#[test]
fn a_slow_lossy_link_200_ms_and_20_percent_loss_keeps_the_policy_flying() {
    // Every message, both ways, 200 ms late and lost with probability 0.2: heartbeats (1 Hz)
    // are lost twice in a row now and then, the telemetry (20 Hz) keeps arriving, so the link
    // is alive; the setpoint stream reaches the flight stack at about 40 Hz, late.
    // A command and its COMMAND_ACK both get through with probability 0.8^2 = 0.64, so the
    // default 3 retries lose a command 0.36^4 = 1.7 % of the time, and the handshake sends
    // several (modes, arming, takeoff, message intervals): a CI run of 2026-12-24 failed to
    // arm that way (no COMMAND_ACK after 4 attempts). On a link this lossy an engineer raises
    // the retries: with 10, 0.36^11 is 1e-5 per command.
    let o = realtime_with(
        "link_slow_lossy",
        &["--max-time-s", "14", "--fault-link-delay-ms", "200", "--fault-link-loss", "0.2"],
        &["command_retries = 10"],
    );
    no_panic(&o);
    let line = o.sim_out.lines().find(|l| l.contains("link fault")).unwrap_or_else(|| panic!("{}", o.sim_out));
    let lost: Vec<u64> = line.rsplit(':').next().unwrap().split(|c: char| !c.is_ascii_digit()).filter(|w| !w.is_empty()).map(|w| w.parse().unwrap()).collect();
    assert!(lost.len() == 2 && lost[0] > 20 && lost[1] > 20, "{line}");
    let ticks = during_episode(&o);
    let (out, ep) = (o.pilot_out.clone(), o.episode["outcome"].to_string() + " " + &o.episode["duration_s"].to_string());
    let st = states(&Outputs { ticks, ..o });
    assert!(st.iter().any(|s| s.starts_with("NOMINAL")), "{st:?}");
    assert!(!st.iter().any(|s| s.starts_with("HOLD") || s.starts_with("LINK_LOST") || s.starts_with("PILOT")), "{st:?} {ep}\n{out}");
}

#[test]
fn a_flight_controller_reboot_in_flight_is_never_armed_or_commanded_again() {
    // At 5 s the flight controller loses power (the motors stop: the vehicle falls) and boots
    // again 3 s later, disarmed in STABILIZE. The pilot sees the link go (LINK_LOST, level
    // setpoints to nobody), then a flight controller that is not armed and not in its mode:
    // someone else's now. It must never arm it, switch its mode or stream setpoints to it.
    let o = realtime("fc_reboot", &["--max-time-s", "30", "--fault-fc-reboot-s", "5", "--linger-s", "8"]);
    assert!(!o.pilot_out.contains("panicked"), "{}", o.pilot_out);
    let st = states(&o);
    let lost = st.iter().position(|s| s.starts_with("LINK_LOST")).unwrap_or_else(|| panic!("{st:?}\n{}", o.pilot_out));
    assert!(st[lost + 1..].iter().any(|s| s.starts_with("PILOT_OVERRIDE")), "{st:?}");
    // What the flight stack received once it had booted again: no arm, no mode change; at most
    // a setpoint or two of the level stream that were on their way before its first heartbeat
    // reached the pilot (a STABILIZE flight controller ignores them).
    let line = o.sim_out.lines().find(|l| l.contains("rebooted at")).unwrap_or_else(|| panic!("{}", o.sim_out));
    let n: Vec<u64> = line.rsplit("sent").next().unwrap().split(|c: char| !c.is_ascii_digit()).filter(|w| !w.is_empty()).map(|w| w.parse().unwrap()).collect();
    assert!(n.len() == 3 && n[0] <= 2 && n[1] == 0 && n[2] == 0, "{line}\n{}", o.pilot_out);
    // In the pilot's own log order: after the first heartbeat of the rebooted flight controller
    // (STABILIZE, disarmed, after the flight in GUIDED_NOGPS), nothing that commands at all.
    let flying = o
        .tlog
        .iter()
        .rposition(|(fc, m)| *fc && matches!(m, MavMessage::HEARTBEAT(h) if h.custom_mode == 20))
        .expect("heartbeats in GUIDED_NOGPS");
    let first = flying
        + o.tlog[flying..]
            .iter()
            .position(|(fc, m)| *fc && matches!(m, MavMessage::HEARTBEAT(h) if h.custom_mode == 0))
            .expect("a heartbeat of the rebooted flight controller in the log");
    let commands = o.tlog[first..]
        .iter()
        .filter(|(fc, m)| !fc && matches!(m, MavMessage::SET_ATTITUDE_TARGET(_) | MavMessage::COMMAND_LONG(_)))
        .count();
    assert_eq!(commands, 0, "commands to the rebooted flight controller");
}

#[test]
fn the_wall_clock_set_back_an_hour_in_flight_does_not_touch_the_loop() {
    // The pilot runs with a shim (hil_tests/clock_jump_shim.c, LD_PRELOAD) that sets its wall
    // clock back an hour 9 s after it started, in flight. The loop runs on the monotonic clock:
    // the flight goes on as before (no hold, no link loss, the setpoint stream at its rate). The
    // .tlog keeps the wall clock's time of each record (the .tlog convention), so it shows the
    // jump: that is how this test knows the jump happened.
    let _serial = serial();
    let dir = tmpdir("clock_jump");
    let shim = dir.join("libclockjump.so");
    let cc = std::env::var("CC").unwrap_or_else(|_| "cc".into());
    let built = Command::new(&cc)
        .args(["-shared", "-fPIC", "-O2", "-o"])
        .arg(&shim)
        .arg(root().join("hil_tests/clock_jump_shim.c"))
        .arg("-ldl")
        .status()
        .unwrap_or_else(|e| panic!("C compiler {cc}: {e}"));
    assert!(built.success(), "building the clock shim failed");
    let sim = start_sim(&dir, &["--start", "eval:2", "--max-time-s", "16"]);
    let (cfg, _, _) = pilot_config(&dir, &sim, &forward_model(), false);
    let pilot = Command::new(bin("gril-pilot"))
        .args(["fly", "--config"])
        .arg(&cfg)
        .env("RUST_LOG", "info")
        .env("LD_PRELOAD", &shim)
        .env("GRIL_CLOCK_JUMP_AFTER_S", "9")
        .env("GRIL_CLOCK_JUMP_S", "3600")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn gril-pilot");
    let o = collect(&dir, sim, pilot, Duration::from_secs(120));
    no_panic(&o);
    let times = tlog_record_times_us(&o.tlog_path);
    let jumps: Vec<(usize, u64)> =
        times.windows(2).enumerate().filter(|(_, w)| w[1] + 1_000_000 < w[0]).map(|(i, w)| (i + 1, w[0] - w[1])).collect();
    assert_eq!(jumps.len(), 1, "one jump back of the wall clock in the .tlog: {jumps:?}");
    let (at, back_us) = jumps[0];
    assert!((3_590_000_000..=3_600_100_000).contains(&back_us), "set back {back_us} us");
    // The setpoint stream after the jump, on the new wall clock: at its rate (50 Hz).
    // SET_ATTITUDE_TARGET (id 82) records the pilot wrote (component id not the FC's 1), read
    // from the raw frames (MAVLink 2: id in bytes 7-9, component in byte 6; MAVLink 1: 5 and 4).
    let bytes = std::fs::read(&o.tlog_path).unwrap();
    let is_setpoint = |f: &[u8]| match f.first() {
        Some(0xFD) if f.len() > 9 => u32::from_le_bytes([f[7], f[8], f[9], 0]) == 82 && f[6] != 1,
        Some(0xFE) if f.len() > 5 => f[5] == 82 && f[4] != 1,
        _ => false,
    };
    let sp_after = gril_pilot::flightlog::tlog_records(&bytes).map_while(Result::ok).skip(at).filter(|(_, f)| is_setpoint(f)).count();
    let span_s = (times[times.len() - 1] - times[at]) as f64 * 1e-6;
    let rate = sp_after as f64 / span_s.max(1e-3);
    assert!(span_s > 3.0 && rate > 35.0 && rate < 70.0, "{sp_after} setpoints in {span_s:.1} s after the jump: {rate:.1} Hz");
    // The loop itself: the policy flew through the jump, nothing held or lost.
    let ticks = during_episode(&o);
    let st = states(&Outputs { ticks, ..o });
    assert!(st.iter().any(|s| s.starts_with("NOMINAL")), "{st:?}");
    assert!(!st.iter().any(|s| s.starts_with("HOLD") || s.starts_with("LINK_LOST")), "{st:?}");
}
