//! `gril-sim`: the software-in-the-loop world for gril-pilot.
//!
//! Subcommands: `serve` (one episode over MAVLink TCP + MJPEG camera), `json-backend` (real
//! ArduCopter SITL flies our vehicle through ArduPilot's JSON physics interface), `clearance`
//! (privileged look-ahead clearances of a dataset, a training-only target), `map`, `render`,
//! `demos` (gaze-augmented demonstrations), `demos-view` (gaze overlay strip), `bench`.

use std::path::PathBuf;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};

use gril_sim::render::{CameraConfig, RenderIsa, Renderer};
use gril_sim::server::{EpisodeServer, ServeOptions, StartRef};
use gril_sim::world::{Task, World};

/// Default world seed: the world every shipped dataset, model and report uses.
const DEFAULT_WORLD_SEED: u64 = 7;

#[derive(Parser)]
#[command(name = "gril-sim", version, about = "SITL world for gril-pilot: forest, truck, quadrotor, ArduCopter-like MAVLink flight stack")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Serve one episode: MAVLink 2 on TCP (like ArduPilot SITL SERIAL0) and the camera as MJPEG.
    Serve(ServeArgs),
    /// ArduPilot JSON physics backend: real ArduCopter SITL (`arducopter --model
    /// JSON:127.0.0.1`) flies our quadrotor in the forest; the camera is served as MJPEG. The
    /// pilot connects to ArduCopter's MAVLink port, not to this.
    JsonBackend(JsonBackendArgs),
    /// Write the expert's look-ahead clearances (privileged depth, m) beside every episode's
    /// log.csv under each dataset folder, as clearance.csv: a training-only auxiliary target.
    Clearance {
        /// Dataset folders (demonstrations or on-policy collections).
        #[arg(required = true)]
        roots: Vec<PathBuf>,
        /// World seed the datasets were recorded in.
        #[arg(long, default_value_t = DEFAULT_WORLD_SEED)]
        seed: u64,
        /// Recompute episodes whose clearance.csv is already newer than log.csv.
        #[arg(long)]
        force: bool,
    },
    /// The start points of a set as CSV: position, seeded heading, and where the stationary
    /// truck and the sun lie from it (distance, bearing off the heading).
    Starts {
        /// train, eval, extra or holdout.
        #[arg(long, default_value = "eval")]
        set: String,
        #[arg(long, default_value_t = DEFAULT_WORLD_SEED)]
        seed: u64,
    },
    /// Bird's-eye map of the world with the truck and the start points.
    Map {
        #[arg(long, default_value = "map.png")]
        out: PathBuf,
        #[arg(long, default_value_t = DEFAULT_WORLD_SEED)]
        seed: u64,
        #[arg(long, default_value = "stationary")]
        task: Task,
        /// Picture size, pixels.
        #[arg(long, default_value_t = 800)]
        px: u32,
        /// Also draw the extra (cyan) and held-out (orange) training-region starts.
        #[arg(long)]
        all_starts: bool,
    },
    /// The forward camera's view from a start point.
    Render {
        /// Start point: N (training start), train:N, eval:N, extra:N or holdout:N.
        #[arg(long, default_value = "train:0")]
        start: String,
        #[arg(long, default_value = "frame.png")]
        out: PathBuf,
        #[arg(long, default_value_t = DEFAULT_WORLD_SEED)]
        seed: u64,
        #[arg(long, default_value = "stationary")]
        task: Task,
        /// Height above the ground, metres.
        #[arg(long, default_value_t = 3.0)]
        altitude_m: f64,
        #[arg(long, default_value_t = 224)]
        width: u32,
        #[arg(long, default_value_t = 224)]
        height: u32,
        #[arg(long, default_value_t = 90.0)]
        hfov_deg: f64,
    },
    /// Record gaze-augmented expert demonstrations (the GRIL reference layout).
    Demos {
        /// stationary | moving
        #[arg(long, default_value = "stationary")]
        task: Task,
        /// Start set: train (the paper's 24 demonstration starts) or eval.
        #[arg(long, default_value = "train")]
        starts: String,
        /// Number of episodes (the paper: 90).
        #[arg(long, default_value_t = 90)]
        episodes: usize,
        /// Dataset seed (starts, headings, per-episode seeds).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// World seed.
        #[arg(long, default_value_t = DEFAULT_WORLD_SEED)]
        world_seed: u64,
        /// Output folder (must not exist, be empty, or hold a dataset with --overwrite).
        #[arg(long)]
        out: PathBuf,
        /// Worker threads (0 = all cores).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Replace an existing dataset at --out.
        #[arg(long)]
        overwrite: bool,
    },
    /// Draw a strip of frames of one episode with the gaze point and its recent history.
    DemosView {
        /// Episode folder (`<root>/<task>_l<start>/fly<n>`).
        episode: PathBuf,
        #[arg(long, default_value = "overlay.png")]
        out: PathBuf,
        /// Frames in the strip.
        #[arg(long, default_value_t = 6)]
        frames: usize,
    },
    /// Benchmarks: render frames/s on one core, simulated seconds per wall second.
    Bench {
        #[arg(long, default_value_t = 600)]
        frames: usize,
        #[arg(long, default_value_t = 120.0)]
        sim_seconds: f64,
        #[arg(long, default_value_t = DEFAULT_WORLD_SEED)]
        seed: u64,
    },
}

/// The episode both `serve` and `json-backend` fly: task, start and world.
#[derive(clap::Args)]
struct WorldArgs {
    /// stationary | moving
    #[arg(long, default_value = "stationary")]
    task: Task,
    /// Start point: train:N (0-23), eval:N (0-9), extra:N (0-47) or holdout:N (0-23).
    #[arg(long, default_value = "eval:0")]
    start: StartRef,
    /// World seed.
    #[arg(long, default_value_t = DEFAULT_WORLD_SEED)]
    seed: u64,
}

/// Options of `gril-sim serve`.
#[derive(clap::Args)]
struct ServeArgs {
    #[command(flatten)]
    world: WorldArgs,
    /// Lockstep: the world waits for the setpoint answering each frame.
    #[arg(long)]
    lockstep: bool,
    /// Real-time speed-up factor (real-time mode).
    #[arg(long, default_value_t = 1.0)]
    speedup: f64,
    /// Modelled onboard compute latency in lockstep, seconds.
    #[arg(long, default_value_t = 0.05)]
    compute_latency_s: f64,
    /// Camera frame rate, Hz.
    #[arg(long, default_value_t = 15.0)]
    camera_hz: f64,
    /// MAVLink TCP listen address.
    #[arg(long, default_value = "127.0.0.1:5760")]
    mavlink: String,
    /// Camera HTTP listen address.
    #[arg(long, default_value = "127.0.0.1:5600")]
    camera: String,
    /// Serve episodes back to back until interrupted (a new episode after each outcome).
    #[arg(long)]
    repeat: bool,
    /// Write the episode report (JSON) here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Time limit of the episode, simulated seconds.
    #[arg(long, default_value_t = 60.0)]
    max_time_s: f64,
    /// Fault: stop the camera this long after the vehicle is first commanded, s.
    #[arg(long)]
    fault_camera_stop_s: Option<f64>,
    /// Fault: cut the MAVLink link this long after the vehicle is first commanded, s.
    #[arg(long)]
    fault_link_cut_s: Option<f64>,
    /// Fault: inject this many garbage bytes into the MAVLink stream with every frame.
    #[arg(long, default_value_t = 0)]
    fault_garbage_bytes: usize,
    /// Fault: the camera's clock runs back 5 s this long after the vehicle is first
    /// commanded (a camera restart), s. Real time only.
    #[arg(long)]
    fault_camera_clock_back_s: Option<f64>,
    /// Fault: the camera server sends every frame twice (same sequence number and stamp).
    #[arg(long)]
    fault_camera_repeat: bool,
    /// Fault: every MAVLink message, both ways, arrives this much later, ms. Real time only.
    #[arg(long, default_value_t = 0.0)]
    fault_link_delay_ms: f64,
    /// Fault: every MAVLink message, both ways, is lost with this probability. Real time only.
    #[arg(long, default_value_t = 0.0)]
    fault_link_loss: f64,
    /// Fault: the flight controller loses power this long after the vehicle is first
    /// commanded (motors off) and boots again 3 s later, disarmed in STABILIZE, s. Real time only.
    #[arg(long)]
    fault_fc_reboot_s: Option<f64>,
    /// Keep the sockets open this long (wall s) after the outcome.
    #[arg(long, default_value_t = 0.5)]
    linger_s: f64,
    /// Flight-stack parameter NAME=VALUE set before the episode (repeatable), e.g.
    /// `--param GUID_OPTIONS=8` for raw-thrust SET_ATTITUDE_TARGET.
    #[arg(long = "param", value_parser = parse_param)]
    params: Vec<(String, f32)>,
    /// MAVLink 2 signing: the flight stack starts with this key (a file of 64 hex digits),
    /// signs every frame and ignores unsigned ones, as ArduPilot does after SETUP_SIGNING.
    #[arg(long)]
    signing_key_file: Option<PathBuf>,
}

/// Options of `gril-sim json-backend`.
#[derive(clap::Args)]
struct JsonBackendArgs {
    #[command(flatten)]
    world: WorldArgs,
    /// UDP address SITL sends its servo packets to (9002 + 10 x its -I instance).
    #[arg(long, default_value = "127.0.0.1:9002")]
    fdm: String,
    /// Camera HTTP listen address.
    #[arg(long, default_value = "127.0.0.1:5600")]
    camera: String,
    /// Camera frame rate, Hz.
    #[arg(long, default_value_t = 15.0)]
    camera_hz: f64,
    /// Time limit of the episode from arming, simulated seconds.
    #[arg(long, default_value_t = 60.0)]
    max_time_s: f64,
    /// Do not slow SITL to real time once armed (its own --speedup alone paces it).
    #[arg(long)]
    no_realtime: bool,
    /// Stop this long (wall s) after the outcome (default: when the motors are disarmed
    /// after the flight, so the pilot can still land).
    #[arg(long)]
    linger_s: Option<f64>,
    /// Keep serving after the motors are disarmed (until interrupted or --linger-s).
    #[arg(long)]
    keep_after_disarm: bool,
    /// Fault injection: the vehicle counts as collided this many seconds after arming (a
    /// wreck without a tree: its motors die and it falls), to test the crash branch.
    #[arg(long)]
    crash_after_s: Option<f64>,
    /// Write the episode report (JSON) here.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Print the parameters ArduCopter needs to fly this airframe (a --defaults file) and exit.
    #[arg(long)]
    print_params: bool,
}

fn parse_start_arg(s: &str) -> Result<StartRef> {
    if let Ok(n) = s.parse::<usize>() {
        return Ok(StartRef::Train(n));
    }
    s.parse::<StartRef>().map_err(anyhow::Error::msg)
}

/// Reads a MAVLink 2 signing key file: 64 hex digits (white space around them ignored).
fn read_hex_key(path: &std::path::Path) -> Result<[u8; 32]> {
    let text = std::fs::read_to_string(path).with_context(|| format!("signing key file {}", path.display()))?;
    let t = text.trim();
    if t.len() != 64 || !t.bytes().all(|b| b.is_ascii_hexdigit()) {
        bail!("signing key file {}: expected 64 hex digits", path.display());
    }
    let mut key = [0u8; 32];
    for (i, k) in key.iter_mut().enumerate() {
        *k = u8::from_str_radix(&t[2 * i..2 * i + 2], 16)?;
    }
    Ok(key)
}

/// `NAME=VALUE` of `--param`.
fn parse_param(s: &str) -> std::result::Result<(String, f32), String> {
    let (name, value) = s.split_once('=').ok_or_else(|| format!("{s:?}: expected NAME=VALUE"))?;
    let v: f32 = value.trim().parse().map_err(|e| format!("{s:?}: value: {e}"))?;
    Ok((name.trim().to_string(), v))
}

/// `gril-sim serve`: episodes over MAVLink TCP and the MJPEG camera, one after another with
/// `--repeat`.
fn serve(a: ServeArgs) -> Result<()> {
    let ServeArgs {
        world: WorldArgs { task, start, seed },
        lockstep, speedup, compute_latency_s, camera_hz, mavlink, camera, repeat,
        report, max_time_s, fault_camera_stop_s, fault_link_cut_s, fault_garbage_bytes,
        fault_camera_clock_back_s, fault_camera_repeat, fault_link_delay_ms, fault_link_loss,
        fault_fc_reboot_s, linger_s, params, signing_key_file,
    } = a;
    let signing_key = match &signing_key_file {
        None => None,
        Some(p) => Some(read_hex_key(p)?),
    };
    if !(max_time_s > 0.0 && max_time_s <= 3600.0) {
        bail!("--max-time-s {max_time_s}: must be in (0, 3600]");
    }
    if !(speedup > 0.0 && speedup <= 1000.0) {
        bail!("--speedup {speedup}: must be in (0, 1000]");
    }
    if !(camera_hz > 0.0 && camera_hz <= 120.0) {
        bail!("--camera-hz {camera_hz}: must be in (0, 120]");
    }
    if !(0.0..=3600.0).contains(&linger_s) {
        bail!("--linger-s {linger_s}: must be in [0, 3600]");
    }
    let world = Arc::new(World::generate(seed));
    let stop = AtomicBool::new(false);
    loop {
        let opts = ServeOptions {
            task,
            start,
            lockstep,
            speedup,
            compute_latency_s,
            camera_hz,
            mavlink_addr: mavlink.clone(),
            camera_addr: camera.clone(),
            episode: gril_sim::episode::EpisodeConfig { max_time_s, ..Default::default() },
            faults: gril_sim::server::Faults {
                camera_stop_s: fault_camera_stop_s,
                link_cut_s: fault_link_cut_s,
                garbage_bytes_per_frame: fault_garbage_bytes,
                camera_clock_back_s: fault_camera_clock_back_s,
                camera_repeat_parts: fault_camera_repeat,
                link_delay_s: fault_link_delay_ms / 1000.0,
                link_loss: fault_link_loss,
                fc_reboot_s: fault_fc_reboot_s,
            },
            linger_s,
            params: params.clone(),
            signing_key,
            ..ServeOptions::default()
        };
        let server = EpisodeServer::bind(world.clone(), opts)?;
        use std::io::Write as _;
        println!(
            "gril-sim: world seed {seed}, task {task}, start {start}; MAVLink tcp:{} camera http://{}/stream{}",
            server.mavlink_addr(),
            server.camera_addr(),
            if lockstep { " (lockstep)" } else { "" }
        );
        let _ = std::io::stdout().flush();
        let served = server.run(&stop);
        let r = &served.report;
        println!(
            "gril-sim: outcome {} at t = {:.1} s, path {:.1} m, min distance to truck {:.1} m ({} frames, {:.1} s wall{})",
            r.outcome_name(),
            r.duration_s,
            r.path_length_m,
            r.min_truck_distance_m,
            served.stats.frames,
            served.stats.wall_s,
            if served.stats.signing_rejects > 0 || signing_key.is_some() {
                format!("; {} frames ignored, not validly signed", served.stats.signing_rejects)
            } else {
                String::new()
            }
        );
        let st = &served.stats;
        if fault_link_loss > 0.0 || fault_link_delay_ms > 0.0 {
            println!(
                "gril-sim: link fault: {} ms delay, {} of messages lost: {} to the client, {} from it",
                fault_link_delay_ms, fault_link_loss, st.link_lost_out, st.link_lost_in
            );
        }
        if fault_fc_reboot_s.is_some() {
            match st.rebooted_at_s {
                Some(t) => println!(
                    "gril-sim: flight controller rebooted at t = {t:.2} s; after that the client sent {} setpoints, {} arm/disarm commands, {} mode changes",
                    st.after_reboot_setpoints, st.after_reboot_arm_commands, st.after_reboot_mode_commands
                ),
                None => println!("gril-sim: flight controller powered off, not yet booted again when the episode ended"),
            }
        }
        if let Some(p) = &report {
            std::fs::write(p, serde_json::to_string_pretty(r)?).with_context(|| format!("writing {}", p.display()))?;
        }
        if !repeat {
            break;
        }
    }
    Ok(())
}

/// `gril-sim json-backend`: ArduCopter SITL flies our vehicle through ArduPilot's JSON physics
/// interface.
fn json_backend(a: JsonBackendArgs) -> Result<()> {
    let JsonBackendArgs {
        world: WorldArgs { task, start, seed },
        fdm, camera, camera_hz, max_time_s, no_realtime, linger_s,
        keep_after_disarm, crash_after_s, report, print_params,
    } = a;
    use gril_sim::ardupilot::{process, protocol::MotorCurve, JsonBackend, JsonBackendOptions};
    if print_params {
        for (k, v) in process::backend_params(&gril_sim::vehicle::AirframeParams::default(), &MotorCurve::default()) {
            println!("{k} {v}");
        }
        return Ok(());
    }
    if !(max_time_s > 0.0 && max_time_s <= 3600.0) {
        bail!("--max-time-s {max_time_s}: must be in (0, 3600]");
    }
    if !(camera_hz > 0.0 && camera_hz <= 120.0) {
        bail!("--camera-hz {camera_hz}: must be in (0, 120]");
    }
    let world = Arc::new(World::generate(seed));
    let defaults = JsonBackendOptions::default();
    let opts = JsonBackendOptions {
        task,
        start,
        fdm_addr: fdm,
        camera_addr: camera,
        camera_hz,
        episode: gril_sim::episode::EpisodeConfig { max_time_s, ..defaults.episode.clone() },
        realtime_when_armed: !no_realtime,
        linger_s,
        stop_on_disarm: !keep_after_disarm,
        crash_after_s,
        ..defaults
    };
    let backend = JsonBackend::bind(world, opts)?;
    println!(
        "gril-sim: JSON backend for ArduCopter SITL on udp {}, camera http://{}/stream; world seed {seed}, task {task}, start {start}",
        backend.fdm_addr(),
        backend.camera_addr()
    );
    println!("  start SITL with: arducopter --model JSON:127.0.0.1 --defaults copter.parm,<gril-sim json-backend --print-params> ...");
    let stop = AtomicBool::new(false);
    let ep = backend.run(&stop);
    let r = &ep.served.report;
    println!(
        "gril-sim: outcome {} at t = {:.1} s after arming, path {:.1} m, min distance to truck {:.1} m ({} servo frames, {} resent, {} lost, {} bad)",
        r.outcome_name(),
        r.duration_s,
        r.path_length_m,
        r.min_truck_distance_m,
        ep.exchange.frames,
        ep.exchange.resent,
        ep.exchange.lost,
        ep.exchange.bad_packets
    );
    if let Some(p) = &report {
        std::fs::write(p, serde_json::to_string_pretty(r)?).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

fn main() -> Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    let cli = Cli::parse();
    match cli.cmd {
        Cmd::Serve(a) => serve(a)?,
        Cmd::JsonBackend(a) => json_backend(a)?,
        Cmd::Clearance { roots, seed, force } => {
            let world = World::generate(seed);
            let cfg = gril_sim::expert::perception::PerceptionConfig::default();
            let t0 = std::time::Instant::now();
            let s = gril_sim::dataset::clearance::write_clearances(&world, &cfg, &roots, force)?;
            println!(
                "clearances (world {seed}): {} episodes, {} rows ({} with a bad pose, NaN), {} already up to date, {:.1} s",
                s.episodes,
                s.rows,
                s.bad_rows,
                s.up_to_date,
                t0.elapsed().as_secs_f64()
            );
        }
        Cmd::Starts { set, seed } => {
            let set: gril_sim::dataset::StartSet = set
                .parse()
                .map_err(|_| anyhow::anyhow!("--set {set:?}: expected train, eval, extra or holdout"))?;
            let world = World::generate(seed);
            println!("set,index,north_m,east_m,heading_deg,truck_dist_m,truck_off_heading_deg,sun_off_heading_deg");
            for s in set.starts(&world) {
                let g = world.start_geometry(s, s.heading_rad);
                println!(
                    "{set},{},{:.3},{:.3},{:.1},{:.2},{:.1},{:.1}",
                    s.index,
                    s.north_m,
                    s.east_m,
                    s.heading_rad.to_degrees(),
                    g.truck_dist_m,
                    g.truck_off_heading_rad.to_degrees(),
                    g.sun_off_heading_rad.to_degrees()
                );
            }
        }
        Cmd::Map { out, seed, task, px, all_starts } => {
            let world = World::generate(seed);
            let img = gril_sim::world::render_map_with(&world, task, px, all_starts);
            img.save(&out).with_context(|| format!("writing {}", out.display()))?;
            println!("map of world {seed} written to {}", out.display());
        }
        Cmd::Render { start, out, seed, task, altitude_m, width, height, hfov_deg } => {
            let start = parse_start_arg(&start)?;
            let world = Arc::new(World::generate(seed));
            let sp = start.resolve(&world)?;
            let cam = CameraConfig { width_px: width, height_px: height, hfov_deg, ..CameraConfig::default() };
            cam.validate()?;
            let r = Renderer::new(world.clone(), cam);
            let img = r.render_start(&sp, altitude_m, task);
            img.save(&out).with_context(|| format!("writing {}", out.display()))?;
            println!("view from {start} ({altitude_m} m up, heading {:.0} deg) written to {}", sp.heading_rad.to_degrees(), out.display());
        }
        Cmd::Demos { task, starts, episodes, seed, world_seed, out, threads, overwrite } => {
            let opts = gril_sim::dataset::DemosOptions {
                task,
                starts: starts.parse()?,
                episodes,
                seed,
                world_seed,
                out_dir: out,
                threads,
                overwrite,
                progress: true,
                ..Default::default()
            };
            let s = gril_sim::dataset::write_demos(&opts)?;
            println!(
                "dataset {} at {}: {} episodes ({} succeeded, {} failed: expert success {:.1}%), {} frames ({} in successful episodes), zero-yaw share {:.1}%, {:.1} MB, {:.1} s",
                s.dataset_id,
                s.manifest.display(),
                s.episodes,
                s.succeeded,
                s.failed,
                100.0 * s.succeeded as f64 / s.episodes.max(1) as f64,
                s.frames_all,
                s.frames,
                100.0 * s.zero_yaw_share,
                s.bytes as f64 / 1e6,
                s.elapsed_s
            );
        }
        Cmd::DemosView { episode, out, frames } => {
            let opts = gril_sim::dataset::ViewOptions { n_frames: frames, ..Default::default() };
            let idx = gril_sim::dataset::demos_view(&episode, &out, &opts)?;
            println!("gaze overlay of frames {idx:?} written to {}", out.display());
        }
        Cmd::Bench { frames, sim_seconds, seed } => {
            let world = Arc::new(World::generate(seed));
            let rb = gril_sim::render::bench_render(world.clone(), CameraConfig::default(), frames);
            println!("{rb}");
            if rb.isa != RenderIsa::Baseline {
                // The same frames without the run-time instruction set (equal digests: same bits).
                let base = gril_sim::render::bench_render_isa(world.clone(), CameraConfig::default(), frames, RenderIsa::Baseline);
                println!("{base} ({:.2}x with {})", rb.single_thread_fps / base.single_thread_fps, rb.isa);
            }
            let half_px = CameraConfig { width_px: 112, height_px: 112, ..CameraConfig::default() };
            let rb112 = gril_sim::render::bench_render(world.clone(), half_px, frames);
            println!("{rb112} (gril-pilot's SITL camera, `sitl.camera_px` default)");
            let model_px = CameraConfig { width_px: 96, height_px: 96, ..CameraConfig::default() };
            let rb96 = gril_sim::render::bench_render(world.clone(), model_px, frames);
            println!("{rb96} (the shipped model's input size)");
            let r = gril_sim::render::Renderer::new(world.clone(), CameraConfig::default());
            let views: Vec<_> = world
                .eval_starts()
                .iter()
                .map(|s| r.render_start(s, 2.5, gril_sim::world::Task::Stationary))
                .collect();
            let (fast_ms, reference_ms) = gril_sim::jpeg::bench_encoders(&views, 85, 40);
            println!(
                "jpeg encode 224x224 q85: {fast_ms:.3} ms per frame (image crate's encoder, same bytes: {reference_ms:.3} ms)"
            );
            let rate = gril_sim::fc::bench_physics(sim_seconds);
            println!("physics + flight stack at 400 Hz: {rate:.0} simulated s per wall s (one core)");
        }
    }
    Ok(())
}
