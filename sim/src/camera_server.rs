//! MJPEG-over-HTTP camera server, the mjpg-streamer / IP-camera convention.
//!
//! `GET /stream` answers `multipart/x-mixed-replace` with one JPEG part per published frame;
//! every part carries `X-Timestamp: <sec>.<usec>` (capture time on the simulator's clock) and
//! `X-Frame-Seq`. `GET /snapshot.jpg` answers the newest frame; `GET /` a small page that shows
//! the stream in a browser.
//!
//! The simulation publishes frames with [`CameraServer::publish`]; each client thread sends the
//! newest frame it has not sent yet (latest wins: a slow client skips frames, it never queues).

use std::io::{self, BufRead, BufReader, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread;
use std::time::Duration;

/// Multipart boundary used on `/stream`.
pub const BOUNDARY: &str = "grilframe";

/// One encoded camera frame.
#[derive(Debug, Clone)]
pub struct EncodedFrame {
    /// Frame sequence number, starting at 0 for the first frame of a server.
    pub seq: u64,
    /// Capture time on the simulator clock, seconds.
    pub t_s: f64,
    /// JPEG bytes.
    pub jpeg: Vec<u8>,
}

#[derive(Default)]
struct Slot {
    latest: Option<Arc<EncodedFrame>>,
    closed: bool,
}

struct Shared {
    slot: Mutex<Slot>,
    cond: Condvar,
    clients: AtomicUsize,
    stop: AtomicBool,
    /// Fault: every stream part is sent twice.
    repeat_parts: AtomicBool,
}

/// Encodes RGB frames to JPEG: [`crate::jpeg::FrameEncoder`], byte for byte what `image`'s
/// encoder writes, with its headers and tables kept between frames of one size.
pub struct JpegEncoder {
    quality: u8,
    inner: crate::jpeg::FrameEncoder,
}

impl JpegEncoder {
    /// `quality` in 1..=100 (clamped).
    pub fn new(quality: u8) -> Self {
        Self { quality: quality.clamp(1, 100), inner: crate::jpeg::FrameEncoder::new() }
    }

    /// Encodes a `width x height` RGB8 frame (row-major, top row first) into `out`.
    pub fn encode(&mut self, rgb: &[u8], width: u32, height: u32, out: &mut Vec<u8>) -> Result<(), crate::jpeg::JpegError> {
        self.inner.encode(rgb, width, height, self.quality, out)
    }
}

/// A running MJPEG server. Dropping it stops the accept loop and closes client streams.
pub struct CameraServer {
    shared: Arc<Shared>,
    addr: SocketAddr,
}

impl CameraServer {
    /// Binds `addr` (e.g. `127.0.0.1:5600`; port 0 picks a free one) and starts serving.
    pub fn bind(addr: &str) -> io::Result<CameraServer> {
        let listener = TcpListener::bind(addr)?;
        let local = listener.local_addr()?;
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot::default()),
            cond: Condvar::new(),
            clients: AtomicUsize::new(0),
            stop: AtomicBool::new(false),
            repeat_parts: AtomicBool::new(false),
        });
        let sh = shared.clone();
        thread::Builder::new().name("mjpeg-accept".into()).spawn(move || {
            for conn in listener.incoming() {
                if sh.stop.load(Ordering::Relaxed) {
                    break;
                }
                match conn {
                    Ok(stream) => {
                        let sh2 = sh.clone();
                        let _ = thread::Builder::new().name("mjpeg-client".into()).spawn(move || {
                            if let Err(e) = serve_client(stream, &sh2) {
                                log::debug!("camera client ended: {e}");
                            }
                        });
                    }
                    Err(e) => log::warn!("camera accept failed: {e}"),
                }
            }
        })?;
        log::info!("camera server on http://{local}/stream");
        Ok(CameraServer { shared, addr: local })
    }

    /// Fault: send every stream part twice (same sequence number and stamp), as a camera or
    /// proxy that resends.
    pub fn set_repeat_parts(&self, on: bool) {
        self.shared.repeat_parts.store(on, Ordering::Relaxed);
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Number of clients currently connected to `/stream`.
    pub fn stream_clients(&self) -> usize {
        self.shared.clients.load(Ordering::Relaxed)
    }

    /// Publishes a frame; every streaming client sends it next (replacing any unsent one).
    pub fn publish(&self, frame: EncodedFrame) {
        let mut slot = lock(&self.shared.slot);
        slot.latest = Some(Arc::new(frame));
        drop(slot);
        self.shared.cond.notify_all();
    }
}

impl Drop for CameraServer {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        lock(&self.shared.slot).closed = true;
        self.shared.cond.notify_all();
        // Wake the accept loop so it sees `stop`.
        let _ = TcpStream::connect_timeout(&self.addr, Duration::from_millis(200));
    }
}

fn lock(m: &Mutex<Slot>) -> std::sync::MutexGuard<'_, Slot> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// Formats a capture time as `<sec>.<usec>` (the X-Timestamp convention).
pub fn format_timestamp(t_s: f64) -> String {
    let us = (t_s.max(0.0) * 1e6).round() as u64;
    format!("{}.{:06}", us / 1_000_000, us % 1_000_000)
}

fn serve_client(stream: TcpStream, sh: &Shared) -> io::Result<()> {
    stream.set_read_timeout(Some(Duration::from_secs(5)))?;
    stream.set_nodelay(true)?;
    let mut reader = BufReader::new(stream.try_clone()?);
    let mut request_line = String::new();
    reader.read_line(&mut request_line)?;
    // Drain the request headers (bounded).
    for _ in 0..100 {
        let mut line = String::new();
        if reader.read_line(&mut line)? == 0 || line == "\r\n" || line == "\n" {
            break;
        }
    }
    let mut parts = request_line.split_whitespace();
    let method = parts.next().unwrap_or("");
    let path = parts.next().unwrap_or("");
    let mut out = stream;
    if method != "GET" {
        return write_simple(&mut out, "405 Method Not Allowed", "text/plain", b"GET only\n");
    }
    match path.split('?').next().unwrap_or("") {
        "/stream" => stream_frames(&mut out, sh),
        "/snapshot.jpg" => {
            let frame = wait_frame(sh, None, Duration::from_secs(5));
            match frame {
                Some(f) => {
                    let head = format!(
                        "HTTP/1.1 200 OK\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\nX-Timestamp: {}\r\nX-Frame-Seq: {}\r\nCache-Control: no-cache\r\nConnection: close\r\n\r\n",
                        f.jpeg.len(),
                        format_timestamp(f.t_s),
                        f.seq
                    );
                    out.write_all(head.as_bytes())?;
                    out.write_all(&f.jpeg)
                }
                None => write_simple(&mut out, "503 Service Unavailable", "text/plain", b"no frame yet\n"),
            }
        }
        "/" | "/index.html" => write_simple(
            &mut out,
            "200 OK",
            "text/html",
            b"<!doctype html><title>gril-sim camera</title><body style=\"background:#222;color:#ddd\">\
<h3>gril-sim forward camera</h3><img src=\"/stream\" style=\"width:448px;image-rendering:pixelated\"></body>\n",
        ),
        _ => write_simple(&mut out, "404 Not Found", "text/plain", b"try /stream or /snapshot.jpg\n"),
    }
}

fn write_simple(out: &mut TcpStream, status: &str, ctype: &str, body: &[u8]) -> io::Result<()> {
    let head = format!(
        "HTTP/1.1 {status}\r\nContent-Type: {ctype}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    out.write_all(head.as_bytes())?;
    out.write_all(body)
}

/// Waits for a frame newer than `after` (any frame when `None`).
fn wait_frame(sh: &Shared, after: Option<u64>, timeout: Duration) -> Option<Arc<EncodedFrame>> {
    let mut slot = lock(&sh.slot);
    let deadline = std::time::Instant::now() + timeout;
    loop {
        if slot.closed {
            return None;
        }
        if let Some(f) = &slot.latest {
            if after.is_none_or(|a| f.seq > a) {
                return Some(f.clone());
            }
        }
        let now = std::time::Instant::now();
        if now >= deadline {
            return None;
        }
        slot = sh.cond.wait_timeout(slot, deadline - now).unwrap_or_else(|p| p.into_inner()).0;
    }
}

struct ClientCount<'a>(&'a AtomicUsize);
impl Drop for ClientCount<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, Ordering::Relaxed);
    }
}

/// Writes every slice, in order, in as few `writev` calls as the socket takes (one for a part
/// that fits its buffer): with TCP_NODELAY, one write per part instead of three keeps the
/// client's wake-ups to one per frame.
fn write_all_vectored(out: &mut impl Write, mut bufs: &mut [io::IoSlice<'_>]) -> io::Result<()> {
    io::IoSlice::advance_slices(&mut bufs, 0);
    while !bufs.is_empty() {
        match out.write_vectored(bufs) {
            Ok(0) => return Err(io::Error::new(io::ErrorKind::WriteZero, "failed to write the whole part")),
            Ok(n) => io::IoSlice::advance_slices(&mut bufs, n),
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

fn stream_frames(out: &mut TcpStream, sh: &Shared) -> io::Result<()> {
    sh.clients.fetch_add(1, Ordering::Relaxed);
    let _guard = ClientCount(&sh.clients);
    let head = format!(
        "HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary={BOUNDARY}\r\nCache-Control: no-cache\r\nConnection: close\r\n\r\n"
    );
    out.write_all(head.as_bytes())?;
    let mut last: Option<u64> = None;
    let mut part_head = String::with_capacity(160);
    loop {
        if sh.stop.load(Ordering::Relaxed) {
            return Ok(());
        }
        let Some(f) = wait_frame(sh, last, Duration::from_millis(500)) else {
            if lock(&sh.slot).closed {
                return Ok(());
            }
            continue;
        };
        last = Some(f.seq);
        part_head.clear();
        use std::fmt::Write as _;
        let _ = write!(
            part_head,
            "--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {}\r\nX-Timestamp: {}\r\nX-Frame-Seq: {}\r\n\r\n",
            f.jpeg.len(),
            format_timestamp(f.t_s),
            f.seq
        );
        let times = if sh.repeat_parts.load(Ordering::Relaxed) { 2 } else { 1 };
        for _ in 0..times {
            write_all_vectored(out, &mut [
                io::IoSlice::new(part_head.as_bytes()),
                io::IoSlice::new(&f.jpeg),
                io::IoSlice::new(b"\r\n"),
            ])?;
        }
        out.flush()?;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Read;

    /// Takes at most 5 bytes per call (the slices' own boundaries ignored), interrupted once.
    struct Trickle {
        got: Vec<u8>,
        calls: usize,
    }
    impl Write for Trickle {
        fn write(&mut self, b: &[u8]) -> io::Result<usize> {
            self.write_vectored(&[io::IoSlice::new(b)])
        }
        fn write_vectored(&mut self, bufs: &[io::IoSlice<'_>]) -> io::Result<usize> {
            self.calls += 1;
            if self.calls == 2 {
                return Err(io::Error::from(io::ErrorKind::Interrupted));
            }
            let mut n = 0;
            for b in bufs {
                let take = (5 - n).min(b.len());
                self.got.extend_from_slice(&b[..take]);
                n += take;
                if n == 5 {
                    break;
                }
            }
            Ok(n)
        }
        fn flush(&mut self) -> io::Result<()> {
            Ok(())
        }
    }

    #[test]
    fn a_part_is_written_whole_and_in_order_through_short_and_interrupted_writes() {
        let mut w = Trickle { got: Vec::new(), calls: 0 };
        let (head, body) = (b"--head\r\n".to_vec(), (0..=255u8).cycle().take(1000).collect::<Vec<u8>>());
        write_all_vectored(&mut w, &mut [io::IoSlice::new(&head), io::IoSlice::new(&body), io::IoSlice::new(b"\r\n")])
            .expect("written");
        let mut want = head.clone();
        want.extend_from_slice(&body);
        want.extend_from_slice(b"\r\n");
        assert_eq!(w.got, want);
        assert!(w.calls > 200, "{} calls", w.calls);
    }

    fn frame(seq: u64, t_s: f64) -> EncodedFrame {
        let mut enc = JpegEncoder::new(85);
        let rgb: Vec<u8> = (0..32 * 24 * 3).map(|i| (i % 251) as u8).collect();
        let mut jpeg = Vec::new();
        enc.encode(&rgb, 32, 24, &mut jpeg).unwrap();
        EncodedFrame { seq, t_s, jpeg }
    }

    #[test]
    fn timestamp_format() {
        assert_eq!(format_timestamp(12.5), "12.500000");
        assert_eq!(format_timestamp(0.000001), "0.000001");
        assert_eq!(format_timestamp(3.0666667), "3.066667");
    }

    #[test]
    fn snapshot_and_stream_carry_headers() {
        let server = CameraServer::bind("127.0.0.1:0").unwrap();
        server.publish(frame(0, 1.25));
        let addr = server.local_addr();

        let mut s = TcpStream::connect(addr).unwrap();
        s.write_all(b"GET /snapshot.jpg HTTP/1.1\r\nHost: x\r\n\r\n").unwrap();
        let mut resp = Vec::new();
        s.read_to_end(&mut resp).unwrap();
        let text = String::from_utf8_lossy(&resp);
        assert!(text.starts_with("HTTP/1.1 200 OK"), "{text}");
        assert!(text.contains("X-Timestamp: 1.250000"));
        assert!(text.contains("X-Frame-Seq: 0"));
        let body_at = text.find("\r\n\r\n").unwrap() + 4;
        assert!(image::load_from_memory(&resp[body_at..]).is_ok());

        let mut s = TcpStream::connect(addr).unwrap();
        s.set_read_timeout(Some(Duration::from_secs(5))).unwrap();
        s.write_all(b"GET /stream HTTP/1.1\r\n\r\n").unwrap();
        // Wait for the client to register, then publish two more frames.
        for _ in 0..200 {
            if server.stream_clients() == 1 {
                break;
            }
            thread::sleep(Duration::from_millis(5));
        }
        server.publish(frame(1, 1.3));
        let mut buf = Vec::new();
        let mut chunk = [0u8; 4096];
        while !String::from_utf8_lossy(&buf).contains("X-Frame-Seq: 1") {
            let n = s.read(&mut chunk).unwrap();
            assert!(n > 0, "stream closed early");
            buf.extend_from_slice(&chunk[..n]);
        }
        let text = String::from_utf8_lossy(&buf);
        assert!(text.contains("multipart/x-mixed-replace; boundary=grilframe"));
        assert!(text.contains("--grilframe\r\nContent-Type: image/jpeg"));
        assert!(text.contains("X-Timestamp: 1.300000"));
    }

    #[test]
    fn unknown_path_is_404() {
        let server = CameraServer::bind("127.0.0.1:0").unwrap();
        let mut s = TcpStream::connect(server.local_addr()).unwrap();
        s.write_all(b"GET /nope HTTP/1.1\r\n\r\n").unwrap();
        let mut resp = String::new();
        s.read_to_string(&mut resp).unwrap();
        assert!(resp.starts_with("HTTP/1.1 404"));
    }
}
