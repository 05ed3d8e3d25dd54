//! Attention telemetry, the ground side: the pilot's predicted gaze and raw action
//! ([`crate::link::ATTENTION_NAMES`], NAMED_VALUE_FLOAT at `link.attention_rate_hz`) read back
//! from a flight log (.tlog) or a live MAVLink stream, and drawn: a crosshair on camera frames,
//! a trace of gaze and action over time.
//!
//! The reading is pure and allocation-light; `gril-pilot gaze-view` (the binary) does the I/O.

use std::path::Path;

use image::RgbImage;
use mavlink::dialects::ardupilotmega::{MavMessage, NAMED_VALUE_FLOAT_DATA};
use mavlink::{MAVLinkV2MessageRaw, MavlinkVersion, Message, MessageData};

use crate::link::ATTENTION_NAMES;

/// Errors of the attention reader.
#[derive(Debug, thiserror::Error)]
pub enum AttentionError {
    /// The flight log could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The file is not a .tlog (8-byte timestamp + MAVLink 2 frame records).
    #[error("{path}: not a MAVLink 2 .tlog at byte {offset}: {reason}")]
    Format {
        /// The file.
        path: String,
        /// Where the records stopped making sense.
        offset: usize,
        /// What was found.
        reason: String,
    },
}

/// One frame's attention telemetry as the ground sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttentionPoint {
    /// The sender (sysid, compid).
    pub source: (u8, u8),
    /// NAMED_VALUE_FLOAT `time_boot_ms` (the FC time of the pilot's frame), ms.
    pub time_boot_ms: u32,
    /// Wall time of the record (tlog timestamp, or receive time live), µs since the Unix epoch.
    pub unix_us: u64,
    /// GAZE_X, GAZE_Y (normalised, x right, y down), when both came.
    pub gaze: Option<[f32; 2]>,
    /// ACT_ROLL, ACT_PITCH, ACT_YAW, ACT_THR, each when it came.
    pub action: [Option<f32>; 4],
}

/// Groups NAMED_VALUE_FLOATs into [`AttentionPoint`]s: the values one sender stamps with one
/// `time_boot_ms` belong to one frame. Names other than [`ATTENTION_NAMES`] are ignored.
#[derive(Debug, Default)]
pub struct Assembler {
    current: Option<Partial>,
}

#[derive(Debug, Clone, Copy)]
struct Partial {
    point: AttentionPoint,
    gaze: [Option<f32>; 2],
}

impl Partial {
    fn finish(self) -> AttentionPoint {
        let mut p = self.point;
        p.gaze = match self.gaze {
            [Some(x), Some(y)] => Some([x, y]),
            _ => None,
        };
        p
    }
}

/// The attention name of a NAMED_VALUE_FLOAT (index into [`ATTENTION_NAMES`]).
pub fn attention_index(nvf: &NAMED_VALUE_FLOAT_DATA) -> Option<usize> {
    let raw = nvf.name.to_str().ok()?;
    let name = raw.trim_end_matches('\0');
    ATTENTION_NAMES.iter().position(|n| *n == name)
}

impl Assembler {
    /// Adds one NAMED_VALUE_FLOAT from `source` seen at `unix_us`; returns the previous frame's
    /// point when this value starts a new one.
    pub fn push(&mut self, source: (u8, u8), unix_us: u64, nvf: &NAMED_VALUE_FLOAT_DATA) -> Option<AttentionPoint> {
        let idx = attention_index(nvf)?;
        let same = self
            .current
            .as_ref()
            .is_some_and(|c| c.point.source == source && c.point.time_boot_ms == nvf.time_boot_ms);
        let done = if same { None } else { self.current.take().map(Partial::finish) };
        let c = self.current.get_or_insert(Partial {
            point: AttentionPoint { source, time_boot_ms: nvf.time_boot_ms, unix_us, gaze: None, action: [None; 4] },
            gaze: [None; 2],
        });
        match idx {
            0 | 1 => c.gaze[idx] = Some(nvf.value),
            i => c.point.action[i - 2] = Some(nvf.value),
        }
        done
    }

    /// The last frame's point, if any values are pending.
    pub fn finish(&mut self) -> Option<AttentionPoint> {
        self.current.take().map(Partial::finish)
    }
}

/// Reads every attention point of a .tlog (the pilot's own flight log, or a ground station's:
/// 8-byte big-endian µs timestamp + MAVLink 2 frame, repeated). Frames with a bad CRC are
/// skipped; a record that is not a MAVLink 2 frame ends the file with an error (a truncated
/// last record is tolerated: a crash can cut one).
pub fn read_tlog(path: &Path) -> Result<Vec<AttentionPoint>, AttentionError> {
    let name = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| AttentionError::Io { path: name.clone(), source })?;
    let mut asm = Assembler::default();
    let mut out = Vec::new();
    for record in crate::flightlog::tlog_records(&bytes) {
        let (unix_us, frame) = record.map_err(|offset| AttentionError::Format {
            path: name.clone(),
            offset,
            reason: format!("byte 0x{:02x}, not 0xFD", bytes[offset]),
        })?;
        let mut buf = [0u8; mavlink::consts::MAX_FRAME_SIZE];
        buf[..frame.len()].copy_from_slice(frame);
        let raw = MAVLinkV2MessageRaw::from_bytes_unparsed(buf);
        if raw.message_id() != NAMED_VALUE_FLOAT_DATA::ID || !raw.has_valid_crc::<MavMessage>() {
            continue;
        }
        if let Ok(MavMessage::NAMED_VALUE_FLOAT(nvf)) = MavMessage::parse(MavlinkVersion::V2, raw.message_id(), raw.payload()) {
            let source = (raw.system_id() as u8, raw.component_id());
            if let Some(p) = asm.push(source, unix_us, &nvf) {
                out.push(p);
            }
        }
    }
    out.extend(asm.finish());
    Ok(out)
}

/// One CSV line per point: `unix_s,time_boot_ms,sysid,compid,gaze_x,gaze_y,act_roll,act_pitch,act_yaw,act_thr`
/// (empty where a value did not come).
pub const CSV_HEADER: &str = "unix_s,time_boot_ms,sysid,compid,gaze_x,gaze_y,act_roll,act_pitch,act_yaw,act_thr";

/// A point as a [`CSV_HEADER`] row.
pub fn csv_row(p: &AttentionPoint) -> String {
    let f = |v: Option<f32>| v.map_or(String::new(), |v| format!("{v}"));
    let g = p.gaze.map_or([None, None], |g| [Some(g[0]), Some(g[1])]);
    format!(
        "{:.6},{},{},{},{},{},{},{},{},{}",
        p.unix_us as f64 * 1e-6,
        p.time_boot_ms,
        p.source.0,
        p.source.1,
        f(g[0]),
        f(g[1]),
        f(p.action[0]),
        f(p.action[1]),
        f(p.action[2]),
        f(p.action[3])
    )
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: [u8; 3]) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, image::Rgb(c));
    }
}

/// Draws a gaze crosshair (a `+` with a gap at its centre, outlined in black so that it shows on
/// any background) at normalised `gaze` (x right, y down, 0..1) on `img`.
pub fn draw_crosshair(img: &mut RgbImage, gaze: [f32; 2], color: [u8; 3]) {
    let (w, h) = (img.width() as f32, img.height() as f32);
    let (cx, cy) = ((gaze[0].clamp(0.0, 1.0) * w) as i64, (gaze[1].clamp(0.0, 1.0) * h) as i64);
    let arm = (img.width().min(img.height()) / 12).max(4) as i64;
    let gap = (arm / 3).max(1);
    for (col, width) in [([0u8, 0, 0], 2i64), (color, 1)] {
        for d in gap..=arm {
            for o in -width / 2..=width / 2 {
                for (dx, dy) in [(d, o), (-d, o), (o, d), (o, -d)] {
                    put(img, cx + dx, cy + dy, if width == 2 && o == 0 && d > gap && d < arm { color } else { col });
                }
            }
        }
    }
}

/// Colours of the trace's series: gaze x, gaze y, then roll, pitch, yaw, throttle.
pub const TRACE_COLORS: [[u8; 3]; 6] = [[255, 0, 255], [0, 200, 255], [230, 60, 60], [60, 200, 60], [240, 200, 0], [120, 120, 255]];

/// A trace image of `points` over their wall time: the top panel gaze x and y (0..1), the
/// bottom panel the four raw action values (-1..1), grey grid lines at the quarters.
pub fn trace_image(points: &[AttentionPoint], width: u32, height: u32) -> RgbImage {
    let mut img = RgbImage::from_pixel(width, height, image::Rgb([255, 255, 255]));
    let panel_h = height / 2;
    for p in 0..2u32 {
        for q in 0..=4u32 {
            let y = p * panel_h + q * (panel_h - 1) / 4;
            for x in 0..width {
                img.put_pixel(x, y, image::Rgb(if q == 0 || q == 4 { [120, 120, 120] } else { [220, 220, 220] }));
            }
        }
    }
    let (Some(t0), Some(t1)) = (points.first().map(|p| p.unix_us), points.last().map(|p| p.unix_us)) else {
        return img;
    };
    let span = (t1.saturating_sub(t0)).max(1) as f64;
    let xs = |p: &AttentionPoint| ((p.unix_us - t0) as f64 / span * f64::from(width - 1)) as i64;
    let y_in = |panel: u32, frac: f64| (f64::from(panel * panel_h) + (1.0 - frac.clamp(0.0, 1.0)) * f64::from(panel_h - 1)) as i64;
    let series = |p: &AttentionPoint, s: usize| -> Option<(u32, f64)> {
        match s {
            0 | 1 => p.gaze.map(|g| (0, f64::from(g[s]))),
            _ => p.action[s - 2].map(|a| (1, (f64::from(a) + 1.0) / 2.0)),
        }
    };
    for (s, color) in TRACE_COLORS.iter().enumerate() {
        let mut last: Option<(i64, i64)> = None;
        for p in points {
            let Some((panel, frac)) = series(p, s) else {
                last = None;
                continue;
            };
            let (x, y) = (xs(p), y_in(panel, frac));
            if let Some((x0, y0)) = last {
                let n = (x - x0).abs().max((y - y0).abs()).max(1);
                for k in 0..=n {
                    put(&mut img, x0 + (x - x0) * k / n, y0 + (y - y0) * k / n, *color);
                }
            } else {
                put(&mut img, x, y, *color);
            }
            last = Some((x, y));
        }
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::{attention_messages, AttentionSample};

    fn nvfs(sample: &AttentionSample) -> Vec<NAMED_VALUE_FLOAT_DATA> {
        attention_messages(sample)
            .map(|m| match m {
                MavMessage::NAMED_VALUE_FLOAT(n) => n,
                other => panic!("{other:?}"),
            })
            .collect()
    }

    #[test]
    fn the_assembler_groups_one_frames_values_and_reads_back_what_was_sent() {
        let a = AttentionSample { time_boot_ms: 1000, gaze: Some([0.25, 0.75]), action: [0.1, -0.2, 0.3, -0.4] };
        let b = AttentionSample { time_boot_ms: 1200, gaze: None, action: [0.5, 0.6, 0.7, 0.8] };
        let mut asm = Assembler::default();
        let mut got = Vec::new();
        for (s, t) in [(&a, 10u64), (&b, 20)] {
            for n in nvfs(s) {
                got.extend(asm.push((1, 191), t, &n));
            }
        }
        got.extend(asm.finish());
        assert_eq!(got.len(), 2);
        assert_eq!(got[0].gaze, Some([0.25, 0.75]));
        assert_eq!(got[0].action, [Some(0.1), Some(-0.2), Some(0.3), Some(-0.4)]);
        assert_eq!((got[0].time_boot_ms, got[0].unix_us, got[0].source), (1000, 10, (1, 191)));
        assert_eq!(got[1].gaze, None, "a model without a gaze head sends no gaze");
        assert_eq!(got[1].action[3], Some(0.8));
        // Another name is not attention telemetry.
        let mut other = nvfs(&a)[0].clone();
        other.name = mavlink::types::CharArray::new(*b"BATT_V\0\0\0\0");
        assert!(asm.push((1, 191), 30, &other).is_none() && asm.finish().is_none());
        let row = csv_row(&got[1]);
        assert_eq!(row.split(',').count(), CSV_HEADER.split(',').count());
        assert!(row.contains(",,,0.5,"), "{row}");
    }

    #[test]
    fn a_tlog_is_read_back_and_a_bad_one_is_refused() {
        use crate::flightlog::FlightLog;
        let dir = std::env::temp_dir().join(format!("gril-att-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let mut log = FlightLog::create(&dir, "att").unwrap();
        let s = AttentionSample { time_boot_ms: 42, gaze: Some([0.5, 0.125]), action: [0.0, 0.25, -0.5, 1.0] };
        let hdr = mavlink::MavHeader { system_id: 1, component_id: 191, sequence: 0 };
        for m in attention_messages(&s) {
            log.log_packet(&hdr, &m).unwrap();
        }
        log.flush().unwrap();
        let path = log.tlog_path().to_path_buf();
        drop(log);
        let pts = read_tlog(&path).unwrap();
        assert_eq!(pts.len(), 1);
        assert_eq!(pts[0].gaze, Some([0.5, 0.125]));
        assert_eq!(pts[0].action, [Some(0.0), Some(0.25), Some(-0.5), Some(1.0)]);
        let img = trace_image(&pts, 64, 32);
        assert_eq!(img.dimensions(), (64, 32));
        std::fs::write(&path, b"this is not a tlog at all, no").unwrap();
        assert!(matches!(read_tlog(&path), Err(AttentionError::Format { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_crosshair_is_drawn_where_the_gaze_is() {
        let mut img = RgbImage::new(96, 96);
        draw_crosshair(&mut img, [0.25, 0.5], [255, 0, 255]);
        let lit = |x: u32, y: u32| img.get_pixel(x, y).0 == [255, 0, 255];
        assert!(lit(24 + 6, 48) && lit(24, 48 - 6), "arms around (24, 48)");
        assert!(!lit(24, 48), "the centre is left clear to show what is looked at");
        assert!(!lit(80, 10));
        draw_crosshair(&mut img, [2.0, -1.0], [0, 255, 0]); // clamped into the image, no panic
    }
}
