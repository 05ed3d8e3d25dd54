//! Reading a demonstration's `log.csv` back, and `demos-view`: a strip of frames with the gaze
//! point and its recent history drawn as circles (like the paper's gaze figure), so a person can
//! check the gaze by eye.

use std::fs;
use std::path::{Path, PathBuf};

use image::{Rgb, RgbImage};

use super::{io_err, DatasetError, LOG_COLUMNS};

/// The reference columns of one log row (plus the few extras the viewer uses).
#[derive(Clone, Debug, PartialEq)]
pub struct LogRow {
    /// Frame path relative to the episode directory.
    pub rgb_addr: String,
    /// Gaze x (normalized) or -1.
    pub gaze_x: f64,
    /// Gaze y (normalized) or -1.
    pub gaze_y: f64,
    /// Actions: roll, pitch, yaw, throttle.
    pub act: [f64; 4],
    /// Frame time, s.
    pub t_s: f64,
    /// Whether the truck was visible.
    pub target_visible: bool,
    /// Gaze pattern label.
    pub gaze_pattern: String,
}

/// Reads `log.csv`, checking that the header starts with the reference columns.
pub fn read_log(path: &Path) -> Result<Vec<LogRow>, DatasetError> {
    let text = fs::read_to_string(path).map_err(io_err(path))?;
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next().unwrap_or("").split(',').collect();
    let bad = |line: usize, msg: String| DatasetError::Log {
        path: path.to_path_buf(),
        line,
        msg,
    };
    for (i, want) in LOG_COLUMNS.iter().take(7).enumerate() {
        if header.get(i) != Some(want) {
            return Err(bad(
                1,
                format!("column {i} is {:?}, expected {want:?}", header.get(i)),
            ));
        }
    }
    let col = |name: &str| header.iter().position(|h| *h == name);
    let (ti, vi, pi) = (col("t_s"), col("target_visible"), col("gaze_pattern"));
    let mut rows = Vec::new();
    for (n, line) in lines.enumerate() {
        let lineno = n + 2;
        if line.is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != header.len() {
            return Err(bad(
                lineno,
                format!("{} fields, header has {}", f.len(), header.len()),
            ));
        }
        let num = |i: usize| -> Result<f64, DatasetError> {
            f[i].parse::<f64>()
                .map_err(|_| bad(lineno, format!("{}: not a number: {:?}", header[i], f[i])))
        };
        rows.push(LogRow {
            rgb_addr: f[0].to_string(),
            gaze_x: num(1)?,
            gaze_y: num(2)?,
            act: [num(3)?, num(4)?, num(5)?, num(6)?],
            t_s: ti.map(num).transpose()?.unwrap_or(f64::NAN),
            target_visible: vi.is_some_and(|i| f[i] == "1"),
            gaze_pattern: pi.map(|i| f[i].to_string()).unwrap_or_default(),
        });
    }
    Ok(rows)
}

/// Options of [`demos_view`].
#[derive(Clone, Debug)]
pub struct ViewOptions {
    /// Number of frames in the strip (default 6).
    pub n_frames: usize,
    /// Gaze history drawn with each frame, in frames (default 8 = 0.53 s at 15 Hz).
    pub history: usize,
    /// Upscaling of each frame (default 2, so circles are legible).
    pub scale: u32,
    /// First frame of the span the strip is drawn from (default 0).
    pub first: usize,
    /// Last frame of the span (default: the episode's last).
    pub last: Option<usize>,
}

impl Default for ViewOptions {
    fn default() -> Self {
        ViewOptions {
            n_frames: 6,
            history: 8,
            scale: 2,
            first: 0,
            last: None,
        }
    }
}

fn blend(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3], a: f32) {
    if x < 0 || y < 0 || x >= img.width() as i64 || y >= img.height() as i64 {
        return;
    }
    let p = img.get_pixel_mut(x as u32, y as u32);
    for k in 0..3 {
        p.0[k] = (p.0[k] as f32 * (1.0 - a) + c[k] as f32 * a).round() as u8;
    }
}

/// Draws a ring of radius `r` px and thickness `w` px centred at (cx, cy), anti-aliased.
pub fn draw_ring(img: &mut RgbImage, cx: f64, cy: f64, r: f64, w: f64, c: [u8; 3], alpha: f32) {
    let ext = (r + w + 1.0).ceil() as i64;
    for dy in -ext..=ext {
        for dx in -ext..=ext {
            let x = cx.floor() as i64 + dx;
            let y = cy.floor() as i64 + dy;
            let d = ((x as f64 + 0.5 - cx).powi(2) + (y as f64 + 0.5 - cy).powi(2)).sqrt();
            let cov = (0.5 * w + 0.5 - (d - r).abs()).clamp(0.0, 1.0) as f32;
            if cov > 0.0 {
                blend(img, x, y, c, alpha * cov);
            }
        }
    }
}

/// Draws a filled disc.
pub fn draw_disc(img: &mut RgbImage, cx: f64, cy: f64, r: f64, c: [u8; 3], alpha: f32) {
    let ext = (r + 1.0).ceil() as i64;
    for dy in -ext..=ext {
        for dx in -ext..=ext {
            let x = cx.floor() as i64 + dx;
            let y = cy.floor() as i64 + dy;
            let d = ((x as f64 + 0.5 - cx).powi(2) + (y as f64 + 0.5 - cy).powi(2)).sqrt();
            let cov = (r + 0.5 - d).clamp(0.0, 1.0) as f32;
            if cov > 0.0 {
                blend(img, x, y, c, alpha * cov);
            }
        }
    }
}

/// Writes a strip of `opts.n_frames` frames of the episode at `episode_dir` (evenly spread over
/// the frames `first..=last`) to `out_png`, each with the gaze point (magenta ring) and its recent history
/// (smaller, fading rings joined in time order); blinks are skipped. Returns the frame indices.
pub fn demos_view(
    episode_dir: &Path,
    out_png: &Path,
    opts: &ViewOptions,
) -> Result<Vec<usize>, DatasetError> {
    let rows = read_log(&episode_dir.join("log.csv"))?;
    if rows.is_empty() {
        return Err(DatasetError::Options(format!(
            "{}: log.csv has no frames",
            episode_dir.display()
        )));
    }
    let last = opts.last.unwrap_or(rows.len() - 1).min(rows.len() - 1);
    let first = opts.first.min(last);
    let span = last - first + 1;
    let n = opts.n_frames.clamp(1, span);
    let picks: Vec<usize> = (0..n)
        .map(|i| {
            // Spread over the span, nudged to the nearest frame with a valid gaze sample.
            let base = first
                + if n == 1 {
                    span / 2
                } else {
                    i * (span - 1) / (n - 1)
                };
            (0..span)
                .flat_map(|d| [base.saturating_sub(d).max(first), (base + d).min(last)])
                .find(|&k| rows[k].gaze_x >= 0.0)
                .unwrap_or(base)
        })
        .collect();
    let scale = opts.scale.clamp(1, 8);
    let mut tiles: Vec<RgbImage> = Vec::with_capacity(n);
    for &k in &picks {
        let path: PathBuf = episode_dir.join(&rows[k].rgb_addr);
        let img = image::open(&path)
            .map_err(|source| DatasetError::Image {
                path: path.clone(),
                source,
            })?
            .to_rgb8();
        let mut img = image::imageops::resize(
            &img,
            img.width() * scale,
            img.height() * scale,
            image::imageops::FilterType::Nearest,
        );
        let (w, h) = (img.width() as f64, img.height() as f64);
        let s = scale as f64;
        let lo = k.saturating_sub(opts.history);
        let hist: Vec<(f64, f64)> = rows[lo..=k]
            .iter()
            .filter(|r| r.gaze_x >= 0.0 && r.gaze_y >= 0.0)
            .map(|r| (r.gaze_x * w, r.gaze_y * h))
            .collect();
        let m = hist.len();
        for (j, &(x, y)) in hist.iter().enumerate() {
            let age = (m - 1 - j) as f32 / (opts.history.max(1) as f32);
            if j + 1 < m {
                // Older samples: cyan rings, fading with age.
                draw_ring(
                    &mut img,
                    x,
                    y,
                    3.5 * s,
                    1.0 * s,
                    [0, 230, 255],
                    0.9 * (1.0 - 0.7 * age),
                );
            }
        }
        if rows[k].gaze_x >= 0.0 {
            let (x, y) = (rows[k].gaze_x * w, rows[k].gaze_y * h);
            draw_ring(&mut img, x, y, 7.0 * s, 1.5 * s, [255, 0, 255], 1.0);
            draw_disc(&mut img, x, y, 1.2 * s, [255, 0, 255], 1.0);
        }
        // A thin bar at the bottom: green when the truck is visible.
        let bar = if rows[k].target_visible {
            [40, 200, 60]
        } else {
            [90, 90, 90]
        };
        for y in (img.height() - 3 * scale)..img.height() {
            for x in 0..img.width() {
                img.put_pixel(x, y, Rgb(bar));
            }
        }
        tiles.push(img);
    }
    let gap = 4 * scale;
    let tw = tiles[0].width();
    let th = tiles[0].height();
    let mut strip = RgbImage::from_pixel(
        tw * n as u32 + gap * (n as u32 - 1),
        th,
        Rgb([255, 255, 255]),
    );
    for (i, t) in tiles.iter().enumerate() {
        image::imageops::replace(&mut strip, t, (i as u32 * (tw + gap)) as i64, 0);
    }
    strip.save(out_png).map_err(|source| DatasetError::Image {
        path: out_png.to_path_buf(),
        source,
    })?;
    Ok(picks)
}
