//! Replay a folder of frames (`.png`, `.jpg`, `.jpeg`) at a fixed rate.
//!
//! Files are played in natural name order (`rgb_2.png` before `rgb_10.png`, as the GRIL
//! demonstration layout names them). An optional `timestamps.csv` in the folder, with a header
//! and columns `file,t_s`, gives each frame's capture time; without it frame `i` is stamped
//! `i / fps`. JPEGs go through the same decode path as the live camera; PNGs are decoded with
//! `image` (which allocates; replay is for tests and benches, not flight).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use super::{mono_now_s, CameraError, Frame, FrameSource, Preprocessor};

/// Natural-order sort key: digit runs compare by value.
fn natural_key(name: &str) -> Vec<(String, u64)> {
    let mut out = Vec::new();
    let mut text = String::new();
    let mut chars = name.chars().peekable();
    while let Some(&c) = chars.peek() {
        if c.is_ascii_digit() {
            let mut n: u64 = 0;
            while let Some(&d) = chars.peek() {
                if !d.is_ascii_digit() {
                    break;
                }
                n = n.saturating_mul(10).saturating_add(d as u64 - '0' as u64);
                chars.next();
            }
            out.push((std::mem::take(&mut text), n));
        } else {
            text.push(c);
            chars.next();
        }
    }
    out.push((text, u64::MAX));
    out
}

/// Image files of `dir`, in natural name order.
pub fn list_frames(dir: &Path) -> Result<Vec<PathBuf>, CameraError> {
    let rd = std::fs::read_dir(dir)
        .map_err(|e| CameraError::Config(format!("replay folder {}: {e}", dir.display())))?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension().and_then(|e| e.to_str()).is_some_and(|e| {
                    matches!(e.to_ascii_lowercase().as_str(), "png" | "jpg" | "jpeg")
                })
        })
        .collect();
    files.sort_by_cached_key(|p| {
        natural_key(
            &p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        )
    });
    Ok(files)
}

/// Reads `timestamps.csv` (`file,t_s` with a header line) if the folder has one.
fn read_timestamps(dir: &Path) -> Result<Option<HashMap<String, f64>>, CameraError> {
    let path = dir.join("timestamps.csv");
    let text = match std::fs::read_to_string(&path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(CameraError::Config(format!("{}: {e}", path.display()))),
    };
    let mut map = HashMap::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let line = line.trim();
        if line.is_empty() {
            continue;
        }
        let (f, t) = line.split_once(',').ok_or_else(|| {
            CameraError::Config(format!(
                "{} line {}: expected `file,t_s`",
                path.display(),
                i + 1
            ))
        })?;
        let t: f64 = t
            .trim()
            .parse()
            .ok()
            .filter(|t: &f64| t.is_finite())
            .ok_or_else(|| {
                CameraError::Config(format!("{} line {}: bad time {t:?}", path.display(), i + 1))
            })?;
        map.insert(f.trim().to_string(), t);
    }
    Ok(Some(map))
}

/// A folder of frames played at `fps`.
pub struct ReplaySource {
    name: String,
    files: Vec<PathBuf>,
    times_s: Vec<f64>,
    fps: f64,
    looping: bool,
    next: usize,
    played: u64,
    start: Option<Instant>,
    bytes: Vec<u8>,
    pre: Preprocessor,
}

impl ReplaySource {
    /// Frames of `dir` resized to `dst_w x dst_h`, played at `fps` (> 0; `f64::INFINITY` plays
    /// as fast as they decode), from the start again at the end when `looping`.
    pub fn new(
        dir: &Path,
        fps: f64,
        looping: bool,
        dst_w: u32,
        dst_h: u32,
    ) -> Result<Self, CameraError> {
        if !(fps > 0.0) {
            return Err(CameraError::Config(format!(
                "replay fps must be > 0, got {fps}"
            )));
        }
        let files = list_frames(dir)?;
        if files.is_empty() {
            return Err(CameraError::Config(format!(
                "replay folder {} has no .png/.jpg frames",
                dir.display()
            )));
        }
        let stamps = read_timestamps(dir)?;
        let mut times_s = Vec::with_capacity(files.len());
        for (i, f) in files.iter().enumerate() {
            let name = f
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            times_s.push(match &stamps {
                Some(m) => *m.get(&name).ok_or_else(|| {
                    CameraError::Config(format!(
                        "timestamps.csv in {} has no line for {name}",
                        dir.display()
                    ))
                })?,
                None if fps.is_finite() => i as f64 / fps,
                None => i as f64,
            });
        }
        Ok(Self {
            name: format!("replay {}", dir.display()),
            files,
            times_s,
            fps,
            looping,
            next: 0,
            played: 0,
            start: None,
            bytes: Vec::new(),
            pre: Preprocessor::new(dst_w, dst_h, dst_w, dst_h),
        })
    }

    /// Number of frames in the folder.
    pub fn len(&self) -> usize {
        self.files.len()
    }

    /// Always false (a replay folder has at least one frame).
    pub fn is_empty(&self) -> bool {
        self.files.is_empty()
    }

    fn load(&mut self, ix: usize, out: &mut Frame) -> Result<(), CameraError> {
        use std::io::Read;
        let path = &self.files[ix];
        self.bytes.clear();
        std::fs::File::open(path)
            .and_then(|mut f| f.read_to_end(&mut self.bytes))
            .map_err(|e| CameraError::Decode(format!("{}: {e}", path.display())))?;
        let is_jpeg = self.bytes.starts_with(&[0xFF, 0xD8]);
        if is_jpeg {
            self.pre.process(&self.bytes, &mut out.rgb)?;
        } else {
            let img = image::load_from_memory(&self.bytes)
                .map_err(|e| CameraError::Decode(format!("{}: {e}", path.display())))?
                .into_rgb8();
            let (w, h) = img.dimensions();
            self.pre.process_rgb(img.as_raw(), w, h, &mut out.rgb)?;
        }
        Ok(())
    }
}

impl FrameSource for ReplaySource {
    fn set_jpeg_dct_min_ratio(&mut self, ratio: f64) {
        self.pre.set_dct_min_ratio(ratio);
    }

    fn name(&self) -> &str {
        &self.name
    }

    fn next_frame(&mut self, out: &mut Frame) -> Result<(), CameraError> {
        if self.next >= self.files.len() {
            if !self.looping {
                return Err(CameraError::End);
            }
            self.next = 0;
        }
        let start = *self.start.get_or_insert_with(Instant::now);
        if self.fps.is_finite() {
            let due = start + Duration::from_secs_f64(self.played as f64 / self.fps);
            let now = Instant::now();
            if due > now {
                // Sleep in short steps so that the capture thread can notice a stop.
                let wait = (due - now).min(Duration::from_millis(100));
                std::thread::sleep(wait);
                if Instant::now() < due {
                    return Err(CameraError::Timeout);
                }
            }
        }
        let ix = self.next;
        self.next += 1;
        self.played += 1;
        self.load(ix, out)?;
        let laps = (self.played - 1) / self.files.len() as u64;
        let lap_s = self.files.len() as f64 / if self.fps.is_finite() { self.fps } else { 1.0 };
        out.seq = self.played - 1;
        out.capture_time_s = self.times_s[ix] + laps as f64 * lap_s;
        out.received_mono_s = mono_now_s();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::preprocess::{encode_jpeg, synthetic_scene};

    fn tmpdir(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("gril-replay-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn natural_order() {
        let mut v = vec!["rgb_10.png", "rgb_2.png", "rgb_1.png", "a.png"];
        v.sort_by_cached_key(|s| natural_key(s));
        assert_eq!(v, vec!["a.png", "rgb_1.png", "rgb_2.png", "rgb_10.png"]);
    }

    #[test]
    fn plays_pngs_and_jpegs_in_order_with_timestamps() {
        let d = tmpdir("ts");
        for i in [0u32, 1, 2, 10] {
            let rgb = vec![(i * 20) as u8; 40 * 30 * 3];
            if i % 2 == 0 {
                image::save_buffer(
                    d.join(format!("rgb_{i}.png")),
                    &rgb,
                    40,
                    30,
                    image::ColorType::Rgb8,
                )
                .unwrap();
            } else {
                std::fs::write(
                    d.join(format!("rgb_{i}.jpg")),
                    encode_jpeg(&rgb, 40, 30, 95).unwrap(),
                )
                .unwrap();
            }
        }
        std::fs::write(d.join("notes.txt"), "ignored").unwrap();
        std::fs::write(
            d.join("timestamps.csv"),
            "file,t_s\nrgb_0.png,1.0\nrgb_1.jpg,1.1\nrgb_2.png,1.2\nrgb_10.png,2.0\n",
        )
        .unwrap();
        let mut src = ReplaySource::new(&d, f64::INFINITY, false, 20, 15).unwrap();
        assert_eq!(src.len(), 4);
        let mut f = Frame::new(20, 15);
        let mut got = Vec::new();
        loop {
            match src.next_frame(&mut f) {
                Ok(()) => got.push((f.seq, f.capture_time_s, f.rgb[0])),
                Err(CameraError::End) => break,
                Err(e) => panic!("{e}"),
            }
        }
        assert_eq!(got.len(), 4);
        let times: Vec<f64> = got.iter().map(|g| g.1).collect();
        assert_eq!(times, vec![1.0, 1.1, 1.2, 2.0]);
        let values: Vec<i32> = got.iter().map(|g| g.2 as i32).collect();
        for (v, want) in values.iter().zip([0, 20, 40, 200]) {
            assert!((v - want).abs() <= 2, "{values:?}");
        }
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn paces_at_fps_and_loops() {
        let d = tmpdir("fps");
        for i in 0..3 {
            image::save_buffer(
                d.join(format!("{i}.png")),
                &synthetic_scene(16, 16, i),
                16,
                16,
                image::ColorType::Rgb8,
            )
            .unwrap();
        }
        let mut src = ReplaySource::new(&d, 50.0, true, 16, 16).unwrap();
        let mut f = Frame::new(16, 16);
        let t0 = Instant::now();
        let mut n = 0;
        let mut last_t = 0.0;
        while n < 7 {
            match src.next_frame(&mut f) {
                Ok(()) => {
                    n += 1;
                    last_t = f.capture_time_s;
                }
                Err(CameraError::Timeout) => {}
                Err(e) => panic!("{e}"),
            }
        }
        // 7 frames at 50 fps: the 7th is due at 120 ms.
        assert!(
            t0.elapsed() >= Duration::from_millis(115),
            "{:?}",
            t0.elapsed()
        );
        assert!((last_t - 6.0 / 50.0).abs() < 1e-9, "{last_t}");
        assert_eq!(f.seq, 6);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn bad_folders_are_config_errors() {
        assert!(matches!(
            ReplaySource::new(Path::new("/nonexistent/gril"), 10.0, false, 8, 8),
            Err(CameraError::Config(_))
        ));
        let d = tmpdir("empty");
        assert!(matches!(
            ReplaySource::new(&d, 10.0, false, 8, 8),
            Err(CameraError::Config(_))
        ));
        assert!(matches!(
            ReplaySource::new(&d, 0.0, false, 8, 8),
            Err(CameraError::Config(_))
        ));
        std::fs::write(d.join("a.png"), b"not a png").unwrap();
        let mut src = ReplaySource::new(&d, 1000.0, false, 8, 8).unwrap();
        let mut f = Frame::new(8, 8);
        loop {
            match src.next_frame(&mut f) {
                Err(CameraError::Decode(_)) => break,
                Err(CameraError::Timeout) => {}
                other => panic!("{other:?}"),
            }
        }
        std::fs::remove_dir_all(&d).ok();
    }
}
