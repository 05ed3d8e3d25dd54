//! The built-in expert under evaluation (the ceiling of the table), and the gaze strips: frames
//! of the expert's flight with the expert's gaze (magenta) and each gaze model's prediction
//! on the same frames (cyan), as in the paper's gaze figure.
//!
//! The expert flies in process through the same flight stack (SET_ATTITUDE_TARGET into the
//! episode's MAVLink handler), with its map memory and the same wind as the models' rollouts.

use std::path::PathBuf;
use std::sync::Arc;

use gril_sim::episode::{Episode, EpisodeConfig};
use gril_sim::expert::{fly_expert, DisturbanceConfig, ExpertPilot, ExpertSettings, FrameRecord};
use gril_sim::render::{CameraConfig, Renderer};
use gril_sim::server::{EpisodeReport, StartRef, Wind};
use gril_sim::world::{Task, World};
use gril_sim::dataset::view::{draw_disc, draw_ring};
use image::{Rgb, RgbImage};

use super::{EvalError, ModelEntry};
use crate::camera::resize::RgbResizer;
use crate::policy::{Policy, PolicyOptions};

/// Expert seed of a rollout: distinct per start and rollout, fixed for a world seed.
pub fn expert_seed(world_seed: u64, task: Task, start: usize, rollout: usize) -> u64 {
    super::mix(&[world_seed, task as u64, start as u64, rollout as u64, 0xE1])
}

/// Flies the expert from eval start `start` at `heading_rad`, in `wind`; returns the same
/// episode report a served rollout gets (flight time counted from the first command).
#[allow(clippy::too_many_arguments)]
pub fn fly_expert_episode(
    world: &Arc<World>,
    task: Task,
    start_ref: StartRef,
    heading_rad: f64,
    seed: u64,
    wind: Option<Wind>,
    max_time_s: f64,
    mut on_frame: impl FnMut(&FrameRecord, &Renderer),
) -> Result<EpisodeReport, EvalError> {
    let sp = start_ref.resolve(world)?;
    let camera = CameraConfig::default();
    // The clean expert: the demonstrations' disturbances (recovery data) would only lower the
    // ceiling this row stands for.
    let mut settings = ExpertSettings::default().for_camera(&camera);
    settings.disturbance = DisturbanceConfig::none();
    let renderer = Renderer::new(Arc::clone(world), camera);
    let route = Arc::new(ExpertPilot::route_map(world, &settings));
    let mut ep = Episode::new(
        Arc::clone(world),
        task,
        &sp,
        heading_rad,
        EpisodeConfig {
            max_time_s,
            ..EpisodeConfig::default()
        },
    );
    if let Some(w) = wind {
        w.apply(&mut ep);
    }
    let mut pilot = ExpertPilot::new(settings, seed).with_route_map(route);
    fly_expert(&mut ep, &mut pilot, &renderer, |rec| {
        on_frame(rec, &renderer);
        Ok::<(), std::convert::Infallible>(())
    })
    .unwrap_or_else(|e| match e {});
    Ok(EpisodeReport::from_episode(&ep, start_ref, Some(0.0)))
}

/// One frame of a gaze strip: the 224x224 render and the expert's gaze (`None`: a blink).
pub struct StripFrame {
    /// Capture time, s.
    pub t_s: f64,
    /// RGB8 pixels.
    pub rgb: RgbImage,
    /// Expert gaze (x, y in [0, 1]).
    pub expert_gaze: Option<[f64; 2]>,
}

/// Frames of the expert's stationary-task flight from `start_ref`: `n` frames evenly spaced over
/// the flight after take-off.
pub fn strip_frames(world: &Arc<World>, start_ref: StartRef, world_seed: u64, n: usize) -> Result<Vec<StripFrame>, EvalError> {
    let start = start_ref.index();
    // First flight: how long it lasts (the expert is deterministic for a seed).
    let seed = expert_seed(world_seed, Task::Stationary, start, 0);
    let heading_rad = start_ref.resolve(world)?.heading_rad;
    let mut frames = 0usize;
    fly_expert_episode(world, Task::Stationary, start_ref, heading_rad, seed, None, 60.0, |_, _| frames += 1)?;
    let first = frames / 8; // skip most of the take-off
    let pick: Vec<usize> = (0..n)
        .map(|i| first + (frames.saturating_sub(1 + first)) * i / n.saturating_sub(1).max(1))
        .collect();
    let mut out = Vec::new();
    fly_expert_episode(world, Task::Stationary, start_ref, heading_rad, seed, None, 60.0, |rec, renderer| {
        if pick.contains(&rec.index) && out.len() < n {
            let s = rec.state;
            let img = renderer.render_image(&s.pos_ned, &s.att, Task::Stationary, rec.t_s);
            let g = rec.tick.gaze;
            out.push(StripFrame {
                t_s: rec.t_s,
                rgb: img,
                expert_gaze: (!g.blink).then_some(g.xy),
            });
        }
    })?;
    Ok(out)
}

/// Loads `m`'s policy (hash verified).
fn load(m: &ModelEntry) -> Result<Policy, EvalError> {
    Policy::load(
        &m.path,
        PolicyOptions {
            expected_sha256: Some(m.sha256.clone()),
            ..PolicyOptions::default()
        },
    )
    .map_err(|e| crate::pilot::PilotError::from(e).into())
}

/// Frames side by side (4 px white gaps), each with the expert's gaze as a magenta ring where
/// given and `policy`'s predicted gaze on that frame as a cyan disc.
fn gaze_strip(policy: &mut Policy, frames: &[(&RgbImage, Option<[f64; 2]>)]) -> Result<RgbImage, EvalError> {
    let (fw, fh) = frames.first().map_or((1, 1), |f| f.0.dimensions());
    let (ih, iw) = policy.input_hw();
    let mut resizer = RgbResizer::new(fw, fh, iw, ih);
    let mut input = vec![0u8; policy.frame_len()];
    let gap = 4u32;
    let mut strip = RgbImage::from_pixel(
        (frames.len() as u32 * (fw + gap)).saturating_sub(gap).max(1),
        fh,
        Rgb([255, 255, 255]),
    );
    for (i, (frame, expert_gaze)) in frames.iter().enumerate() {
        let mut img = (*frame).clone();
        resizer.resize(frame.as_raw(), &mut input);
        let inf = policy.infer(&input).map_err(crate::pilot::PilotError::from)?;
        if let Some([x, y]) = expert_gaze {
            draw_ring(&mut img, x * fw as f64, y * fh as f64, 9.0, 2.5, [255, 0, 255], 1.0);
        }
        if let Some([x, y]) = inf.gaze {
            if x.is_finite() && y.is_finite() {
                draw_disc(&mut img, x as f64 * fw as f64, y as f64 * fh as f64, 5.0, [0, 255, 255], 1.0);
            }
        }
        image::imageops::overlay(&mut strip, &img, (i as u32 * (fw + gap)) as i64, 0);
    }
    Ok(strip)
}

fn save(img: &RgbImage, p: PathBuf) -> Result<PathBuf, EvalError> {
    if let Some(d) = p.parent() {
        std::fs::create_dir_all(d).map_err(super::io_err(d))?;
    }
    img.save(&p).map_err(|source| EvalError::Image {
        path: p.clone(),
        source,
    })?;
    Ok(p)
}

/// Draws one gaze strip per model that predicts gaze: `gaze_<stem>.png` in `dir`, the frames
/// side by side, expert gaze as a magenta ring, the model's prediction as a cyan disc.
/// Returns the files written.
pub fn write_gaze_strips(
    dir: &std::path::Path,
    models: &[ModelEntry],
    frames: &[StripFrame],
) -> Result<Vec<PathBuf>, EvalError> {
    let mut written = Vec::new();
    if frames.is_empty() {
        return Ok(written);
    }
    let pairs: Vec<(&RgbImage, Option<[f64; 2]>)> =
        frames.iter().map(|f| (&f.rgb, f.expert_gaze)).collect();
    for m in models.iter().filter(|m| m.has_gaze) {
        let mut policy = load(m)?;
        let strip = gaze_strip(&mut policy, &pairs)?;
        written.push(save(&strip, dir.join(format!("gaze_{}.png", m.stem())))?);
    }
    Ok(written)
}

/// For every rollout that kept frames (the plotted start, gaze models): the frames the pilot
/// was served in flight (before JPEG), with the model's predicted gaze on each, in
/// `dir/gaze_rollouts/<rollout>.png`. Returns the files written.
pub fn write_rollout_gaze(
    dir: &std::path::Path,
    o: &super::EvalOptions,
    results: &[super::RolloutResult],
) -> Result<Vec<PathBuf>, EvalError> {
    let mut written = Vec::new();
    for (mi, m) in o.models.iter().enumerate().filter(|(_, m)| m.has_gaze) {
        let rs: Vec<&super::RolloutResult> = results
            .iter()
            .filter(|r| r.spec.model == mi && !r.snapshots.is_empty())
            .collect();
        if rs.is_empty() {
            continue;
        }
        let mut policy = load(m)?;
        for r in rs {
            let imgs: Vec<RgbImage> = r
                .snapshots
                .iter()
                .filter_map(|s| RgbImage::from_raw(s.width, s.height, s.rgb.clone()))
                .collect();
            let pairs: Vec<(&RgbImage, Option<[f64; 2]>)> = imgs.iter().map(|i| (i, None)).collect();
            let strip = gaze_strip(&mut policy, &pairs)?;
            let name = format!("{}.png", super::rollout_file_stem(o, &r.spec));
            written.push(save(&strip, dir.join("gaze_rollouts").join(name))?);
        }
    }
    Ok(written)
}
