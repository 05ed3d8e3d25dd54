//! Linux V4L2 cameras (feature `v4l2`): memory-mapped capture in MJPEG or YUYV.
//!
//! Frames are stamped with the driver's buffer timestamp (the kernel's monotonic clock on
//! current drivers) as `capture_time_s`, and the driver's sequence number as `seq`.

use std::time::Duration;

use v4l::buffer::Type;
use v4l::io::mmap::Stream;
use v4l::io::traits::CaptureStream;
use v4l::video::Capture;
use v4l::{Device, FourCC};

use super::{mono_now_s, CameraError, Frame, FrameSource, Preprocessor};

/// Pixel format to ask the camera for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum V4l2Format {
    /// Motion-JPEG (most USB cameras at higher resolutions).
    Mjpeg,
    /// Packed YUV 4:2:2 (`YUYV`).
    Yuyv,
}

impl V4l2Format {
    fn fourcc(self) -> FourCC {
        match self {
            V4l2Format::Mjpeg => FourCC::new(b"MJPG"),
            V4l2Format::Yuyv => FourCC::new(b"YUYV"),
        }
    }
}

/// A V4L2 capture device.
pub struct V4l2Source {
    name: String,
    // Field order matters: the stream (and its mmap'd buffers) is dropped before the device.
    stream: Stream<'static>,
    _device: Device,
    format: V4l2Format,
    width: u32,
    height: u32,
    rgb: Vec<u8>,
    pre: Preprocessor,
}

impl V4l2Source {
    /// Opens `device` (e.g. `/dev/video0`) at `width x height` and `fps` in `format` (the first
    /// one tried; the other is accepted if the driver insists), frames resized to `dst_w x dst_h`.
    pub fn open(
        device: &str,
        width: u32,
        height: u32,
        fps: u32,
        format: V4l2Format,
        dst_w: u32,
        dst_h: u32,
    ) -> Result<Self, CameraError> {
        let dev = Device::with_path(device)
            .map_err(|e| CameraError::Config(format!("open {device}: {e}")))?;
        let mut fmt = dev
            .format()
            .map_err(|e| CameraError::Device(format!("{device}: get format: {e}")))?;
        fmt.width = width;
        fmt.height = height;
        fmt.fourcc = format.fourcc();
        let got = dev
            .set_format(&fmt)
            .map_err(|e| CameraError::Device(format!("{device}: set format: {e}")))?;
        let actual = if got.fourcc == V4l2Format::Mjpeg.fourcc() {
            V4l2Format::Mjpeg
        } else if got.fourcc == V4l2Format::Yuyv.fourcc() {
            V4l2Format::Yuyv
        } else {
            return Err(CameraError::Config(format!(
                "{device} offers {} at {}x{}, neither MJPG nor YUYV",
                got.fourcc, got.width, got.height
            )));
        };
        if actual != format || got.width != width || got.height != height {
            log::warn!(
                "{device}: asked for {format:?} {width}x{height}, driver gave {actual:?} {}x{}",
                got.width,
                got.height
            );
        }
        if fps > 0 {
            if let Err(e) = dev.set_params(&v4l::video::capture::Parameters::with_fps(fps)) {
                log::warn!("{device}: cannot set {fps} fps: {e}");
            }
        }
        let mut stream = Stream::with_buffers(&dev, Type::VideoCapture, 4)
            .map_err(|e| CameraError::Device(format!("{device}: mmap buffers: {e}")))?;
        stream.set_timeout(Duration::from_millis(250));
        Ok(Self {
            name: format!("v4l2 {device}"),
            stream,
            _device: dev,
            format: actual,
            width: got.width,
            height: got.height,
            rgb: vec![0; got.width as usize * got.height as usize * 3],
            pre: Preprocessor::new(got.width, got.height, dst_w, dst_h),
        })
    }

    /// The format the driver delivers.
    pub fn format(&self) -> V4l2Format {
        self.format
    }
}

/// Converts packed YUYV (BT.601, limited range) to RGB8. `yuyv` is `width * height * 2` bytes
/// (rows may be longer: `stride` bytes each), `rgb` is `width * height * 3`.
pub fn yuyv_to_rgb(
    yuyv: &[u8],
    width: u32,
    height: u32,
    stride: usize,
    rgb: &mut [u8],
) -> Result<(), CameraError> {
    let (w, h) = (width as usize, height as usize);
    if w % 2 != 0
        || stride < w * 2
        || yuyv.len() < stride * h.saturating_sub(1) + w * 2
        || rgb.len() != w * h * 3
    {
        return Err(CameraError::Decode(format!(
            "YUYV buffer of {} bytes does not hold {w}x{h}",
            yuyv.len()
        )));
    }
    #[inline]
    fn px(y: i32, u: i32, v: i32, out: &mut [u8]) {
        let c = (y - 16).max(0) * 298;
        let d = u - 128;
        let e = v - 128;
        out[0] = ((c + 409 * e + 128) >> 8).clamp(0, 255) as u8;
        out[1] = ((c - 100 * d - 208 * e + 128) >> 8).clamp(0, 255) as u8;
        out[2] = ((c + 516 * d + 128) >> 8).clamp(0, 255) as u8;
    }
    for row in 0..h {
        let src = &yuyv[row * stride..row * stride + w * 2];
        let dst = &mut rgb[row * w * 3..(row + 1) * w * 3];
        for (q, o) in src.chunks_exact(4).zip(dst.chunks_exact_mut(6)) {
            let (y0, u, y1, v) = (q[0] as i32, q[1] as i32, q[2] as i32, q[3] as i32);
            px(y0, u, v, &mut o[0..3]);
            px(y1, u, v, &mut o[3..6]);
        }
    }
    Ok(())
}

impl FrameSource for V4l2Source {
    fn set_jpeg_dct_min_ratio(&mut self, ratio: f64) {
        self.pre.set_dct_min_ratio(ratio);
    }

    fn name(&self) -> &str {
        &self.name
    }

    fn next_frame(&mut self, out: &mut Frame) -> Result<(), CameraError> {
        let (buf, meta) = match CaptureStream::next(&mut self.stream) {
            Ok(x) => x,
            Err(e) if e.kind() == std::io::ErrorKind::TimedOut => return Err(CameraError::Timeout),
            Err(e) => return Err(CameraError::Device(format!("dequeue: {e}"))),
        };
        let used = (meta.bytesused as usize).min(buf.len());
        let data = &buf[..used];
        match self.format {
            V4l2Format::Mjpeg => self.pre.process(data, &mut out.rgb)?,
            V4l2Format::Yuyv => {
                yuyv_to_rgb(
                    data,
                    self.width,
                    self.height,
                    self.width as usize * 2,
                    &mut self.rgb,
                )?;
                self.pre
                    .process_rgb(&self.rgb, self.width, self.height, &mut out.rgb)?;
            }
        }
        out.seq = meta.sequence as u64;
        out.capture_time_s = meta.timestamp.sec as f64 + meta.timestamp.usec as f64 * 1e-6;
        out.received_mono_s = mono_now_s();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn yuyv_converts_known_colours() {
        // White, black, and mid grey pairs; then a saturated red-ish chroma.
        let yuyv = [
            235u8, 128, 235, 128, 16, 128, 16, 128, 126, 128, 126, 128, 81, 90, 81, 240,
        ];
        let mut rgb = [0u8; 8 * 3];
        yuyv_to_rgb(&yuyv, 8, 1, 16, &mut rgb).unwrap();
        assert_eq!(&rgb[0..6], &[255, 255, 255, 255, 255, 255]);
        assert_eq!(&rgb[6..12], &[0, 0, 0, 0, 0, 0]);
        assert!(rgb[12..18].iter().all(|&v| (v as i32 - 128).abs() <= 2));
        assert!(
            rgb[18] > 200 && rgb[19] < 40 && rgb[20] < 40,
            "{:?}",
            &rgb[18..21]
        );
        assert!(yuyv_to_rgb(&yuyv[..10], 8, 1, 16, &mut rgb).is_err());
    }
}
