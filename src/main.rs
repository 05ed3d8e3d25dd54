//! `gril-pilot`: the onboard autopilot's command line.
//!
//! - `fly --config F`: fly (a real vehicle, or any MAVLink + MJPEG endpoint the config names);
//! - `check --config F [--model M]`: validate the config and the model without flying;
//! - `bench --model M [--frames N] [--frames-dir D] [--input jpeg|yuyv]`: per-stage latency of the pipeline;
//! - `signing keygen --out F`, `signing setup --config F`: MAVLink 2 signing key, given to the FC;
//! - `gaze-view --tlog F --out D` or `gaze-view --link URL --camera URL --out D`: the pilot's
//!   attention telemetry, as a trace or drawn on the camera stream;
//! - `sitl [...]` (feature `sitl`): start the built-in world on loopback and fly it with the same
//!   code path as `fly`, then print the outcome.
//!
//! Logging: `RUST_LOG` (default `info`).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

use gril_pilot::bench::{run_bench, FrameSet};
use gril_pilot::config::PilotConfig;
use gril_pilot::pilot::{self, ClockChoice, FlyOptions};

#[derive(Parser)]
#[command(
    name = "gril-pilot",
    version,
    about = "Onboard autopilot: flies a quadrotor from its camera with a GRIL policy"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Fly: connect to the flight controller and camera of the config and run the pilot loop.
    Fly {
        /// Configuration file (e.g. config/pilot.toml).
        #[arg(long)]
        config: PathBuf,
        /// Fly this model instead of model.path.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Expected sha256 of --model (default: looked up in MODELS.md next to it).
        #[arg(long, requires = "model")]
        sha256: Option<String>,
    },
    /// Validate the config and load + contract-check the model with its hash; nonzero exit on
    /// any problem.
    Check {
        /// Configuration file.
        #[arg(long)]
        config: PathBuf,
        /// Check this model instead of model.path.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Expected sha256 of --model (default: looked up in MODELS.md next to it).
        #[arg(long, requires = "model")]
        sha256: Option<String>,
    },
    /// Per-stage latency benchmark (decode, resize, inference, mapping, encode, end to end).
    Bench {
        /// ONNX model.
        #[arg(long)]
        model: PathBuf,
        /// Timed iterations.
        #[arg(long, default_value_t = 500)]
        frames: usize,
        /// Folder of recorded .jpg/.png frames (default: synthetic 640x480 JPEGs).
        #[arg(long)]
        frames_dir: Option<PathBuf>,
        /// Inference threads.
        #[arg(long, default_value_t = 1)]
        threads: usize,
        /// camera.jpeg_dct_min_ratio: JPEGs at least this many times the model input decode at a
        /// reduced DCT scale (0 = always in full; default: the config default).
        #[arg(long, default_value_t = gril_pilot::config::CameraConfig::default().jpeg_dct_min_ratio)]
        jpeg_dct_min_ratio: f64,
        /// What the camera delivers: `jpeg` (MJPEG, the default) or `yuyv` (raw V4L2 frames: the
        /// same frames converted to packed YUYV; decode is then the colour conversion with its
        /// box reduction).
        #[arg(long, default_value = "jpeg", value_parser = ["jpeg", "yuyv"])]
        input: String,
    },
    /// MAVLink 2 signing: make a key, give it to the flight controller.
    Signing {
        #[command(subcommand)]
        cmd: SigningCmd,
    },
    /// Attention telemetry viewer: the pilot's predicted gaze (GAZE_X, GAZE_Y) and raw action
    /// (ACT_*) from a flight log, or live from a MAVLink stream drawn on the camera stream.
    GazeView(GazeViewArgs),
    /// Fly the built-in SITL world on loopback (same code path as `fly`) and print the outcome.
    #[cfg(feature = "sitl")]
    Sitl {
        /// Configuration file.
        #[arg(long, default_value = "config/sitl.toml")]
        config: PathBuf,
        /// Task: stationary or moving (default: sitl.task).
        #[arg(long)]
        task: Option<String>,
        /// Start point eval:N, train:N, extra:N or holdout:N (default: sitl.start).
        #[arg(long)]
        start: Option<String>,
        /// World seed (default: sitl.seed).
        #[arg(long)]
        seed: Option<u64>,
        /// Fly this model instead of model.path.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Expected sha256 of --model (default: looked up in MODELS.md next to it).
        #[arg(long, requires = "model")]
        sha256: Option<String>,
        /// Free-running real time instead of lockstep.
        #[arg(long)]
        realtime: bool,
        /// Flight stack: builtin (gril-sim's ArduCopter-like stack, lockstep or real time) or
        /// ardupilot (real ArduCopter SITL flying our vehicle through the JSON backend; real
        /// time).
        #[arg(long, default_value = "builtin")]
        fc: FcChoice,
        /// With --fc ardupilot: the folder with `arducopter` and `copter.parm` (default:
        /// $GRIL_ARDUPILOT_SITL, else ../shared/peers/ardupilot-sitl next to the checkout).
        #[arg(long)]
        ardupilot: Option<PathBuf>,
        /// With --fc ardupilot: ArduCopter parameter NAME=VALUE on top of copter.parm (repeatable).
        #[arg(long = "ap-param", value_parser = parse_ap_param)]
        ap_params: Vec<(String, f64)>,
    },
    /// Closed-loop evaluation: every model x task x eval start x rollout flown in lockstep SITL
    /// (same code path as `fly`); writes results.csv, table.md (Table 1), figures, config.json.
    #[cfg(feature = "sitl")]
    Eval(sitl::EvalArgs),
}

#[derive(Subcommand)]
enum SigningCmd {
    /// Write a new random 32-byte key (64 hex digits, mode 0600) for `link.signing_key_file`.
    Keygen {
        /// The key file to create (refused if it exists, unless --force).
        #[arg(long)]
        out: PathBuf,
        /// Overwrite an existing file.
        #[arg(long)]
        force: bool,
    },
    /// Give the key to the flight controller (SETUP_SIGNING; on the ground, disarmed) over the
    /// config's link, then check that the FC signs with it.
    Setup {
        /// Configuration file (its [link]: url, ids, signing_key_file).
        #[arg(long)]
        config: PathBuf,
        /// The key file (default: link.signing_key_file).
        #[arg(long)]
        key_file: Option<PathBuf>,
        /// How long to wait for the FC's heartbeat and then for its signed frames, s.
        #[arg(long, default_value_t = 10.0)]
        timeout_s: f64,
    },
}

/// `gaze-view`: from a flight log, or live.
#[derive(clap::Args)]
struct GazeViewArgs {
    /// A flight log (.tlog: the pilot's own, or a ground station's): writes attention.csv and
    /// trace.png (gaze x/y and the raw action over time).
    #[arg(long, conflicts_with_all = ["link", "camera"], required_unless_present = "link")]
    tlog: Option<PathBuf>,
    /// Live: where the pilot's telemetry can be heard, in the mavlink crate's address form
    /// (tcpout:HOST:PORT, e.g. a ground-station port of the flight controller, which forwards
    /// it; udpin:0.0.0.0:14550).
    #[arg(long, requires = "camera")]
    link: Option<String>,
    /// Live: the camera's MJPEG stream (http://HOST:PORT/PATH); the gaze is drawn on it.
    #[arg(long)]
    camera: Option<String>,
    /// Live: frame size to draw on (the stream is resized to it).
    #[arg(long, default_value_t = 320)]
    width: u32,
    /// Live: see --width.
    #[arg(long, default_value_t = 240)]
    height: u32,
    /// Live: frames to write before stopping.
    #[arg(long, default_value_t = 40)]
    frames: usize,
    /// Live: give up after this long, s.
    #[arg(long, default_value_t = 60.0)]
    timeout_s: f64,
    /// Output folder.
    #[arg(long)]
    out: PathBuf,
}

/// The flight stack a SITL flight uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum FcChoice {
    /// gril-sim's own ArduCopter-like flight stack (lockstep or real time).
    Builtin,
    /// Real ArduCopter SITL through gril-sim's JSON physics backend (real time).
    Ardupilot,
}

/// `NAME=VALUE` of an ArduCopter parameter.
#[cfg(feature = "sitl")]
fn parse_ap_param(s: &str) -> std::result::Result<(String, f64), String> {
    let (k, v) = s.split_once('=').ok_or_else(|| format!("{s:?}: expected NAME=VALUE"))?;
    let v: f64 = v.trim().parse().map_err(|_| format!("{s:?}: {v:?} is not a number"))?;
    let k = k.trim();
    if k.is_empty() || !k.chars().all(|c| c.is_ascii_uppercase() || c.is_ascii_digit() || c == '_') || !v.is_finite() {
        return Err(format!("{s:?}: expected an ArduPilot parameter name (A-Z, 0-9, _) and a finite value"));
    }
    Ok((k.to_string(), v))
}

/// `KEY=VALUE` with a dotted lower-case settings path (`expert.cruise_speed_mps`) and a finite number.
#[cfg(feature = "sitl")]
fn parse_setting(s: &str) -> std::result::Result<(String, f64), String> {
    let (k, v) = s.split_once('=').ok_or_else(|| format!("{s:?}: expected KEY=VALUE"))?;
    let v: f64 = v.trim().parse().map_err(|_| format!("{s:?}: {v:?} is not a number"))?;
    let k = k.trim();
    if k.is_empty() || !k.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_' || c == '.') || !v.is_finite() {
        return Err(format!("{s:?}: expected a settings path (a-z, 0-9, _, .) and a finite value"));
    }
    Ok((k.to_string(), v))
}

// ---------------------------------------------------------------------------------------------
// SIGINT / SIGTERM -> stop flag (std only: the handler just stores an atomic).

static SIGNALLED: AtomicBool = AtomicBool::new(false);

#[cfg(unix)]
mod signals {
    use super::SIGNALLED;
    use std::sync::atomic::Ordering;

    const SIGINT: i32 = 2;
    const SIGTERM: i32 = 15;
    const SIG_DFL: usize = 0;

    extern "C" {
        fn signal(signum: i32, handler: usize) -> usize;
    }

    extern "C" fn on_signal(signum: i32) {
        SIGNALLED.store(true, Ordering::SeqCst);
        // A second signal kills the process the default way.
        // SAFETY: signal() is async-signal-safe; SIG_DFL is a valid disposition.
        unsafe {
            signal(signum, SIG_DFL);
        }
    }

    pub fn install() {
        let h = on_signal as extern "C" fn(i32) as usize;
        // SAFETY: installing a handler that only stores an atomic and calls signal().
        unsafe {
            signal(SIGINT, h);
            signal(SIGTERM, h);
        }
    }
}

#[cfg(not(unix))]
mod signals {
    pub fn install() {}
}

/// A stop flag set by SIGINT/SIGTERM (polled by a small thread every 20 ms).
fn stop_flag() -> Arc<AtomicBool> {
    signals::install();
    let flag = Arc::new(AtomicBool::new(false));
    let f = Arc::clone(&flag);
    let _ = std::thread::Builder::new()
        .name("signals".into())
        .spawn(move || loop {
            if SIGNALLED.load(Ordering::SeqCst) {
                log::warn!("stop requested (signal)");
                f.store(true, Ordering::SeqCst);
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        });
    flag
}

// ---------------------------------------------------------------------------------------------

fn main() -> ExitCode {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    let cli = Cli::parse();
    let r = match cli.cmd {
        Cmd::Fly {
            config,
            model,
            sha256,
        } => cmd_fly(&config, model, sha256),
        Cmd::Check {
            config,
            model,
            sha256,
        } => cmd_check(&config, model.as_deref(), sha256.as_deref()),
        Cmd::Bench {
            model,
            frames,
            frames_dir,
            threads,
            jpeg_dct_min_ratio,
            input,
        } => cmd_bench(&model, frames, frames_dir, threads, jpeg_dct_min_ratio, &input),
        Cmd::Signing { cmd: SigningCmd::Keygen { out, force } } => cmd_signing_keygen(&out, force),
        Cmd::Signing { cmd: SigningCmd::Setup { config, key_file, timeout_s } } => {
            cmd_signing_setup(&config, key_file.as_deref(), timeout_s)
        }
        Cmd::GazeView(a) => cmd_gaze_view(a),
        #[cfg(feature = "sitl")]
        Cmd::Sitl {
            config,
            task,
            start,
            seed,
            model,
            sha256,
            realtime,
            fc,
            ardupilot,
            ap_params,
        } => match fc {
            FcChoice::Builtin => sitl::cmd_sitl(&config, task, start, seed, model, sha256, realtime),
            FcChoice::Ardupilot => sitl::cmd_sitl_ardupilot(&config, task, start, seed, model, sha256, ardupilot, ap_params),
        },
        #[cfg(feature = "sitl")]
        Cmd::Eval(args) => sitl::cmd_eval(args),
    };
    match r {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("gril-pilot: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn cmd_fly(config: &Path, model: Option<PathBuf>, sha256: Option<String>) -> Result<()> {
    let cfg = PilotConfig::load(config)?;
    // Against a lockstep simulator the flight stack's time is the pilot's clock (docs/architecture.md
    // "Time and lockstep"); a deployment config has no [sitl] section and flies on the
    // monotonic clock.
    let clock = match &cfg.sitl {
        Some(s) if s.lockstep => ClockChoice::Lockstep(Arc::new(gril_pilot::clock::SimClock::new())),
        _ => ClockChoice::Monotonic,
    };
    let opts = FlyOptions {
        clock,
        stop: stop_flag(),
        model_path: model,
        model_sha256: sha256,
        log_prefix: "flight".into(),
        ..FlyOptions::default()
    };
    let summary = pilot::fly(&cfg, opts)?;
    println!("{summary}");
    Ok(())
}

fn cmd_check(config: &Path, model: Option<&Path>, sha256: Option<&str>) -> Result<()> {
    let cfg = PilotConfig::load(config)?;
    println!("config {}: valid", config.display());
    println!(
        "  link     {} ({}, we are compid {}), mode {}, auto_arm {}",
        cfg.link.url,
        match (cfg.link.fc_sysid, cfg.link.fc_compid) {
            (0, 0) => "FC = the first autopilot heartbeat's sender, then locked".to_string(),
            (s, c) => format!("FC {}/{}", auto_id(s), auto_id(c)),
        },
        cfg.link.own_compid,
        cfg.link.mode,
        cfg.link.auto_arm
    );
    println!(
        "  streams  setpoints {} Hz, telemetry {} Hz, attention {}",
        cfg.link.setpoint_rate_hz,
        cfg.link.telemetry_rate_hz,
        if cfg.link.attention_rate_hz > 0.0 { format!("{} Hz", cfg.link.attention_rate_hz) } else { "off".into() }
    );
    match cfg.link.signing_key()? {
        Some(_) => println!(
            "  signing  MAVLink 2, key {} (link id {}; {})",
            cfg.link.signing_key_file,
            cfg.link.signing_link_id,
            if cfg.link.require_signed { "unsigned frames ignored" } else { "unsigned frames accepted" }
        ),
        None => println!("  signing  off (link.signing_key_file empty): anyone on the link is believed"),
    }
    let cam = &cfg.camera;
    let cam_desc = match cam.source {
        gril_pilot::config::CameraSource::Mjpeg => format!("mjpeg {}", cam.url),
        gril_pilot::config::CameraSource::V4l2 => format!(
            "v4l2 {} {}x{} @ {} fps ({:?})",
            cam.device, cam.width, cam.height, cam.fps, cam.v4l2_format
        ),
        gril_pilot::config::CameraSource::Replay => format!(
            "replay {} ({} fps, loop {})",
            cam.replay_dir, cam.replay_fps, cam.replay_loop
        ),
    };
    println!("  camera   {cam_desc}");
    println!(
        "  mapping  {} tilt {} deg, yaw rate {} deg/s, vertical {:?}, hover thrust {}",
        cfg.mapping.profile.as_str(),
        cfg.mapping.max_tilt_deg,
        cfg.mapping.max_yaw_rate_dps,
        cfg.mapping.vertical,
        cfg.mapping.hover_thrust
    );
    let s = &cfg.safety;
    println!(
        "  safety   tilt <= {} deg, yaw rate <= {} deg/s, thrust [{}, {}], height [{}, {}] m",
        s.max_tilt_deg,
        s.max_yaw_rate_dps,
        s.thrust_min,
        s.thrust_max,
        s.alt_floor_m,
        s.alt_ceiling_m
    );
    let f = &cfg.failsafe;
    println!("  failsafe stale frame {} s, overrun {} s x{}, FC heartbeat {} s, hover {} s, mission limit {} s", f.stale_frame_s, f.inference_overrun_s, f.overrun_count, f.fc_heartbeat_timeout_s, f.hover_s, f.mission_max_s);
    if cfg.camera.source == gril_pilot::config::CameraSource::V4l2 && !cfg!(feature = "v4l2") {
        bail!("camera.source = \"v4l2\" but this build has no V4L2 support (build with --features v4l2)");
    }
    gril_pilot::link::LinkUrl::parse(&cfg.link.url).context("link.url")?;
    let policy = pilot::load_policy(&cfg.model, model, sha256)
        .with_context(|| format!("config {}", config.display()))?;
    let (h, w) = policy.input_hw();
    let md = policy.metadata();
    println!("model {}: contract OK", policy.path().display());
    println!(
        "  sha256   {} ({})",
        policy.sha256(),
        if model.is_none() && cfg.model.sha256.is_empty() {
            "NOT verified"
        } else {
            "verified"
        }
    );
    println!(
        "  method   {} ({}), input {}x{} RGB8, gaze output {}",
        md.method.as_str(),
        md.quantization.as_str(),
        w,
        h,
        policy.has_gaze()
    );
    println!("  dataset  {}", md.dataset);
    match md.context {
        Some(c) => println!("  context  {c}: fed from the pilot's own last yaw output, cleared on engage"),
        None => println!("  context  none (image only)"),
    }
    println!(
        "  plan     {} nodes, loaded in {:.0} ms",
        policy.node_count(),
        policy.load_time_s() * 1e3
    );
    Ok(())
}

/// A configured id, 0 shown as what it means.
fn auto_id(v: u8) -> String {
    if v == 0 {
        "auto".into()
    } else {
        v.to_string()
    }
}

fn cmd_signing_keygen(out: &Path, force: bool) -> Result<()> {
    use std::io::{Read, Write};
    use std::os::unix::fs::OpenOptionsExt;
    let mut key = [0u8; 32];
    std::fs::File::open("/dev/urandom")
        .and_then(|mut f| f.read_exact(&mut key))
        .context("reading /dev/urandom")?;
    let key = gril_pilot::link::SigningKey(key);
    let mut opts = std::fs::OpenOptions::new();
    opts.write(true).mode(0o600);
    if force {
        opts.create(true).truncate(true);
    } else {
        opts.create_new(true);
    }
    let mut f = opts
        .open(out)
        .with_context(|| format!("creating {} (--force overwrites an existing key)", out.display()))?;
    // An existing file keeps its mode through truncate: make it the owner's alone.
    std::fs::set_permissions(out, std::os::unix::fs::PermissionsExt::from_mode(0o600))?;
    writeln!(f, "{}", key.to_hex()).with_context(|| format!("writing {}", out.display()))?;
    println!("signing key written to {} (mode 600): set link.signing_key_file to it, then run `gril-pilot signing setup`", out.display());
    Ok(())
}

fn cmd_signing_setup(config: &Path, key_file: Option<&Path>, timeout_s: f64) -> Result<()> {
    use gril_pilot::link::{Link, LinkOptions, LinkUrl, SigningKey, SigningOptions};
    if !(timeout_s > 0.0 && timeout_s <= 600.0) {
        bail!("--timeout-s {timeout_s}: must be in (0, 600]");
    }
    let cfg = PilotConfig::load(config)?;
    let key = match key_file {
        Some(p) => SigningKey::from_file(p)?,
        None => cfg.link.signing_key()?.ok_or_else(|| {
            anyhow::anyhow!("link.signing_key_file is empty in {}: name the key there or with --key-file", config.display())
        })?,
    };
    let url = LinkUrl::parse(&cfg.link.url).context("link.url")?;
    // Our frames are signed (an FC without a key accepts them; one with this key needs them),
    // and the FC's are accepted either way, so the link works before and after the setup.
    let opts = LinkOptions {
        fc_sysid: cfg.link.fc_sysid,
        fc_compid: cfg.link.fc_compid,
        own_compid: cfg.link.own_compid,
        connect_timeout_s: timeout_s,
        signing: Some(SigningOptions { key: key.clone(), link_id: cfg.link.signing_link_id, require_signed: false }),
        ..LinkOptions::default()
    };
    let link = Link::start(&url, opts, None).with_context(|| format!("connecting to {url}"))?;
    let timeout = Duration::from_secs_f64(timeout_s);
    link.wait_heartbeat(timeout).context("waiting for the flight controller's heartbeat")?;
    let (sys, comp) = link.fc_ids().unwrap_or_default();
    let before = link.stats();
    link.setup_signing(&key).context("SETUP_SIGNING")?;
    // The FC signs from the next frame on: wait for validly signed frames after the setup.
    let deadline = std::time::Instant::now() + timeout;
    let mut signed = 0;
    while std::time::Instant::now() < deadline {
        std::thread::sleep(Duration::from_millis(200));
        let now = link.stats();
        signed = now.signed_ok - before.signed_ok;
        if signed >= 3 && link.wait_heartbeat(Duration::from_millis(10)).is_ok() {
            break;
        }
    }
    let after = link.stats();
    link.close();
    if signed == 0 {
        let bad = after.bad_signature - before.bad_signature;
        if bad > 0 {
            bail!(
                "the flight controller {sys}/{comp} signs with another key ({bad} frames with a bad signature): \
                 it refused SETUP_SIGNING from a link it does not trust; clear its key (ArduPilot: over its USB \
                 port, SERIAL0, which accepts unsigned frames) and run this again"
            );
        }
        bail!(
            "the flight controller {sys}/{comp} does not sign after SETUP_SIGNING ({} unsigned frames since): \
             is it armed, or does it not support MAVLink 2 signing?",
            after.unsigned - before.unsigned
        );
    }
    println!(
        "flight controller {sys}/{comp} signs with the key now ({signed} validly signed frames); \
         fly with link.signing_key_file = the same key and require_signed = true"
    );
    Ok(())
}

/// attention.csv in `out`.
fn write_attention_csv(out: &Path, points: &[gril_pilot::attention::AttentionPoint]) -> Result<()> {
    use gril_pilot::attention;
    let mut csv = String::from(attention::CSV_HEADER);
    csv.push('\n');
    for p in points {
        csv.push_str(&attention::csv_row(p));
        csv.push('\n');
    }
    let path = out.join("attention.csv");
    std::fs::write(&path, csv).with_context(|| format!("writing {}", path.display()))
}

/// One line: how many samples, how many with gaze, over how long, at what rate.
fn print_attention_summary(points: &[gril_pilot::attention::AttentionPoint]) {
    let with_gaze = points.iter().filter(|p| p.gaze.is_some()).count();
    let span_s = match (points.first(), points.last()) {
        (Some(f), Some(l)) => (l.unix_us.saturating_sub(f.unix_us)) as f64 * 1e-6,
        _ => 0.0,
    };
    let rate = if span_s > 0.0 { (points.len() - 1) as f64 / span_s } else { 0.0 };
    println!("{} attention samples ({with_gaze} with gaze) over {span_s:.1} s, {rate:.2} Hz", points.len());
}

fn cmd_gaze_view(a: GazeViewArgs) -> Result<()> {
    use gril_pilot::attention;
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    if let Some(tlog) = &a.tlog {
        let points = attention::read_tlog(tlog)?;
        if points.is_empty() {
            bail!(
                "{}: no attention telemetry (GAZE_X/GAZE_Y/ACT_* NAMED_VALUE_FLOAT): was link.attention_rate_hz 0?",
                tlog.display()
            );
        }
        write_attention_csv(&a.out, &points)?;
        let trace = a.out.join("trace.png");
        attention::trace_image(&points, 800, 400).save(&trace).with_context(|| format!("writing {}", trace.display()))?;
        print_attention_summary(&points);
        println!("wrote {} and {}", a.out.join("attention.csv").display(), trace.display());
        return Ok(());
    }
    let (Some(link_url), Some(camera)) = (a.link.as_deref(), a.camera.as_deref()) else {
        bail!("gaze-view needs --tlog F, or --link URL with --camera URL");
    };
    gaze_view_live(&a, link_url, camera)
}

/// `gaze-view --link --camera`: a thread reads the pilot's NAMED_VALUE_FLOATs, the main thread
/// draws the newest gaze on each camera frame and writes it.
fn gaze_view_live(a: &GazeViewArgs, link_url: &str, camera: &str) -> Result<()> {
    use gril_pilot::attention::{self, Assembler, AttentionPoint};
    use gril_pilot::flightlog::unix_now_us;
    use gril_pilot::camera::{mjpeg::{MjpegSource, MjpegTiming}, Frame, FrameSource};
    use mavlink::dialects::ardupilotmega::MavMessage;
    use mavlink::MavConnection;
    use std::sync::Mutex;
    if a.width < 16 || a.height < 16 || a.width > 4096 || a.height > 4096 {
        bail!("--width/--height {}x{}: must be in [16, 4096]", a.width, a.height);
    }
    let conn = mavlink::connect::<MavMessage>(link_url).with_context(|| format!("--link {link_url}"))?;
    let points: Arc<Mutex<Vec<AttentionPoint>>> = Arc::default();
    let done = Arc::new(AtomicBool::new(false));
    {
        let (points, done) = (Arc::clone(&points), Arc::clone(&done));
        std::thread::Builder::new().name("gaze-view-link".into()).spawn(move || {
            let mut asm = Assembler::default();
            while !done.load(Ordering::Relaxed) {
                match conn.recv() {
                    Ok((hdr, MavMessage::NAMED_VALUE_FLOAT(n))) => {
                        if let Some(p) = asm.push((hdr.system_id as u8, hdr.component_id), unix_now_us(), &n) {
                            points.lock().unwrap_or_else(|p| p.into_inner()).push(p);
                        }
                    }
                    Ok(_) => {}
                    Err(mavlink::error::MessageReadError::Io(e)) if e.kind() != std::io::ErrorKind::WouldBlock => {
                        log::warn!("gaze-view: link closed: {e}");
                        return;
                    }
                    Err(_) => {}
                }
            }
        })?;
    }
    let mut cam = MjpegSource::new(camera, a.width, a.height, a.width, a.height, MjpegTiming::default())?;
    let mut frame = Frame::new(a.width, a.height);
    let deadline = std::time::Instant::now() + Duration::from_secs_f64(a.timeout_s);
    let (mut written, mut with_gaze) = (0usize, 0usize);
    let mut strip: Vec<image::RgbImage> = Vec::new();
    while written < a.frames && std::time::Instant::now() < deadline {
        if let Err(e) = cam.next_frame(&mut frame) {
            log::warn!("gaze-view: camera: {e}");
            continue;
        }
        let mut img = image::RgbImage::from_raw(frame.width, frame.height, frame.rgb.clone())
            .context("camera frame size")?;
        // The newest gaze, if it is recent (a second): the pilot streams at a few Hz.
        let latest = points.lock().unwrap_or_else(|p| p.into_inner()).last().copied();
        let fresh_us = 1_000_000;
        if let Some(g) = latest.filter(|p| unix_now_us().saturating_sub(p.unix_us) < fresh_us).and_then(|p| p.gaze) {
            attention::draw_crosshair(&mut img, g, [255, 0, 255]);
            with_gaze += 1;
        }
        let path = a.out.join(format!("frame_{written:04}.png"));
        img.save(&path).with_context(|| format!("writing {}", path.display()))?;
        if written % (a.frames / 8).max(1) == 0 && strip.len() < 8 {
            strip.push(img);
        }
        written += 1;
    }
    done.store(true, Ordering::Relaxed);
    if !strip.is_empty() {
        let (w, h) = (a.width, a.height);
        let mut s = image::RgbImage::new(w * strip.len() as u32, h);
        for (i, img) in strip.iter().enumerate() {
            image::imageops::replace(&mut s, img, i64::from(w) * i as i64, 0);
        }
        s.save(a.out.join("strip.png"))?;
    }
    let points = points.lock().unwrap_or_else(|p| p.into_inner()).clone();
    write_attention_csv(&a.out, &points)?;
    print_attention_summary(&points);
    println!("{written} frames written to {} ({with_gaze} with the gaze drawn)", a.out.display());
    if written == 0 {
        bail!("no camera frame from {camera} in {} s", a.timeout_s);
    }
    Ok(())
}

fn cmd_bench(
    model: &Path,
    frames: usize,
    frames_dir: Option<PathBuf>,
    threads: usize,
    jpeg_dct_min_ratio: f64,
    input: &str,
) -> Result<()> {
    let mut set = match frames_dir {
        Some(d) => FrameSet::Dir(d),
        None => FrameSet::default(),
    };
    if input == "yuyv" {
        set = FrameSet::Yuyv(Box::new(set));
    }
    let report = run_bench(model, set, frames, threads, jpeg_dct_min_ratio)?;
    println!("{report}");
    Ok(())
}

#[cfg(feature = "sitl")]
mod sitl {
    use super::*;
    use gril_pilot::config::{SitlConfig, SitlTask};
    use gril_pilot::eval::{self, EvalOptions, ModelEntry};
    use gril_sim::server::{ServeOptions, StartRef};
    use gril_sim::world::{Task, World};

    /// The pilot config of a SITL flight with the command line's overrides (`lockstep`: keep the
    /// config's choice; false: real time), validated.
    fn sitl_config(
        config: &Path,
        task: Option<String>,
        start: Option<String>,
        seed: Option<u64>,
        lockstep: bool,
    ) -> Result<(PilotConfig, SitlConfig)> {
        let mut cfg = PilotConfig::load(config)?;
        let mut s: SitlConfig = cfg.sitl.clone().unwrap_or_default();
        if let Some(t) = task {
            s.task = match t.as_str() {
                "stationary" => SitlTask::Stationary,
                "moving" => SitlTask::Moving,
                other => bail!("--task {other:?}: expected stationary or moving"),
            };
        }
        if let Some(st) = start {
            s.start = st;
        }
        if let Some(seed) = seed {
            s.seed = seed;
        }
        if !lockstep {
            s.lockstep = false;
        }
        cfg.sitl = Some(s.clone());
        cfg.validate().context("after command-line overrides")?;
        Ok((cfg, s))
    }

    #[allow(clippy::too_many_arguments)]
    pub fn cmd_sitl(
        config: &Path,
        task: Option<String>,
        start: Option<String>,
        seed: Option<u64>,
        model: Option<PathBuf>,
        sha256: Option<String>,
        realtime: bool,
    ) -> Result<()> {
        let (cfg, s) = sitl_config(config, task, start, seed, !realtime)?;

        // Refuse before starting anything when the model is not there (no fake models).
        let (model_path, _) =
            pilot::model_identity(&cfg.model, model.as_deref(), sha256.as_deref())?;
        if !model_path.exists() {
            bail!(
                "model {} is missing: refusing to fly. Train and export the GRIL model (see training/ and models/MODELS.md), \
                 then set model.path and model.sha256 in {} (or pass --model M [--sha256 H])",
                model_path.display(),
                config.display()
            );
        }

        let start_ref: StartRef = s.start.parse().map_err(anyhow::Error::msg)?;
        let world = Arc::new(World::generate(s.seed));
        let serve = ServeOptions {
            task: match s.task {
                SitlTask::Stationary => Task::Stationary,
                SitlTask::Moving => Task::Moving,
            },
            start: start_ref,
            lockstep: s.lockstep,
            compute_latency_s: s.compute_latency_s,
            speedup: s.speedup,
            camera: s.camera(),
            // With link.signing_key_file, the built-in flight stack holds the same key (as if
            // `gril-pilot signing setup` had run): the flight is signed both ways.
            signing_key: cfg.link.signing_key()?.map(|k| k.0),
            ..ServeOptions::default()
        };
        log::info!(
            "SITL world seed {} task {:?} start {} ({}) on ephemeral loopback ports",
            s.seed,
            s.task,
            s.start,
            if s.lockstep { "lockstep" } else { "real time" },
        );
        let (flown, served) = eval::fly_episode(
            &cfg,
            world,
            serve,
            FlyOptions {
                clock: ClockChoice::Monotonic, // lockstep gets a SimClock in fly_episode
                stop: stop_flag(),
                model_path: model,
                model_sha256: sha256,
                log_prefix: "sitl".into(),
                ..FlyOptions::default()
            },
        )?;
        let summary = flown?;
        println!("{summary}");
        let r = &served.report;
        println!(
            "SITL episode ({} {} seed {}):",
            if s.lockstep { "lockstep" } else { "real time" },
            s.start,
            s.seed
        );
        println!("  outcome          {}", r.outcome_name());
        match r.flight_time_s {
            Some(t) => println!(
                "  time             {:.2} s ({:.2} s since the pilot took control)",
                r.duration_s, t
            ),
            None => println!("  time             {:.2} s (never commanded)", r.duration_s),
        }
        println!("  path length      {:.1} m", r.path_length_m);
        println!("  min truck dist   {:.2} m", r.min_truck_distance_m);
        println!(
            "  frames served    {} ({} lockstep guard trips), wall {:.1} s for {:.1} sim s",
            served.stats.frames, served.stats.guard_trips, served.stats.wall_s, served.stats.sim_s
        );
        println!("  flight log       {}", summary.tlog_path.display());
        Ok(())
    }

    /// `gril-pilot sitl --fc ardupilot`: the pilot flies real ArduCopter SITL, which flies our
    /// quadrotor in the forest through gril-sim's JSON backend (real time).
    #[allow(clippy::too_many_arguments)]
    pub fn cmd_sitl_ardupilot(
        config: &Path,
        task: Option<String>,
        start: Option<String>,
        seed: Option<u64>,
        model: Option<PathBuf>,
        sha256: Option<String>,
        ardupilot: Option<PathBuf>,
        ap_params: Vec<(String, f64)>,
    ) -> Result<()> {
        use gril_pilot::eval::ardupilot::{fly_episode_ardupilot, ArduPilotStack};
        use gril_sim::ardupilot::JsonBackendOptions;
        let (cfg, s) = sitl_config(config, task, start, seed, false)?;
        let (model_path, _) = pilot::model_identity(&cfg.model, model.as_deref(), sha256.as_deref())?;
        if !model_path.exists() {
            bail!("model {} is missing: refusing to fly", model_path.display());
        }
        let mut stack = ArduPilotStack::locate(ardupilot.as_deref())?;
        stack.params = ap_params;
        let start_ref: StartRef = s.start.parse().map_err(anyhow::Error::msg)?;
        let world = Arc::new(World::generate(s.seed));
        let backend = JsonBackendOptions {
            task: match s.task {
                SitlTask::Stationary => Task::Stationary,
                SitlTask::Moving => Task::Moving,
            },
            start: start_ref,
            ..JsonBackendOptions::default()
        };
        log::info!("ArduCopter SITL from {} flying world seed {} task {:?} start {}", stack.sitl_dir.display(), s.seed, s.task, s.start);
        let (flown, ep) = fly_episode_ardupilot(
            &cfg,
            world,
            backend,
            &stack,
            FlyOptions { stop: stop_flag(), model_path: model, model_sha256: sha256, log_prefix: "ardupilot".into(), ..FlyOptions::default() },
        )?;
        let summary = flown?;
        println!("{summary}");
        let r = &ep.served.report;
        println!("ArduCopter SITL episode (real time, {} seed {}):", s.start, s.seed);
        println!("  outcome          {}", r.outcome_name());
        println!("  time             {:.2} s from arming (SITL armed at {:.1} s of its time)", r.duration_s, ep.armed_at_s.unwrap_or(f64::NAN));
        println!("  path length      {:.1} m", r.path_length_m);
        println!("  min truck dist   {:.2} m", r.min_truck_distance_m);
        println!(
            "  JSON exchange    {} servo frames ({} resent, {} lost, {} bad), {} camera frames, wall {:.1} s",
            ep.exchange.frames, ep.exchange.resent, ep.exchange.lost, ep.exchange.bad_packets, ep.served.stats.frames, ep.served.stats.wall_s
        );
        println!("  flight log       {}", summary.tlog_path.display());
        Ok(())
    }

    /// Arguments of `gril-pilot eval`.
    #[derive(clap::Args)]
    pub struct EvalArgs {
        /// Models, comma-separated (each hash from --sha256 or its folder's MODELS.md).
        #[arg(long, value_delimiter = ',', required_unless_present = "expert")]
        pub models: Vec<PathBuf>,
        /// Also evaluate the built-in expert (the demonstrator; the table's ceiling).
        #[arg(long)]
        pub expert: bool,
        /// Largest seeded steady wind per rollout, m/s (0 = calm; the rollouts of a start then
        /// differ only by timing noise).
        #[arg(long, default_value_t = 1.0)]
        pub wind_max_mps: f64,
        /// Skip the gaze strips.
        #[arg(long)]
        pub no_gaze_strips: bool,
        /// Times after the first command (s, ascending) at which the frames of the plotted
        /// start's rollouts are kept and drawn with the predicted gaze (gaze_rollouts/).
        #[arg(long, value_delimiter = ',', default_value = "2,6,12,20")]
        pub rollout_gaze_s: Vec<f64>,
        /// sha256 of each model, comma-separated, same order (default: MODELS.md).
        #[arg(long, value_delimiter = ',')]
        pub sha256: Vec<String>,
        /// stationary, moving or both.
        #[arg(long, default_value = "both")]
        pub task: String,
        /// Starts 0..N of --start-set (at most 10 eval, 24 train, 48 extra or 24 holdout in the default world).
        #[arg(long, default_value_t = 10)]
        pub starts: usize,
        /// Only these starts of --start-set, comma-separated indices, ascending (e.g. 0,3,5: the
        /// far ones, to weight a collection); replaces --starts. Each start keeps its index, so
        /// its headings and winds are those of a full run.
        #[arg(long, value_delimiter = ',')]
        pub start_indices: Option<Vec<usize>>,
        /// eval (the 10 held-out starts, Table 1), train (the 24 training starts: every
        /// learning choice is judged on these), extra (48 more training-region starts in
        /// clearings, for on-policy collection) or holdout (24 training-region starts that judge
        /// a choice made with the extra ones).
        #[arg(long, default_value = "eval")]
        pub start_set: String,
        /// Seeded random heading per (start, rollout) instead of each start's own heading.
        #[arg(long)]
        pub heading_seed: Option<u64>,
        /// On-policy collection (DAgger): write every rollout's frames with the shadow expert's
        /// labels into this dataset folder (reference layout + manifest.json).
        #[arg(long)]
        pub collect: Option<PathBuf>,
        /// Collection: probability that a frame's executed command is the expert's.
        #[arg(long, default_value_t = 0.0)]
        pub beta: f64,
        /// Collection: the expert flies whenever an obstacle is closer than this, m (0: never).
        #[arg(long, default_value_t = 0.0)]
        pub takeover_clearance_m: f64,
        /// Collection: frames of this many seconds before a collision are dropped.
        #[arg(long, default_value_t = 1.0)]
        pub drop_before_collision_s: f64,
        /// Collection: the shadow expert's search rule while the truck is out of view: `human`
        /// (the demonstrations' sweeps and pauses, the short way round) or `turn-memory` (a steady
        /// turn the way the pilot last turned, as its turn-memory context carries it: its last
        /// yaw action beyond 0.25, the default `gril.context_threshold`) or `turn-memory-detour`
        /// (also a detour around what blocks the way passes on the side of that memory).
        #[arg(long, default_value = "human", value_parser = ["human", "turn-memory", "turn-memory-detour"])]
        pub search_rule: String,
        /// Collection: a shadow-expert setting KEY=VALUE (repeatable), KEY its path in the
        /// `expert` record of meta.json, e.g. `expert.cruise_speed_mps=3` or
        /// `perception.inflate_m=1.1` (a more conservative labeller).
        #[arg(long = "shadow-set", value_parser = super::parse_setting)]
        pub shadow_set: Vec<(String, f64)>,
        /// Collection: a note recorded in meta.json and the manifest (e.g. the DAgger round).
        #[arg(long, default_value = "")]
        pub collect_note: String,
        /// Collection: which image of each frame the dataset keeps: `render` (the frame before
        /// the camera's JPEG coding, lossless PNG, as the demonstrations) or `served` (the
        /// camera's JPEG as the pilot received it, byte for byte, `rgb_<i>.jpg`).
        #[arg(long, default_value = "render", value_parser = ["render", "served"])]
        pub collect_frames: String,
        /// Rollouts per start.
        #[arg(long, default_value_t = 5)]
        pub rollouts: usize,
        /// World seed (default: sitl.seed of the config, 7).
        #[arg(long)]
        pub seed: Option<u64>,
        /// Parallel rollouts (default: one more than the cores, which fills the lockstep waits).
        #[arg(long)]
        pub jobs: Option<usize>,
        /// Episode time limit, s (the paper's 60).
        #[arg(long, default_value_t = 60.0)]
        pub max_time_s: f64,
        /// Start drawn in the trajectory figures (default 0, or with --start-indices the first
        /// of them).
        #[arg(long)]
        pub plot_start: Option<usize>,
        /// Report folder (default reports/<UTC date>-eval).
        #[arg(long)]
        pub out: Option<PathBuf>,
        /// Pilot configuration file.
        #[arg(long, default_value = "config/sitl.toml")]
        pub config: PathBuf,
        /// Diagnostic: start each rollout facing the truck instead of at the start's seeded
        /// heading (measures the approach without the search; not Table 1).
        #[arg(long)]
        pub face_truck: bool,
        /// Side of the simulated camera's square frames, px (overrides sitl.camera_px of the
        /// config, default 112). Every frame differs from another size's: the reports before
        /// 2026-12-25 flew 224, the demonstrations' camera (four times the pixels).
        #[arg(long)]
        pub camera_px: Option<u32>,
        /// Flight stack: builtin (lockstep) or ardupilot (real ArduCopter SITL through the JSON
        /// backend, real time; use --jobs 1 on a small machine).
        #[arg(long, default_value = "builtin")]
        pub fc: super::FcChoice,
        /// With --fc ardupilot: the SITL folder (see `gril-pilot sitl --help`).
        #[arg(long)]
        pub ardupilot: Option<PathBuf>,
        /// With --fc ardupilot: ArduCopter parameter NAME=VALUE (repeatable).
        #[arg(long = "ap-param", value_parser = super::parse_ap_param)]
        pub ap_params: Vec<(String, f64)>,
        /// Campaign (one plan over many processes or machines): print the plan of these options
        /// as JSON lines (index, file stem, model, task, start, rollout, key) and fly nothing.
        #[arg(long, conflicts_with_all = ["rollout_index", "assemble"])]
        pub list_rollouts: bool,
        /// Campaign: fly only these indices of the plan (comma-separated, see --list-rollouts)
        /// and write one record each under OUT/rollouts/ (and their collected frames under
        /// --collect, no manifest) instead of the report.
        #[arg(long, value_delimiter = ',', conflicts_with = "assemble")]
        pub rollout_index: Vec<usize>,
        /// Campaign: fly nothing; read the records of the whole plan from OUT/rollouts/ (written
        /// by --rollout-index runs of the same options) and write the report (and, with
        /// --collect, the collection's manifest) as a local run does.
        #[arg(long)]
        pub assemble: bool,
    }

    /// The collection's options (`--collect` and the settings that only it uses).
    fn collect_options(a: &EvalArgs, cfg: &PilotConfig) -> Result<Option<eval::CollectOptions>> {
        let Some(dir) = &a.collect else { return Ok(None) };
        if !(0.0..=1.0).contains(&a.beta) {
            bail!("--beta {}: must be in [0, 1]", a.beta);
        }
        if !(a.takeover_clearance_m.is_finite() && (0.0..=20.0).contains(&a.takeover_clearance_m)) {
            bail!("--takeover-clearance-m {}: must be in [0, 20]", a.takeover_clearance_m);
        }
        if !(a.drop_before_collision_s.is_finite() && (0.0..=10.0).contains(&a.drop_before_collision_s)) {
            bail!("--drop-before-collision-s {}: must be in [0, 10]", a.drop_before_collision_s);
        }
        Ok(Some(eval::CollectOptions {
            out_dir: dir.clone(),
            beta: a.beta,
            takeover_clearance_m: a.takeover_clearance_m,
            drop_before_collision_s: a.drop_before_collision_s,
            search_rule: match a.search_rule.as_str() {
                rule @ ("turn-memory" | "turn-memory-detour") => gril_sim::dataset::shadow::SearchRule::TurnMemory {
                    threshold: f64::from(gril_pilot::policy::context::DEFAULT_THRESHOLD),
                    full_scale_dps: cfg.mapping.max_yaw_rate_dps,
                    detour: rule == "turn-memory-detour",
                },
                _ => gril_sim::dataset::shadow::SearchRule::Human,
            },
            settings: eval::shadow_settings_with(&a.shadow_set)?,
            frames: match a.collect_frames.as_str() {
                "served" => gril_sim::dataset::shadow::FrameSource::Served,
                _ => gril_sim::dataset::shadow::FrameSource::Render,
            },
            meta: serde_json::json!({ "note": a.collect_note, "shadow_set": a.shadow_set }),
        }))
    }

    /// The models of `--models` (and `--expert`), with distinct labels. A local run loads every
    /// model here (once for all its rollouts); planning, a shard and assembly only check hash
    /// and contract (a shard loads what it flies).
    fn eval_models(a: &EvalArgs, cfg: &PilotConfig) -> Result<Vec<ModelEntry>> {
        if !a.sha256.is_empty() && a.sha256.len() != a.models.len() {
            bail!("--sha256 has {} hashes for {} models", a.sha256.len(), a.models.len());
        }
        let whole = a.rollout_index.is_empty() && !a.assemble && !a.list_rollouts;
        let mut models = Vec::new();
        for (i, m) in a.models.iter().enumerate() {
            let sha = a.sha256.get(i).map(String::as_str);
            let entry = if whole { ModelEntry::load(cfg, m, sha) } else { ModelEntry::inspect(cfg, m, sha) }
                .with_context(|| format!("model {}", m.display()))?;
            models.push(entry);
        }
        if a.expert {
            models.push(ModelEntry::expert());
        }
        eval::disambiguate_labels(&mut models);
        Ok(models)
    }

    /// The evaluation the command line asks for, checked.
    fn eval_options(a: &EvalArgs, cfg: &PilotConfig) -> Result<EvalOptions> {
        let ardupilot = match a.fc {
            super::FcChoice::Builtin => None,
            super::FcChoice::Ardupilot => {
                if a.collect.is_some() {
                    bail!("--fc ardupilot: on-policy collection flies the built-in stack only (lockstep)");
                }
                let mut st = gril_pilot::eval::ardupilot::ArduPilotStack::locate(a.ardupilot.as_deref())?;
                st.params = a.ap_params.clone();
                Some(st)
            }
        };
        let tasks = match a.task.as_str() {
            "stationary" => vec![Task::Stationary],
            "moving" => vec![Task::Moving],
            "both" => vec![Task::Stationary, Task::Moving],
            other => bail!("--task {other:?}: expected stationary, moving or both"),
        };
        if !(a.wind_max_mps.is_finite() && (0.0..=10.0).contains(&a.wind_max_mps)) {
            bail!("--wind-max-mps {}: must be in [0, 10]", a.wind_max_mps);
        }
        if a.rollout_gaze_s.iter().any(|t| !(t.is_finite() && *t >= 0.0))
            || a.rollout_gaze_s.windows(2).any(|w| w[1] <= w[0])
        {
            bail!("--rollout-gaze-s {:?}: times must be finite, >= 0 and ascending", a.rollout_gaze_s);
        }
        let mut sitl = cfg.sitl.clone().unwrap_or_default();
        if let Some(px) = a.camera_px {
            if !gril_pilot::config::SITL_CAMERA_PX.contains(&px) {
                bail!("--camera-px {px}: {}", gril_pilot::config::camera_px_range_reason());
            }
            sitl.camera_px = px;
        }
        let models = eval_models(a, cfg)?;
        Ok(EvalOptions {
            camera: sitl.camera(),
            models,
            tasks,
            starts: a.start_indices.clone().map_or(eval::Starts::First(a.starts), eval::Starts::Only),
            rollouts: a.rollouts,
            world_seed: a.seed.unwrap_or_else(|| cfg.sitl.as_ref().map_or(7, |s| s.seed)),
            jobs: a.jobs.unwrap_or_else(|| eval::default_jobs(std::thread::available_parallelism().map_or(1, |n| n.get()))),
            max_time_s: a.max_time_s,
            plot_start: a.plot_start.unwrap_or_else(|| a.start_indices.as_ref().and_then(|v| v.first().copied()).unwrap_or(0)),
            out_dir: a
                .out
                .clone()
                .unwrap_or_else(|| PathBuf::from(format!("reports/{}-eval", eval::report::utc_date()))),
            command: std::env::args().collect(),
            config_path: a.config.clone(),
            progress: true,
            wind_max_mps: a.wind_max_mps,
            gaze_strips: !a.no_gaze_strips,
            rollout_gaze_times_s: if a.no_gaze_strips { Vec::new() } else { a.rollout_gaze_s.clone() },
            face_truck: a.face_truck,
            ardupilot,
            start_set: a.start_set.parse().map_err(|e| anyhow::anyhow!("--start-set: {e}"))?,
            heading_seed: a.heading_seed,
            collect: collect_options(a, cfg)?,
        })
    }

    /// `eval --list-rollouts`: the plan as JSON lines.
    fn list_rollouts(opts: &EvalOptions, key: &str) {
        for (i, spec) in eval::rollout_plan(opts).iter().enumerate() {
            println!(
                "{}",
                serde_json::json!({
                    "index": i, "stem": eval::rollout_file_stem(opts, spec), "model": spec.model,
                    "label": opts.models[spec.model].label, "task": spec.task.to_string(),
                    "start": spec.start, "rollout": spec.rollout, "key": key,
                })
            );
        }
    }

    /// `eval --rollout-index I,J`: those rollouts flown, one record each.
    fn fly_shard(cfg: &PilotConfig, opts: &EvalOptions, indices: &[usize], key: &str) -> Result<()> {
        let prepared = eval::prepare_eval(cfg, opts, Some(indices))?;
        let results = eval::fly_plan(&prepared, opts, indices, &stop_flag())?;
        for (&i, r) in indices.iter().zip(&results) {
            let p = eval::shard::write_record(opts, key, i, r)?;
            println!("rollout #{i}: {} -> {}", r.outcome.as_str(), p.display());
        }
        Ok(())
    }

    /// `eval --assemble`: the report from the records of the whole plan.
    fn assemble(cfg: &PilotConfig, opts: &EvalOptions, key: &str) -> Result<()> {
        let prepared = eval::prepare_eval(cfg, opts, None)?;
        let results = eval::shard::read_plan(opts, key, &eval::rollout_plan(opts))?;
        eval::finish_eval(&prepared.world, opts, &results)?;
        print!("{}", eval::report::table_markdown(opts, &results));
        println!("report: {} (assembled from {} records)", opts.out_dir.display(), results.len());
        Ok(())
    }

    pub fn cmd_eval(a: EvalArgs) -> Result<()> {
        let cfg = PilotConfig::load(&a.config)?;
        let opts = eval_options(&a, &cfg)?;
        let config_bytes = std::fs::read(&a.config).with_context(|| format!("{}", a.config.display()))?;
        let key = eval::shard::campaign_key(&opts, &config_bytes);
        if a.list_rollouts {
            list_rollouts(&opts, &key);
            return Ok(());
        }
        if a.assemble {
            return assemble(&cfg, &opts, &key);
        }
        if !a.rollout_index.is_empty() {
            return fly_shard(&cfg, &opts, &a.rollout_index, &key);
        }
        let (jobs, out_dir) = (opts.jobs, opts.out_dir.clone());
        let n = eval::rollout_plan(&opts).len();
        eprintln!("evaluating {n} rollouts over {jobs} jobs -> {}", out_dir.display());
        let (wall0, cpu0) = (std::time::Instant::now(), eval::report::process_cpu_s());
        let results = eval::run_eval(&cfg, &opts, stop_flag())?;
        let cpus = std::thread::available_parallelism().map_or(1, |n| n.get());
        let tp = eval::report::Throughput::of(
            &results,
            wall0.elapsed().as_secs_f64(),
            eval::report::process_cpu_s() - cpu0,
            jobs,
            cpus,
        );
        print!("{}", eval::report::table_markdown(&opts, &results));
        let tp_path = out_dir.join("throughput.json");
        let tp_json = serde_json::json!({ "throughput": tp, "cpu": gril_pilot::bench::cpu_info().model });
        if let Err(e) = std::fs::write(&tp_path, format!("{tp_json:#}\n")) {
            log::warn!("{}: {e}", tp_path.display());
        }
        println!("{tp}");
        println!("report: {}", out_dir.display());
        Ok(())
    }
}
