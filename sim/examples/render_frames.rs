//! Renders the renderer's 144 benchmark poses (`bench_poses`, world seed 7) at one camera size,
//! REPS times, and prints the time per frame and an FNV-1a digest of every frame: a small
//! program for instruction counts of the render alone (`valgrind --tool=callgrind`), where
//! `gril-sim bench` also renders other sizes and threads. REPS = 0 counts the set-up only
//! (world and renderer), to subtract. A third argument `jpeg` also encodes every frame as the
//! camera server does (quality 90) and digests the JPEG bytes instead: the difference to the run
//! without it is the encoder's count.
//!
//! `cargo build --release -p gril-sim --example render_frames`, then
//! `target/release/examples/render_frames PX REPS`.

use gril_sim::render::{bench_poses, CameraConfig, Renderer};
use gril_sim::world::{Task, World};
use std::sync::Arc;

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let (Some(px), Some(reps)) = (
        args.get(1).and_then(|a| a.parse::<u32>().ok()),
        args.get(2).and_then(|a| a.parse::<usize>().ok()),
    ) else {
        eprintln!("usage: render_frames PX REPS [jpeg]");
        std::process::exit(2);
    };
    let world = Arc::new(World::generate(7));
    let cam = CameraConfig { width_px: px, height_px: px, ..CameraConfig::default() };
    let r = Renderer::new(Arc::clone(&world), cam);
    let poses = bench_poses(&world);
    let jpeg = args.get(3).is_some_and(|a| a == "jpeg");
    let mut buf = vec![0u8; r.camera().frame_len()];
    let mut enc = gril_sim::jpeg::FrameEncoder::new();
    let mut out = Vec::new();
    let mut digest = 0xcbf2_9ce4_8422_2325u64;
    let t = std::time::Instant::now();
    for _ in 0..reps {
        for (p, q) in &poses {
            r.render(p, q, Task::Stationary, 0.0, &mut buf);
            let bytes = if jpeg {
                if let Err(e) = enc.encode(&buf, px, px, 90, &mut out) {
                    eprintln!("encode: {e}");
                    std::process::exit(1);
                }
                &out
            } else {
                &buf
            };
            digest = bytes.iter().fold(digest, |h, &b| (h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3));
        }
    }
    let frames = reps * poses.len();
    println!(
        "{px}x{px}: {frames} frames, {:.3} ms per frame, digest {digest:016x}",
        t.elapsed().as_secs_f64() * 1e3 / frames.max(1) as f64
    );
}
