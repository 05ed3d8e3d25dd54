//! Helpers shared by the SITL test binaries (hil_tests/sitl.rs: gril-sim's own flight stack;
//! hil_tests/ardupilot.rs: real ArduCopter SITL): the built binaries, child processes, the
//! pilot's flight logs.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::io::{BufRead, BufReader, Read};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use mavlink::dialects::ardupilotmega::MavMessage;

pub fn bin(name: &str) -> PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("target/release").join(name);
    assert!(p.exists(), "{} missing: cargo build --release --workspace --bins", p.display());
    p
}

pub fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Waits for `child` at most `limit`; returns its exit status (None when it had to be killed).
pub fn wait(child: &mut Child, limit: Duration) -> Option<std::process::ExitStatus> {
    let t0 = Instant::now();
    while t0.elapsed() < limit {
        if let Ok(Some(st)) = child.try_wait() {
            return Some(st);
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    let _ = child.kill();
    let _ = child.wait();
    None
}

/// The Python with pymavlink (scripts/test.sh sets `GRIL_PYTHON`; else the training venv).
pub fn python() -> String {
    std::env::var("GRIL_PYTHON").unwrap_or_else(|_| root().join("training/.venv/bin/python").display().to_string())
}

pub fn sigterm(child: &Child) {
    let _ = Command::new("kill").arg("-TERM").arg(child.id().to_string()).status();
}

/// Barometric heights (m, up) from the FC's GLOBAL_POSITION_INT.relative_alt in a tlog read by
/// [`read_tlog`] (the height without GPS).
pub fn relative_alts_m(tlog: &[(bool, MavMessage)]) -> Vec<f64> {
    tlog.iter()
        .filter_map(|(fc, m)| match (fc, m) {
            (true, MavMessage::GLOBAL_POSITION_INT(g)) => Some(f64::from(g.relative_alt) * 1e-3),
            _ => None,
        })
        .collect()
}

/// Parses a .tlog (8-byte big-endian µs timestamp + MAVLink frame, repeated) with the mavlink
/// crate's resynchronising reader; `true` = sent by the flight controller (compid 1).
pub fn read_tlog(path: &Path) -> Vec<(bool, MavMessage)> {
    let bytes = std::fs::read(path).unwrap();
    let mut reader = mavlink::MavlinkReader::new(&bytes[..]);
    let mut out = Vec::new();
    loop {
        match reader.read_any_message::<MavMessage>() {
            Ok((hdr, msg)) => out.push((hdr.component_id == 1, msg)),
            Err(mavlink::error::MessageReadError::Io(_)) => break,
            Err(_) => continue,
        }
    }
    out
}

/// The tick CSV's rows as column -> value maps. A last line cut short (a killed pilot, a full
/// disk) is left out: only complete rows.
pub fn read_ticks(path: &Path) -> Vec<std::collections::HashMap<String, String>> {
    let bytes = std::fs::read(path).unwrap();
    let text = String::from_utf8_lossy(&bytes);
    let complete = &text[..text.rfind('\n').map_or(0, |i| i + 1)];
    let mut lines = complete.lines();
    let header: Vec<String> = lines.next().unwrap_or("").split(',').map(String::from).collect();
    lines
        .filter(|l| l.split(',').count() == header.len())
        .map(|l| header.iter().cloned().zip(l.split(',').map(String::from)).collect())
        .collect()
}

/// Timestamps (µs since the Unix epoch) of the complete records of a .tlog, in file order (a
/// record cut short at the end is left out).
pub fn tlog_record_times_us(path: &Path) -> Vec<u64> {
    let b = std::fs::read(path).unwrap();
    gril_pilot::flightlog::tlog_records(&b).map_while(Result::ok).map(|(t, _)| t).collect()
}

pub fn tmpdir(name: &str) -> PathBuf {
    let d = root().join("target/hil").join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}


/// Starts `gril-pilot fly --config CFG` with its output piped.
pub fn start_pilot(cfg: &Path) -> Child {
    Command::new(bin("gril-pilot"))
        .args(["fly", "--config"])
        .arg(cfg)
        .env("RUST_LOG", "info")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn gril-pilot")
}

/// Spawns `gril-sim ARGS` (stdout piped, `RUST_LOG` = `log`), reads its first line (the banner
/// with its addresses) and drains the rest in a thread; returns the child and the banner.
pub fn spawn_sim(args: &[&str], log: &str) -> (Child, String) {
    let (child, line, _rest) = spawn_sim_capture(args, log);
    (child, line)
}

/// [`spawn_sim`], also returning the rest of its standard output (once it exits).
pub fn spawn_sim_capture(args: &[&str], log: &str) -> (Child, String, std::thread::JoinHandle<String>) {
    let mut child = Command::new(bin("gril-sim"))
        .args(args)
        .env("RUST_LOG", log)
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .spawn()
        .expect("spawn gril-sim");
    let mut out = BufReader::new(child.stdout.take().unwrap());
    let mut line = String::new();
    out.read_line(&mut line).expect("gril-sim banner");
    let rest = std::thread::spawn(move || {
        let mut sink = String::new();
        let _ = out.read_to_string(&mut sink);
        sink
    });
    (child, line, rest)
}

/// The `camera http://HOST:PORT/stream` address in a gril-sim banner.
pub fn banner_camera(line: &str) -> String {
    line.split("camera http://").nth(1).and_then(|s| s.split('/').next()).expect(line).to_string()
}
