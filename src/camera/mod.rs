//! Camera frame sources and the latest-frame slot between the capture thread and the loop.
//!
//! A [`FrameSource`] (`mjpeg`, `replay`, `v4l2` with the feature) blocks until it has decoded
//! the next frame, already resized to the model's input, into a [`Frame`]. [`spawn_capture`] runs
//! a source on its own thread and publishes each frame into a [`LatestFrame`]: one slot, latest
//! wins, a frame nobody took is counted as superseded, nothing queues. Frames change hands by
//! swapping buffers, so neither side allocates per frame.

pub mod mjpeg;
pub mod preprocess;
pub mod replay;
pub mod resize;
pub mod yuyv;
#[cfg(feature = "v4l2")]
pub mod v4l2;

pub use preprocess::{PreprocessError, Preprocessor};

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// Seconds on the process's monotonic clock (zero at its first use in this process).
pub fn mono_now_s() -> f64 {
    static EPOCH: OnceLock<Instant> = OnceLock::new();
    EPOCH.get_or_init(Instant::now).elapsed().as_secs_f64()
}

/// One model-sized RGB frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Sender's frame number (`X-Frame-Seq`), else the source's own count.
    pub seq: u64,
    /// Capture time on the sender's clock (`X-Timestamp`, or replay timestamps), seconds; where
    /// the sender gives none, the receive time ([`mono_now_s`]).
    pub capture_time_s: f64,
    /// When the frame's bytes were complete, on [`mono_now_s`]'s clock.
    pub received_mono_s: f64,
    /// Width in pixels (the model's input width).
    pub width: u32,
    /// Height in pixels (the model's input height).
    pub height: u32,
    /// `height * width * 3` bytes, RGB, row-major, top row first.
    pub rgb: Vec<u8>,
}

impl Frame {
    /// A black `width x height` frame (the one allocation a frame buffer ever makes).
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            seq: 0,
            capture_time_s: 0.0,
            received_mono_s: 0.0,
            width,
            height,
            rgb: vec![0; width as usize * height as usize * 3],
        }
    }
}

/// Why a source produced no frame this time.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    /// Socket or file error.
    #[error("camera I/O error: {0}")]
    Io(#[from] std::io::Error),
    /// The connection dropped or could not be made; the source reconnects on the next call.
    #[error("camera stream disconnected: {0}")]
    Disconnected(String),
    /// The server's answer was not a usable MJPEG stream.
    #[error("camera HTTP error: {0}")]
    Http(String),
    /// The byte stream broke the multipart framing.
    #[error("camera stream framing error: {0}")]
    Framing(String),
    /// One frame could not be decoded; it is skipped.
    #[error("camera frame could not be decoded: {0}")]
    Decode(String),
    /// Nothing arrived within the read timeout (lets the capture thread check for stop).
    #[error("no camera data within the read timeout")]
    Timeout,
    /// The source has no more frames (end of a replay).
    #[error("camera source ended")]
    End,
    /// The source is misconfigured (bad URL, missing folder, unsupported format).
    #[error("camera configuration error: {0}")]
    Config(String),
    /// A video device error.
    #[error("camera device error: {0}")]
    Device(String),
}

impl From<PreprocessError> for CameraError {
    fn from(e: PreprocessError) -> Self {
        CameraError::Decode(e.to_string())
    }
}

/// A camera: blocks until it has the next frame.
pub trait FrameSource: Send {
    /// Short description for logs (`mjpeg http://...`, `replay <dir>`, `v4l2 /dev/video0`).
    fn name(&self) -> &str;
    /// Waits for the next frame and writes it, resized to `out.width x out.height`, into `out`
    /// (whose buffer it reuses). Transient errors ([`CameraError::Decode`],
    /// [`CameraError::Disconnected`], [`CameraError::Timeout`], ...) may be followed by
    /// further calls; [`CameraError::End`] and [`CameraError::Config`] end the source.
    fn next_frame(&mut self, out: &mut Frame) -> Result<(), CameraError>;
    /// JPEGs at least `ratio` times the model input on both sides decode at a reduced DCT scale
    /// (`camera.jpeg_dct_min_ratio`; 0 = never). Sources that decode no JPEG ignore it.
    fn set_jpeg_dct_min_ratio(&mut self, _ratio: f64) {}
}

/// Counters of a capture (a snapshot).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct CameraStats {
    /// Frames decoded and published.
    pub frames_received: u64,
    /// Published frames replaced by a newer one before the consumer took them.
    pub frames_superseded: u64,
    /// Frames that failed to decode (skipped).
    pub decode_errors: u64,
    /// Disconnects, framing and HTTP errors, device errors.
    pub stream_errors: u64,
    /// Whether the source has ended or its capture thread stopped.
    pub ended: bool,
}

#[derive(Default)]
struct Counters {
    received: AtomicU64,
    superseded: AtomicU64,
    decode_errors: AtomicU64,
    stream_errors: AtomicU64,
    ended: AtomicBool,
}

struct Slot {
    frame: Frame,
    fresh: bool,
}

struct Shared {
    slot: Mutex<Slot>,
    cond: Condvar,
    counters: Counters,
}

/// The one-frame slot between a capture thread and its consumer (cheap to clone: a handle).
#[derive(Clone)]
pub struct LatestFrame {
    shared: Arc<Shared>,
}

impl LatestFrame {
    /// An empty slot for `width x height` frames.
    pub fn new(width: u32, height: u32) -> Self {
        Self {
            shared: Arc::new(Shared {
                slot: Mutex::new(Slot {
                    frame: Frame::new(width, height),
                    fresh: false,
                }),
                cond: Condvar::new(),
                counters: Counters::default(),
            }),
        }
    }

    fn lock(&self) -> MutexGuard<'_, Slot> {
        // A panic while holding the lock cannot leave a Frame half-swapped; keep going.
        self.shared.slot.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Producer side: swaps the filled `frame` into the slot; `frame` gets the slot's old
    /// buffer back to fill next. A frame still waiting in the slot counts as superseded.
    pub fn publish(&self, frame: &mut Frame) {
        let mut slot = self.lock();
        if slot.fresh {
            self.shared
                .counters
                .superseded
                .fetch_add(1, Ordering::Relaxed);
        }
        std::mem::swap(&mut slot.frame, frame);
        slot.fresh = true;
        drop(slot);
        self.shared
            .counters
            .received
            .fetch_add(1, Ordering::Relaxed);
        self.shared.cond.notify_all();
    }

    /// Consumer side: if a frame arrived since the last take, swaps it into `out` (handing the
    /// slot `out`'s old buffer) and returns true. Never blocks on the camera, never allocates.
    pub fn take_newer(&self, out: &mut Frame) -> bool {
        let mut slot = self.lock();
        if !slot.fresh {
            return false;
        }
        std::mem::swap(&mut slot.frame, out);
        slot.fresh = false;
        true
    }

    /// Like [`LatestFrame::take_newer`], waiting up to `timeout` for a frame.
    pub fn wait_newer(&self, out: &mut Frame, timeout: Duration) -> bool {
        let deadline = Instant::now() + timeout;
        let mut slot = self.lock();
        while !slot.fresh {
            if self.shared.counters.ended.load(Ordering::Relaxed) {
                return false;
            }
            let now = Instant::now();
            if now >= deadline {
                return false;
            }
            slot = match self.shared.cond.wait_timeout(slot, deadline - now) {
                Ok((s, _)) => s,
                Err(e) => e.into_inner().0,
            };
        }
        std::mem::swap(&mut slot.frame, out);
        slot.fresh = false;
        true
    }

    /// Counts a frame that failed to decode.
    pub fn note_decode_error(&self) {
        self.shared
            .counters
            .decode_errors
            .fetch_add(1, Ordering::Relaxed);
    }

    /// Counts a stream error (disconnect, framing, HTTP, device).
    pub fn note_stream_error(&self) {
        self.shared
            .counters
            .stream_errors
            .fetch_add(1, Ordering::Relaxed);
    }

    /// Marks the source as ended (wakes a waiting consumer).
    pub fn mark_ended(&self) {
        self.shared.counters.ended.store(true, Ordering::Relaxed);
        let _guard = self.lock();
        self.shared.cond.notify_all();
    }

    /// The counters now.
    pub fn stats(&self) -> CameraStats {
        let c = &self.shared.counters;
        CameraStats {
            frames_received: c.received.load(Ordering::Relaxed),
            frames_superseded: c.superseded.load(Ordering::Relaxed),
            decode_errors: c.decode_errors.load(Ordering::Relaxed),
            stream_errors: c.stream_errors.load(Ordering::Relaxed),
            ended: c.ended.load(Ordering::Relaxed),
        }
    }
}

/// A running capture thread.
pub struct CaptureHandle {
    latest: LatestFrame,
    stop: Arc<AtomicBool>,
    join: Option<JoinHandle<()>>,
    name: String,
}

impl CaptureHandle {
    /// The slot the thread publishes into.
    pub fn latest(&self) -> &LatestFrame {
        &self.latest
    }
    /// The source's name.
    pub fn name(&self) -> &str {
        &self.name
    }
    /// Asks the thread to stop and waits for it (at most about one source read timeout).
    pub fn stop(mut self) {
        self.stop_inner();
    }
    fn stop_inner(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(j) = self.join.take() {
            let _ = j.join();
        }
        self.latest.mark_ended();
    }
}

impl Drop for CaptureHandle {
    fn drop(&mut self) {
        self.stop_inner();
    }
}

/// Starts a thread that reads `source` into `width x height` frames and publishes each into
/// the returned handle's [`LatestFrame`]. Errors are counted and logged, never fatal, except
/// [`CameraError::End`] / [`CameraError::Config`], which end the thread.
pub fn spawn_capture(
    mut source: Box<dyn FrameSource>,
    width: u32,
    height: u32,
) -> std::io::Result<CaptureHandle> {
    let latest = LatestFrame::new(width, height);
    let stop = Arc::new(AtomicBool::new(false));
    let name = source.name().to_string();
    let (l, s) = (latest.clone(), stop.clone());
    let join = std::thread::Builder::new()
        .name("camera".into())
        .spawn(move || {
            let mut frame = Frame::new(width, height);
            let mut last_error_log = Instant::now() - Duration::from_secs(60);
            while !s.load(Ordering::Relaxed) {
                match source.next_frame(&mut frame) {
                    Ok(()) => l.publish(&mut frame),
                    Err(CameraError::Timeout) => {}
                    Err(e @ (CameraError::End | CameraError::Config(_))) => {
                        log::warn!("camera {}: {e}; capture stops", source.name());
                        break;
                    }
                    Err(e) => {
                        if matches!(e, CameraError::Decode(_)) {
                            l.note_decode_error();
                        } else {
                            l.note_stream_error();
                        }
                        // Rate-limited: a dead camera must not flood the log.
                        if last_error_log.elapsed() >= Duration::from_secs(1) {
                            log::warn!("camera {}: {e}", source.name());
                            last_error_log = Instant::now();
                        }
                    }
                }
            }
            l.mark_ended();
        })?;
    Ok(CaptureHandle {
        latest,
        stop,
        join: Some(join),
        name,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latest_wins_and_counts_superseded() {
        let slot = LatestFrame::new(2, 1);
        let mut out = Frame::new(2, 1);
        assert!(!slot.take_newer(&mut out));
        let mut f = Frame::new(2, 1);
        for seq in 1..=3 {
            f.seq = seq;
            f.rgb.fill(seq as u8);
            slot.publish(&mut f);
        }
        assert!(slot.take_newer(&mut out));
        assert_eq!(out.seq, 3);
        assert_eq!(out.rgb, vec![3; 6]);
        assert!(!slot.take_newer(&mut out));
        let s = slot.stats();
        assert_eq!((s.frames_received, s.frames_superseded), (3, 2));
    }

    #[test]
    fn buffers_are_swapped_not_copied() {
        let slot = LatestFrame::new(4, 4);
        let mut f = Frame::new(4, 4);
        let mut out = Frame::new(4, 4);
        let mut ptrs = std::collections::HashSet::new();
        for _ in 0..10 {
            slot.publish(&mut f);
            assert!(slot.take_newer(&mut out));
            ptrs.insert(f.rgb.as_ptr() as usize);
            ptrs.insert(out.rgb.as_ptr() as usize);
        }
        // Only the three buffers that exist (producer's, slot's, consumer's) ever circulate.
        assert!(ptrs.len() <= 3, "{}", ptrs.len());
    }

    #[test]
    fn wait_newer_times_out_and_wakes() {
        let slot = LatestFrame::new(1, 1);
        let mut out = Frame::new(1, 1);
        let t0 = Instant::now();
        assert!(!slot.wait_newer(&mut out, Duration::from_millis(30)));
        assert!(t0.elapsed() >= Duration::from_millis(30));
        let s2 = slot.clone();
        let h = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            let mut f = Frame::new(1, 1);
            f.seq = 9;
            s2.publish(&mut f);
        });
        assert!(slot.wait_newer(&mut out, Duration::from_secs(5)));
        assert_eq!(out.seq, 9);
        h.join().unwrap();
    }

    struct Counting {
        n: u64,
        limit: u64,
    }
    impl FrameSource for Counting {
        fn name(&self) -> &str {
            "counting"
        }
        fn next_frame(&mut self, out: &mut Frame) -> Result<(), CameraError> {
            self.n += 1;
            if self.n > self.limit {
                return Err(CameraError::End);
            }
            if self.n % 3 == 0 {
                return Err(CameraError::Decode("every third frame is bad".into()));
            }
            out.seq = self.n;
            Ok(())
        }
    }

    #[test]
    fn capture_thread_publishes_counts_errors_and_ends() {
        let h = spawn_capture(Box::new(Counting { n: 0, limit: 9 }), 2, 2).unwrap();
        let mut out = Frame::new(2, 2);
        let t0 = Instant::now();
        while !h.latest().stats().ended && t0.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(5));
        }
        let s = h.latest().stats();
        assert!(s.ended);
        assert_eq!(s.frames_received, 6);
        assert_eq!(s.decode_errors, 3);
        assert!(h.latest().take_newer(&mut out));
        assert_eq!(out.seq, 8);
        h.stop();
    }
}
