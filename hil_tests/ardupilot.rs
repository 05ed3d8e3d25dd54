//! Scenarios against real ArduCopter SITL (ArduPilot's own `arducopter` build): it flies our
//! quadrotor in the forest through `gril-sim json-backend` (ArduPilot's JSON physics
//! interface), and the real `gril-pilot fly` binary flies it over MAVLink on SERIAL0, as it
//! would a flight controller. Three processes over real sockets, in real time (SITL boots at
//! `--speedup 5`; the backend holds it to real time from arming).
//!
//! The build is found at `$GRIL_ARDUPILOT_SITL`, else at `../shared/peers/ardupilot-sitl` next
//! to the checkout; without one every scenario is skipped with a message saying so.

use std::io::Read;
use std::path::{Path, PathBuf};
use std::process::{Child, Command};
use std::time::{Duration, Instant};

use gril_pilot::policy::testmodel::{build_test_model, TestModelSpec};
use gril_pilot::policy::{sha256_hex, Method};
use gril_sim::ardupilot::process::{locate, InstancePorts};
use mavlink::dialects::ardupilotmega::{self as apm, MavMessage};
use mavlink::{MavConnection, MavHeader};

mod common;
use common::{python, relative_alts_m, banner_camera, bin, read_ticks, read_tlog, root, sigterm, spawn_sim, start_pilot, tmpdir, wait};

/// ArduCopter SITL, if this machine has it.
fn sitl_dir() -> Option<PathBuf> {
    match locate(None) {
        Ok(d) => Some(d),
        Err(e) => {
            eprintln!("SKIPPED (no real ArduCopter SITL here): {e}");
            None
        }
    }
}

/// One flight's processes: the JSON backend and ArduCopter (killed when dropped).
struct Ap {
    backend: Child,
    sitl: Child,
    ports: InstancePorts,
    cam: String,
    report: PathBuf,
}

impl Drop for Ap {
    fn drop(&mut self) {
        for c in [&mut self.sitl, &mut self.backend] {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Scenarios run one at a time: each is three real-time processes.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Starts the backend at `start` and ArduCopter SITL (copter.parm + the backend's parameters +
/// `params`) on a free instance.
fn start_ap(sitl: &Path, dir: &Path, start: &str, params: &[(&str, f64)]) -> Ap {
    start_ap_with(sitl, dir, start, params, &[])
}

/// [`start_ap`] with extra `gril-sim json-backend` arguments (fault injection).
fn start_ap_with(sitl: &Path, dir: &Path, start: &str, params: &[(&str, f64)], backend_args: &[&str]) -> Ap {
    let (ports, sock) = InstancePorts::claim(20..60).expect("a free SITL instance");
    drop(sock);
    let report = dir.join("episode.json");
    let (fdm, report_s) = (format!("127.0.0.1:{}", ports.fdm), report.display().to_string());
    // --linger-s: after a crash ArduCopter may never disarm the wreck; the episode (and its
    // report) still ends.
    let mut args = vec!["json-backend", "--seed", "7", "--start", start, "--camera", "127.0.0.1:0", "--fdm", &fdm, "--report", &report_s];
    if !backend_args.contains(&"--linger-s") {
        args.extend_from_slice(&["--linger-s", "30"]);
    }
    args.extend_from_slice(backend_args);
    let (backend, line) = spawn_sim(&args, "info");
    let cam = banner_camera(&line);
    let printed = Command::new(bin("gril-sim")).args(["json-backend", "--print-params"]).output().unwrap();
    let mut parm = String::from_utf8(printed.stdout).unwrap();
    for (k, v) in params {
        parm.push_str(&format!("{k} {v}\n"));
    }
    let work = dir.join("sitl");
    std::fs::create_dir_all(&work).unwrap();
    std::fs::write(work.join("gril.parm"), parm).unwrap();
    let log = std::fs::File::create(work.join("arducopter.log")).unwrap();
    let sitl_child = Command::new(sitl.join("arducopter"))
        .args(["--model", "JSON:127.0.0.1", "--speedup", "5", "--defaults"])
        .arg(format!("{},{}", sitl.join("copter.parm").display(), work.join("gril.parm").display()))
        .arg("-I")
        .arg(ports.instance.to_string())
        .current_dir(&work)
        .stdout(log.try_clone().unwrap())
        .stderr(log)
        .spawn()
        .expect("spawn arducopter");
    Ap { backend, sitl: sitl_child, ports, cam, report }
}

/// The pilot's config (config/sitl.toml, real time) pointed at `ap`, flying `model`
/// (`None`: the shipped GRIL, models/gril_int8.onnx) for `mission_s`.
fn pilot_config(dir: &Path, ap: &Ap, model: Option<&TestModelSpec>, mission_s: f64, edits: &[(&str, &str)]) -> PathBuf {
    let (model_path, sha) = match model {
        Some(spec) => {
            let p = dir.join("model.onnx");
            let bytes = build_test_model(spec);
            std::fs::write(&p, &bytes).unwrap();
            (p, Some(sha256_hex(&bytes)))
        }
        None => (root().join("models/gril_int8.onnx"), None),
    };
    let base = std::fs::read_to_string(root().join("config/sitl.toml")).unwrap();
    let mut cfg = String::new();
    let mut section = String::new();
    for l in base.lines() {
        if l.starts_with('[') {
            section = l.to_string();
        }
        let key = l.split('=').next().unwrap_or("").trim().to_string();
        let l2 = match (section.as_str(), key.as_str()) {
            ("[link]", "url") => format!("url = \"tcp:127.0.0.1:{}\"", ap.ports.serial0),
            ("[camera]", "url") => format!("url = \"http://{}/stream\"", ap.cam),
            ("[model]", "path") => format!("path = {:?}", model_path.display().to_string()),
            ("[model]", "sha256") => match &sha {
                Some(h) => format!("sha256 = \"{h}\""),
                None => l.to_string(),
            },
            ("[log]", "dir") => format!("dir = {:?}", dir.join("logs").display().to_string()),
            ("[failsafe]", "mission_max_s") => format!("mission_max_s = {mission_s}"),
            ("[sitl]", "lockstep") => "lockstep = false".to_string(),
            _ => l.to_string(),
        };
        cfg.push_str(&l2);
        cfg.push('\n');
    }
    for (from, to) in edits {
        assert!(cfg.contains(from), "config has no {from:?}");
        cfg = cfg.replace(from, to);
    }
    let path = dir.join("pilot.toml");
    std::fs::write(&path, cfg).unwrap();
    path
}

struct Flown {
    status: Option<std::process::ExitStatus>,
    out: String,
    episode: serde_json::Value,
    tlog: Vec<(bool, MavMessage)>,
    ticks: Vec<std::collections::HashMap<String, String>>,
}

/// Waits for the pilot (at most `limit`), then for the backend to end (it stops a second after
/// the motors are disarmed), and reads the logs and the episode report.
fn finish(dir: &Path, mut ap: Ap, mut pilot: Child, limit: Duration) -> Flown {
    let status = wait(&mut pilot, limit);
    let mut out = String::new();
    if let Some(mut o) = pilot.stdout.take() {
        let _ = o.read_to_string(&mut out);
    }
    if let Some(mut e) = pilot.stderr.take() {
        let _ = e.read_to_string(&mut out);
    }
    if wait(&mut ap.backend, Duration::from_secs(15)).is_none() {
        sigterm(&ap.backend);
    }
    let episode = std::fs::read_to_string(&ap.report)
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or(serde_json::Value::Null);
    let logs = dir.join("logs");
    let find = |ext: &str| -> Option<PathBuf> {
        std::fs::read_dir(&logs).ok()?.filter_map(|e| e.ok().map(|e| e.path())).find(|p| p.to_string_lossy().ends_with(ext))
    };
    let tlog = find(".tlog").map(|p| read_tlog(&p)).unwrap_or_default();
    let ticks = find(".ticks.csv").map(|p| read_ticks(&p)).unwrap_or_default();
    assert!(!out.contains("panicked"), "the pilot panicked:\n{out}");
    Flown { status, out, episode, tlog, ticks }
}

fn engaged_ticks(f: &Flown) -> usize {
    f.ticks.iter().filter(|t| t["failsafe_state"] == "NOMINAL").count()
}

fn fc_modes(f: &Flown) -> Vec<u32> {
    let mut v = Vec::new();
    for (from_fc, m) in &f.tlog {
        if let (true, MavMessage::HEARTBEAT(h)) = (from_fc, m) {
            if v.last() != Some(&h.custom_mode) {
                v.push(h.custom_mode);
            }
        }
    }
    v
}

/// Heights (m, up) from ArduCopter's LOCAL_POSITION_NED in the pilot's log.
fn heights(f: &Flown) -> Vec<f64> {
    f.tlog
        .iter()
        .filter_map(|(fc, m)| match (fc, m) {
            (true, MavMessage::LOCAL_POSITION_NED(p)) => Some(-f64::from(p.z)),
            _ => None,
        })
        .collect()
}

/// The nominal flight: the shipped GRIL (int8, tract) flies real ArduCopter in the forest from
/// eval:8. ArduCopter's own EKF, arming checks, GUIDED_NOGPS and LAND; our airframe, world and
/// camera. What is asserted is the flight, not its outcome (a real-time flight is not
/// reproducible): the pilot waited for readiness, armed, took off to its 3 m, flew the policy
/// with every setpoint accepted, landed at mission end and disarmed (or, after a crash, was
/// disarmed by ArduCopter's crash check); the world recorded the trajectory it flew.
#[test]
fn shipped_gril_flies_real_arducopter_in_the_forest_and_lands() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(sitl) = sitl_dir() else { return };
    let dir = tmpdir("ap_nominal");
    let ap = start_ap(&sitl, &dir, "eval:8", &[]);
    let cfg = pilot_config(&dir, &ap, None, 20.0, &[]);
    let pilot = start_pilot(&cfg);
    let f = finish(&dir, ap, pilot, Duration::from_secs(150));
    let crashed = f.episode["outcome"].as_str() == Some("collision");
    assert!(f.status.is_some_and(|s| s.success()), "{:?}\n{}", f.status, f.out);
    if crashed {
        // The wreck tips over and ArduCopter's crash check disarms it (see the wreck scenario):
        // a takeover for the pilot, before or after its mission-end LAND.
        assert!(f.out.contains("exit       taken over, then disarmed") || f.out.contains("exit       done"), "{}", f.out);
    } else {
        assert!(f.out.contains("exit       done"), "{}", f.out);
        assert!(f.out.contains("(0 refused)"), "every setpoint accepted:\n{}", f.out);
    }
    assert!(f.out.contains("take-off complete"), "{}", f.out);
    let modes = fc_modes(&f);
    // A crash before the mission's end is disarmed by ArduCopter's crash check (a takeover):
    // then the pilot never commands LAND, and it flew only until the crash.
    let crash_disarmed = crashed && f.out.contains("exit       taken over, then disarmed");
    assert!(modes.contains(&20), "GUIDED_NOGPS: {modes:?}");
    assert!(crash_disarmed || modes.contains(&9), "LAND at mission end: {modes:?} (outcome {})", f.episode["outcome"]);
    // ~15 frames/s of the policy for most of the 20 s mission (or until the world's outcome).
    let inferences: usize = f.ticks.iter().filter(|t| !t["infer_ms"].is_empty()).count();
    let least = if crash_disarmed { 15 } else { 100 };
    assert!(
        engaged_ticks(&f) > least && inferences > least,
        "{} engaged ticks, {inferences} inferences (outcome {})",
        engaged_ticks(&f),
        f.episode["outcome"]
    );
    let h = heights(&f);
    let max_h = h.iter().cloned().fold(f64::MIN, f64::max);
    assert!((2.5..6.0).contains(&max_h), "ArduCopter climbed to {max_h:.1} m (take-off to 3 m)");
    let ep = &f.episode;
    let outcome = ep["outcome"].as_str().unwrap_or("?");
    let path_m = ep["path_length_m"].as_f64().unwrap_or(0.0);
    // `none`: the 20 s mission ended first and the pilot landed it (a touchdown, not a crash).
    assert!(["reached", "collision", "timeout", "none"].contains(&outcome), "outcome {outcome:?}");
    assert!(path_m > 5.0, "the vehicle flew in the world: {path_m:.1} m");
    if outcome == "none" {
        let last = ep["trajectory"].as_array().and_then(|t| t.last()).expect("trajectory");
        assert!(last["pos_ned"][2].as_f64().is_some(), "landed where it was");
    }
    eprintln!("ArduCopter eval:8: {} after {:.1} s, {:.1} m flown", outcome, ep["duration_s"], ep["path_length_m"]);
}

/// The crash branch on purpose, deterministic: 10 s after arming (6 s into the policy's flight)
/// the vehicle collides (gril-sim's fault injection `--crash-after-s`). The wreck's motors die,
/// it falls and tips onto its side. ArduCopter's own crash check disarms it ("Crash:
/// Disarming"); the pilot reads the disarm it did not command as a takeover, sends nothing
/// more, and exits cleanly with the vehicle disarmed. (Before the wreck tipped over, it rested
/// level and ignored every command: ArduCopter's LAND never saw it landed and it stayed armed
/// for good, the failure of the nominal scenario in the clean-clone run of 2026-12-18.)
#[test]
fn a_wreck_on_arducopter_is_disarmed_by_its_crash_check_and_the_pilot_stops() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(sitl) = sitl_dir() else { return };
    let dir = tmpdir("ap_wreck");
    let ap = start_ap_with(&sitl, &dir, "eval:8", &[], &["--crash-after-s", "10"]);
    let slow_ahead = TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.1, 0.0, 0.0]);
    let cfg = pilot_config(&dir, &ap, Some(&slow_ahead), 40.0, &[]);
    let pilot = start_pilot(&cfg);
    let f = finish(&dir, ap, pilot, Duration::from_secs(150));
    assert_eq!(f.episode["outcome"].as_str(), Some("collision"), "{}", f.episode);
    assert!(f.out.contains("Crash: Disarming"), "ArduCopter's crash check disarmed the wreck:\n{}", f.out);
    assert!(f.out.contains("PILOT_OVERRIDE (disarmed)"), "{}", f.out);
    assert!(f.status.is_some_and(|s| s.success()), "{:?}\n{}", f.status, f.out);
    assert!(f.out.contains("exit       taken over, then disarmed"), "{}", f.out);
    // Nothing commanded after the disarm: no setpoint from the pilot after the FC's disarmed
    // heartbeat (the takeover latch), and no mode change or arm command of its own.
    let (mut was_armed, mut disarmed_at, mut after) = (false, None, 0);
    for (i, (from_fc, m)) in f.tlog.iter().enumerate() {
        match (from_fc, m) {
            (true, MavMessage::HEARTBEAT(h)) if disarmed_at.is_none() => {
                let armed = h.base_mode.contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                if was_armed && !armed {
                    disarmed_at = Some(i);
                }
                was_armed |= armed;
            }
            (false, MavMessage::SET_ATTITUDE_TARGET(_)) if disarmed_at.is_some() => after += 1,
            (false, MavMessage::COMMAND_LONG(c)) if disarmed_at.is_some() => panic!("a command after the disarm: {c:?}"),
            _ => {}
        }
    }
    assert!(disarmed_at.is_some(), "the FC's disarmed heartbeat is in the log");
    assert!(after <= 2, "{after} setpoints after the FC's disarm (at most the ones already in flight)");
    let done_s = f.episode["duration_s"].as_f64().unwrap_or(f64::NAN);
    eprintln!("ArduCopter wreck: collision at {done_s:.1} s after arming, disarmed by its crash check");
}

/// Issue 16's high-severity defect, on the real firmware: raw-thrust mode (GUID_OPTIONS = 8).
/// The pilot reads ArduCopter's MOT_THST_HOVER (0.4 for this airframe) and a model that asks
/// for a steady climb stays under the 8 m ceiling.
#[test]
fn raw_thrust_mode_on_arducopter_reads_mot_thst_hover_and_the_ceiling_holds() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(sitl) = sitl_dir() else { return };
    let dir = tmpdir("ap_raw_thrust");
    let ap = start_ap(&sitl, &dir, "eval:2", &[("GUID_OPTIONS", 8.0)]);
    let climb = TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.0, 0.0, 0.6]);
    let cfg = pilot_config(&dir, &ap, Some(&climb), 25.0, &[("alt_ceiling_m = 30.0", "alt_ceiling_m = 8.0")]);
    let pilot = start_pilot(&cfg);
    let f = finish(&dir, ap, pilot, Duration::from_secs(150));
    assert!(f.out.contains("hover thrust 0.400"), "flew on the vehicle's MOT_THST_HOVER:\n{}", f.out);
    assert!(engaged_ticks(&f) > 100, "{}", f.out);
    let h = heights(&f);
    let max_h = h.iter().cloned().fold(f64::MIN, f64::max);
    assert!(max_h > 7.0, "the climb reached the ceiling ({max_h:.1} m), so the check means something");
    assert!(max_h < 9.5, "climbed to {max_h:.1} m through the 8 m ceiling in raw-thrust mode");
}

/// A ground station on SERIAL2 switches the vehicle to ALT_HOLD (a pilot taking over) while
/// the policy flies: the pilot stops commanding at once and for good; then, on a second flight,
/// kill -9 of the pilot flying nose down: ArduCopter levels the vehicle (GUID_TIMEOUT) within
/// 4.5 s of the last setpoint.
#[test]
fn takeover_on_serial2_stops_the_pilot_and_kill_9_is_caught_by_guid_timeout() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(sitl) = sitl_dir() else { return };
    let forward = TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.2027, 0.0, 0.0]);

    // 1. Takeover.
    let dir = tmpdir("ap_takeover");
    let ap = start_ap(&sitl, &dir, "eval:2", &[]);
    let cfg = pilot_config(&dir, &ap, Some(&forward), 40.0, &[]);
    let pilot = start_pilot(&cfg);
    let gcs = connect_gcs(ap.ports.serial2);
    let engaged = wait_engaged(&gcs, Duration::from_secs(90));
    assert!(engaged, "the pilot never flew in GUIDED_NOGPS");
    std::thread::sleep(Duration::from_secs(3));
    let cmd = MavMessage::COMMAND_LONG(apm::COMMAND_LONG_DATA {
        param1: 1.0, // MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        param2: 2.0, // ALT_HOLD
        command: apm::MavCmd::MAV_CMD_DO_SET_MODE,
        target_system: 1,
        target_component: 1,
        ..Default::default()
    });
    gcs.send(&gcs_header(), &cmd).unwrap();
    let f = finish(&dir, ap, pilot, Duration::from_secs(60));
    let modes = fc_modes(&f);
    assert!(modes.contains(&2), "ALT_HOLD seen: {modes:?}");
    // After the ALT_HOLD heartbeat in the pilot's log, no setpoint left it.
    let i = f
        .tlog
        .iter()
        .position(|(fc, m)| *fc && matches!(m, MavMessage::HEARTBEAT(h) if h.custom_mode == 2))
        .unwrap();
    let after = f.tlog[i..].iter().filter(|(fc, m)| !*fc && matches!(m, MavMessage::SET_ATTITUDE_TARGET(_))).count();
    assert_eq!(after, 0, "setpoints after the takeover");
    assert!(f.out.contains("PILOT_OVERRIDE"), "{}", f.out);

    // 2. kill -9 while flying forward (pitch 4 deg nose down).
    let dir = tmpdir("ap_kill9");
    let ap = start_ap(&sitl, &dir, "eval:2", &[]);
    let cfg = pilot_config(&dir, &ap, Some(&forward), 40.0, &[]);
    let mut pilot = start_pilot(&cfg);
    let gcs = connect_gcs(ap.ports.serial2);
    assert!(wait_engaged(&gcs, Duration::from_secs(90)), "the pilot never flew in GUIDED_NOGPS");
    request_attitude(&gcs);
    let mut samples = Vec::new();
    let record = |until: Instant, t0: Instant, samples: &mut Vec<(f64, f64)>| {
        while Instant::now() < until {
            if let Ok((_, MavMessage::ATTITUDE(a))) = gcs.recv() {
                samples.push((Instant::now().duration_since(t0).as_secs_f64(), f64::from(a.pitch).to_degrees()));
            }
        }
    };
    let t0 = Instant::now();
    record(t0 + Duration::from_secs(4), t0, &mut samples);
    let _ = pilot.kill(); // SIGKILL: no landing, no goodbye
    let _ = pilot.wait();
    let killed_s = t0.elapsed().as_secs_f64();
    record(Instant::now() + Duration::from_secs(6), t0, &mut samples);
    drop(ap);
    let pitch_at = |a: f64, b: f64| -> Vec<f64> {
        samples.iter().filter(|(t, _)| *t >= killed_s + a && *t < killed_s + b).map(|s| s.1).collect()
    };
    let before = pitch_at(-1.5, 0.0);
    let early = pitch_at(0.5, 2.0);
    let late = pitch_at(4.5, 6.0);
    assert!(!before.is_empty() && !early.is_empty() && !late.is_empty(), "{} ATTITUDE samples", samples.len());
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert!(mean(&before) < -2.0, "flying nose down before the kill: {:.1} deg", mean(&before));
    // Then ArduCopter levels it (GUID_TIMEOUT). How fast it relaxes in between is ArduCopter's
    // business (measured: about -1.9 deg on average 0.5-2 s after the kill, from -4.0).
    eprintln!("kill -9: pitch {:.1} deg before, {:.1} 0.5-2 s after, {:.1} 4.5-6 s after", mean(&before), mean(&early), mean(&late));
    assert!(mean(&late).abs() < 1.5, "levelled by GUID_TIMEOUT: {:.1} deg", mean(&late));
}

/// Arming refused (BATT_ARM_VOLT above the simulated 12.6 V battery): the pilot logs
/// ArduCopter's own PreArm reason, retries, and gives up after `link.ready_timeout_s` without
/// ever flying.
#[test]
fn arducopter_refusing_to_arm_is_retried_with_its_reason_then_given_up() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(sitl) = sitl_dir() else { return };
    let dir = tmpdir("ap_arm_refused");
    let ap = start_ap(&sitl, &dir, "eval:2", &[("BATT_ARM_VOLT", 13.0)]);
    let forward = TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.2027, 0.0, 0.0]);
    let cfg = pilot_config(&dir, &ap, Some(&forward), 20.0, &[("[link]\n", "[link]\nready_timeout_s = 25.0\n")]);
    let pilot = start_pilot(&cfg);
    let f = finish(&dir, ap, pilot, Duration::from_secs(90));
    assert!(f.status.is_some_and(|s| !s.success()), "must fail: {:?}\n{}", f.status, f.out);
    assert!(f.out.contains("Battery 1 below minimum arming voltage"), "{}", f.out);
    assert!(f.out.contains("attempt 2 refused"), "retried: {}", f.out);
    assert!(!f.out.contains("NOMINAL (engaged)"), "{}", f.out);
}

/// The operator flow (`auto_arm = false`) on the real firmware: the pilot sends nothing while
/// an operator on SERIAL2 arms ArduCopter in ALT_HOLD and climbs on the throttle stick
/// (RC_CHANNELS_OVERRIDE, as a ground station's joystick does); it engages only when the
/// operator hands over by switching to GUIDED_NOGPS, and never arms or switches modes itself.
#[test]
fn operator_takes_off_on_serial2_and_hands_over_in_guided_nogps() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(sitl) = sitl_dir() else { return };
    let dir = tmpdir("ap_operator");
    let ap = start_ap(&sitl, &dir, "eval:2", &[]);
    let forward = TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.1, 0.0, 0.0]);
    let cfg = pilot_config(&dir, &ap, Some(&forward), 12.0, &[("auto_arm = true", "auto_arm = false")]);
    let pilot = start_pilot(&cfg);
    let gcs = connect_gcs(ap.ports.serial2);
    let sticks = |throttle: u16| {
        MavMessage::RC_CHANNELS_OVERRIDE(apm::RC_CHANNELS_OVERRIDE_DATA {
            chan1_raw: 1500,
            chan2_raw: 1500,
            chan3_raw: throttle,
            chan4_raw: 1500,
            target_system: 1,
            target_component: 1,
            ..Default::default()
        })
    };
    // ALT_HOLD, then arm (retried while the pre-arm checks still fail), throttle low.
    let t0 = Instant::now();
    let mut stage = 0;
    let mut last_try = Instant::now() - Duration::from_secs(5);
    while stage < 2 && t0.elapsed() < Duration::from_secs(90) {
        if last_try.elapsed() > Duration::from_millis(700) {
            last_try = Instant::now();
            gcs.send(&gcs_header(), &sticks(1000)).unwrap();
            let (command, p1, p2) = match stage {
                0 => (apm::MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 2.0),
                _ => (apm::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0),
            };
            let cmd = MavMessage::COMMAND_LONG(apm::COMMAND_LONG_DATA {
                param1: p1,
                param2: p2,
                command,
                target_system: 1,
                target_component: 1,
                ..Default::default()
            });
            gcs.send(&gcs_header(), &cmd).unwrap();
        }
        if let Ok((_, MavMessage::COMMAND_ACK(a))) = gcs.recv() {
            if a.result == apm::MavResult::MAV_RESULT_ACCEPTED {
                stage += 1;
                last_try = Instant::now() - Duration::from_secs(5);
            }
        }
    }
    assert_eq!(stage, 2, "the operator could not arm in ALT_HOLD");
    // Climb on the stick for 4 s, then centre it (ALT_HOLD holds the height).
    for i in 0..60 {
        gcs.send(&gcs_header(), &sticks(if i < 40 { 1800 } else { 1500 })).unwrap();
        std::thread::sleep(Duration::from_millis(100));
    }
    let hand_over = MavMessage::COMMAND_LONG(apm::COMMAND_LONG_DATA {
        param1: 1.0,
        param2: 20.0,
        command: apm::MavCmd::MAV_CMD_DO_SET_MODE,
        target_system: 1,
        target_component: 1,
        ..Default::default()
    });
    gcs.send(&gcs_header(), &hand_over).unwrap();
    std::thread::spawn(move || while gcs.recv().is_ok() {});
    let f = finish(&dir, ap, pilot, Duration::from_secs(90));
    assert!(f.out.contains("operator selected"), "engaged on the hand-over:\n{}", f.out);
    assert!(engaged_ticks(&f) > 50, "{} engaged ticks", engaged_ticks(&f));
    // Nothing from the pilot before the GUIDED_NOGPS heartbeat: no setpoint, no arm, no mode.
    let handed = f
        .tlog
        .iter()
        .position(|(fc, m)| *fc && matches!(m, MavMessage::HEARTBEAT(h) if h.custom_mode == 20))
        .expect("GUIDED_NOGPS heartbeat in the log");
    let before: Vec<_> = f.tlog[..handed]
        .iter()
        .filter(|(fc, m)| {
            !*fc && match m {
                MavMessage::SET_ATTITUDE_TARGET(_) => true,
                // Stream requests are fine; arming or a mode change is not.
                MavMessage::COMMAND_LONG(c) => matches!(
                    c.command,
                    apm::MavCmd::MAV_CMD_COMPONENT_ARM_DISARM | apm::MavCmd::MAV_CMD_DO_SET_MODE | apm::MavCmd::MAV_CMD_NAV_TAKEOFF
                ),
                _ => false,
            }
        })
        .collect();
    assert!(before.is_empty(), "the pilot commanded before the hand-over: {} messages", before.len());
    let h = heights(&f);
    assert!(h.iter().cloned().fold(f64::MIN, f64::max) > 2.0, "the operator's take-off climbed");
}

/// Issue 16's design gap on the real firmware: ArduCopter without GPS (SIM_GPS1_ENABLE 0,
/// GPS1_TYPE 0, EKF on barometer and compass only) sends no LOCAL_POSITION_NED. With
/// `safety.height_source = "auto"` the pilot takes its height from GLOBAL_POSITION_INT's
/// barometric relative_alt; it retries the arm (setting GUIDED_NOGPS again each time, as
/// ArduCopter leaves it after a refusal while its EKF starts), takes off, and a model asking
/// for a climb stays under the 8 m ceiling.
#[test]
fn without_gps_the_pilot_flies_arducopter_on_the_barometric_height() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(sitl) = sitl_dir() else { return };
    let dir = tmpdir("ap_no_gps");
    let no_gps = [("SIM_GPS1_ENABLE", 0.0), ("GPS1_TYPE", 0.0), ("EK3_SRC1_POSXY", 0.0), ("EK3_SRC1_VELXY", 0.0), ("EK3_SRC1_VELZ", 0.0)];
    let ap = start_ap(&sitl, &dir, "eval:2", &no_gps);
    let climb = TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.0, 0.0, 0.6]);
    let cfg = pilot_config(
        &dir,
        &ap,
        Some(&climb),
        20.0,
        &[("alt_ceiling_m = 30.0", "alt_ceiling_m = 8.0"), ("[safety]\n", "[safety]\nheight_source = \"auto\"\n")],
    );
    let pilot = start_pilot(&cfg);
    let f = finish(&dir, ap, pilot, Duration::from_secs(150));
    assert!(f.out.contains("height     auto"), "{}", f.out);
    assert!(f.out.contains("take-off complete"), "took off on the barometric height:\n{}", f.out);
    assert!(
        !f.tlog.iter().any(|(fc, m)| *fc && matches!(m, MavMessage::LOCAL_POSITION_NED(_))),
        "ArduCopter had no GPS, so no LOCAL_POSITION_NED"
    );
    let h = relative_alts_m(&f.tlog);
    let max_h = h.iter().cloned().fold(f64::MIN, f64::max);
    assert!(engaged_ticks(&f) > 100, "{} engaged ticks", engaged_ticks(&f));
    assert!(max_h > 7.0 && max_h < 9.5, "max barometric height {max_h:.1} m under an 8 m ceiling");
}

fn gcs_header() -> MavHeader {
    MavHeader { system_id: 255, component_id: 190, sequence: 0 }
}

fn connect_gcs(port: u16) -> impl MavConnection<MavMessage> {
    let t0 = Instant::now();
    loop {
        match mavlink::connect::<MavMessage>(&format!("tcpout:127.0.0.1:{port}")) {
            Ok(c) => return c,
            Err(e) if t0.elapsed() < Duration::from_secs(30) => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(200));
            }
            Err(e) => panic!("SERIAL2 on {port}: {e}"),
        }
    }
}

/// Waits for three heartbeats armed in GUIDED_NOGPS (the pilot has taken off and flies).
fn wait_engaged(gcs: &impl MavConnection<MavMessage>, limit: Duration) -> bool {
    let t0 = Instant::now();
    let mut beats = 0;
    while t0.elapsed() < limit {
        if let Ok((_, MavMessage::HEARTBEAT(h))) = gcs.recv() {
            let armed = h.base_mode.contains(apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
            if armed && h.custom_mode == 20 && h.autopilot == apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA {
                beats += 1;
                if beats >= 8 {
                    return true;
                }
            }
        }
    }
    false
}

/// Asks for ATTITUDE at 20 Hz on this link.
fn request_attitude(gcs: &impl MavConnection<MavMessage>) {
    let cmd = MavMessage::COMMAND_LONG(apm::COMMAND_LONG_DATA {
        param1: 30.0,
        param2: 50_000.0,
        command: apm::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
        target_system: 1,
        target_component: 1,
        ..Default::default()
    });
    gcs.send(&gcs_header(), &cmd).unwrap();
}

/// Issue 19 on the real firmware. `gril-pilot signing setup` gives ArduCopter a fresh key over
/// SERIAL0 (SETUP_SIGNING; ArduPilot stores it and signs on every port from then on). The pilot
/// then flies signed on SERIAL1 with `require_signed`: everything it accepted was validly
/// signed. On SERIAL2 a ground station nobody here wrote (pymavlink, hil_tests/gcs_probe.py)
/// that holds the key receives the pilot's attention telemetry (GAZE_X ...), which ArduPilot
/// forwards from the pilot's port (to ports where it has heard a system: the ground station's
/// signed heartbeats); and an intruder without the key on the same port tries to take the
/// vehicle over with an unsigned DO_SET_MODE ALT_HOLD every second: ArduPilot ignores it (not
/// channel 0, not signed), the mode stays GUIDED_NOGPS and the pilot flies its mission to the
/// end.
#[test]
fn signing_on_arducopter_a_signed_flight_an_unsigned_intruder_ignored_and_gaze_forwarded() {
    let _s = SERIAL.lock().unwrap_or_else(|p| p.into_inner());
    let Some(sitl) = sitl_dir() else { return };
    let dir = tmpdir("ap_signed");
    let ap = start_ap(&sitl, &dir, "eval:2", &[]);
    let key = dir.join("fc.key");
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::write(&key, gril_pilot::link::SigningKey([0x3c; 32]).to_hex()).unwrap();
        std::fs::set_permissions(&key, std::fs::Permissions::from_mode(0o600)).unwrap();
    }
    // Hovers where it took off (no tree to meet: this flight is about the link).
    let hover = TestModelSpec::constant_action(Method::Gril, 32, 32, [0.0, 0.0, 0.0, 0.0]);
    let link_key = format!("[link]\nsigning_key_file = {:?}\nattention_rate_hz = 5.0\n", key.display().to_string());
    let cfg = pilot_config(&dir, &ap, Some(&hover), 20.0, &[("[link]\n", &link_key)]);
    // 1. The key, over SERIAL0 (which also lets SITL boot: it waits for a client there).
    let setup = Command::new(bin("gril-pilot"))
        .args(["signing", "setup", "--timeout-s", "60", "--config"])
        .arg(&cfg)
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    let setup_out = String::from_utf8_lossy(&setup.stdout).into_owned() + &String::from_utf8_lossy(&setup.stderr);
    assert!(setup.status.success() && setup_out.contains("signs with the key now"), "{setup_out}");
    // 2. Fly on SERIAL1, signed.
    let text = std::fs::read_to_string(&cfg).unwrap();
    let serial0 = format!("tcp:127.0.0.1:{}\"", ap.ports.serial0);
    assert!(text.contains(&serial0));
    std::fs::write(&cfg, text.replace(&serial0, &format!("tcp:127.0.0.1:{}\"", ap.ports.serial1))).unwrap();
    let pilot = start_pilot(&cfg);
    // 3. The unsigned ground station on SERIAL2.
    let py = python();
    let mut probe = Command::new(&py)
        .arg(root().join("hil_tests/gcs_probe.py"))
        .args(["--url", &format!("tcp:127.0.0.1:{}", ap.ports.serial2), "--duration-s", "240", "--inject-mode", "2", "--key-file"])
        .arg(&key)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("cannot run {py}: {e} (scripts/test.sh sets GRIL_PYTHON)"));
    let f = finish(&dir, ap, pilot, Duration::from_secs(150));
    // It ends when ArduCopter closes SERIAL2 (finish() has stopped it).
    let _ = wait(&mut probe, Duration::from_secs(30));
    let mut probe_out = String::new();
    probe.stdout.take().unwrap().read_to_string(&mut probe_out).unwrap();
    let report: serde_json::Value = probe_out.lines().last().and_then(|l| serde_json::from_str(l).ok()).unwrap_or_else(|| panic!("gcs_probe: {probe_out}"));
    eprintln!("gcs_probe on SERIAL2: {report}");
    assert!(f.status.is_some_and(|s| s.success()), "{:?}\n{}", f.status, f.out);
    assert!(engaged_ticks(&f) > 100, "{}", f.out);
    // The intruder's ALT_HOLD never took.
    assert!(report["injected"].as_u64().unwrap_or(0) >= 3, "the probe tried: {report}");
    let modes = fc_modes(&f);
    assert!(!modes.contains(&2) && !f.out.contains("PILOT_OVERRIDE"), "an unsigned mode change took: {modes:?}\n{}", f.out);
    assert!(f.out.contains("exit       done"), "{}", f.out);
    // Everything the pilot accepted from ArduCopter was signed with the key.
    let line = f.out.lines().find(|l| l.trim_start().starts_with("signing ")).unwrap_or_else(|| panic!("no signing line:\n{}", f.out));
    let nums: Vec<u64> = line.split(|c: char| !c.is_ascii_digit()).filter_map(|s| s.parse().ok()).collect();
    assert!(nums.len() == 4 && nums[0] > 500 && nums[2] == 0 && nums[3] == 0, "{line}");
    eprintln!("ArduCopter signed flight on SERIAL1: {}", line.trim());
    // The attention telemetry reached the unsigned ground station through ArduPilot's routing.
    let gaze_n = report["named"]["GAZE_X"].as_u64().unwrap_or(0);
    assert!(gaze_n >= 20 && report["named"]["ACT_PITCH"].as_u64().unwrap_or(0) >= 20, "{report}");
}
