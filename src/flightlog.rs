//! Flight log: every MAVLink packet sent and received into a standard `.tlog`, plus one CSV
//! record per pilot tick.
//!
//! `.tlog` format (what pymavlink's `mavlogfile`, MAVExplorer and Mission Planner read): a
//! sequence of records, each an 8-byte big-endian u64 of microseconds since the Unix epoch
//! followed by the raw MAVLink v2 frame.
//!
//! Both files are buffered and flushed at least every [`FLUSH_INTERVAL_S`] of wall time (checked
//! on every write; the pilot loop writes many times per second), on [`FlightLog::flush`] and on
//! drop, so a crash loses at most the last second. Writing a record allocates nothing: frames
//! are serialized into a reused buffer and CSV fields are formatted straight into the
//! `BufWriter`.
//!
//! Tick CSV columns ([`TICK_HEADER`]): times in s, angles in rad, latencies in ms; an empty field
//! means "not available this tick" (no new frame, no setpoint sent, stage not run).

use crate::control::{AttitudeCommand, GateReport};
use crate::failsafe::{Command, State};
use mavlink::{MavHeader, Message};
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{Instant, SystemTime, UNIX_EPOCH};

/// Longest time data may sit in the buffers, s (wall time).
pub const FLUSH_INTERVAL_S: f64 = 0.5;

const BUF_BYTES: usize = 64 * 1024;

/// Header line of the per-tick CSV.
pub const TICK_HEADER: &str = "t_s,frame_seq,frame_capture_s,frame_age_s,\
act_roll,act_pitch,act_yaw_rate,act_throttle,gaze_x,gaze_y,\
sp_roll_rad,sp_pitch_rad,sp_yaw_rad,sp_yaw_rate_rads,sp_thrust,gate_flags,\
failsafe_state,failsafe_reason,command,\
decode_ms,resize_ms,infer_ms,map_ms,total_ms";

/// Flight-log errors.
#[derive(Debug, thiserror::Error)]
pub enum FlightLogError {
    /// File system error on a log file.
    #[error("flight log {}: {source}", path.display())]
    Io {
        /// File or folder.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// A message could not be serialized.
    #[error("flight log: cannot encode MAVLink message {0}")]
    Encode(&'static str),
    /// A raw frame longer than a MAVLink v2 frame.
    #[error("flight log: raw frame of {0} bytes exceeds the MAVLink v2 maximum")]
    FrameTooLong(usize),
}

/// The setpoint actually sent this tick (after the safety gate).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoggedSetpoint {
    /// Roll, rad.
    pub roll_rad: f64,
    /// Pitch, rad (nose down negative).
    pub pitch_rad: f64,
    /// Yaw target, rad.
    pub yaw_rad: f64,
    /// Yaw rate, rad/s.
    pub yaw_rate_rads: f64,
    /// Thrust field.
    pub thrust: f64,
}

impl LoggedSetpoint {
    /// From a gated command and the yaw target.
    pub fn from_command(cmd: &AttitudeCommand, yaw_target_rad: f64) -> LoggedSetpoint {
        LoggedSetpoint {
            roll_rad: cmd.roll_rad,
            pitch_rad: cmd.pitch_rad,
            yaw_rad: yaw_target_rad,
            yaw_rate_rads: cmd.yaw_rate_rads,
            thrust: cmd.thrust,
        }
    }
}

/// Per-stage latencies of the frame processed this tick, ms.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct StageLatencies {
    /// JPEG/YUYV decode.
    pub decode_ms: Option<f64>,
    /// Resize to the model input.
    pub resize_ms: Option<f64>,
    /// Inference.
    pub infer_ms: Option<f64>,
    /// Mapping + safety gate.
    pub map_ms: Option<f64>,
    /// Capture (or frame arrival) to setpoint.
    pub total_ms: Option<f64>,
}

/// One pilot tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickRecord {
    /// Pilot clock, s.
    pub t_s: f64,
    /// Sequence number of the frame used (new or held).
    pub frame_seq: Option<u64>,
    /// Its capture time, s (sender's clock).
    pub frame_capture_s: Option<f64>,
    /// Its age at this tick, s.
    pub frame_age_s: Option<f64>,
    /// Model action [roll, pitch, yaw_rate, throttle] (raw, before mapping).
    pub action: Option<[f32; 4]>,
    /// Model gaze [x, y] (normalized image coordinates), if the model has one.
    pub gaze: Option<[f32; 2]>,
    /// Setpoint sent, if any.
    pub setpoint: Option<LoggedSetpoint>,
    /// Safety-gate report of that setpoint.
    pub gate: GateReport,
    /// Failsafe state after this tick.
    pub state: State,
    /// Failsafe command this tick.
    pub command: Command,
    /// Stage latencies.
    pub latency: StageLatencies,
}

/// An open flight log (one `.tlog` and optionally one tick CSV).
#[derive(Debug)]
pub struct FlightLog {
    tlog_path: PathBuf,
    tlog: BufWriter<File>,
    ticks_path: Option<PathBuf>,
    ticks: Option<BufWriter<File>>,
    frame: [u8; mavlink::consts::MAX_FRAME_SIZE],
    last_flush: Instant,
    packets: u64,
    tick_count: u64,
    /// Writes and flushes that failed (a full disk, a removed card): counted, never fatal.
    write_errors: u64,
}

/// UTC civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
fn civil_from_days(z: i64) -> (i64, u32, u32) {
    let z = z + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = (doy - (153 * mp + 2) / 5 + 1) as u32;
    let m = if mp < 10 { mp + 3 } else { mp - 9 } as u32;
    (if m <= 2 { y + 1 } else { y }, m, d)
}

/// `YYYYmmdd-HHMMSS` (UTC) for Unix seconds.
fn utc_stamp(unix_s: u64) -> String {
    let days = (unix_s / 86_400) as i64;
    let sod = unix_s % 86_400;
    let (y, mo, d) = civil_from_days(days);
    format!(
        "{y:04}{mo:02}{d:02}-{:02}{:02}{:02}",
        sod / 3600,
        (sod / 60) % 60,
        sod % 60
    )
}

/// The records of a `.tlog` held in memory, in order: `Ok((unix_us, frame))` for each whole
/// MAVLink 2 record, `Err(offset)` once where a record does not start with a MAVLink 2 frame
/// (then nothing more). A record cut short at the end (a killed pilot, a full disk) ends the
/// iteration quietly.
pub fn tlog_records(bytes: &[u8]) -> impl Iterator<Item = Result<(u64, &[u8]), usize>> + '_ {
    let mut i = 0;
    std::iter::from_fn(move || {
        if i + 8 + 12 > bytes.len() {
            return None;
        }
        let unix_us = u64::from_be_bytes(bytes[i..i + 8].try_into().ok()?);
        let f = &bytes[i + 8..];
        if f[0] != mavlink::MAV_STX_V2 {
            let at = i + 8;
            i = bytes.len();
            return Some(Err(at));
        }
        let len = 12 + f[1] as usize + if f[2] & crate::link::signing::IFLAG_SIGNED != 0 { 13 } else { 0 };
        if f.len() < len {
            return None;
        }
        i += 8 + len;
        Some(Ok((unix_us, &f[..len])))
    })
}

/// Microseconds since the Unix epoch now (0 if the system clock is before 1970).
pub fn unix_now_us() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

fn open_new(path: &Path) -> std::io::Result<File> {
    OpenOptions::new().write(true).create_new(true).open(path)
}

fn opt_f64(w: &mut impl Write, v: Option<f64>, prec: usize) -> std::io::Result<()> {
    match v {
        Some(x) => write!(w, "{x:.prec$},"),
        None => w.write_all(b","),
    }
}

impl FlightLog {
    /// Creates `dir` if needed and opens `<prefix>_<UTC stamp>.tlog` and
    /// `<prefix>_<UTC stamp>.ticks.csv` in it (with `_<n>` added if those exist).
    pub fn create(dir: impl AsRef<Path>, name_prefix: &str) -> Result<FlightLog, FlightLogError> {
        Self::create_with(dir, name_prefix, true)
    }

    /// Like [`create`](Self::create); the tick CSV only if `tick_records`.
    pub fn create_with(
        dir: impl AsRef<Path>,
        name_prefix: &str,
        tick_records: bool,
    ) -> Result<FlightLog, FlightLogError> {
        let dir = dir.as_ref();
        std::fs::create_dir_all(dir).map_err(|source| FlightLogError::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let stamp = utc_stamp(unix_now_us() / 1_000_000);
        let (tlog_path, tlog_file) = {
            let mut n = 0u32;
            loop {
                let base = if n == 0 {
                    format!("{name_prefix}_{stamp}")
                } else {
                    format!("{name_prefix}_{stamp}_{n}")
                };
                let p = dir.join(format!("{base}.tlog"));
                match open_new(&p) {
                    Ok(f) => break (p, f),
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists && n < 1000 => n += 1,
                    Err(source) => return Err(FlightLogError::Io { path: p, source }),
                }
            }
        };
        let (ticks_path, ticks) = if tick_records {
            let p = tlog_path.with_extension("ticks.csv");
            let f = open_new(&p).map_err(|source| FlightLogError::Io {
                path: p.clone(),
                source,
            })?;
            let mut w = BufWriter::with_capacity(BUF_BYTES, f);
            writeln!(w, "{TICK_HEADER}").map_err(|source| FlightLogError::Io {
                path: p.clone(),
                source,
            })?;
            (Some(p), Some(w))
        } else {
            (None, None)
        };
        let mut log = FlightLog {
            tlog_path,
            tlog: BufWriter::with_capacity(BUF_BYTES, tlog_file),
            ticks_path,
            ticks,
            frame: [0; mavlink::consts::MAX_FRAME_SIZE],
            last_flush: Instant::now(),
            write_errors: 0,
            packets: 0,
            tick_count: 0,
        };
        log.flush()?;
        Ok(log)
    }

    /// The `.tlog` path.
    pub fn tlog_path(&self) -> &Path {
        &self.tlog_path
    }

    /// The tick CSV path, if tick records are on.
    pub fn ticks_path(&self) -> Option<&Path> {
        self.ticks_path.as_deref()
    }

    /// Packets logged so far.
    pub fn packets_logged(&self) -> u64 {
        self.packets
    }

    /// Writes (packets, ticks) and flushes that failed so far, e.g. on a full disk. The log
    /// goes on trying; what could not be written is lost, the flight is not affected.
    pub fn write_errors(&self) -> u64 {
        self.write_errors
    }

    fn counted<T>(&mut self, r: Result<T, FlightLogError>) -> Result<T, FlightLogError> {
        if r.is_err() {
            self.write_errors += 1;
        }
        r
    }

    /// Tick records written so far.
    pub fn ticks_logged(&self) -> u64 {
        self.tick_count
    }

    /// Logs a sent or received message, stamped now. The header's system id must fit a u8
    /// (as every real MAVLink system id does) for pymavlink to read the frame.
    pub fn log_packet<M: Message>(
        &mut self,
        header: &MavHeader,
        msg: &M,
    ) -> Result<(), FlightLogError> {
        self.log_packet_at(unix_now_us(), header, msg)
    }

    /// Logs a message with an explicit timestamp (µs since the Unix epoch).
    pub fn log_packet_at<M: Message>(
        &mut self,
        unix_us: u64,
        header: &MavHeader,
        msg: &M,
    ) -> Result<(), FlightLogError> {
        let mut cursor: &mut [u8] = &mut self.frame[..];
        let len = mavlink::write_v2_msg(&mut cursor, *header, msg)
            .map_err(|_| FlightLogError::Encode(msg.message_name()))?;
        self.write_record(unix_us, len)
    }

    /// Logs raw frame bytes (e.g. exactly as received), stamped now.
    pub fn log_raw(&mut self, frame: &[u8]) -> Result<(), FlightLogError> {
        self.log_raw_at(unix_now_us(), frame)
    }

    /// Logs raw frame bytes with an explicit timestamp (µs since the Unix epoch).
    pub fn log_raw_at(&mut self, unix_us: u64, frame: &[u8]) -> Result<(), FlightLogError> {
        if frame.len() > self.frame.len() {
            return Err(FlightLogError::FrameTooLong(frame.len()));
        }
        self.frame[..frame.len()].copy_from_slice(frame);
        self.write_record(unix_us, frame.len())
    }

    fn write_record(&mut self, unix_us: u64, len: usize) -> Result<(), FlightLogError> {
        let r = self.write_record_inner(unix_us, len);
        self.counted(r)
    }

    fn write_record_inner(&mut self, unix_us: u64, len: usize) -> Result<(), FlightLogError> {
        let r = self
            .tlog
            .write_all(&unix_us.to_be_bytes())
            .and_then(|_| self.tlog.write_all(&self.frame[..len]));
        r.map_err(|source| FlightLogError::Io {
            path: self.tlog_path.clone(),
            source,
        })?;
        self.packets += 1;
        self.maybe_flush()
    }

    /// Writes one tick record (no-op if tick records are off).
    pub fn log_tick(&mut self, r: &TickRecord) -> Result<(), FlightLogError> {
        let res = self.log_tick_inner(r);
        self.counted(res)
    }

    fn log_tick_inner(&mut self, r: &TickRecord) -> Result<(), FlightLogError> {
        let Some(w) = self.ticks.as_mut() else {
            return Ok(());
        };
        let res = (|| -> std::io::Result<()> {
            write!(w, "{:.6},", r.t_s)?;
            match r.frame_seq {
                Some(s) => write!(w, "{s},")?,
                None => w.write_all(b",")?,
            }
            opt_f64(w, r.frame_capture_s, 6)?;
            opt_f64(w, r.frame_age_s, 6)?;
            match r.action {
                Some(a) => write!(w, "{:.5},{:.5},{:.5},{:.5},", a[0], a[1], a[2], a[3])?,
                None => w.write_all(b",,,,")?,
            }
            match r.gaze {
                Some(g) => write!(w, "{:.5},{:.5},", g[0], g[1])?,
                None => w.write_all(b",,")?,
            }
            match r.setpoint {
                Some(s) => write!(
                    w,
                    "{:.6},{:.6},{:.6},{:.6},{:.6},",
                    s.roll_rad, s.pitch_rad, s.yaw_rad, s.yaw_rate_rads, s.thrust
                )?,
                None => w.write_all(b",,,,,")?,
            }
            write!(w, "{},{},", r.gate.bits(), r.state.name())?;
            w.write_all(
                r.state
                    .reason()
                    .map(|x| x.as_str())
                    .unwrap_or("")
                    .as_bytes(),
            )?;
            write!(w, ",{},", r.command.as_str())?;
            let l = &r.latency;
            opt_f64(w, l.decode_ms, 3)?;
            opt_f64(w, l.resize_ms, 3)?;
            opt_f64(w, l.infer_ms, 3)?;
            opt_f64(w, l.map_ms, 3)?;
            match l.total_ms {
                Some(x) => writeln!(w, "{x:.3}"),
                None => w.write_all(b"\n"),
            }
        })();
        if let Err(source) = res {
            return Err(FlightLogError::Io {
                path: self.ticks_path.clone().unwrap_or_default(),
                source,
            });
        }
        self.tick_count += 1;
        self.maybe_flush()
    }

    fn maybe_flush(&mut self) -> Result<(), FlightLogError> {
        if self.last_flush.elapsed().as_secs_f64() >= FLUSH_INTERVAL_S {
            self.flush_inner()
        } else {
            Ok(())
        }
    }

    /// Flushes both files to the OS.
    pub fn flush(&mut self) -> Result<(), FlightLogError> {
        let r = self.flush_inner();
        self.counted(r)
    }

    fn flush_inner(&mut self) -> Result<(), FlightLogError> {
        self.last_flush = Instant::now();
        self.tlog.flush().map_err(|source| FlightLogError::Io {
            path: self.tlog_path.clone(),
            source,
        })?;
        if let Some(w) = self.ticks.as_mut() {
            w.flush().map_err(|source| FlightLogError::Io {
                path: self.ticks_path.clone().unwrap_or_default(),
                source,
            })?;
        }
        Ok(())
    }
}

impl Drop for FlightLog {
    fn drop(&mut self) {
        if let Err(e) = self.flush() {
            log::warn!("{e}");
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::VerticalMode;
    use crate::failsafe::Reason;
    use mavlink::dialects::ardupilotmega as apm;
    use mavlink::{MAVLinkV2MessageRaw, MavlinkVersion};

    fn test_dir(name: &str) -> PathBuf {
        let d = Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("target")
            .join("flightlog-test")
            .join(format!("{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn header(sys: u32, comp: u8, seq: u8) -> MavHeader {
        MavHeader {
            system_id: sys,
            component_id: comp,
            sequence: seq,
        }
    }

    fn heartbeat() -> apm::MavMessage {
        apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA {
            custom_mode: 20,
            mavtype: apm::MavType::MAV_TYPE_QUADROTOR,
            autopilot: apm::MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA,
            base_mode: apm::MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
                | apm::MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED,
            system_status: apm::MavState::MAV_STATE_ACTIVE,
            mavlink_version: 3,
        })
    }

    fn setpoint(k: u32) -> apm::MavMessage {
        apm::MavMessage::SET_ATTITUDE_TARGET(apm::SET_ATTITUDE_TARGET_DATA {
            time_boot_ms: k * 20,
            q: [1.0, 0.0, 0.0, 0.0],
            body_roll_rate: 0.0,
            body_pitch_rate: 0.0,
            body_yaw_rate: 0.1,
            thrust: 0.5,
            target_system: 1,
            target_component: 1,
            type_mask: apm::AttitudeTargetTypemask::empty(),
        })
    }

    /// Parses a tlog back: (timestamp, header fields, message).
    fn read_tlog(path: &Path) -> Vec<(u64, u32, u8, apm::MavMessage)> {
        let bytes = std::fs::read(path).unwrap();
        let mut out = Vec::new();
        let mut i = 0;
        while i < bytes.len() {
            let ts = u64::from_be_bytes(bytes[i..i + 8].try_into().unwrap());
            i += 8;
            assert_eq!(bytes[i], 0xFD, "MAVLink v2 magic at {i}");
            let plen = bytes[i + 1] as usize;
            let flen = 10 + plen + 2;
            let mut raw = [0u8; mavlink::consts::MAX_FRAME_SIZE];
            raw[..flen].copy_from_slice(&bytes[i..i + flen]);
            let raw = MAVLinkV2MessageRaw::from_bytes_unparsed(raw);
            assert!(
                raw.has_valid_crc::<apm::MavMessage>(),
                "CRC of record at {i}"
            );
            let msg = apm::MavMessage::parse(MavlinkVersion::V2, raw.message_id(), raw.payload())
                .unwrap();
            out.push((ts, raw.system_id(), raw.component_id(), msg));
            i += flen;
        }
        out
    }

    fn tick(t: f64, seq: u64) -> TickRecord {
        TickRecord {
            t_s: t,
            frame_seq: Some(seq),
            frame_capture_s: Some(t - 0.04),
            frame_age_s: Some(0.04),
            action: Some([0.1, -0.2, 0.3, -0.4]),
            gaze: Some([0.5, 0.25]),
            setpoint: Some(LoggedSetpoint::from_command(
                &AttitudeCommand {
                    roll_rad: 0.01,
                    pitch_rad: -0.02,
                    yaw_rate_rads: 0.03,
                    thrust: 0.55,
                    vertical: VerticalMode::ClimbRate,
                },
                1.5,
            )),
            gate: GateReport {
                slew_tilt: true,
                ..Default::default()
            },
            state: State::Nominal,
            command: Command::Policy,
            latency: StageLatencies {
                decode_ms: Some(1.25),
                resize_ms: Some(0.5),
                infer_ms: Some(12.0),
                map_ms: Some(0.01),
                total_ms: Some(20.0),
            },
        }
    }

    #[test]
    fn tlog_records_round_trip() {
        let dir = test_dir("roundtrip");
        let mut log = FlightLog::create(&dir, "unit").unwrap();
        let t0 = unix_now_us();
        for k in 0..100u32 {
            if k % 50 == 0 {
                log.log_packet(&header(1, 1, k as u8), &heartbeat())
                    .unwrap();
            }
            log.log_packet(&header(1, 191, k as u8), &setpoint(k))
                .unwrap();
        }
        // A raw frame (as received) goes in byte for byte.
        let mut raw = Vec::new();
        mavlink::write_v2_msg(&mut raw, header(1, 1, 7), &heartbeat()).unwrap();
        let t_raw = unix_now_us() + 1_000;
        log.log_raw_at(t_raw, &raw).unwrap();
        let mut text = apm::STATUSTEXT_DATA::DEFAULT;
        text.severity = apm::MavSeverity::MAV_SEVERITY_WARNING;
        text.text = "GRIL HOLD: stale frame 0.31s".into();
        log.log_packet(&header(1, 191, 200), &apm::MavMessage::STATUSTEXT(text))
            .unwrap();
        assert!(log.log_raw(&[0u8; 300]).is_err());
        assert_eq!(log.packets_logged(), 104);
        let path = log.tlog_path().to_path_buf();
        assert!(path.extension().unwrap() == "tlog");
        drop(log);

        let recs = read_tlog(&path);
        assert_eq!(recs.len(), 104);
        let hb = recs
            .iter()
            .filter(|r| matches!(r.3, apm::MavMessage::HEARTBEAT(_)))
            .count();
        assert_eq!(hb, 3);
        for (ts, _, _, _) in &recs {
            assert!(
                *ts >= t0 && *ts < t0 + 60_000_000,
                "timestamp {ts} near now {t0}"
            );
        }
        assert_eq!(recs[102].0, t_raw);
        match &recs[103].3 {
            apm::MavMessage::STATUSTEXT(d) => {
                assert!(d.text.to_str().unwrap().starts_with("GRIL HOLD"))
            }
            m => panic!("unexpected {m:?}"),
        }
        match &recs[1].3 {
            apm::MavMessage::SET_ATTITUDE_TARGET(d) => {
                assert_eq!(d.time_boot_ms, 0);
                assert_eq!(d.thrust, 0.5);
                assert_eq!(recs[1].2, 191);
            }
            m => panic!("unexpected {m:?}"),
        }
        // Keep a copy where hil_tests/check_tlog.py can find it.
        std::fs::copy(&path, dir.parent().unwrap().join("unit_sample.tlog")).unwrap();
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn tick_csv_has_header_and_fields() {
        let dir = test_dir("ticks");
        let mut log = FlightLog::create(&dir, "unit").unwrap();
        log.log_tick(&tick(1.0, 7)).unwrap();
        let mut r = tick(1.02, 8);
        r.action = None;
        r.gaze = None;
        r.setpoint = None;
        r.frame_seq = None;
        r.state = State::Hold {
            reason: Reason::StaleFrame,
            since_s: 1.0,
        };
        r.command = Command::Level;
        r.latency = StageLatencies::default();
        log.log_tick(&r).unwrap();
        let p = log.ticks_path().unwrap().to_path_buf();
        assert!(p.to_string_lossy().ends_with(".ticks.csv"));
        drop(log);
        let text = std::fs::read_to_string(&p).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        assert_eq!(lines[0], TICK_HEADER);
        let ncols = TICK_HEADER.split(',').count();
        assert_eq!(ncols, 24);
        for l in &lines[1..] {
            assert_eq!(l.split(',').count(), ncols, "{l}");
        }
        assert_eq!(
            lines[1],
            "1.000000,7,0.960000,0.040000,0.10000,-0.20000,0.30000,-0.40000,0.50000,0.25000,\
             0.010000,-0.020000,1.500000,0.030000,0.550000,4096,NOMINAL,,POLICY,1.250,0.500,12.000,0.010,20.000"
        );
        assert_eq!(
            lines[2],
            "1.020000,,0.980000,0.040000,,,,,,,,,,,,4096,HOLD,stale_frame,LEVEL,,,,,"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn flushed_within_interval_without_drop() {
        let dir = test_dir("flush");
        let mut log = FlightLog::create(&dir, "unit").unwrap();
        log.log_packet(&header(1, 1, 0), &heartbeat()).unwrap();
        log.log_tick(&tick(0.0, 0)).unwrap();
        // Buffered: nothing of the packet on disk yet (the header line was flushed at create).
        assert_eq!(std::fs::metadata(log.tlog_path()).unwrap().len(), 0);
        std::thread::sleep(std::time::Duration::from_secs_f64(FLUSH_INTERVAL_S + 0.05));
        log.log_packet(&header(1, 1, 1), &heartbeat()).unwrap();
        // The write after the interval flushed everything, while the log is still open.
        let on_disk = std::fs::metadata(log.tlog_path()).unwrap().len();
        assert_eq!(on_disk, 2 * (8 + 12 + 9));
        let csv = std::fs::read_to_string(log.ticks_path().unwrap()).unwrap();
        assert_eq!(csv.lines().count(), 2);
        std::mem::forget(log); // simulate a crash: no drop, yet the data is there
        assert_eq!(
            read_tlog(
                &std::fs::read_dir(&dir)
                    .unwrap()
                    .filter_map(|e| e.ok())
                    .map(|e| e.path())
                    .find(|p| p.extension().is_some_and(|x| x == "tlog"))
                    .unwrap()
            )
            .len(),
            2
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn names_do_not_collide_and_ticks_optional() {
        let dir = test_dir("names");
        let a = FlightLog::create(&dir, "f").unwrap();
        let b = FlightLog::create(&dir, "f").unwrap();
        assert_ne!(a.tlog_path(), b.tlog_path());
        let c = FlightLog::create_with(&dir, "g", false).unwrap();
        assert!(c.ticks_path().is_none());
        let name = a
            .tlog_path()
            .file_name()
            .unwrap()
            .to_string_lossy()
            .to_string();
        assert!(
            name.starts_with("f_20") && name.ends_with(".tlog"),
            "{name}"
        );
        // Unwritable location is a clean error naming the path.
        let blocker = dir.join("file");
        std::fs::write(&blocker, b"x").unwrap();
        let e = FlightLog::create(blocker.join("sub"), "x")
            .unwrap_err()
            .to_string();
        assert!(e.contains("file"), "{e}");
        drop((a, b, c));
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn utc_stamps() {
        assert_eq!(utc_stamp(0), "19700101-000000");
        assert_eq!(utc_stamp(951_782_400), "20000229-000000");
        assert_eq!(utc_stamp(1_700_000_000), "20231114-221320");
        assert_eq!(utc_stamp(4_102_444_799), "20991231-235959");
    }
}
