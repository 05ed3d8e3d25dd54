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
    let (path, options) = checked_model_options(cfg, path_override, sha256_override)?;
    if options.expected_sha256.is_none() {
        log::warn!(
            "model {}: hash NOT verified (model.allow_unverified = true)",
            path.display()
        );
    }
    Ok(Policy::load(&path, options)?)
}

/// The model file of `cfg` (or the override), checked to be readable, and the options it is
/// loaded or inspected with.
fn checked_model_options(
    cfg: &ModelConfig,
    path_override: Option<&Path>,
    sha256_override: Option<&str>,
) -> Result<(PathBuf, PolicyOptions), PilotError> {
    let (path, hash) = model_identity(cfg, path_override, sha256_override)?;
    check_model_path(&path)?;
    let options = PolicyOptions {
        expected_sha256: hash,
        expect_method: cfg.expect_method.clone(),
        threads: cfg.threads as usize,
        int8_rewrite: true,
    };
    Ok((path, options))
}

/// [`load_policy`]'s checks without building the model ([`Policy::inspect`]): the sha256, the
/// metadata and whether it has a gaze output.
pub fn inspect_policy(
    cfg: &ModelConfig,
    path_override: Option<&Path>,
    sha256_override: Option<&str>,
) -> Result<(String, crate::policy::ModelMetadata, bool), PilotError> {
    let (path, options) = checked_model_options(cfg, path_override, sha256_override)?;
    Ok(Policy::inspect(&path, &options)?)
}

/// A model path that names nothing is missing; one that names something unreadable (a symlink
/// loop or a dangling link, a folder, no permission) says why.
fn check_model_path(path: &Path) -> Result<(), PilotError> {
    let unreadable = |reason: String| PilotError::ModelUnreadable { path: path.to_path_buf(), reason };
    // `symlink_metadata` sees the name itself, `metadata` what it resolves to.
    let is_link = std::fs::symlink_metadata(path).map(|m| m.file_type().is_symlink());
    match (std::fs::metadata(path), is_link) {
        (Ok(m), _) if m.is_file() => Ok(()),
        (Ok(_), _) => Err(unreadable("not a regular file".into())),
        (Err(_), Err(_)) => Err(PilotError::ModelMissing(path.to_path_buf())),
        (Err(e), Ok(true)) => Err(unreadable(format!("a symbolic link that does not resolve ({e})"))),
        (Err(e), Ok(false)) => Err(unreadable(e.to_string())),
    }
}

/// Like [`load_policy`], reusing `preloaded` when it is the same file with the same verified
/// hash (and the method `cfg` expects): a new state on its plan, no second read or optimization.
/// Anything else loads the file as usual.
pub fn load_or_reuse_policy(
    cfg: &ModelConfig,
    path_override: Option<&Path>,
    sha256_override: Option<&str>,
    preloaded: Option<&PolicyPrototype>,
) -> Result<Policy, PilotError> {
    if let Some(proto) = preloaded {
        let (path, hash) = model_identity(cfg, path_override, sha256_override)?;
        let method_ok = cfg.expect_method.as_ref().is_none_or(|m| proto.method().as_str().eq_ignore_ascii_case(m));
        // Threads are part of the plan: only single-threaded plans (the evaluation's) are shared.
        if path == proto.path() && hash.as_deref() == Some(proto.sha256()) && method_ok && cfg.threads <= 1 {
            return Ok(proto.instantiate()?);
        }
        log::info!("preloaded model {} does not match {}: loading it", proto.path().display(), path.display());
    }
    load_policy(cfg, path_override, sha256_override)
}

/// Opens the configured camera for a `width x height` model input, with the JPEG decode options
/// of `cfg` applied.
pub fn open_camera(
    cfg: &CameraConfig,
    width: u32,
    height: u32,
) -> Result<Box<dyn FrameSource>, CameraError> {
    let mut source = open_camera_source(cfg, width, height)?;
    source.set_jpeg_dct_min_ratio(cfg.jpeg_dct_min_ratio);
    Ok(source)
}

/// The configured frame source, frames resized to `width x height` (the model input).
fn open_camera_source(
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

