//! Every model shipped in models/ (and in each folder under it) loads in the pilot's policy module with the hash MODELS.md
//! lists, satisfies the model contract, and gives finite, in-range outputs on a camera frame of
//! the SITL world; the shipped configs name the hash of the model they fly.

use std::path::{Path, PathBuf};

use gril_pilot::config::PilotConfig;
use gril_pilot::pilot::hash_from_model_card;
use gril_pilot::policy::{Policy, PolicyOptions, Quantization};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The models of one folder with the hashes of its MODELS.md (every `.onnx` must be listed).
fn shipped_in(dir: &Path) -> Vec<(PathBuf, String)> {
    let card = std::fs::read_to_string(dir.join("MODELS.md"))
        .unwrap_or_else(|e| panic!("{}/MODELS.md: {e}", dir.display()));
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "onnx") {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            let sha = hash_from_model_card(&card, &name)
                .unwrap_or_else(|| panic!("{name} is not listed in {}/MODELS.md", dir.display()));
            out.push((p, sha));
        }
    }
    out.sort();
    assert!(!out.is_empty(), "{} ships no model", dir.display());
    out
}

/// The models the pilot flies by default: `models/`.
fn shipped() -> Vec<(PathBuf, String)> {
    shipped_in(&root().join("models"))
}

/// Every model in the repository: `models/` and each folder under it (`models/offline/`: the
/// paper-protocol group of Table 1), each with its own MODELS.md.
fn every_model() -> Vec<(PathBuf, String)> {
    let mut out = shipped();
    let mut dirs: Vec<PathBuf> = std::fs::read_dir(root().join("models"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.is_dir())
        .collect();
    dirs.sort();
    assert!(dirs.iter().any(|d| d.ends_with("offline")), "models/offline/ is missing");
    for d in dirs {
        out.extend(shipped_in(&d));
    }
    out
}

/// A frame of the SITL world from an evaluation start, resized to `h x w` by the same path
/// the camera uses.
fn frame(h: u32, w: u32) -> Vec<u8> {
    use gril_sim::render::{CameraConfig, Renderer};
    use gril_sim::world::{Task, World};
    let world = std::sync::Arc::new(World::generate(7));
    let r = Renderer::new(world.clone(), CameraConfig::default());
    let img = r.render_start(&world.eval_starts()[0], 2.0, Task::Stationary);
    let mut pre = gril_pilot::camera::Preprocessor::new(img.width(), img.height(), w, h);
    let mut out = vec![0u8; (h * w * 3) as usize];
    pre.process_rgb(img.as_raw(), img.width(), img.height(), &mut out).expect("resize");
    out
}

#[test]
fn every_shipped_model_loads_and_runs_in_the_policy_module() {
    for (path, sha) in every_model() {
        let mut p = Policy::load(&path, PolicyOptions { expected_sha256: Some(sha.clone()), ..Default::default() })
            .unwrap_or_else(|e| panic!("{}: {e}", path.display()));
        let (h, w) = p.input_hw();
        let inf = p.infer(&frame(h, w)).unwrap();
        assert!(inf.is_finite(), "{}: {inf:?}", path.display());
        assert!(inf.action.iter().all(|a| (-1.0..=1.0).contains(a)), "{}: {inf:?}", path.display());
        if let Some(g) = inf.gaze {
            assert!(g.iter().all(|v| (-0.5..=1.5).contains(v)), "{}: gaze {g:?}", path.display());
        }
        let name = path.file_name().unwrap().to_string_lossy();
        if name.contains("int8") {
            assert_eq!(p.quantization(), Quantization::Int8, "{name}");
        }
        let shown = path.strip_prefix(root()).unwrap_or(&path).display();
        println!("{shown}: {} {:?} input {h}x{w}, action {:?} gaze {:?}", p.method(), p.quantization(), inf.action, inf.gaze);
        // A wrong hash is refused.
        let bad = "0".repeat(64);
        assert!(Policy::load(&path, PolicyOptions { expected_sha256: Some(bad), ..Default::default() }).is_err());
    }
}

#[test]
fn shipped_configs_pin_the_shipped_model_hash() {
    let models = shipped();
    for cfg_name in ["config/sitl.toml", "config/pilot.toml"] {
        let cfg = PilotConfig::load(root().join(cfg_name)).unwrap();
        let name = Path::new(&cfg.model.path).file_name().unwrap().to_owned();
        let (_, sha) = models
            .iter()
            .find(|(p, _)| p.file_name() == Some(name.as_os_str()))
            .unwrap_or_else(|| panic!("{cfg_name} flies {:?}, which models/ does not ship", cfg.model.path));
        assert_eq!(&cfg.model.sha256_lower(), sha, "{cfg_name}: model.sha256 is not the MODELS.md hash");
    }
}
