//! Start-up faults of the onboard binary's `fly` path: a stop request while the flight
//! controller has not answered yet, and model paths that name something unreadable.

use std::net::TcpListener;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};

use gril_pilot::config::{ModelConfig, PilotConfig};
use gril_pilot::pilot::{self, FlyOptions, PilotError};
use gril_pilot::policy::testmodel::{build_test_model, TestModelSpec};
use gril_pilot::policy::Method;

fn test_dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("target")
        .join("startup-faults")
        .join(format!("{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Flies `fc_port` with a test model, a 60 s connect timeout and a stop request after 0.4 s:
/// the result and how long `fly` took.
fn fly_and_stop(name: &str, fc_port: u16) -> (Result<pilot::FlightSummary, PilotError>, Duration) {
    let dir = test_dir(name);
    let model = dir.join("m.onnx");
    std::fs::write(&model, build_test_model(&TestModelSpec::new(Method::Gril, 32, 32))).unwrap();
    let toml = format!(
        "[link]\nurl = \"tcp:127.0.0.1:{fc_port}\"\nconnect_timeout_s = 60.0\n\
         [camera]\nurl = \"http://127.0.0.1:9/stream\"\n\
         [model]\npath = \"{}\"\nallow_unverified = true\n[log]\ndir = \"{}\"\n",
        model.display(),
        dir.join("logs").display()
    );
    let cfg = PilotConfig::from_toml_str(&toml).unwrap();
    let opts = FlyOptions::default();
    let stop = opts.stop.clone();
    let t0 = Instant::now();
    std::thread::spawn(move || {
        std::thread::sleep(Duration::from_millis(400));
        stop.store(true, Ordering::SeqCst);
    });
    let r = pilot::fly(&cfg, opts);
    (r, t0.elapsed())
}

#[test]
fn a_stop_while_waiting_for_the_first_heartbeat_ends_the_wait() {
    // A flight controller that accepts the connection and never says anything.
    let fc = TcpListener::bind("127.0.0.1:0").unwrap();
    let fc_port = fc.local_addr().unwrap().port();
    let silent = std::thread::spawn(move || {
        let conn = fc.accept();
        std::thread::sleep(Duration::from_secs(3));
        drop(conn);
    });
    let (r, waited) = fly_and_stop("heartbeat", fc_port);
    match r {
        Err(PilotError::Interrupted(what)) => assert!(what.contains("heartbeat"), "{what}"),
        other => panic!("expected an interrupted start-up, got {other:?}"),
    }
    // Well before the 60 s connect timeout: within a wait slice of the stop request.
    assert!(waited < Duration::from_secs(2), "{waited:?}");
    silent.join().unwrap();
}

#[test]
fn a_stop_while_the_flight_controller_refuses_connections_ends_the_wait() {
    // Nobody listens on the port (bound, then closed).
    let port = TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let (r, waited) = fly_and_stop("refused", port);
    match r {
        Err(PilotError::Interrupted(what)) => assert!(what.contains("connecting"), "{what}"),
        other => panic!("expected an interrupted start-up, got {other:?}"),
    }
    assert!(waited < Duration::from_secs(3), "{waited:?}");
}

#[cfg(unix)]
#[test]
fn unreadable_model_paths_say_why() {
    let dir = test_dir("paths");
    let cfg = |p: &std::path::Path| ModelConfig {
        path: p.display().to_string(),
        allow_unverified: true,
        ..ModelConfig::default()
    };
    let load = |p: &std::path::Path| pilot::load_policy(&cfg(p), None, None).unwrap_err();
    // Nothing there: missing.
    let e = load(&dir.join("absent.onnx"));
    assert!(matches!(e, PilotError::ModelMissing(_)), "{e}");
    // A symlink loop and a dangling link: there, but unreadable (not "missing").
    let a = dir.join("loop_a.onnx");
    let b = dir.join("loop_b.onnx");
    std::os::unix::fs::symlink(&b, &a).unwrap();
    std::os::unix::fs::symlink(&a, &b).unwrap();
    let e = load(&a);
    assert!(matches!(e, PilotError::ModelUnreadable { .. }), "{e}");
    assert!(e.to_string().contains("symbolic link"), "{e}");
    let dangling = dir.join("dangling.onnx");
    std::os::unix::fs::symlink(dir.join("gone.onnx"), &dangling).unwrap();
    let e = load(&dangling);
    assert!(e.to_string().contains("symbolic link") && e.to_string().contains("refusing to fly"), "{e}");
    // A folder is not a model.
    let e = load(&dir);
    assert!(e.to_string().contains("not a regular file"), "{e}");
}
