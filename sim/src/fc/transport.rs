//! MAVLink over TCP, server side, like ArduPilot SITL's SERIAL0 on 5760: several clients, one
//! reader thread each (MAVLink 1 and 2 frames), one writer thread each (MAVLink 2 out), and a
//! channel of received `(MavHeader, MavMessage)` for the runtime loop to drain.
//! Garbage, bad CRCs, unknown message ids and clients vanishing mid-frame are logged and skipped.
//!
//! **Routing**, as ArduPilot's MAVLink router does between its channels: a frame from one
//! client that targets no system (HEARTBEAT, STATUSTEXT, NAMED_VALUE_FLOAT, ...), every system
//! other than the flight stack's is forwarded, bytes unchanged, to every other client; frames
//! for the flight stack itself are not. So a ground station beside the pilot sees the pilot's
//! heartbeat and telemetry.
//!
//! **MAVLink 2 signing**, as ArduPilot does it once a key is set (SETUP_SIGNING, handled by the
//! flight stack, or `--signing-key-file`): every frame sent is signed (link id 0), and every
//! frame received must be validly signed with a new timestamp (the mavlink crate's
//! verification); the rest are dropped and counted ([`FcServer::signing_rejects`]). An all-zero
//! key turns signing off.

use std::io::Write;
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream, ToSocketAddrs};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::mpsc::{self, Receiver, Sender, SyncSender, TrySendError};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use mavlink::dialects::ardupilotmega::MavMessage;
use mavlink::error::MessageReadError;
use mavlink::{MAVLinkMessageRaw, MAVLinkV2MessageRaw, MavHeader, Message, MavlinkReader, SigningConfig, SigningData};

/// ArduPilot SITL's SERIAL0 address.
pub const DEFAULT_ADDR: &str = "127.0.0.1:5760";
/// Frames queued per client before new ones are dropped (a stalled client never blocks the sim).
pub const CLIENT_QUEUE_FRAMES: usize = 4096;

/// Transport errors.
#[derive(Debug, thiserror::Error)]
pub enum TransportError {
    /// Could not bind or configure the listening socket.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// Requested address.
        addr: String,
        /// Cause.
        source: std::io::Error,
    },
}

struct Client {
    id: u64,
    peer: SocketAddr,
    stream: TcpStream,
    tx: SyncSender<Arc<Vec<u8>>>,
    alive: Arc<AtomicBool>,
}

struct Shared {
    clients: Mutex<Vec<Client>>,
    shutdown: AtomicBool,
    rx_frames: AtomicU64,
    rx_errors: AtomicU64,
    /// The signing state once a key is set (`None`: signing off).
    signing: Mutex<Option<SigningData>>,
    /// Frames dropped for their signature (unsigned, bad, replayed) while signing is on.
    rx_sign_rejects: AtomicU64,
    /// The flight stack's system id (frames for it are not forwarded).
    sysid: AtomicU8,
}

/// Forwards a received frame, bytes unchanged, to every client but its sender.
fn forward(shared: &Shared, from: u64, raw: &MAVLinkMessageRaw) {
    let clients = lock(&shared.clients);
    if clients.len() < 2 {
        return;
    }
    let bytes = match raw {
        MAVLinkMessageRaw::V1(r) => r.raw_bytes(),
        MAVLinkMessageRaw::V2(r) => r.raw_bytes(),
    };
    let frame = Arc::new(bytes.to_vec());
    for c in clients.iter().filter(|c| c.id != from && c.alive.load(Ordering::Relaxed)) {
        let _ = c.tx.try_send(frame.clone());
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// The TCP MAVLink server. Dropping it closes every connection and stops its threads.
pub struct FcServer {
    local: SocketAddr,
    sysid: u8,
    compid: u8,
    seq: AtomicU8,
    shared: Arc<Shared>,
    rx: Receiver<(MavHeader, MavMessage)>,
    accept_thread: Option<JoinHandle<()>>,
    /// Frames held back while coalescing ([`FcServer::set_coalescing`]), in order.
    held: Mutex<Held>,
}

/// The outgoing bytes held back while coalescing.
#[derive(Default)]
struct Held {
    on: bool,
    bytes: Vec<u8>,
}

impl FcServer {
    /// Listen on `addr` (e.g. [`DEFAULT_ADDR`]; port 0 picks a free one). Outgoing frames carry
    /// system id 1 and component 1 until [`Self::set_ids`].
    pub fn bind(addr: impl ToSocketAddrs + std::fmt::Debug) -> Result<Self, TransportError> {
        let addr_s = format!("{addr:?}");
        let listener = TcpListener::bind(&addr).map_err(|source| TransportError::Bind {
            addr: addr_s.clone(),
            source,
        })?;
        let local = listener
            .local_addr()
            .map_err(|source| TransportError::Bind {
                addr: addr_s,
                source,
            })?;
        let shared = Arc::new(Shared {
            clients: Mutex::new(Vec::new()),
            shutdown: AtomicBool::new(false),
            rx_frames: AtomicU64::new(0),
            rx_errors: AtomicU64::new(0),
            signing: Mutex::new(None),
            rx_sign_rejects: AtomicU64::new(0),
            sysid: AtomicU8::new(1),
        });
        let (tx, rx) = mpsc::channel();
        let sh = shared.clone();
        let accept_thread = std::thread::Builder::new()
            .name("fc-accept".into())
            .spawn(move || accept_loop(listener, sh, tx))
            .ok();
        log::info!("MAVLink server listening on tcp:{local}");
        Ok(Self {
            local,
            sysid: 1,
            compid: super::stack::COMPONENT_ID,
            seq: AtomicU8::new(0),
            shared,
            rx,
            accept_thread,
            held: Mutex::new(Held::default()),
        })
    }

    /// Set the system and component id written into outgoing frames.
    pub fn set_ids(&mut self, sysid: u8, compid: u8) {
        self.sysid = sysid;
        self.compid = compid;
        self.shared.sysid.store(sysid, Ordering::Relaxed);
    }

    /// The bound address.
    pub fn local_addr(&self) -> SocketAddr {
        self.local
    }

    /// Next received message, if any (non-blocking).
    pub fn try_recv(&self) -> Option<(MavHeader, MavMessage)> {
        self.rx.try_recv().ok()
    }

    /// Next received message, waiting at most `timeout`. The frames held back while coalescing
    /// are sent first: nothing outgoing waits while the caller does.
    pub fn recv_timeout(&self, timeout: Duration) -> Option<(MavHeader, MavMessage)> {
        self.flush();
        self.rx.recv_timeout(timeout).ok()
    }

    /// Coalescing: while on, [`Self::send`] and [`Self::send_raw`] append their frames to one
    /// buffer, and [`Self::flush`] (or a [`Self::recv_timeout`], which flushes first) hands it
    /// to the clients as one write, the frames in the order they were sent. A lockstep world
    /// emits a frame interval's telemetry in a burst of physics steps that takes microseconds
    /// of wall time: sent as one write at the frame marker, the client gets the same bytes in
    /// the same order with one wake-up instead of one per message. Turning it off flushes.
    pub fn set_coalescing(&self, on: bool) {
        lock(&self.held).on = on;
        if !on {
            self.flush();
        }
    }

    /// Sends the frames held back while coalescing, as one write (nothing when none are held).
    pub fn flush(&self) {
        let bytes = {
            let mut h = lock(&self.held);
            if h.bytes.is_empty() {
                return;
            }
            std::mem::take(&mut h.bytes)
        };
        self.broadcast(Arc::new(bytes));
    }

    /// Sets the MAVLink 2 signing key (ArduPilot's SETUP_SIGNING): from now on every frame
    /// sent is signed and every frame received must be validly signed. `None` or an all-zero
    /// key turns signing off.
    pub fn set_signing_key(&self, key: Option<[u8; 32]>) {
        let data = key
            .filter(|k| *k != [0u8; 32])
            .map(|k| SigningData::from_config(SigningConfig::new(k, 0, true, false)));
        log::info!("MAVLink signing {}", if data.is_some() { "on: unsigned frames are ignored" } else { "off" });
        *lock(&self.shared.signing) = data;
    }

    /// Whether a signing key is set.
    pub fn signing_enabled(&self) -> bool {
        lock(&self.shared.signing).is_some()
    }

    /// Frames dropped so far because signing is on and they were not validly signed.
    pub fn signing_rejects(&self) -> u64 {
        self.shared.rx_sign_rejects.load(Ordering::Relaxed)
    }

    /// Send `msg` as a MAVLink 2 frame (signed when signing is on) to every connected client.
    pub fn send(&self, msg: &MavMessage) {
        let header = MavHeader {
            system_id: self.sysid as u32,
            component_id: self.compid,
            sequence: self.seq.fetch_add(1, Ordering::Relaxed),
        };
        let mut raw = MAVLinkV2MessageRaw::new();
        match lock(&self.shared.signing).as_ref() {
            Some(sd) => {
                raw.serialize_message_for_signing(header, msg);
                sd.sign_message(&mut raw);
            }
            None => raw.serialize_message(header, msg),
        }
        self.send_raw(raw.raw_bytes());
    }

    /// Send raw bytes (a frame built elsewhere, or deliberate garbage for fault injection) to
    /// every connected client.
    pub fn send_raw(&self, bytes: &[u8]) {
        {
            let mut h = lock(&self.held);
            if h.on {
                h.bytes.extend_from_slice(bytes);
                return;
            }
        }
        self.broadcast(Arc::new(bytes.to_vec()));
    }

    /// Queues `frame` (one or more MAVLink frames) to every connected client's writer.
    fn broadcast(&self, frame: Arc<Vec<u8>>) {
        let mut clients = match self.shared.clients.lock() {
            Ok(c) => c,
            Err(p) => p.into_inner(),
        };
        clients.retain(|c| {
            if !c.alive.load(Ordering::Relaxed) {
                log::info!("client {} ({}) gone", c.id, c.peer);
                return false;
            }
            match c.tx.try_send(frame.clone()) {
                Ok(()) => true,
                Err(TrySendError::Full(_)) => {
                    log::warn!("client {} ({}) not reading: frame dropped", c.id, c.peer);
                    true
                }
                Err(TrySendError::Disconnected(_)) => false,
            }
        });
    }

    /// Number of connected clients.
    pub fn client_count(&self) -> usize {
        let clients = match self.shared.clients.lock() {
            Ok(c) => c,
            Err(p) => p.into_inner(),
        };
        clients
            .iter()
            .filter(|c| c.alive.load(Ordering::Relaxed))
            .count()
    }

    /// Frames received and parsed so far, and frames/bytes that failed to parse.
    pub fn rx_counts(&self) -> (u64, u64) {
        (
            self.shared.rx_frames.load(Ordering::Relaxed),
            self.shared.rx_errors.load(Ordering::Relaxed),
        )
    }
}

impl Drop for FcServer {
    fn drop(&mut self) {
        self.shared.shutdown.store(true, Ordering::Relaxed);
        if let Ok(mut clients) = self.shared.clients.lock() {
            for c in clients.drain(..) {
                let _ = c.stream.shutdown(Shutdown::Both);
            }
        }
        // The accept thread blocks in accept(): one connection of our own wakes it to see the
        // shutdown (no polling while it waits). If that cannot connect, it is left to end with
        // the process rather than joined.
        if let Some(t) = self.accept_thread.take() {
            let mut wake = self.local;
            if wake.ip().is_unspecified() {
                wake.set_ip(match wake {
                    SocketAddr::V4(_) => std::net::Ipv4Addr::LOCALHOST.into(),
                    SocketAddr::V6(_) => std::net::Ipv6Addr::LOCALHOST.into(),
                });
            }
            if TcpStream::connect_timeout(&wake, Duration::from_secs(1)).is_ok() {
                let _ = t.join();
            }
        }
    }
}

fn accept_loop(listener: TcpListener, shared: Arc<Shared>, tx: Sender<(MavHeader, MavMessage)>) {
    let mut next_id = 0u64;
    while !shared.shutdown.load(Ordering::Relaxed) {
        match listener.accept() {
            Ok((stream, peer)) => {
                if shared.shutdown.load(Ordering::Relaxed) {
                    return; // the server's own wake-up connection (Drop)
                }
                next_id += 1;
                if let Err(e) = add_client(next_id, stream, peer, &shared, tx.clone()) {
                    log::warn!("client {peer} rejected: {e}");
                }
            }
            Err(e) => {
                log::warn!("accept failed: {e}");
                std::thread::sleep(Duration::from_millis(50));
            }
        }
    }
}

fn add_client(
    id: u64,
    stream: TcpStream,
    peer: SocketAddr,
    shared: &Arc<Shared>,
    tx: Sender<(MavHeader, MavMessage)>,
) -> std::io::Result<()> {
    stream.set_nonblocking(false)?;
    stream.set_nodelay(true)?;
    let reader = stream.try_clone()?;
    let mut writer = stream.try_clone()?;
    let alive = Arc::new(AtomicBool::new(true));
    let (ftx, frx) = mpsc::sync_channel::<Arc<Vec<u8>>>(CLIENT_QUEUE_FRAMES);
    log::info!("client {id} connected from {peer}");
    {
        let alive = alive.clone();
        std::thread::Builder::new()
            .name(format!("fc-tx-{id}"))
            .spawn(move || {
                while let Ok(frame) = frx.recv() {
                    if let Err(e) = writer.write_all(&frame) {
                        log::info!("client {id}: write failed ({e}), closing");
                        break;
                    }
                }
                alive.store(false, Ordering::Relaxed);
                let _ = writer.shutdown(Shutdown::Both);
            })?;
    }
    {
        let alive = alive.clone();
        let shared = shared.clone();
        std::thread::Builder::new()
            .name(format!("fc-rx-{id}"))
            .spawn(move || {
                read_loop(id, reader, &shared, tx);
                alive.store(false, Ordering::Relaxed);
            })?;
    }
    let mut clients = match shared.clients.lock() {
        Ok(c) => c,
        Err(p) => p.into_inner(),
    };
    clients.push(Client {
        id,
        peer,
        stream,
        tx: ftx,
        alive,
    });
    Ok(())
}

fn read_loop(id: u64, stream: TcpStream, shared: &Shared, tx: Sender<(MavHeader, MavMessage)>) {
    let mut reader = MavlinkReader::new(stream);
    loop {
        if shared.shutdown.load(Ordering::Relaxed) {
            return;
        }
        match reader.read_any_raw_message::<MavMessage>() {
            Ok(raw) => {
                let accepted = match lock(&shared.signing).as_ref() {
                    None => true,
                    Some(sd) => match &raw {
                        MAVLinkMessageRaw::V1(_) => false,
                        MAVLinkMessageRaw::V2(r) => sd.verify_signature(r),
                    },
                };
                if !accepted {
                    let n = shared.rx_sign_rejects.fetch_add(1, Ordering::Relaxed);
                    if n.is_power_of_two() || n == 0 {
                        log::warn!(
                            "client {id}: ignored a frame that is not validly signed (message {} from {}/{}; {} so far)",
                            raw.message_id(),
                            raw.system_id(),
                            raw.component_id(),
                            n + 1
                        );
                    }
                    continue;
                }
                let header = MavHeader {
                    system_id: raw.system_id(),
                    component_id: raw.component_id(),
                    sequence: raw.sequence(),
                };
                match MavMessage::parse(raw.version(), raw.message_id(), raw.payload()) {
                    Ok(msg) => {
                        shared.rx_frames.fetch_add(1, Ordering::Relaxed);
                        if msg.target_system_id().is_none_or(|t| t != shared.sysid.load(Ordering::Relaxed)) {
                            forward(shared, id, &raw);
                        }
                        if tx.send((header, msg)).is_err() {
                            return; // server dropped
                        }
                    }
                    Err(e) => {
                        shared.rx_errors.fetch_add(1, Ordering::Relaxed);
                        log::debug!("client {id}: skipped undecodable frame: {e}");
                    }
                }
            }
            Err(MessageReadError::Parse(e)) => {
                shared.rx_errors.fetch_add(1, Ordering::Relaxed);
                log::debug!("client {id}: skipped undecodable frame: {e}");
            }
            Err(MessageReadError::Io(e)) => {
                match e.kind() {
                    std::io::ErrorKind::UnexpectedEof => log::info!("client {id} disconnected"),
                    _ => log::info!("client {id}: read error {e}, closing"),
                }
                return;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega::{SYSTEM_TIME_DATA, MavMessage};
    use std::io::Read;

    fn time_msg(ms: u32) -> MavMessage {
        MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA { time_unix_usec: 0, time_boot_ms: ms })
    }

    /// A connected raw client (after the server has registered it).
    fn client(server: &FcServer) -> TcpStream {
        let s = TcpStream::connect(server.local_addr()).expect("connect");
        let t0 = std::time::Instant::now();
        while server.client_count() == 0 {
            assert!(t0.elapsed() < Duration::from_secs(5), "client not registered");
            std::thread::sleep(Duration::from_millis(2));
        }
        s
    }

    /// Every SYSTEM_TIME stamp readable within `wait`.
    fn stamps(s: &TcpStream, wait: Duration) -> Vec<u32> {
        s.set_read_timeout(Some(wait)).unwrap();
        let mut bytes = Vec::new();
        let mut buf = [0u8; 4096];
        let mut r = s;
        while let Ok(n) = r.read(&mut buf) {
            if n == 0 {
                break;
            }
            bytes.extend_from_slice(&buf[..n]);
        }
        let mut reader = MavlinkReader::new(std::io::Cursor::new(bytes));
        let mut out = Vec::new();
        while let Ok((_, m)) = reader.read_any_message::<MavMessage>() {
            if let MavMessage::SYSTEM_TIME(d) = m {
                out.push(d.time_boot_ms);
            }
        }
        out
    }

    #[test]
    fn coalesced_frames_are_held_until_a_flush_or_a_wait_and_keep_their_order() {
        let server = FcServer::bind("127.0.0.1:0").expect("bind");
        let c = client(&server);
        let short = Duration::from_millis(150);
        // Off (the default): each frame goes out at once.
        server.send(&time_msg(1));
        assert_eq!(stamps(&c, short), vec![1]);
        // On: held, garbage bytes included, in order, until the flush.
        server.set_coalescing(true);
        server.send(&time_msg(2));
        server.send_raw(b"\x01\x02garbage");
        server.send(&time_msg(3));
        assert_eq!(stamps(&c, short), Vec::<u32>::new(), "nothing goes out before the flush");
        server.flush();
        assert_eq!(stamps(&c, short), vec![2, 3]);
        // A wait for a message flushes first.
        server.send(&time_msg(4));
        assert!(server.recv_timeout(Duration::from_millis(1)).is_none());
        assert_eq!(stamps(&c, short), vec![4]);
        // Turning it off flushes, and then frames go out at once again.
        server.send(&time_msg(5));
        server.set_coalescing(false);
        server.send(&time_msg(6));
        assert_eq!(stamps(&c, short), vec![5, 6]);
    }
}
