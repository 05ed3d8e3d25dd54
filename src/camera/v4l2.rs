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
    /// Bytes per YUYV row (the driver's `bytesperline`).
    stride: usize,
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
            stride: got.stride as usize,
            pre: Preprocessor::new(got.width, got.height, dst_w, dst_h),
        })
    }

    /// The format the driver delivers.
    pub fn format(&self) -> V4l2Format {
        self.format
    }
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
            // Converted and box-reduced in one pass (camera::yuyv), then resized.
            V4l2Format::Yuyv => self.pre.process_yuyv(
                data,
                self.width,
                self.height,
                self.stride,
                &mut out.rgb,
            )?,
        }
        out.seq = meta.sequence as u64;
        out.capture_time_s = meta.timestamp.sec as f64 + meta.timestamp.usec as f64 * 1e-6;
        out.received_mono_s = mono_now_s();
        Ok(())
    }
}
