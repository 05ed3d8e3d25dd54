//! MJPEG over HTTP (`multipart/x-mixed-replace`, the mjpg-streamer / IP-camera convention).
//!
//! [`MultipartParser`] is a byte-stream parser with no I/O (tested on split reads and garbage);
//! [`MjpegSource`] drives it from a plain HTTP/1.1 GET over a `TcpStream`, reconnecting with
//! exponential backoff when the stream drops. Per part it reads `Content-Type`,
//! `Content-Length` (optional: without it the part ends at the next boundary),
//! `X-Timestamp: <sec>.<usec>` and `X-Frame-Seq`.

use std::io::{Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use super::{mono_now_s, CameraError, Frame, FrameSource, Preprocessor};

/// Largest accepted header block (response or part), bytes.
pub const MAX_HEADER_BYTES: usize = 16 * 1024;
/// Largest accepted part body, bytes.
pub const MAX_PART_BYTES: usize = 16 * 1024 * 1024;

/// Headers of one part.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PartInfo {
    /// `X-Frame-Seq`.
    pub seq: Option<u64>,
    /// `X-Timestamp`, seconds.
    pub timestamp_s: Option<f64>,
    /// `Content-Type` is `image/jpeg` (or absent, which is taken as JPEG).
    pub is_jpeg: bool,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum State {
    /// Waiting for the HTTP response header block.
    Response,
    /// Looking for the next boundary line.
    Boundary,
    /// Reading a part's header block.
    PartHeaders,
    /// Reading a body of known length.
    BodyLen(usize),
    /// Reading a body up to the next boundary.
    BodyScan,
}

/// Incremental `multipart/x-mixed-replace` parser. Feed it bytes as they arrive and take the
/// parts out; it keeps one growing buffer and never allocates once that has reached its size.
#[derive(Debug)]
pub struct MultipartParser {
    buf: Vec<u8>,
    /// Start of unconsumed data in `buf`.
    pos: usize,
    /// Bytes of the last returned part to drop on the next call.
    consumed: usize,
    state: State,
    /// `--` + boundary.
    delimiter: Vec<u8>,
    info: PartInfo,
    /// Bytes of garbage skipped while looking for a boundary.
    pub skipped_bytes: u64,
    /// Parts dropped for framing errors (oversized, bad headers).
    pub bad_parts: u64,
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    if needle.is_empty() || hay.len() < needle.len() {
        return None;
    }
    let first = needle[0];
    let last_start = hay.len() - needle.len();
    let mut i = 0;
    while i <= last_start {
        match hay[i..=last_start].iter().position(|&b| b == first) {
            None => return None,
            Some(off) => {
                let j = i + off;
                if &hay[j..j + needle.len()] == needle {
                    return Some(j);
                }
                i = j + 1;
            }
        }
    }
    None
}

fn trim(s: &[u8]) -> &[u8] {
    let start = s
        .iter()
        .position(|b| !b.is_ascii_whitespace())
        .unwrap_or(s.len());
    let end = s
        .iter()
        .rposition(|b| !b.is_ascii_whitespace())
        .map_or(start, |e| e + 1);
    &s[start..end]
}

/// Iterates `name: value` header lines (the first line of a response is its status line).
fn header_lines(block: &[u8]) -> impl Iterator<Item = (&[u8], &[u8])> {
    block.split(|&b| b == b'\n').filter_map(|line| {
        let colon = line.iter().position(|&b| b == b':')?;
        Some((trim(&line[..colon]), trim(&line[colon + 1..])))
    })
}

fn parse_f64(v: &[u8]) -> Option<f64> {
    std::str::from_utf8(v)
        .ok()?
        .trim()
        .parse::<f64>()
        .ok()
        .filter(|t| t.is_finite())
}

fn parse_u64(v: &[u8]) -> Option<u64> {
    std::str::from_utf8(v).ok()?.trim().parse::<u64>().ok()
}

/// The boundary parameter of a `multipart/x-mixed-replace` Content-Type value.
pub fn boundary_of(content_type: &[u8]) -> Option<Vec<u8>> {
    let ct = std::str::from_utf8(content_type).ok()?;
    let mut parts = ct.split(';');
    let mime = parts.next()?.trim();
    if !mime.eq_ignore_ascii_case("multipart/x-mixed-replace") {
        return None;
    }
    for p in parts {
        let p = p.trim();
        // Bytes, not a str slice: a non-ASCII character across byte 9 must not panic (found
        // by fuzz/ mjpeg_frame).
        if p.len() > 9 && p.as_bytes()[..9].eq_ignore_ascii_case(b"boundary=") {
            let b = p["boundary=".len()..].trim().trim_matches('"');
            // Some servers declare the boundary with its leading dashes.
            let b = b.strip_prefix("--").unwrap_or(b);
            if b.is_empty() {
                return None;
            }
            return Some(b.as_bytes().to_vec());
        }
    }
    None
}

impl MultipartParser {
    /// A parser that first expects the HTTP response header block.
    pub fn new() -> Self {
        Self {
            buf: Vec::with_capacity(256 * 1024),
            pos: 0,
            consumed: 0,
            state: State::Response,
            delimiter: Vec::new(),
            info: PartInfo {
                seq: None,
                timestamp_s: None,
                is_jpeg: true,
            },
            skipped_bytes: 0,
            bad_parts: 0,
        }
    }

    /// A parser for a body whose boundary is already known (no HTTP response header).
    pub fn with_boundary(boundary: &[u8]) -> Self {
        let mut p = Self::new();
        p.set_boundary(boundary);
        p.state = State::Boundary;
        p
    }

    fn set_boundary(&mut self, boundary: &[u8]) {
        let b = boundary.strip_prefix(b"--").unwrap_or(boundary);
        self.delimiter.clear();
        self.delimiter.extend_from_slice(b"--");
        self.delimiter.extend_from_slice(b);
    }

    /// Forgets everything (for a new connection).
    pub fn reset(&mut self) {
        self.buf.clear();
        self.pos = 0;
        self.consumed = 0;
        self.state = State::Response;
    }

    /// Appends received bytes.
    pub fn feed(&mut self, data: &[u8]) {
        self.compact();
        self.buf.extend_from_slice(data);
    }

    fn compact(&mut self) {
        self.pos += std::mem::take(&mut self.consumed);
        if self.pos > 0 && (self.pos == self.buf.len() || self.pos > self.buf.capacity() / 2) {
            self.buf.copy_within(self.pos.., 0);
            self.buf.truncate(self.buf.len() - self.pos);
            self.pos = 0;
        }
    }

    /// Bytes waiting to be parsed.
    pub fn buffered(&self) -> usize {
        self.buf.len() - self.pos - self.consumed
    }

    /// The next complete part, if the buffered bytes hold one. `Err` for an unusable HTTP
    /// response (not 200, not multipart); framing damage inside the stream is skipped and
    /// counted in `skipped_bytes` / `bad_parts` instead.
    pub fn next_part(&mut self) -> Result<Option<(PartInfo, &[u8])>, CameraError> {
        self.compact();
        loop {
            let data = &self.buf[self.pos..];
            match self.state {
                State::Response => {
                    let Some(end) = find(data, b"\r\n\r\n") else {
                        if data.len() > MAX_HEADER_BYTES {
                            return Err(CameraError::Http("response header too long".into()));
                        }
                        return Ok(None);
                    };
                    let block = &data[..end];
                    let status_line = block.split(|&b| b == b'\n').next().unwrap_or(&[]);
                    let status = std::str::from_utf8(trim(status_line)).unwrap_or("?");
                    let mut it = status.split_whitespace();
                    let (proto, code) = (it.next().unwrap_or(""), it.next().unwrap_or(""));
                    if !proto.starts_with("HTTP/1.") || code != "200" {
                        return Err(CameraError::Http(format!("server answered {status:?}")));
                    }
                    let ct = header_lines(block)
                        .find(|(k, _)| k.eq_ignore_ascii_case(b"content-type"))
                        .map(|(_, v)| v);
                    let Some(boundary) = ct.and_then(boundary_of) else {
                        let ct = ct.map(|c| String::from_utf8_lossy(c).into_owned());
                        return Err(CameraError::Http(format!(
                            "not a multipart/x-mixed-replace stream with a boundary (Content-Type {ct:?})"
                        )));
                    };
                    self.set_boundary(&boundary);
                    self.pos += end + 4;
                    self.state = State::Boundary;
                }
                State::Boundary => {
                    match find(data, &self.delimiter) {
                        Some(at) => {
                            // The rest of the boundary line (CRLF, or "--" at the end).
                            let after = &data[at + self.delimiter.len()..];
                            let Some(eol) = after.iter().position(|&b| b == b'\n') else {
                                if after.len() > 256 {
                                    self.skipped_bytes += (at + self.delimiter.len()) as u64;
                                    self.pos += at + self.delimiter.len();
                                    continue;
                                }
                                return Ok(None);
                            };
                            self.skipped_bytes += trim(&data[..at]).len() as u64;
                            self.pos += at + self.delimiter.len() + eol + 1;
                            self.state = State::PartHeaders;
                        }
                        None => {
                            // Keep a tail that could hold the start of a delimiter.
                            let keep = self.delimiter.len();
                            if data.len() > keep {
                                let drop = data.len() - keep;
                                self.skipped_bytes += trim(&data[..drop]).len() as u64;
                                self.pos += drop;
                            }
                            return Ok(None);
                        }
                    }
                }
                State::PartHeaders => {
                    // A part with no headers starts with an empty line.
                    let end = if data.starts_with(b"\r\n") {
                        Some((0, 2))
                    } else {
                        find(data, b"\r\n\r\n").map(|e| (e, 4))
                    };
                    let Some((end, sep)) = end else {
                        if data.len() > MAX_HEADER_BYTES {
                            self.bad_parts += 1;
                            self.state = State::Boundary;
                            continue;
                        }
                        return Ok(None);
                    };
                    let block = &data[..end];
                    let mut info = PartInfo {
                        seq: None,
                        timestamp_s: None,
                        is_jpeg: true,
                    };
                    let mut len: Option<usize> = None;
                    let mut bad_len = false;
                    for (k, v) in header_lines(block) {
                        if k.eq_ignore_ascii_case(b"content-type") {
                            info.is_jpeg = v.len() >= 10
                                && v[..10].eq_ignore_ascii_case(b"image/jpeg")
                                || v.eq_ignore_ascii_case(b"image/jpg");
                        } else if k.eq_ignore_ascii_case(b"content-length") {
                            match parse_u64(v) {
                                Some(n) if (n as usize) <= MAX_PART_BYTES => len = Some(n as usize),
                                _ => bad_len = true,
                            }
                        } else if k.eq_ignore_ascii_case(b"x-timestamp") {
                            info.timestamp_s = parse_f64(v);
                        } else if k.eq_ignore_ascii_case(b"x-frame-seq") {
                            info.seq = parse_u64(v);
                        }
                    }
                    self.pos += end + sep;
                    self.info = info;
                    if bad_len {
                        self.bad_parts += 1;
                        self.state = State::Boundary;
                        continue;
                    }
                    self.state = match len {
                        Some(n) => State::BodyLen(n),
                        None => State::BodyScan,
                    };
                }
                State::BodyLen(n) => {
                    if data.len() < n {
                        return Ok(None);
                    }
                    self.state = State::Boundary;
                    self.consumed = n;
                    let start = self.pos;
                    return Ok(Some((self.info, &self.buf[start..start + n])));
                }
                State::BodyScan => match find(data, &self.delimiter) {
                    Some(at) => {
                        let mut end = at;
                        if end >= 2 && &data[end - 2..end] == b"\r\n" {
                            end -= 2;
                        } else if end >= 1 && data[end - 1] == b'\n' {
                            end -= 1;
                        }
                        self.state = State::Boundary;
                        self.consumed = end;
                        let start = self.pos;
                        return Ok(Some((self.info, &self.buf[start..start + end])));
                    }
                    None => {
                        if data.len() > MAX_PART_BYTES {
                            self.bad_parts += 1;
                            self.skipped_bytes += data.len() as u64;
                            self.pos += data.len();
                            self.state = State::Boundary;
                        }
                        return Ok(None);
                    }
                },
            }
        }
    }
}

impl Default for MultipartParser {
    fn default() -> Self {
        Self::new()
    }
}

/// `host`, `port`, `path` of an `http://host[:port]/path` URL.
pub fn parse_http_url(url: &str) -> Result<(String, u16, String), CameraError> {
    let rest = url.strip_prefix("http://").ok_or_else(|| {
        CameraError::Config(format!("camera URL {url:?} must start with http://"))
    })?;
    let (authority, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    let (host, port) = match authority.rsplit_once(':') {
        Some((h, p)) if !h.is_empty() => {
            let port = p
                .parse::<u16>()
                .map_err(|_| CameraError::Config(format!("bad port in camera URL {url:?}")))?;
            (h, port)
        }
        _ => (authority, 80),
    };
    if host.is_empty() {
        return Err(CameraError::Config(format!(
            "no host in camera URL {url:?}"
        )));
    }
    Ok((
        host.trim_matches(['[', ']']).to_string(),
        port,
        path.to_string(),
    ))
}

/// Timing of an [`MjpegSource`].
#[derive(Debug, Clone, Copy)]
pub struct MjpegTiming {
    /// Socket read timeout (how often the capture thread can notice a stop), seconds.
    pub read_timeout_s: f64,
    /// Reconnect when no decodable frame arrived for this long, seconds (bytes that never
    /// complete a frame, a stream without boundaries, or only corrupt JPEGs count as nothing).
    pub stall_timeout_s: f64,
    /// First reconnect delay, seconds (doubles per failed attempt).
    pub backoff_initial_s: f64,
    /// Longest reconnect delay, seconds.
    pub backoff_max_s: f64,
}

impl Default for MjpegTiming {
    fn default() -> Self {
        Self {
            read_timeout_s: 0.25,
            stall_timeout_s: 3.0,
            backoff_initial_s: 0.1,
            backoff_max_s: 2.0,
        }
    }
}

/// An MJPEG HTTP camera.
pub struct MjpegSource {
    name: String,
    host: String,
    port: u16,
    path: String,
    timing: MjpegTiming,
    stream: Option<TcpStream>,
    read_buf: Vec<u8>,
    parser: MultipartParser,
    pre: Preprocessor,
    backoff_s: f64,
    next_attempt: Instant,
    /// Last decoded frame (or the connection's start): the stall watchdog's reference.
    last_frame: Instant,
    local_seq: u64,
}

impl MjpegSource {
    /// A source for `url` (`http://host:port/path`) whose frames are about `src_w x src_h`
    /// (buffers adapt to other sizes), resized to `dst_w x dst_h`. Connects on first use.
    pub fn new(
        url: &str,
        src_w: u32,
        src_h: u32,
        dst_w: u32,
        dst_h: u32,
        timing: MjpegTiming,
    ) -> Result<Self, CameraError> {
        let (host, port, path) = parse_http_url(url)?;
        Ok(Self {
            name: format!("mjpeg {url}"),
            host,
            port,
            path,
            timing,
            stream: None,
            read_buf: vec![0; 64 * 1024],
            parser: MultipartParser::new(),
            pre: Preprocessor::new(src_w, src_h, dst_w, dst_h),
            backoff_s: 0.0,
            next_attempt: Instant::now(),
            last_frame: Instant::now(),
            local_seq: 0,
        })
    }

    fn connect(&mut self) -> Result<(), CameraError> {
        let now = Instant::now();
        if now < self.next_attempt {
            // Sleep in read-timeout steps so a stop request is noticed.
            let wait =
                (self.next_attempt - now).min(Duration::from_secs_f64(self.timing.read_timeout_s));
            std::thread::sleep(wait);
            return Err(CameraError::Timeout);
        }
        self.backoff_s = if self.backoff_s == 0.0 {
            self.timing.backoff_initial_s
        } else {
            (self.backoff_s * 2.0).min(self.timing.backoff_max_s)
        };
        self.next_attempt = Instant::now() + Duration::from_secs_f64(self.backoff_s);
        let addr = (self.host.as_str(), self.port)
            .to_socket_addrs()
            .map_err(|e| CameraError::Disconnected(format!("resolve {}: {e}", self.host)))?
            .next()
            .ok_or_else(|| CameraError::Disconnected(format!("{} has no address", self.host)))?;
        let timeout = Duration::from_secs_f64(self.timing.read_timeout_s.max(0.01));
        let mut s = TcpStream::connect_timeout(&addr, Duration::from_secs(2))
            .map_err(|e| CameraError::Disconnected(format!("connect {addr}: {e}")))?;
        s.set_read_timeout(Some(timeout))?;
        s.set_nodelay(true)?;
        let req = format!(
            "GET {} HTTP/1.1\r\nHost: {}:{}\r\nUser-Agent: gril-pilot\r\nAccept: multipart/x-mixed-replace\r\nConnection: keep-alive\r\n\r\n",
            self.path, self.host, self.port
        );
        s.write_all(req.as_bytes())
            .map_err(|e| CameraError::Disconnected(format!("send request: {e}")))?;
        self.parser.reset();
        self.stream = Some(s);
        self.last_frame = Instant::now();
        log::info!(
            "camera connected to {}:{}{}",
            self.host,
            self.port,
            self.path
        );
        Ok(())
    }

    fn drop_connection(&mut self) {
        self.stream = None;
        self.parser.reset();
    }
}

impl FrameSource for MjpegSource {
    fn set_jpeg_dct_min_ratio(&mut self, ratio: f64) {
        self.pre.set_dct_min_ratio(ratio);
    }

    fn name(&self) -> &str {
        &self.name
    }

    fn next_frame(&mut self, out: &mut Frame) -> Result<(), CameraError> {
        let entered = Instant::now();
        let slice = Duration::from_secs_f64(self.timing.read_timeout_s.max(0.01));
        loop {
            if self.stream.is_none() {
                self.connect()?;
            }
            // No decodable frame for the stall timeout, whatever bytes arrive: reconnect.
            if self.last_frame.elapsed().as_secs_f64() > self.timing.stall_timeout_s {
                self.drop_connection();
                // The next connection gets its own full timeout.
                self.last_frame = Instant::now();
                return Err(CameraError::Disconnected(format!(
                    "no frame for {:.1} s",
                    self.timing.stall_timeout_s
                )));
            }
            // Parts already buffered first.
            match self.parser.next_part() {
                Ok(Some((info, body))) => {
                    self.backoff_s = 0.0;
                    if !info.is_jpeg {
                        continue;
                    }
                    let received = mono_now_s();
                    self.pre.process(body, &mut out.rgb)?;
                    self.last_frame = Instant::now();
                    self.local_seq += 1;
                    out.seq = info.seq.unwrap_or(self.local_seq);
                    out.capture_time_s = info.timestamp_s.unwrap_or(received);
                    out.received_mono_s = received;
                    return Ok(());
                }
                Ok(None) => {}
                Err(e) => {
                    self.drop_connection();
                    return Err(e);
                }
            }
            let Some(stream) = self.stream.as_mut() else {
                continue;
            };
            match stream.read(&mut self.read_buf) {
                Ok(0) => {
                    self.drop_connection();
                    return Err(CameraError::Disconnected("server closed the stream".into()));
                }
                Ok(n) => {
                    self.parser.feed(&self.read_buf[..n]);
                    // A stream that keeps sending without completing a frame must not keep the
                    // capture thread from its stop check: hand back every read timeout.
                    if entered.elapsed() >= slice {
                        return Err(CameraError::Timeout);
                    }
                }
                Err(e)
                    if matches!(
                        e.kind(),
                        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
                    ) =>
                {
                    // Silence is caught by the no-frame watchdog at the top of the loop.
                    return Err(CameraError::Timeout);
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => {
                    self.drop_connection();
                    return Err(CameraError::Disconnected(format!("read: {e}")));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests;
