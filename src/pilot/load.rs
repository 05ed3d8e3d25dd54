//! Load and verify: the model (contract, sha256 from the config or the model card) and the camera source (shared with `gril-pilot check`).

use super::*;


/// Finds `file_name`'s sha256 in a model card (MODELS.md): the first 64-hex-digit word on a line
/// that names the file.
pub fn hash_from_model_card(card_text: &str, file_name: &str) -> Option<String> {
    card_text
        .lines()
        .filter(|l| l.contains(file_name))
        .find_map(|l| {
            l.split(|c: char| !c.is_ascii_hexdigit())
                .find(|w| w.len() == 64)
                .map(|w| w.to_ascii_lowercase())
        })
}

/// The model file and the hash it must have: `model.path` / `model.sha256`, or an override path
/// with an explicit hash or the one its folder's MODELS.md lists. `None` hash = unverified
/// (only with `model.allow_unverified`).
pub fn model_identity(
    cfg: &ModelConfig,
    path_override: Option<&Path>,
    sha256_override: Option<&str>,
) -> Result<(PathBuf, Option<String>), PilotError> {
    let Some(path) = path_override else {
        let hash = (!cfg.sha256.is_empty()).then(|| cfg.sha256_lower());
        return Ok((PathBuf::from(&cfg.path), hash));
    };
    if let Some(h) = sha256_override {
        return Ok((path.to_path_buf(), Some(h.to_ascii_lowercase())));
    }
    let card = path.parent().unwrap_or(Path::new(".")).join("MODELS.md");
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default();
    let found = std::fs::read_to_string(&card)
        .ok()
        .and_then(|text| hash_from_model_card(&text, &name));
    match found {
        Some(h) => Ok((path.to_path_buf(), Some(h))),
        None if cfg.allow_unverified => Ok((path.to_path_buf(), None)),
        None => Err(PilotError::ModelHashUnknown {
            path: path.to_path_buf(),
            card,
        }),
    }
}

/// Loads and contract-checks the model of `cfg` (or the override), verifying its hash.
pub fn load_policy(
    cfg: &ModelConfig,
    path_override: Option<&Path>,
    sha256_override: Option<&str>,
) -> Result<Policy, PilotError> {
    let (path, hash) = model_identity(cfg, path_override, sha256_override)?;
    if !path.exists() {
        return Err(PilotError::ModelMissing(path));
    }
    if hash.is_none() {
        log::warn!(
            "model {}: hash NOT verified (model.allow_unverified = true)",
            path.display()
        );
    }
    let policy = Policy::load(
        &path,
        PolicyOptions {
            expected_sha256: hash,
            expect_method: cfg.expect_method.clone(),
            threads: cfg.threads as usize,
            int8_rewrite: true,
        },
    )?;
    Ok(policy)
}

/// Opens the configured frame source, frames resized to `width x height` (the model input).
pub fn open_camera(
    cfg: &CameraConfig,
    width: u32,
    height: u32,
) -> Result<Box<dyn FrameSource>, CameraError> {
    match cfg.source {
        CameraSource::Mjpeg => {
            let timing = MjpegTiming {
                read_timeout_s: cfg.read_timeout_s.min(0.25),
                stall_timeout_s: cfg.read_timeout_s,
                ..MjpegTiming::default()
            };
            Ok(Box::new(MjpegSource::new(
                &cfg.url, cfg.width, cfg.height, width, height, timing,
            )?))
        }
        CameraSource::Replay => Ok(Box::new(ReplaySource::new(
            Path::new(&cfg.replay_dir),
            cfg.replay_fps,
            cfg.replay_loop,
            width,
            height,
        )?)),
        CameraSource::V4l2 => open_v4l2(cfg, width, height),
    }
}

#[cfg(feature = "v4l2")]
fn open_v4l2(
    cfg: &CameraConfig,
    width: u32,
    height: u32,
) -> Result<Box<dyn FrameSource>, CameraError> {
    use crate::camera::v4l2::{V4l2Format, V4l2Source};
    use crate::config::V4l2Format as Cfg;
    // "auto" asks for MJPEG first; the source accepts YUYV if the driver insists.
    let fmt = match cfg.v4l2_format {
        Cfg::Auto | Cfg::Mjpeg => V4l2Format::Mjpeg,
        Cfg::Yuyv => V4l2Format::Yuyv,
    };
    Ok(Box::new(V4l2Source::open(
        &cfg.device,
        cfg.width,
        cfg.height,
        cfg.fps,
        fmt,
        width,
        height,
    )?))
}

#[cfg(not(feature = "v4l2"))]
fn open_v4l2(
    _cfg: &CameraConfig,
    _width: u32,
    _height: u32,
) -> Result<Box<dyn FrameSource>, CameraError> {
    Err(CameraError::Config(
        "camera.source = \"v4l2\" needs a build with --features v4l2".into(),
    ))
}

