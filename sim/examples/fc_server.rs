//! Minimal real-time SITL server: FlightStack over TCP on flat ground, no world, no camera.
//! For trying MAVLink clients (pymavlink, QGroundControl, MAVProxy) against the flight stack.
//!
//! ```text
//! cargo build --release -p gril-sim --example fc_server
//! target/release/examples/fc_server [--addr 127.0.0.1:5760] [--speedup 1] [--sysid 1] [--duration-s 0]
//! ```

use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use gril_sim::fc::{FcServer, FlightStack, DEFAULT_ADDR};
use gril_sim::vehicle::{FlatGround, PHYSICS_HZ};
use nalgebra::Vector3;

struct Args {
    addr: String,
    speedup: f64,
    sysid: u8,
    duration_s: f64,
}

fn parse_args() -> Result<Args> {
    let mut a = Args {
        addr: DEFAULT_ADDR.to_string(),
        speedup: 1.0,
        sysid: 1,
        duration_s: 0.0,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut val = || it.next().with_context(|| format!("{flag} needs a value"));
        match flag.as_str() {
            "--addr" => a.addr = val()?,
            "--speedup" => a.speedup = val()?.parse().context("--speedup")?,
            "--sysid" => a.sysid = val()?.parse().context("--sysid")?,
            "--duration-s" => a.duration_s = val()?.parse().context("--duration-s")?,
            "-h" | "--help" => {
                println!("fc_server [--addr HOST:PORT] [--speedup N] [--sysid ID] [--duration-s S (0 = forever)]");
                std::process::exit(0);
            }
            other => bail!("unknown argument {other}"),
        }
    }
    if !(a.speedup.is_finite() && a.speedup > 0.0 && a.speedup <= 100.0) {
        bail!("--speedup must be in (0, 100]");
    }
    if a.sysid == 0 {
        bail!("--sysid must be 1..255");
    }
    Ok(a)
}

fn main() -> Result<()> {
    env_logger::Builder::from_env(env_logger::Env::default().default_filter_or("info")).init();
    let args = parse_args()?;
    let mut server = FcServer::bind(args.addr.as_str())?;
    server.set_ids(args.sysid, gril_sim::fc::COMPONENT_ID);
    println!(
        "fc_server: MAVLink on tcp:{} (speedup {})",
        server.local_addr(),
        args.speedup
    );
    let mut fc = FlightStack::new(args.sysid, Vector3::zeros(), 0.0, 0.0);
    let ground = FlatGround::default();
    let dt = 1.0 / PHYSICS_HZ;
    let start = Instant::now();
    let mut t = 0.0;
    loop {
        let sim_target = start.elapsed().as_secs_f64() * args.speedup;
        while t < sim_target {
            while let Some((h, m)) = server.try_recv() {
                fc.handle(&h, &m, t);
            }
            t += dt;
            fc.step(dt, &ground, t);
            for m in fc.drain_outgoing() {
                server.send(&m);
            }
        }
        if args.duration_s > 0.0 && t >= args.duration_s {
            println!("fc_server: {t:.1} s simulated, exiting");
            return Ok(());
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}
