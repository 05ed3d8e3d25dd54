//! Typed pilot configuration: one TOML file -> [`PilotConfig`].
//!
//! Every key has a default, so an empty file is a valid (ArduPilot, serial, MJPEG) configuration
//! except for the model hash, which must be given (or explicitly waived with
//! `model.allow_unverified = true`). Unknown keys are errors naming the key
//! (`unknown key 'link.baud'`), and [`PilotConfig::validate`] checks every range, naming the key,
//! its value and the rule (`safety.max_tilt_deg = 95: must be in [1, 60]`).
//!
//! Units are in the key names (`_m`, `_s`, `_hz`, `_deg`, `_dps` = degrees per second,
//! `_dps2` = degrees per second squared). The shipped files `config/pilot.toml` and
//! `config/sitl.toml` document every key with unit, default and range.

pub use crate::link::LinkUrl;
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Path, PathBuf};

/// A configuration error. The display text always starts with `config error`, names the file
/// when there is one, and names the offending key.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("config error: cannot read {}: {source}", path.display())]
    Io {
        /// File that failed.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// TOML syntax or type error (toml's message, with line, column and a snippet).
    #[error("config error{}: {message}", in_file(path))]
    Parse {
        /// File, if loaded from one.
        path: Option<PathBuf>,
        /// toml's message.
        message: String,
    },
    /// A key that the pilot does not know (typo or a key from another version).
    #[error("config error{}: unknown key '{key}'", in_file(path))]
    UnknownKey {
        /// File, if loaded from one.
        path: Option<PathBuf>,
        /// Dotted key, e.g. `link.baud`.
        key: String,
    },
    /// A key whose value is out of range or malformed.
    #[error("config error{}: {key} = {value}: {reason}", in_file(path))]
    Invalid {
        /// File, if loaded from one.
        path: Option<PathBuf>,
        /// Dotted key, e.g. `safety.max_tilt_deg`.
        key: String,
        /// The offending value as written (TOML-ish).
        value: String,
        /// The rule it breaks.
        reason: String,
    },
}

fn in_file(path: &Option<PathBuf>) -> String {
    match path {
        Some(p) => format!(" in {}", p.display()),
        None => String::new(),
    }
}

impl ConfigError {
    /// Dotted key this error is about, if any.
    pub fn key(&self) -> Option<&str> {
        match self {
            ConfigError::UnknownKey { key, .. } | ConfigError::Invalid { key, .. } => Some(key),
            _ => None,
        }
    }

    fn with_path(mut self, file: &Path) -> Self {
        match &mut self {
            ConfigError::Parse { path, .. }
            | ConfigError::UnknownKey { path, .. }
            | ConfigError::Invalid { path, .. } => *path = Some(file.to_path_buf()),
            ConfigError::Io { .. } => {}
        }
        self
    }
}

fn invalid(key: &str, value: impl fmt::Display, reason: impl Into<String>) -> ConfigError {
    ConfigError::Invalid {
        path: None,
        key: key.to_string(),
        value: value.to_string(),
        reason: reason.into(),
    }
}

fn check_f64(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), ConfigError> {
    if v >= lo && v <= hi {
        Ok(())
    } else {
        Err(invalid(key, v, format!("must be in [{lo}, {hi}]")))
    }
}

fn check_u32(key: &str, v: u32, lo: u32, hi: u32) -> Result<(), ConfigError> {
    if v >= lo && v <= hi {
        Ok(())
    } else {
        Err(invalid(key, v, format!("must be in [{lo}, {hi}]")))
    }
}

fn quoted(s: &str) -> String {
    format!("{s:?}")
}

// ---------------------------------------------------------------------------------------------
// Top level

/// The whole pilot configuration (one TOML file).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
pub struct PilotConfig {
    /// `[link]`: MAVLink connection to the flight controller.
    pub link: LinkConfig,
    /// `[camera]`: frame source.
    pub camera: CameraConfig,
    /// `[model]`: the ONNX policy.
    pub model: ModelConfig,
    /// `[mapping]`: normalized action -> physical command.
    pub mapping: MappingConfig,
    /// `[safety]`: hard limits applied to every setpoint.
    pub safety: SafetyConfig,
    /// `[failsafe]`: thresholds and timings of the failsafe state machine.
    pub failsafe: FailsafeConfig,
    /// `[log]`: flight log.
    pub log: LogConfig,
    /// `[sitl]`: only for `gril-pilot sitl` (built-in world). Absent in a deployment file.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub sitl: Option<SitlConfig>,
}

impl PilotConfig {
    /// Reads, parses and validates a TOML file. Errors name the file and the key.
    pub fn load(path: impl AsRef<Path>) -> Result<PilotConfig, ConfigError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::from_toml_str(&text).map_err(|e| e.with_path(path))
    }

    /// Parses and validates TOML text.
    pub fn from_toml_str(text: &str) -> Result<PilotConfig, ConfigError> {
        let value: toml::Table = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: None,
            message: e.to_string(),
        })?;
        // Name unknown keys by their full dotted path before serde (whose message would only
        // say "unknown field `baud`").
        let schema = Self::key_schema();
        check_unknown_keys(&value, &schema, "")?;
        let cfg: PilotConfig = toml::from_str(text).map_err(|e| ConfigError::Parse {
            path: None,
            message: e.to_string(),
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// A table holding every known key (used to name unknown keys).
    fn key_schema() -> toml::Table {
        let mut full = PilotConfig::default();
        full.sitl = Some(SitlConfig::default());
        full.model.expect_method = Some(String::new());
        match toml::Table::try_from(full) {
            Ok(t) => t,
            // Serializing plain structs of strings, numbers and bools cannot fail; an empty schema
            // would only weaken the unknown-key message (serde's deny_unknown_fields still errors).
            Err(_) => toml::Table::new(),
        }
    }

    /// Checks every range and cross-key rule. Returns the first violation.
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.link.validate()?;
        self.camera.validate()?;
        self.model.validate()?;
        self.mapping.validate()?;
        self.safety.validate()?;
        self.failsafe.validate()?;
        self.log.validate()?;
        if let Some(s) = &self.sitl {
            s.validate()?;
        }
        self.validate_cross()
    }

    /// HEARTBEAT custom_mode of `link.mode` for the configured flight stack (the value the
    /// failsafe compares the FC's mode with, and DO_SET_MODE's param2). Valid after `validate`.
    pub fn commanded_mode(&self) -> Option<u32> {
        flight_mode_number(self.mapping.profile, &self.link.mode)
    }

    /// custom_mode of LAND for the configured flight stack (ArduCopter 9, PX4 AUTO.LAND).
    pub fn land_mode(&self) -> u32 {
        match flight_mode_number(self.mapping.profile, "LAND") {
            Some(m) => m,
            None => 9,
        }
    }

    fn validate_cross(&self) -> Result<(), ConfigError> {
        let m = &self.mapping;
        let s = &self.safety;
        if m.max_tilt_deg > s.max_tilt_deg {
            return Err(invalid(
                "mapping.max_tilt_deg",
                m.max_tilt_deg,
                format!("must be <= safety.max_tilt_deg = {}", s.max_tilt_deg),
            ));
        }
        if m.max_yaw_rate_dps > s.max_yaw_rate_dps {
            return Err(invalid(
                "mapping.max_yaw_rate_dps",
                m.max_yaw_rate_dps,
                format!(
                    "must be <= safety.max_yaw_rate_dps = {}",
                    s.max_yaw_rate_dps
                ),
            ));
        }
        // Hold values (what "level, hold altitude" sends) must be inside the thrust limits.
        let climb_rate_possible =
            m.profile == Profile::Ardupilot && m.vertical != VerticalSetting::Thrust;
        let raw_thrust_possible =
            m.profile == Profile::Px4 || m.vertical != VerticalSetting::ClimbRate;
        if climb_rate_possible && !(s.thrust_min < 0.5 && 0.5 < s.thrust_max) {
            return Err(invalid(
                "safety.thrust_min",
                s.thrust_min,
                format!(
                    "climb-rate thrust 0.5 (hold altitude) must lie strictly inside [safety.thrust_min, safety.thrust_max] = [{}, {}]",
                    s.thrust_min, s.thrust_max
                ),
            ));
        }
        if raw_thrust_possible && !(s.thrust_min < m.hover_thrust && m.hover_thrust < s.thrust_max)
        {
            return Err(invalid(
                "mapping.hover_thrust",
                m.hover_thrust,
                format!(
                    "must lie strictly inside [safety.thrust_min, safety.thrust_max] = [{}, {}]",
                    s.thrust_min, s.thrust_max
                ),
            ));
        }
        if m.profile == Profile::Px4 && m.vertical == VerticalSetting::ClimbRate {
            return Err(invalid(
                "mapping.vertical",
                quoted("climb_rate"),
                "PX4 offboard attitude takes raw thrust: use \"auto\" or \"thrust\"",
            ));
        }
        let modes: &[&str] = match m.profile {
            Profile::Ardupilot => &["GUIDED_NOGPS", "GUIDED"],
            Profile::Px4 => &["OFFBOARD"],
        };
        if !modes.contains(&self.link.mode.as_str()) {
            return Err(invalid(
                "link.mode",
                quoted(&self.link.mode),
                format!(
                    "must be one of {modes:?} for mapping.profile = {:?}",
                    m.profile.as_str()
                ),
            ));
        }
        if self.link.takeoff_alt_m < s.alt_floor_m || self.link.takeoff_alt_m > s.alt_ceiling_m {
            return Err(invalid(
                "link.takeoff_alt_m",
                self.link.takeoff_alt_m,
                format!(
                    "must be within [safety.alt_floor_m, safety.alt_ceiling_m] = [{}, {}]",
                    s.alt_floor_m, s.alt_ceiling_m
                ),
            ));
        }
        if self.link.own_compid == self.link.fc_compid && self.link.fc_compid != 0 {
            return Err(invalid(
                "link.own_compid",
                self.link.own_compid,
                "must differ from link.fc_compid",
            ));
        }
        if self.failsafe.inference_overrun_s > self.failsafe.stale_frame_s {
            return Err(invalid(
                "failsafe.inference_overrun_s",
                self.failsafe.inference_overrun_s,
                format!(
                    "must be <= failsafe.stale_frame_s = {} (an overrun longer than the stale limit is a stale frame)",
                    self.failsafe.stale_frame_s
                ),
            ));
        }
        Ok(())
    }
}

/// HEARTBEAT custom_mode for a mode name: ArduCopter mode numbers (GUIDED 4, LAND 9,
/// GUIDED_NOGPS 20); PX4 `main_mode << 16 | sub_mode << 24` (OFFBOARD 6, AUTO.LAND 4/6).
pub fn flight_mode_number(profile: Profile, name: &str) -> Option<u32> {
    match (profile, name) {
        (Profile::Ardupilot, "GUIDED") => Some(4),
        (Profile::Ardupilot, "LAND") => Some(9),
        (Profile::Ardupilot, "GUIDED_NOGPS") => Some(20),
        (Profile::Px4, "OFFBOARD") => Some(6 << 16),
        (Profile::Px4, "LAND") => Some((4 << 16) | (6 << 24)),
        _ => None,
    }
}

fn check_unknown_keys(
    value: &toml::Table,
    schema: &toml::Table,
    prefix: &str,
) -> Result<(), ConfigError> {
    for (k, v) in value {
        let dotted = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match schema.get(k) {
            None => {
                return Err(ConfigError::UnknownKey {
                    path: None,
                    key: dotted,
                });
            }
            Some(toml::Value::Table(sub_schema)) => {
                if let toml::Value::Table(sub) = v {
                    check_unknown_keys(sub, sub_schema, &dotted)?;
                }
                // A non-table where a table is expected is reported by serde as a type error.
            }
            Some(_) => {}
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// [link]

/// `[link]`: MAVLink 2 connection to the flight controller. The pilot uses the vehicle's sysid
/// (`fc_sysid`) with its own component id (`own_compid`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LinkConfig {
    /// Connection: `serial:<device>:<baud>`, `tcp:<host>:<port>` (client; also `tcpout:`),
    /// `udpin:<addr>:<port>`, `udpout:<host>:<port>`.
    /// Default `serial:/dev/ttyAMA0:921600`. See [`LinkUrl`].
    pub url: String,
    /// Flight controller system id; only its messages are accepted. 0 (the default) = the
    /// sender of the first autopilot HEARTBEAT, then locked for the flight; range [0, 255].
    /// Pin it where the FC's id is known (and sign the link: an unsigned link lets anyone who
    /// speaks first be the FC).
    pub fc_sysid: u8,
    /// Flight controller component id. 0 (the default) = that of the first autopilot
    /// HEARTBEAT (from `fc_sysid` where set); range [0, 255].
    pub fc_compid: u8,
    /// The pilot's component id. Default 191 (MAV_COMP_ID_ONBOARD_COMPUTER), range [1, 255],
    /// must differ from `fc_compid`.
    pub own_compid: u8,
    /// SET_ATTITUDE_TARGET stream rate, independent of the inference rate. Hz, default 50,
    /// range [1, 200]. ArduPilot's GUID_TIMEOUT (3 s) levels the vehicle if it stops.
    pub setpoint_rate_hz: f64,
    /// Rate requested (SET_MESSAGE_INTERVAL) for ATTITUDE and LOCAL_POSITION_NED. Hz, default 20,
    /// range [1, 200].
    pub telemetry_rate_hz: f64,
    /// Time to wait for the first flight-controller heartbeat. s, default 30, range [1, 600].
    pub connect_timeout_s: f64,
    /// Time to wait for a COMMAND_ACK before resending. s, default 1.0, range [0.1, 10].
    pub command_ack_timeout_s: f64,
    /// Resends of an unacknowledged COMMAND_LONG. Default 3, range [0, 10].
    pub command_retries: u32,
    /// Arm and take off automatically. Default false (a person arms); true only in SITL.
    pub auto_arm: bool,
    /// With `auto_arm`: how long to wait for the flight controller to be ready (its height,
    /// LOCAL_POSITION_NED, flowing; arming accepted). ArduCopter SITL needs about 42 s after
    /// boot. s, default 90, range [1, 600].
    pub ready_timeout_s: f64,
    /// With `auto_arm`: pause between arming attempts the flight controller refused (its
    /// PreArm reason is logged each time), until `ready_timeout_s`. s, default 2, range [0.2, 60].
    pub arm_retry_s: f64,
    /// Take-off height above the take-off point (when `auto_arm`). m, default 3.0,
    /// range [0.5, 100] and within [safety.alt_floor_m, safety.alt_ceiling_m].
    pub takeoff_alt_m: f64,
    /// Flight mode the pilot commands in: ArduPilot `GUIDED_NOGPS` (default) or `GUIDED`;
    /// PX4 `OFFBOARD`.
    pub mode: String,
    /// MAVLink 2 signing key file: 64 hex digits or the base64 of 32 bytes, readable by its
    /// owner only (chmod 600; `gril-pilot signing keygen` writes one). Empty (the default) =
    /// no signing. With a key the pilot signs every frame it sends; `gril-pilot signing setup`
    /// gives the same key to the flight controller (SETUP_SIGNING).
    pub signing_key_file: String,
    /// With a signing key: ignore every received frame that is unsigned, badly signed or
    /// replayed (counted in the flight summary, reported every 5 s in the log and by
    /// STATUSTEXT). Default true; false accepts unsigned frames (a migration step).
    pub require_signed: bool,
    /// Link id in our signatures. Default 0, range [0, 255].
    pub signing_link_id: u8,
    /// Attention telemetry: the policy's predicted gaze and raw action sent to the ground
    /// station as NAMED_VALUE_FLOAT (GAZE_X, GAZE_Y, ACT_ROLL, ACT_PITCH, ACT_YAW, ACT_THR) at
    /// this rate. Hz, default 5, 0 = off, else range [0.2, 50].
    pub attention_rate_hz: f64,
}

impl Default for LinkConfig {
    fn default() -> Self {
        LinkConfig {
            url: "serial:/dev/ttyAMA0:921600".into(),
            fc_sysid: 0,
            fc_compid: 0,
            own_compid: 191,
            setpoint_rate_hz: 50.0,
            telemetry_rate_hz: 20.0,
            connect_timeout_s: 30.0,
            command_ack_timeout_s: 1.0,
            command_retries: 3,
            auto_arm: false,
            ready_timeout_s: 90.0,
            arm_retry_s: 2.0,
            takeoff_alt_m: 3.0,
            mode: "GUIDED_NOGPS".into(),
            signing_key_file: String::new(),
            require_signed: true,
            signing_link_id: 0,
            attention_rate_hz: 5.0,
        }
    }
}

impl LinkConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        self.endpoint()?;
        if self.own_compid == 0 {
            return Err(invalid("link.own_compid", 0, "must be in [1, 255] (0 is broadcast)"));
        }
        if self.attention_rate_hz != 0.0 {
            check_f64("link.attention_rate_hz", self.attention_rate_hz, 0.2, 50.0)?;
        }
        self.signing_key()?;
        check_f64("link.setpoint_rate_hz", self.setpoint_rate_hz, 1.0, 200.0)?;
        check_f64("link.telemetry_rate_hz", self.telemetry_rate_hz, 1.0, 200.0)?;
        check_f64("link.connect_timeout_s", self.connect_timeout_s, 1.0, 600.0)?;
        check_f64(
            "link.command_ack_timeout_s",
            self.command_ack_timeout_s,
            0.1,
            10.0,
        )?;
        check_u32("link.command_retries", self.command_retries, 0, 10)?;
        check_f64("link.takeoff_alt_m", self.takeoff_alt_m, 0.5, 100.0)?;
        check_f64("link.ready_timeout_s", self.ready_timeout_s, 1.0, 600.0)?;
        check_f64("link.arm_retry_s", self.arm_retry_s, 0.2, 60.0)?;
        Ok(())
    }

    /// The signing key from `signing_key_file` (`None` when empty); the error names the key
    /// and the reason (missing file, readable by others, not a key).
    pub fn signing_key(&self) -> Result<Option<crate::link::SigningKey>, ConfigError> {
        if self.signing_key_file.is_empty() {
            return Ok(None);
        }
        crate::link::SigningKey::from_file(Path::new(&self.signing_key_file))
            .map(Some)
            .map_err(|e| invalid("link.signing_key_file", quoted(&self.signing_key_file), e.to_string()))
    }

    /// The parsed connection endpoint, with the link's own parser (valid after
    /// [`PilotConfig::validate`]).
    pub fn endpoint(&self) -> Result<LinkUrl, ConfigError> {
        LinkUrl::parse(&self.url).map_err(|e| invalid("link.url", quoted(&self.url), e.to_string()))
    }
}

// ---------------------------------------------------------------------------------------------
// [camera]

/// Frame source kind.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraSource {
    /// HTTP multipart MJPEG (`camera.url`), e.g. the SITL camera server.
    Mjpeg,
    /// Linux V4L2 camera (`camera.device`, feature `v4l2`).
    V4l2,
    /// A folder of recorded frames (`camera.replay_dir`).
    Replay,
}

/// V4L2 pixel format to request.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum V4l2Format {
    /// MJPEG if the camera offers it, else YUYV.
    Auto,
    /// Compressed MJPEG.
    Mjpeg,
    /// Uncompressed YUYV 4:2:2.
    Yuyv,
}

/// `[camera]`: where frames come from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// `mjpeg` (default), `v4l2` or `replay`.
    pub source: CameraSource,
    /// MJPEG stream URL (source = mjpeg). Default `http://127.0.0.1:5600/stream`; must start
    /// with `http://` and name a host.
    pub url: String,
    /// V4L2 device (source = v4l2). Default `/dev/video0`.
    pub device: String,
    /// V4L2 capture width. px, default 640, range [16, 4096].
    pub width: u32,
    /// V4L2 capture height. px, default 480, range [16, 4096].
    pub height: u32,
    /// V4L2 capture rate. frames/s, default 30, range [1, 240].
    pub fps: u32,
    /// V4L2 pixel format: `auto` (default), `mjpeg`, `yuyv`.
    pub v4l2_format: V4l2Format,
    /// Folder of frames (source = replay); required for replay. Default empty.
    pub replay_dir: String,
    /// Replay rate when the folder has no timestamps. frames/s, default 10, range [0.1, 240].
    pub replay_fps: f64,
    /// Start over at the end of the folder. Default false (end of folder = camera stopped).
    pub replay_loop: bool,
    /// No frame for this long on the MJPEG connection -> reconnect. s, default 2.0,
    /// range [0.1, 60].
    pub read_timeout_s: f64,
    /// A JPEG frame at least this many times the model input on both sides is decoded at 1/2,
    /// 1/4 or 1/8 scale in the DCT domain (the largest that keeps it at least the model's size),
    /// then resized: a 640x480 camera for a 96x96 model decodes at 160x120, several times
    /// cheaper. Frames nearer the model's size decode in full (the simulator's 224x224 for a
    /// 96 px model is 2.33x, decoded as in training). 0 = always decode in full. Default 3.0,
    /// range 0 or [1, 64]. Needs the `jpeg-dct-scaling` build feature (default on). A raw
    /// YUYV V4L2 camera follows the same rule in any build: its frame is averaged in 2x2, 4x4
    /// or 8x8 boxes in the colour-conversion pass (`camera::yuyv`).
    pub jpeg_dct_min_ratio: f64,
}

impl Default for CameraConfig {
    fn default() -> Self {
        CameraConfig {
            source: CameraSource::Mjpeg,
            url: "http://127.0.0.1:5600/stream".into(),
            device: "/dev/video0".into(),
            width: 640,
            height: 480,
            fps: 30,
            v4l2_format: V4l2Format::Auto,
            replay_dir: String::new(),
            replay_fps: 10.0,
            replay_loop: false,
            read_timeout_s: 2.0,
            jpeg_dct_min_ratio: 3.0,
        }
    }
}

impl CameraConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        match self.url.strip_prefix("http://") {
            Some(rest) if !rest.is_empty() && !rest.starts_with('/') && !rest.starts_with(':') => {}
            _ => {
                return Err(invalid(
                    "camera.url",
                    quoted(&self.url),
                    "must be http://<host>[:port]/<path>",
                ))
            }
        }
        if self.device.is_empty() {
            return Err(invalid(
                "camera.device",
                quoted(&self.device),
                "must not be empty",
            ));
        }
        check_u32("camera.width", self.width, 16, 4096)?;
        check_u32("camera.height", self.height, 16, 4096)?;
        check_u32("camera.fps", self.fps, 1, 240)?;
        check_f64("camera.replay_fps", self.replay_fps, 0.1, 240.0)?;
        check_f64("camera.read_timeout_s", self.read_timeout_s, 0.1, 60.0)?;
        let r = self.jpeg_dct_min_ratio;
        if !(r == 0.0 || (1.0..=64.0).contains(&r)) {
            return Err(invalid("camera.jpeg_dct_min_ratio", r, "must be 0 (always decode in full) or in [1, 64]"));
        }
        if self.source == CameraSource::Replay && self.replay_dir.is_empty() {
            return Err(invalid(
                "camera.replay_dir",
                quoted(&self.replay_dir),
                "must name a folder when camera.source = \"replay\"",
            ));
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// [model]

/// `[model]`: the ONNX policy file and its expected identity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ModelConfig {
    /// ONNX file, relative to the working directory. Default `models/gril_int8.onnx`.
    pub path: String,
    /// Expected sha256 of the file: 64 hex digits (from models/MODELS.md). Empty only with
    /// `allow_unverified = true`. Default empty.
    pub sha256: String,
    /// Fly a model whose hash is not configured. Default false; for development only, never in
    /// a deployment file.
    pub allow_unverified: bool,
    /// Refuse a model whose `gril.method` metadata differs: `gril`, `bc`, `agil` or `cgl`.
    /// Default: not checked.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub expect_method: Option<String>,
    /// Inference threads. Default 1, range [1, 16].
    pub threads: u32,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig {
            path: "models/gril_int8.onnx".into(),
            sha256: String::new(),
            allow_unverified: false,
            expect_method: None,
            threads: 1,
        }
    }
}

impl ModelConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if self.path.is_empty() {
            return Err(invalid(
                "model.path",
                quoted(&self.path),
                "must not be empty",
            ));
        }
        if self.sha256.is_empty() {
            if !self.allow_unverified {
                return Err(invalid(
                    "model.sha256",
                    quoted(&self.sha256),
                    "must be the model's sha256 (64 hex digits, see models/MODELS.md); \
                     an unverified model needs model.allow_unverified = true",
                ));
            }
        } else if self.sha256.len() != 64 || !self.sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(invalid(
                "model.sha256",
                quoted(&self.sha256),
                "must be 64 hex digits",
            ));
        }
        if let Some(m) = &self.expect_method {
            if !["gril", "bc", "agil", "cgl"].contains(&m.as_str()) {
                return Err(invalid(
                    "model.expect_method",
                    quoted(m),
                    "must be one of gril, bc, agil, cgl",
                ));
            }
        }
        check_u32("model.threads", self.threads, 1, 16)
    }

    /// The configured hash in lower case (empty if unverified).
    pub fn sha256_lower(&self) -> String {
        self.sha256.to_ascii_lowercase()
    }
}

// ---------------------------------------------------------------------------------------------
// [mapping]

/// Flight stack the setpoints are for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Profile {
    /// ArduCopter GUIDED_NOGPS: type_mask 0, thrust = climb rate (or raw with GUID_OPTIONS bit 3).
    Ardupilot,
    /// PX4 OFFBOARD: type_mask 3, raw thrust around `hover_thrust`.
    Px4,
}

impl Profile {
    /// Config spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Profile::Ardupilot => "ardupilot",
            Profile::Px4 => "px4",
        }
    }
}

/// How the throttle action maps to SET_ATTITUDE_TARGET.thrust.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum VerticalSetting {
    /// ArduPilot: read GUID_OPTIONS, bit 3 set = raw thrust, else climb rate. PX4: thrust.
    Auto,
    /// ArduPilot climb-rate semantics: thrust = 0.5 + 0.5 * throttle.
    ClimbRate,
    /// Raw thrust: throttle -1 / 0 / +1 -> 0 / hover_thrust / 1 (piecewise linear).
    Thrust,
}

/// `[mapping]`: normalized action -> physical command (docs/architecture.md "Actions to setpoints").
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MappingConfig {
    /// `ardupilot` (default) or `px4`.
    pub profile: Profile,
    /// Roll/pitch at action +-1. deg, default 20, range [1, 60], <= safety.max_tilt_deg.
    pub max_tilt_deg: f64,
    /// Yaw rate at action +-1. deg/s, default 90, range [1, 360], <= safety.max_yaw_rate_dps.
    pub max_yaw_rate_dps: f64,
    /// `auto` (default), `climb_rate` or `thrust`.
    pub vertical: VerticalSetting,
    /// Raw thrust that hovers, for PX4 (and ArduPilot with `vertical = "climb_rate"`, where it
    /// is unused). 0..1, default 0.5, range [0.1, 0.9]. ArduPilot in raw-thrust mode
    /// (GUID_OPTIONS bit 3) does not use it: the pilot reads the vehicle's own MOT_THST_HOVER and
    /// refuses to fly when it cannot.
    pub hover_thrust: f64,
}

impl Default for MappingConfig {
    fn default() -> Self {
        MappingConfig {
            profile: Profile::Ardupilot,
            max_tilt_deg: 20.0,
            max_yaw_rate_dps: 90.0,
            vertical: VerticalSetting::Auto,
            hover_thrust: 0.5,
        }
    }
}

impl MappingConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check_f64("mapping.max_tilt_deg", self.max_tilt_deg, 1.0, 60.0)?;
        check_f64(
            "mapping.max_yaw_rate_dps",
            self.max_yaw_rate_dps,
            1.0,
            360.0,
        )?;
        check_f64("mapping.hover_thrust", self.hover_thrust, 0.1, 0.9)
    }
}

// ---------------------------------------------------------------------------------------------
// [safety]

/// Source of the height above the take-off point (see [`SafetyConfig::height_source`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HeightSource {
    /// LOCAL_POSITION_NED `-z` (and `-vz`).
    LocalPosition,
    /// GLOBAL_POSITION_INT `relative_alt` (and `-vz`).
    RelativeAlt,
    /// LOCAL_POSITION_NED while fresh, else GLOBAL_POSITION_INT `relative_alt`.
    Auto,
}

impl HeightSource {
    /// Config spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            HeightSource::LocalPosition => "local_position",
            HeightSource::RelativeAlt => "relative_alt",
            HeightSource::Auto => "auto",
        }
    }
}

/// `[safety]`: hard limits the safety gate enforces on every setpoint, whatever the model says.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SafetyConfig {
    /// Largest roll, pitch and combined tilt. deg, default 25, range [1, 60].
    pub max_tilt_deg: f64,
    /// Largest yaw rate. deg/s, default 120, range [1, 360].
    pub max_yaw_rate_dps: f64,
    /// Smallest thrust field. 0..1, default 0.1, range [0, 1], < thrust_max.
    pub thrust_min: f64,
    /// Largest thrust field. 0..1, default 0.9, range [0, 1].
    pub thrust_max: f64,
    /// Roll/pitch command slew limit. deg/s, default 180, range [1, 2000].
    pub tilt_slew_dps: f64,
    /// Yaw-rate command slew limit. deg/s^2, default 360, range [1, 10000].
    pub yaw_rate_slew_dps2: f64,
    /// Thrust field slew limit. 1/s, default 1.0, range [0.05, 20].
    pub thrust_slew_per_s: f64,
    /// Below this height above the take-off point (LOCAL_POSITION_NED): no descent, climb.
    /// m, default 1.0, range [0, 500], < alt_ceiling_m.
    pub alt_floor_m: f64,
    /// Above this height above the take-off point: no climb. m, default 30, range [1, 1000].
    pub alt_ceiling_m: f64,
    /// Climb command below the floor, as a normalized throttle. Default 0.3, range [0.05, 1].
    pub floor_climb_throttle: f64,
    /// Height older than this is stale: no climb beyond hold. s, default 0.5, range [0.05, 5].
    pub alt_stale_s: f64,
    /// Where the height above the take-off point comes from: `local_position` (default,
    /// LOCAL_POSITION_NED: needs the FC's position estimate, i.e. GPS or another position
    /// source), `relative_alt` (GLOBAL_POSITION_INT.relative_alt: ArduPilot's barometer-led EKF
    /// height, also without GPS, e.g. in GUIDED_NOGPS indoors), or `auto` (LOCAL_POSITION_NED
    /// while it is fresh, else relative_alt).
    pub height_source: HeightSource,
    /// Raw-thrust mode, above the ceiling: the thrust cap falls below hover by this much per
    /// metre over the ceiling, so a wrong hover estimate cannot carry the vehicle on up (the
    /// overshoot is at most the hover error over this gain). 1/m, default 0.05, range [0, 1].
    pub ceiling_thrust_per_m: f64,
    /// Raw-thrust mode, above the ceiling: and by this much per m/s of climb (damping).
    /// s/m, default 0.1, range [0, 1].
    pub ceiling_thrust_per_mps: f64,
}

impl Default for SafetyConfig {
    fn default() -> Self {
        SafetyConfig {
            max_tilt_deg: 25.0,
            max_yaw_rate_dps: 120.0,
            thrust_min: 0.1,
            thrust_max: 0.9,
            tilt_slew_dps: 180.0,
            yaw_rate_slew_dps2: 360.0,
            thrust_slew_per_s: 1.0,
            alt_floor_m: 1.0,
            alt_ceiling_m: 30.0,
            floor_climb_throttle: 0.3,
            alt_stale_s: 0.5,
            height_source: HeightSource::LocalPosition,
            ceiling_thrust_per_m: 0.05,
            ceiling_thrust_per_mps: 0.1,
        }
    }
}

impl SafetyConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check_f64("safety.max_tilt_deg", self.max_tilt_deg, 1.0, 60.0)?;
        check_f64("safety.max_yaw_rate_dps", self.max_yaw_rate_dps, 1.0, 360.0)?;
        check_f64("safety.thrust_min", self.thrust_min, 0.0, 1.0)?;
        check_f64("safety.thrust_max", self.thrust_max, 0.0, 1.0)?;
        if self.thrust_min >= self.thrust_max {
            return Err(invalid(
                "safety.thrust_min",
                self.thrust_min,
                format!("must be < safety.thrust_max = {}", self.thrust_max),
            ));
        }
        check_f64("safety.tilt_slew_dps", self.tilt_slew_dps, 1.0, 2000.0)?;
        check_f64(
            "safety.yaw_rate_slew_dps2",
            self.yaw_rate_slew_dps2,
            1.0,
            10000.0,
        )?;
        check_f64(
            "safety.thrust_slew_per_s",
            self.thrust_slew_per_s,
            0.05,
            20.0,
        )?;
        check_f64("safety.alt_floor_m", self.alt_floor_m, 0.0, 500.0)?;
        check_f64("safety.alt_ceiling_m", self.alt_ceiling_m, 1.0, 1000.0)?;
        if self.alt_floor_m >= self.alt_ceiling_m {
            return Err(invalid(
                "safety.alt_floor_m",
                self.alt_floor_m,
                format!("must be < safety.alt_ceiling_m = {}", self.alt_ceiling_m),
            ));
        }
        check_f64(
            "safety.floor_climb_throttle",
            self.floor_climb_throttle,
            0.05,
            1.0,
        )?;
        check_f64("safety.alt_stale_s", self.alt_stale_s, 0.05, 5.0)?;
        check_f64("safety.ceiling_thrust_per_m", self.ceiling_thrust_per_m, 0.0, 1.0)?;
        check_f64("safety.ceiling_thrust_per_mps", self.ceiling_thrust_per_mps, 0.0, 1.0)
    }
}

// ---------------------------------------------------------------------------------------------
// [failsafe]

/// `[failsafe]`: when the pilot stops trusting the policy, and what it does then.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FailsafeConfig {
    /// Newest frame older than this -> HOLD. s, default 0.3, range [0.02, 5].
    pub stale_frame_s: f64,
    /// One inference slower than this counts as an overrun. s, default 0.25, range [0.005, 5],
    /// <= stale_frame_s.
    pub inference_overrun_s: f64,
    /// This many consecutive overruns -> HOLD. Default 3, range [1, 100].
    pub overrun_count: u32,
    /// Nothing from the flight controller (no heartbeat, no telemetry) for this long -> link
    /// lost. s, default 2.0, range [0.5, 30].
    pub fc_heartbeat_timeout_s: f64,
    /// Level hover time in HOLD before LAND (a cleared glitch returns to the policy within it).
    /// s, default 3.0, range [0, 60].
    pub hover_s: f64,
    /// Times per flight a HOLD may return to the policy; the next fault lands. Default 3,
    /// range [0, 100] (0 = every fault lands after the hover).
    pub max_recoveries: u32,
    /// Mission time limit after engaging, then LAND. s, default 0 (none), range [0, 86400].
    pub mission_max_s: f64,
}

impl Default for FailsafeConfig {
    fn default() -> Self {
        FailsafeConfig {
            stale_frame_s: 0.3,
            inference_overrun_s: 0.25,
            overrun_count: 3,
            fc_heartbeat_timeout_s: 2.0,
            hover_s: 3.0,
            max_recoveries: 3,
            mission_max_s: 0.0,
        }
    }
}

impl FailsafeConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        check_f64("failsafe.stale_frame_s", self.stale_frame_s, 0.02, 5.0)?;
        check_f64(
            "failsafe.inference_overrun_s",
            self.inference_overrun_s,
            0.005,
            5.0,
        )?;
        check_u32("failsafe.overrun_count", self.overrun_count, 1, 100)?;
        check_f64(
            "failsafe.fc_heartbeat_timeout_s",
            self.fc_heartbeat_timeout_s,
            0.5,
            30.0,
        )?;
        check_f64("failsafe.hover_s", self.hover_s, 0.0, 60.0)?;
        check_u32("failsafe.max_recoveries", self.max_recoveries, 0, 100)?;
        check_f64("failsafe.mission_max_s", self.mission_max_s, 0.0, 86400.0)
    }
}

// ---------------------------------------------------------------------------------------------
// [log]

/// `[log]`: flight log (`.tlog` of every MAVLink packet + per-tick CSV).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// Folder for flight logs, created if missing. Default `flightlogs`.
    pub dir: String,
    /// Also write one CSV record per tick. Default true.
    pub tick_records: bool,
}

impl Default for LogConfig {
    fn default() -> Self {
        LogConfig {
            dir: "flightlogs".into(),
            tick_records: true,
        }
    }
}

impl LogConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        if self.dir.is_empty() {
            return Err(invalid("log.dir", quoted(&self.dir), "must not be empty"));
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// [sitl]

/// SITL task.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SitlTask {
    /// Truck parked.
    Stationary,
    /// Truck driving a fixed path.
    Moving,
}

/// `[sitl]`: the built-in world for `gril-pilot sitl` (ignored by `fly`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SitlConfig {
    /// `stationary` (default) or `moving`.
    pub task: SitlTask,
    /// Start point: `eval:<n>` (n in [0, 9]), `train:<n>` (n in [0, 23]), or the training-region
    /// `extra:<n>` (n in [0, 47]) and `holdout:<n>` (n in [0, 23]). Default `eval:0`.
    pub start: String,
    /// World and rollout seed. Default 7 (the world of the shipped dataset, models and reports).
    pub seed: u64,
    /// Lockstep: the world waits for each frame's setpoint. Default true.
    pub lockstep: bool,
    /// Modelled compute latency in lockstep. s, default 0.05, range [0, 1].
    pub compute_latency_s: f64,
    /// Free-running speed relative to real time (lockstep = false). Default 1.0, range [0.1, 20].
    pub speedup: f64,
    /// MAVLink TCP port of the simulated flight stack. Default 5760, range [1, 65535].
    pub mavlink_port: u16,
    /// MJPEG camera port. Default 5600, range [1, 65535].
    pub camera_port: u16,
    /// Side of the square frames the simulated camera renders and serves (90 deg field of
    /// view), px. Default 112: a quarter of the demonstrations' 224 x 224 pixels, still above
    /// the shipped models' 96 x 96 input; it flies the shipped GRIL as well as 224 does
    /// (reports/2026-12-22-camera-px) at about twice the rollout rate. Range [32, 1024]. Every
    /// frame differs from another size's, so flights at 224 (every report before 2026-12-25,
    /// whose scripts pin `--camera-px 224`) are not these.
    pub camera_px: u32,
}

/// The allowed range of [`SitlConfig::camera_px`] (and `eval --camera-px`), px.
pub const SITL_CAMERA_PX: std::ops::RangeInclusive<u32> = 32..=1024;

/// Why a camera size outside [`SITL_CAMERA_PX`] is refused (the config key and `--camera-px`).
pub fn camera_px_range_reason() -> String {
    format!("must be in [{}, {}]", SITL_CAMERA_PX.start(), SITL_CAMERA_PX.end())
}

impl Default for SitlConfig {
    fn default() -> Self {
        SitlConfig {
            task: SitlTask::Stationary,
            start: "eval:0".into(),
            seed: 7,
            lockstep: true,
            compute_latency_s: 0.05,
            speedup: 1.0,
            mavlink_port: 5760,
            camera_port: 5600,
            camera_px: 112,
        }
    }
}

/// A parsed `sitl.start`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SitlStart {
    /// Evaluation start point n (0-based).
    Eval(u32),
    /// Training start point n (0-based).
    Train(u32),
    /// Extra training-region start point n (0-based; the simulator's `extra` set).
    Extra(u32),
    /// Held-out training-region start point n (0-based; the simulator's `holdout` set).
    Holdout(u32),
}

/// Number of evaluation start points.
pub const SITL_EVAL_STARTS: u32 = 10;
/// Number of training start points.
pub const SITL_TRAIN_STARTS: u32 = 24;
/// Number of extra training-region start points (the default world's).
pub const SITL_EXTRA_STARTS: u32 = 48;
/// Number of held-out training-region start points (the default world's).
pub const SITL_HOLDOUT_STARTS: u32 = 24;

impl SitlStart {
    /// Parses `eval:<n>` / `train:<n>` / `extra:<n>` / `holdout:<n>`.
    pub fn parse(s: &str) -> Result<SitlStart, String> {
        const EXPECTED: &str = "must be eval:<n>, train:<n>, extra:<n> or holdout:<n>";
        let (kind, n) = s.split_once(':').ok_or_else(|| EXPECTED.to_string())?;
        let n: u32 = n
            .parse()
            .map_err(|_| format!("'{n}' is not a start index"))?;
        let (count, start): (u32, fn(u32) -> SitlStart) = match kind {
            "eval" => (SITL_EVAL_STARTS, SitlStart::Eval),
            "train" => (SITL_TRAIN_STARTS, SitlStart::Train),
            "extra" => (SITL_EXTRA_STARTS, SitlStart::Extra),
            "holdout" => (SITL_HOLDOUT_STARTS, SitlStart::Holdout),
            _ => return Err(EXPECTED.to_string()),
        };
        if n < count {
            Ok(start(n))
        } else {
            Err(format!("{kind} start must be in [0, {}]", count - 1))
        }
    }
}

impl SitlConfig {
    fn validate(&self) -> Result<(), ConfigError> {
        SitlStart::parse(&self.start).map_err(|r| invalid("sitl.start", quoted(&self.start), r))?;
        check_f64("sitl.compute_latency_s", self.compute_latency_s, 0.0, 1.0)?;
        check_f64("sitl.speedup", self.speedup, 0.1, 20.0)?;
        if self.mavlink_port == 0 {
            return Err(invalid("sitl.mavlink_port", 0, "must be in [1, 65535]"));
        }
        if self.camera_port == 0 {
            return Err(invalid("sitl.camera_port", 0, "must be in [1, 65535]"));
        }
        if self.camera_port == self.mavlink_port {
            return Err(invalid(
                "sitl.camera_port",
                self.camera_port,
                "must differ from sitl.mavlink_port",
            ));
        }
        if !SITL_CAMERA_PX.contains(&self.camera_px) {
            return Err(invalid("sitl.camera_px", self.camera_px, camera_px_range_reason()));
        }
        Ok(())
    }

    /// The simulated camera: [`CameraConfig::default`] at `camera_px` x `camera_px`. Only in a
    /// build with the simulator (feature `sitl`); the section itself parses in every build.
    #[cfg(feature = "sitl")]
    pub fn camera(&self) -> gril_sim::render::CameraConfig {
        gril_sim::render::CameraConfig {
            width_px: self.camera_px,
            height_px: self.camera_px,
            ..gril_sim::render::CameraConfig::default()
        }
    }

    /// The parsed start point (valid after [`PilotConfig::validate`]).
    pub fn start_point(&self) -> Result<SitlStart, ConfigError> {
        SitlStart::parse(&self.start).map_err(|r| invalid("sitl.start", quoted(&self.start), r))
    }
}

// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;

    const HASH: &str = "0123456789abcdef0123456789abcdef0123456789abcdef0123456789abcdef";

    fn manifest(rel: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
    }

    fn with_hash(extra: &str) -> String {
        format!("[model]\nsha256 = \"{HASH}\"\n{extra}")
    }

    #[test]
    fn shipped_pilot_toml_parses_and_validates() {
        let c = PilotConfig::load(manifest("config/pilot.toml")).unwrap();
        assert_eq!(
            c.link.endpoint().unwrap(),
            LinkUrl::Serial {
                path: "/dev/ttyAMA0".into(),
                baud: 921600
            }
        );
        assert_eq!(c.camera.source, CameraSource::V4l2);
        assert!(!c.link.auto_arm);
        assert!(!c.model.allow_unverified);
        assert_eq!(c.model.sha256.len(), 64);
        assert!(c.sitl.is_none());
    }

    #[test]
    fn shipped_sitl_toml_parses_and_validates() {
        let c = PilotConfig::load(manifest("config/sitl.toml")).unwrap();
        assert_eq!(
            c.link.endpoint().unwrap(),
            LinkUrl::Tcp {
                host: "127.0.0.1".into(),
                port: 5760
            }
        );
        assert_eq!(
            c.link.endpoint().unwrap().mavlink_address(),
            "tcpout:127.0.0.1:5760"
        );
        assert_eq!(c.camera.source, CameraSource::Mjpeg);
        assert_eq!(c.camera.url, "http://127.0.0.1:5600/stream");
        assert!(c.link.auto_arm);
        let s = c.sitl.unwrap();
        assert!(s.lockstep);
        assert!(s.start_point().is_ok());
    }

    #[test]
    fn defaults_match_documentation() {
        let c = PilotConfig::from_toml_str(&with_hash("")).unwrap();
        assert_eq!(c.link.setpoint_rate_hz, 50.0);
        assert_eq!(c.link.own_compid, 191);
        assert_eq!(c.link.mode, "GUIDED_NOGPS");
        assert_eq!(c.mapping.max_tilt_deg, 20.0);
        assert_eq!(c.mapping.max_yaw_rate_dps, 90.0);
        assert_eq!(c.safety.max_tilt_deg, 25.0);
        assert_eq!(c.failsafe.stale_frame_s, 0.3);
        assert_eq!(c.failsafe.fc_heartbeat_timeout_s, 2.0);
        assert_eq!(c.failsafe.hover_s, 3.0);
        assert_eq!(c.log.dir, "flightlogs");
        assert!(c.log.tick_records);
        assert_eq!(
            c,
            PilotConfig {
                model: ModelConfig {
                    sha256: HASH.into(),
                    ..Default::default()
                },
                ..Default::default()
            }
        );
    }

    #[test]
    fn unknown_key_is_named() {
        let e = PilotConfig::from_toml_str(&with_hash("[link]\nbaud = 57600\n")).unwrap_err();
        assert_eq!(e.key(), Some("link.baud"));
        assert!(e.to_string().contains("unknown key 'link.baud'"), "{e}");
        let e = PilotConfig::from_toml_str(&with_hash("[sitl]\nlockstepp = true\n")).unwrap_err();
        assert!(
            e.to_string().contains("unknown key 'sitl.lockstepp'"),
            "{e}"
        );
        let e = PilotConfig::from_toml_str(&with_hash("[bogus]\nx = 1\n")).unwrap_err();
        assert!(e.to_string().contains("unknown key 'bogus'"), "{e}");
        let e = PilotConfig::from_toml_str("top = 1\n").unwrap_err();
        assert!(e.to_string().contains("unknown key 'top'"), "{e}");
    }

    #[test]
    fn unknown_key_names_file() {
        let dir = std::env::temp_dir().join(format!("gril-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("bad.toml");
        std::fs::write(&f, with_hash("[link]\nbaud = 57600\n")).unwrap();
        let e = PilotConfig::load(&f).unwrap_err().to_string();
        assert!(
            e.contains("bad.toml") && e.contains("unknown key 'link.baud'"),
            "{e}"
        );
        let e = PilotConfig::load(dir.join("missing.toml"))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cannot read") && e.contains("missing.toml"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn out_of_range_is_named() {
        let e =
            PilotConfig::from_toml_str(&with_hash("[safety]\nmax_tilt_deg = 95\n")).unwrap_err();
        assert_eq!(
            e.to_string(),
            "config error: safety.max_tilt_deg = 95: must be in [1, 60]"
        );
        let e =
            PilotConfig::from_toml_str(&with_hash("[link]\nsetpoint_rate_hz = 500\n")).unwrap_err();
        assert_eq!(e.key(), Some("link.setpoint_rate_hz"));
        let e = PilotConfig::from_toml_str(&with_hash("[failsafe]\nstale_frame_s = nan\n"))
            .unwrap_err();
        assert_eq!(e.key(), Some("failsafe.stale_frame_s"));
        let e = PilotConfig::from_toml_str(&with_hash("[link]\nown_compid = 0\n")).unwrap_err();
        assert_eq!(e.key(), Some("link.own_compid"));
        let e = PilotConfig::from_toml_str(&with_hash("[link]\nattention_rate_hz = 0.1\n")).unwrap_err();
        assert_eq!(e.key(), Some("link.attention_rate_hz"));
        let e = PilotConfig::from_toml_str(&with_hash("[link]\nsigning_key_file = \"/nonexistent/key\"\n"))
            .unwrap_err();
        assert_eq!(e.key(), Some("link.signing_key_file"));
        // 0 = learn the FC's ids from its first heartbeat (the default).
        let c = PilotConfig::from_toml_str(&with_hash("[link]\nfc_sysid = 0\n")).unwrap();
        assert_eq!((c.link.fc_sysid, c.link.fc_compid), (0, 0));
    }

    #[test]
    fn cross_key_rules() {
        let e = PilotConfig::from_toml_str(&with_hash(
            "[safety]\nalt_floor_m = 40\nalt_ceiling_m = 30\n",
        ))
        .unwrap_err();
        assert_eq!(e.key(), Some("safety.alt_floor_m"));
        let e =
            PilotConfig::from_toml_str(&with_hash("[mapping]\nmax_tilt_deg = 30\n")).unwrap_err();
        assert_eq!(e.key(), Some("mapping.max_tilt_deg"));
        assert!(e.to_string().contains("safety.max_tilt_deg = 25"), "{e}");
        let e = PilotConfig::from_toml_str(&with_hash("[mapping]\nmax_yaw_rate_dps = 200\n"))
            .unwrap_err();
        assert_eq!(e.key(), Some("mapping.max_yaw_rate_dps"));
        let e = PilotConfig::from_toml_str(&with_hash("[safety]\nthrust_min = 0.6\n")).unwrap_err();
        assert_eq!(e.key(), Some("safety.thrust_min"));
        let e =
            PilotConfig::from_toml_str(&with_hash("[mapping]\nprofile = \"px4\"\n")).unwrap_err();
        assert_eq!(e.key(), Some("link.mode"));
        let ok = PilotConfig::from_toml_str(&with_hash(
            "[mapping]\nprofile = \"px4\"\n[link]\nmode = \"OFFBOARD\"\n",
        ));
        assert!(ok.is_ok(), "{ok:?}");
        let e =
            PilotConfig::from_toml_str(&with_hash("[link]\ntakeoff_alt_m = 0.6\n")).unwrap_err();
        assert_eq!(e.key(), Some("link.takeoff_alt_m"));
        let e = PilotConfig::from_toml_str(&with_hash("[link]\nfc_compid = 1\nown_compid = 1\n")).unwrap_err();
        assert_eq!(e.key(), Some("link.own_compid"));
        // With the FC's compid learned (0), any own compid but 0 is accepted here.
        assert!(PilotConfig::from_toml_str(&with_hash("[link]\nown_compid = 1\n")).is_ok());
    }

    #[test]
    fn bad_url_is_named() {
        for url in [
            "ttyAMA0",
            "serial:/dev/ttyAMA0",
            "serial:/dev/ttyAMA0:fast",
            "serial::921600",
            "tcp:127.0.0.1",
            "tcp:127.0.0.1:0",
            "tcp:127.0.0.1:70000",
            "udp:1.2.3.4:14550",
            "udpout::14550",
        ] {
            let e = PilotConfig::from_toml_str(&with_hash(&format!("[link]\nurl = \"{url}\"\n")))
                .unwrap_err();
            assert_eq!(e.key(), Some("link.url"), "{url}: {e}");
            assert!(e.to_string().contains(url), "{e}");
        }
        for url in [
            "serial:/dev/ttyAMA0:921600",
            "tcp:127.0.0.1:5760",
            "udpin:0.0.0.0:14550",
            "udpout:gcs.local:14550",
        ] {
            assert!(PilotConfig::from_toml_str(&with_hash(&format!("[link]\nurl = \"{url}\"\n"))).is_ok(), "{url}");
        }
        let e = PilotConfig::from_toml_str(&with_hash("[camera]\nurl = \"rtsp://cam/stream\"\n"))
            .unwrap_err();
        assert_eq!(e.key(), Some("camera.url"));
    }

    #[test]
    fn jpeg_dct_min_ratio_is_zero_or_in_range() {
        for bad in ["0.5", "-1.0", "65.0", "nan"] {
            let e = PilotConfig::from_toml_str(&with_hash(&format!("[camera]\njpeg_dct_min_ratio = {bad}\n")))
                .unwrap_err();
            assert_eq!(e.key(), Some("camera.jpeg_dct_min_ratio"), "{bad}: {e}");
            assert!(e.to_string().contains("must be 0"), "{e}");
        }
        for ok in ["0.0", "1.0", "3.0", "64.0"] {
            let c = PilotConfig::from_toml_str(&with_hash(&format!("[camera]\njpeg_dct_min_ratio = {ok}\n")));
            assert!(c.is_ok(), "{ok}");
        }
        assert_eq!(CameraConfig::default().jpeg_dct_min_ratio, 3.0);
    }

    #[test]
    fn model_hash_rules() {
        let e = PilotConfig::from_toml_str("").unwrap_err();
        assert_eq!(e.key(), Some("model.sha256"));
        let e = PilotConfig::from_toml_str("[model]\nsha256 = \"abc\"\n").unwrap_err();
        assert_eq!(e.key(), Some("model.sha256"));
        let e =
            PilotConfig::from_toml_str(&"[model]\nsha256 = \"X\"\n".replace('X', &"g".repeat(64)))
                .unwrap_err();
        assert_eq!(e.key(), Some("model.sha256"));
        assert!(PilotConfig::from_toml_str("[model]\nallow_unverified = true\n").is_ok());
        let e = PilotConfig::from_toml_str(&with_hash("expect_method = \"ppo\"\n")).unwrap_err();
        assert_eq!(e.key(), Some("model.expect_method"));
        assert!(PilotConfig::from_toml_str(&with_hash("expect_method = \"gril\"\n")).is_ok());
    }

    #[test]
    fn type_and_enum_errors_are_parse_errors_with_location() {
        let e = PilotConfig::from_toml_str(&with_hash("[mapping]\nprofile = \"betaflight\"\n"))
            .unwrap_err();
        let s = e.to_string();
        assert!(
            matches!(e, ConfigError::Parse { .. })
                && s.contains("betaflight")
                && s.contains("line"),
            "{s}"
        );
        let e = PilotConfig::from_toml_str(&with_hash("[link]\nauto_arm = \"yes\"\n")).unwrap_err();
        assert!(e.to_string().contains("auto_arm"), "{e}");
        let e = PilotConfig::from_toml_str("[link\n").unwrap_err();
        assert!(matches!(e, ConfigError::Parse { .. }));
    }

    #[test]
    fn mode_numbers() {
        let c = PilotConfig::from_toml_str(&with_hash("")).unwrap();
        assert_eq!((c.commanded_mode(), c.land_mode()), (Some(20), 9));
        let c = PilotConfig::from_toml_str(&with_hash("[link]\nmode = \"GUIDED\"\n")).unwrap();
        assert_eq!(c.commanded_mode(), Some(4));
        let c = PilotConfig::from_toml_str(&with_hash(
            "[link]\nmode = \"OFFBOARD\"\n[mapping]\nprofile = \"px4\"\n",
        ))
        .unwrap();
        assert_eq!(
            (c.commanded_mode(), c.land_mode()),
            (Some(393216), 0x0604_0000)
        );
        let e = PilotConfig::from_toml_str(&with_hash("[link]\nmode = \"LOITER\"\n")).unwrap_err();
        assert_eq!(e.key(), Some("link.mode"));
    }

    #[test]
    fn sitl_start_forms() {
        assert_eq!(SitlStart::parse("eval:3"), Ok(SitlStart::Eval(3)));
        assert_eq!(SitlStart::parse("train:5"), Ok(SitlStart::Train(5)));
        assert!(SitlStart::parse("eval:10").is_err());
        assert!(SitlStart::parse("train:24").is_err());
        assert!(SitlStart::parse("test:1").is_err());
        assert_eq!(SitlStart::parse("extra:47"), Ok(SitlStart::Extra(47)));
        assert_eq!(SitlStart::parse("holdout:23"), Ok(SitlStart::Holdout(23)));
        assert_eq!(SitlStart::parse("holdout:24").unwrap_err(), "holdout start must be in [0, 23]");
        let e = PilotConfig::from_toml_str(&with_hash("[sitl]\nstart = \"eval:x\"\n")).unwrap_err();
        assert_eq!(e.key(), Some("sitl.start"));
    }

    #[test]
    #[cfg(feature = "sitl")]
    fn sitl_camera_size_has_a_default_and_a_range() {
        let c = PilotConfig::from_toml_str(&with_hash("[sitl]\n")).unwrap();
        let cam = c.sitl.as_ref().unwrap().camera();
        assert_eq!((cam.width_px, cam.height_px), (112, 112));
        // The rest of the camera is the simulator's (90 deg field of view, level mount), and
        // 224 is the simulator's own camera, the demonstrations'.
        let c = PilotConfig::from_toml_str(&with_hash("[sitl]\ncamera_px = 224\n")).unwrap();
        assert_eq!(c.sitl.as_ref().unwrap().camera(), gril_sim::render::CameraConfig::default());
        for bad in ["16", "2000"] {
            let e = PilotConfig::from_toml_str(&with_hash(&format!("[sitl]\ncamera_px = {bad}\n"))).unwrap_err();
            assert_eq!(e.key(), Some("sitl.camera_px"), "{e}");
            assert!(e.to_string().contains("[32, 1024]"), "{e}");
        }
    }
}
