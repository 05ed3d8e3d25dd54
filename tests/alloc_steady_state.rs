//! Steady-state heap allocations of the pilot's per-tick pipeline, counted by a global allocator
//! on the loop's own thread: newest frame from a `LatestFrame` fed by a capture thread,
//! `policy.infer` (a contract-conforming test model), the failsafe + take-off + mapping + safety
//! gate + yaw integration + setpoint of `pilot::TickCore`, `Link::post_setpoint` on a real TCP
//! link, the telemetry snapshot, a tick record and a MAVLink packet into the flight log, and the
//! latency histograms. The non-tract part must not allocate at all (a NaN glitch with its
//! HOLD -> recovery transitions included); tract's own count per inference is printed and must
//! be the same every frame. Run with `--nocapture` to see the figures.

use std::io::Read;
use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use gril_pilot::camera::preprocess::synthetic_scene;
use gril_pilot::camera::{Frame, LatestFrame};
use gril_pilot::config::PilotConfig;
use gril_pilot::control::{AltitudeInfo, VerticalMode};
use gril_pilot::failsafe::State;
use gril_pilot::flightlog::{FlightLog, StageLatencies, TickRecord};
use gril_pilot::link::{Link, LinkOptions, LinkSetpoint, LinkUrl};
use gril_pilot::pilot::{LatencyHistogram, TickCore, TickInference, TickInputs};
use gril_pilot::policy::testmodel::{build_test_model, TestModelSpec};
use gril_pilot::policy::{Method, Policy, PolicyOptions};
use mavlink::dialects::ardupilotmega as apm;
use mavlink::MavHeader;

#[path = "common/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::counts;

const H: u32 = 224;
const W: u32 = 224;
const WARMUP: u32 = 50;
const TICKS: u32 = 400;

fn test_dir() -> PathBuf {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("target")
        .join("alloc-steady-state")
        .join(std::process::id().to_string());
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn pilot_tick_pipeline_steady_state_allocations() {
    // --- set-up (allocates freely) ---
    let mut cfg = PilotConfig::default();
    cfg.model.sha256 = "0".repeat(64);
    let mut core = TickCore::new(&cfg, VerticalMode::ClimbRate).unwrap();
    let mut spec = TestModelSpec::new(Method::Gril, H, W);
    spec.action_weights = [
        [0.8, -0.3, 0.5, 0.2],
        [-0.4, 0.6, -0.2, 0.1],
        [0.1, 0.2, 0.3, -0.5],
    ];
    spec.gaze_weights = [[0.5, -0.5], [0.2, 0.3], [-0.1, 0.4]];
    let mut policy = Policy::from_bytes(
        &build_test_model(&spec),
        "alloc-test",
        PolicyOptions::default(),
    )
    .unwrap();
    let dir = test_dir();
    let mut flog = FlightLog::create(&dir, "alloc").unwrap();

    // A real link to a local TCP peer that drains whatever it gets.
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let port = listener.local_addr().unwrap().port();
    let drain = std::thread::spawn(move || {
        if let Ok((mut s, _)) = listener.accept() {
            let mut buf = [0u8; 4096];
            while matches!(s.read(&mut buf), Ok(n) if n > 0) {}
        }
    });
    let url = LinkUrl::parse(&format!("tcp:127.0.0.1:{port}")).unwrap();
    let link = Link::start(&url, LinkOptions::default(), None).unwrap();

    // Capture thread: publishes a new scene every 2 ms (its allocations are its own thread's).
    let latest = LatestFrame::new(W, H);
    let feed_stop = Arc::new(AtomicBool::new(false));
    let feeder = {
        let latest = latest.clone();
        let stop = Arc::clone(&feed_stop);
        std::thread::spawn(move || {
            let scenes: Vec<Vec<u8>> = (0..8).map(|v| synthetic_scene(W, H, v)).collect();
            let mut f = Frame::new(W, H);
            let mut seq = 0u64;
            let t0 = Instant::now();
            while !stop.load(Ordering::Relaxed) {
                f.rgb.copy_from_slice(&scenes[(seq % 8) as usize]);
                f.seq = seq;
                f.capture_time_s = t0.elapsed().as_secs_f64();
                f.received_mono_s = f.capture_time_s;
                latest.publish(&mut f);
                seq += 1;
                std::thread::sleep(Duration::from_millis(2));
            }
        })
    };

    let mut frame = Frame::new(W, H);
    let (mut h_infer, mut h_core, mut h_tick) = (
        LatencyHistogram::new(),
        LatencyHistogram::new(),
        LatencyHistogram::new(),
    );
    let header = MavHeader {
        system_id: 1,
        component_id: 191,
        sequence: 0,
    };
    let t0 = Instant::now();
    let mut infer_allocs = 0u64;
    let mut infer_bytes = 0u64;
    let mut other_allocs = 0u64;
    let mut other_bytes = 0u64;
    let mut posted = 0u64;
    let mut states_seen = [false; 3]; // nominal, hold, recovered-to-nominal

    for k in 0..WARMUP + TICKS {
        let measuring = k >= WARMUP;
        let a0 = counts();
        let tick0 = Instant::now();

        // Newest frame.
        assert!(
            latest.wait_newer(&mut frame, Duration::from_secs(2)),
            "no frame"
        );
        let now_s = t0.elapsed().as_secs_f64();

        // Inference (counted on its own).
        let ai0 = counts();
        let ti = Instant::now();
        let inf = policy.infer(&frame.rgb).unwrap();
        let infer_s = ti.elapsed().as_secs_f64();
        let ai1 = counts();

        // Everything else of the tick.
        let core0 = Instant::now();
        // The loop reads a telemetry snapshot every tick (a Copy under the link's lock).
        std::hint::black_box(link.telemetry());
        // A NaN glitch of a few frames in the measured window: HOLD, then recovery.
        let glitch = (WARMUP + 100..WARMUP + 104).contains(&k);
        let inference = if glitch {
            TickInference::failed(Some(infer_s))
        } else {
            TickInference::from_inference(&inf, Some(infer_s))
        };
        let inputs = TickInputs {
            now_s,
            frame_age_s: Some((now_s - frame.capture_time_s).max(0.0)),
            inference: Some(inference),
            fc_link_age_s: 0.2 + 0.1 * f64::from(k % 5),
            fc_mode: Some(20),
            armed: true,
            yaw_rad: Some(0.3 + 0.01 * f64::from(k % 17)),
            altitude: AltitudeInfo::new(5.0 + 0.1 * f64::from(k % 13), 0.02),
            mission_done: false,
            stamp_ms: (frame.capture_time_s * 1000.0) as u32,
        };
        let out = core.tick(&inputs);
        let core_s = core0.elapsed().as_secs_f64();
        match out.decision.state {
            State::Nominal if !states_seen[1] => states_seen[0] = true,
            State::Hold { .. } => states_seen[1] = true,
            State::Nominal => states_seen[2] = true,
            s => panic!("unexpected state {s:?}"),
        }
        let mut logged = None;
        if let Some((sp, l)) = out.setpoint {
            link.post_setpoint(LinkSetpoint {
                q: sp.q,
                body_yaw_rate_rads: sp.body_yaw_rate_rads,
                thrust: sp.thrust,
                type_mask: sp.type_mask,
                time_boot_ms: sp.time_boot_ms,
            })
            .unwrap();
            if measuring {
                posted += 1;
            }
            logged = Some(l);
            let msg = apm::MavMessage::SET_ATTITUDE_TARGET(apm::SET_ATTITUDE_TARGET_DATA {
                time_boot_ms: sp.time_boot_ms,
                q: sp.q,
                body_roll_rate: 0.0,
                body_pitch_rate: 0.0,
                body_yaw_rate: sp.body_yaw_rate_rads,
                thrust: sp.thrust,
                target_system: 1,
                target_component: 1,
                type_mask: apm::AttitudeTargetTypemask::from_bits_truncate(sp.type_mask),
            });
            flog.log_packet(&header, &msg).unwrap();
        }
        let record = TickRecord {
            t_s: now_s,
            frame_seq: Some(frame.seq),
            frame_capture_s: Some(frame.capture_time_s),
            frame_age_s: inputs.frame_age_s,
            action: Some(inference.action),
            gaze: inference.gaze,
            setpoint: logged,
            gate: out.gate,
            state: out.decision.state,
            command: out.effective,
            latency: StageLatencies {
                decode_ms: None,
                resize_ms: None,
                infer_ms: Some(infer_s * 1e3),
                map_ms: Some(core_s * 1e3),
                total_ms: Some(tick0.elapsed().as_secs_f64() * 1e3),
            },
        };
        flog.log_tick(&record).unwrap();
        if measuring {
            h_infer.record_ms(infer_s * 1e3);
            h_core.record_ms(core_s * 1e3);
            h_tick.record_ms(tick0.elapsed().as_secs_f64() * 1e3 - infer_s * 1e3);
        }
        let a1 = counts();
        if measuring {
            infer_allocs += ai1.0 - ai0.0;
            infer_bytes += ai1.1 - ai0.1;
            other_allocs += (a1.0 - a0.0) - (ai1.0 - ai0.0);
            other_bytes += (a1.1 - a0.1) - (ai1.1 - ai0.1);
        }
    }

    feed_stop.store(true, Ordering::Relaxed);
    feeder.join().unwrap();
    link.close();
    drain.join().unwrap();
    drop(flog);
    let _ = std::fs::remove_dir_all(&dir);

    let (i, c, t) = (h_infer.stats(), h_core.stats(), h_tick.stats());
    println!(
        "steady state over {TICKS} ticks ({posted} setpoints posted, NaN glitch -> HOLD -> recovered included):"
    );
    println!(
        "  pilot tick outside tract: {other_allocs} allocations ({other_bytes} bytes) in total"
    );
    println!(
        "  policy.infer {H}x{W} test model ({} plan nodes): {:.2} allocations, {:.0} bytes per inference",
        policy.node_count(),
        infer_allocs as f64 / f64::from(TICKS),
        infer_bytes as f64 / f64::from(TICKS)
    );
    println!(
        "  latency ms (p50/p99/max): infer {:.3}/{:.3}/{:.3}; core (failsafe+map+gate+setpoint) {:.4}/{:.4}/{:.4}; tick without infer {:.3}/{:.3}/{:.3}",
        i.p50_ms, i.p99_ms, i.max_ms, c.p50_ms, c.p99_ms, c.max_ms, t.p50_ms, t.p99_ms, t.max_ms
    );
    assert!(
        states_seen.iter().all(|s| *s),
        "expected nominal, hold and recovery: {states_seen:?}"
    );
    assert_eq!(
        other_allocs, 0,
        "the pilot's per-tick path allocated {other_allocs} times ({other_bytes} bytes) over {TICKS} ticks"
    );
    assert_eq!(
        infer_allocs % u64::from(TICKS),
        0,
        "tract's allocations vary between frames: {infer_allocs} over {TICKS}"
    );
}

/// The shipped models as the pilot runs them (int8 rewritten by `src/int8`, and the float GRIL):
/// tract's allocations per inference, printed, and required to be the same on every frame (its
/// intermediate tensors, freed again within the call: the count and the bytes do not grow).
#[test]
fn shipped_models_allocate_the_same_every_inference() {
    let models = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models");
    let files = [
        "gril_int8.onnx",
        "gril_fp32.onnx",
        "bc_int8.onnx",
        "agil_int8.onnx",
        "cgl_int8.onnx",
    ];
    const RUNS: u64 = 100;
    for name in files {
        let path = models.join(name);
        assert!(path.exists(), "shipped model {} is missing", path.display());
        let mut policy = Policy::load(&path, PolicyOptions::default()).unwrap();
        let (h, w) = policy.input_hw();
        let scenes: Vec<Vec<u8>> = (0..4).map(|v| synthetic_scene(w, h, v)).collect();
        for s in scenes.iter().cycle().take(20) {
            policy.infer(s).unwrap();
        }
        let mut per_run = Vec::with_capacity(RUNS as usize);
        for k in 0..RUNS {
            let a0 = counts();
            let inf = policy.infer(&scenes[(k % 4) as usize]).unwrap();
            let a1 = counts();
            assert!(inf.is_finite(), "{name}: non-finite output");
            per_run.push((a1.0 - a0.0, a1.1 - a0.1));
        }
        let first = per_run[0];
        println!(
            "  {name} ({:?}, {}x{}, {} plan nodes): {} allocations, {} bytes per inference",
            policy.quantization(),
            w,
            h,
            policy.node_count(),
            first.0,
            first.1
        );
        assert!(
            per_run.iter().all(|r| *r == first),
            "{name}: tract's allocations vary between frames: {per_run:?}"
        );
    }
}

#[test]
fn a_raw_yuyv_camera_frame_path_allocates_nothing_per_frame() {
    // The V4L2 YUYV source's per-frame work: the 4x4 box colour conversion of a 640x480 frame
    // (camera.jpeg_dct_min_ratio = 3) and the resize to a 96 x 96 model input.
    use gril_pilot::camera::preprocess::Preprocessor;
    use gril_pilot::camera::yuyv::rgb_to_yuyv;
    let frames: Vec<Vec<u8>> = (0..4).map(|v| rgb_to_yuyv(&synthetic_scene(640, 480, v), 640, 480)).collect();
    let mut pre = Preprocessor::new(640, 480, 96, 96);
    pre.set_dct_min_ratio(3.0);
    let mut out = vec![0u8; 96 * 96 * 3];
    pre.process_yuyv(&frames[0], 640, 480, 0, &mut out).unwrap();
    assert_eq!(pre.last_dct_denominator(), 4);
    let (a0, b0) = counts();
    for i in 0..200 {
        pre.process_yuyv(&frames[i % frames.len()], 640, 480, 0, &mut out).unwrap();
    }
    let (a1, b1) = counts();
    println!("YUYV 640x480 -> 96 x 96, 200 frames: {} allocations, {} bytes", a1 - a0, b1 - b0);
    assert_eq!((a1 - a0, b1 - b0), (0, 0));
    assert!(out.iter().any(|&v| v != out[0]), "the frame is not blank");
}
