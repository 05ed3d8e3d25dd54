//! MAVLink 2 message signing (<https://mavlink.io/en/guide/message_signing.html>), as ArduPilot
//! implements it: a 32-byte secret key shared with the flight controller, every frame carrying a
//! link id, a 48-bit timestamp (10 µs units since 2015-01-01 UTC) and the first 6 bytes of
//! `SHA-256(key || frame header .. CRC || link id || timestamp)`.
//!
//! - [`SigningKey::from_file`]: the key file (64 hex digits, or base64 of 32 bytes; one line,
//!   surrounding white space ignored). A file that other users can read is refused, as ssh does.
//! - [`Signer`]: signs outgoing frames; its timestamp never repeats and never runs backwards
//!   (at least one more than the last, and at least the wall clock).
//! - [`Verifier`]: classifies an incoming frame as unsigned, badly signed, replayed (a
//!   timestamp not newer than the last one seen on its stream, or a new stream more than a
//!   minute behind the newest timestamp known) or valid, per stream `(link id, sysid, compid)`,
//!   in a fixed table (no allocation per frame).
//!
//! The arithmetic is pure: the wall clock is passed in ([`now_timestamp`] reads it).

use std::path::Path;

use mavlink::{MAVLinkV2MessageRaw, MavHeader, Message};

/// MAVLink 2 incompatibility flag: the frame is signed.
pub const IFLAG_SIGNED: u8 = 0x01;
/// Seconds from the Unix epoch to 2015-01-01 00:00 UTC (the signing epoch).
pub const SIGNING_EPOCH_UNIX_S: u64 = 1_420_070_400;
/// A stream seen for the first time may be this far behind the newest timestamp known (the
/// MAVLink specification's one minute), in timestamp units (10 µs).
pub const NEW_STREAM_SLACK: u64 = 60 * 100_000;
/// Streams remembered by a [`Verifier`]; the least recently used is forgotten beyond this.
pub const MAX_STREAMS: usize = 32;

/// Key-file errors.
#[derive(Debug, thiserror::Error)]
pub enum SigningKeyError {
    /// The file could not be read.
    #[error("signing key file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// Group or others may read the file.
    #[error("signing key file {path} is readable by other users (mode {mode:o}); run chmod 600 {path}")]
    Permissions {
        /// The file.
        path: String,
        /// Its permission bits.
        mode: u32,
    },
    /// The content is not a 32-byte key.
    #[error("signing key file {path}: {reason}")]
    Format {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
}

/// A 32-byte MAVLink 2 signing key. `Debug` does not print it.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey(pub [u8; 32]);

impl std::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "SigningKey(<32 bytes>)")
    }
}

impl SigningKey {
    /// Parses 64 hex digits or the base64 encoding (standard alphabet, padding optional) of
    /// 32 bytes. An all-zero key is refused: to ArduPilot it means "signing off".
    pub fn parse(text: &str) -> Result<SigningKey, String> {
        let t = text.trim();
        let bytes = if t.len() == 64 && t.bytes().all(|b| b.is_ascii_hexdigit()) {
            (0..32)
                .map(|i| u8::from_str_radix(&t[2 * i..2 * i + 2], 16).map_err(|e| e.to_string()))
                .collect::<Result<Vec<u8>, String>>()?
        } else {
            decode_base64(t).ok_or_else(|| {
                "expected 64 hex digits or the base64 of 32 bytes".to_string()
            })?
        };
        let key: [u8; 32] = bytes
            .try_into()
            .map_err(|b: Vec<u8>| format!("the key is {} bytes, not 32", b.len()))?;
        if key == [0; 32] {
            return Err("an all-zero key means \"signing off\" to the flight controller".into());
        }
        Ok(SigningKey(key))
    }

    /// Reads a key file (see [`SigningKey::parse`]); refuses one that group or others can read.
    pub fn from_file(path: &Path) -> Result<SigningKey, SigningKeyError> {
        let name = path.display().to_string();
        let io = |source| SigningKeyError::Io { path: name.clone(), source };
        let meta = std::fs::metadata(path).map_err(io)?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = meta.permissions().mode() & 0o777;
            if mode & 0o077 != 0 {
                return Err(SigningKeyError::Permissions { path: name, mode });
            }
        }
        #[cfg(not(unix))]
        let _ = meta;
        let text = std::fs::read_to_string(path).map_err(io)?;
        SigningKey::parse(&text).map_err(|reason| SigningKeyError::Format { path: name, reason })
    }

    /// The key as 64 lower-case hex digits (what a key file holds).
    pub fn to_hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }
}

/// Standard base64 (RFC 4648, `+/`, `=` padding optional); `None` on any other character.
fn decode_base64(s: &str) -> Option<Vec<u8>> {
    let s = s.trim_end_matches('=');
    let mut out = Vec::with_capacity(s.len() * 3 / 4);
    let (mut acc, mut bits) = (0u32, 0u32);
    for c in s.bytes() {
        let v = match c {
            b'A'..=b'Z' => c - b'A',
            b'a'..=b'z' => c - b'a' + 26,
            b'0'..=b'9' => c - b'0' + 52,
            b'+' => 62,
            b'/' => 63,
            _ => return None,
        };
        acc = (acc << 6) | u32::from(v);
        bits += 6;
        if bits >= 8 {
            bits -= 8;
            out.push((acc >> bits) as u8);
        }
    }
    Some(out)
}

/// The signing timestamp of a wall-clock time given as µs since the Unix epoch (0 before 2015).
pub fn timestamp_from_unix_us(unix_us: u64) -> u64 {
    unix_us.saturating_sub(SIGNING_EPOCH_UNIX_S * 1_000_000) / 10
}

/// The signing timestamp now, from the system clock.
pub fn now_timestamp() -> u64 {
    let us = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_micros() as u64);
    timestamp_from_unix_us(us)
}

/// The 6-byte signature of a frame whose link id and timestamp are already in place.
pub fn signature(key: &SigningKey, raw: &MAVLinkV2MessageRaw) -> [u8; 6] {
    let mut sig = [0u8; 6];
    raw.calculate_signature(&key.0, &mut sig);
    sig
}

/// Signs outgoing frames.
#[derive(Debug)]
pub struct Signer {
    key: SigningKey,
    link_id: u8,
    last_timestamp: u64,
}

impl Signer {
    /// A signer for `link_id` (ArduPilot's SETUP_SIGNING uses one link id per channel; any value
    /// works, the FC tracks each (link id, sysid, compid) stream separately).
    pub fn new(key: SigningKey, link_id: u8) -> Signer {
        Signer { key, link_id, last_timestamp: 0 }
    }

    /// The next timestamp: the wall clock `now`, or one more than the last if that is later.
    pub fn next_timestamp(&mut self, now: u64) -> u64 {
        self.last_timestamp = now.max(self.last_timestamp + 1);
        self.last_timestamp
    }

    /// Serializes `msg` into `raw` as a signed MAVLink 2 frame stamped `now` (a signing
    /// timestamp, see [`now_timestamp`]).
    pub fn serialize_signed<M: Message>(&mut self, raw: &mut MAVLinkV2MessageRaw, header: MavHeader, msg: &M, now: u64) {
        raw.serialize_message_for_signing(header, msg);
        self.sign_serialized(raw, now);
    }

    /// Fills the signature block of a frame serialized with the signed flag set.
    pub fn sign_serialized(&mut self, raw: &mut MAVLinkV2MessageRaw, now: u64) {
        let ts = self.next_timestamp(now);
        *raw.signature_link_id_mut() = self.link_id;
        raw.signature_timestamp_bytes_mut().copy_from_slice(&ts.to_le_bytes()[..6]);
        let sig = signature(&self.key, raw);
        raw.signature_value_mut().copy_from_slice(&sig);
    }
}

/// What [`Verifier::check`] made of a frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// Signed with our key, newer than anything seen on its stream.
    Valid,
    /// MAVLink 1, or MAVLink 2 without a signature.
    Unsigned,
    /// The signature does not match the key (another key, or altered bytes).
    BadSignature,
    /// Correctly signed but not newer than the stream's last timestamp (a replay), or a new
    /// stream too far in the past.
    Replayed,
}

#[derive(Debug, Clone, Copy)]
struct Stream {
    key: (u8, u8, u8),
    timestamp: u64,
    used: u64,
}

/// Verifies incoming frames against one key, tracking the timestamp of each stream.
#[derive(Debug)]
pub struct Verifier {
    key: SigningKey,
    streams: heapless::Vec<Stream, MAX_STREAMS>,
    /// The newest timestamp known: the wall clock or any valid frame's, whichever is later.
    newest: u64,
    uses: u64,
}

impl Verifier {
    /// A verifier for `key`.
    pub fn new(key: SigningKey) -> Verifier {
        Verifier { key, streams: heapless::Vec::new(), newest: 0, uses: 0 }
    }

    /// Checks a MAVLink 2 frame (`now`: the wall clock as a signing timestamp). Only a
    /// [`Verdict::Valid`] frame advances its stream's timestamp.
    pub fn check(&mut self, raw: &MAVLinkV2MessageRaw, now: u64) -> Verdict {
        if raw.incompatibility_flags() & IFLAG_SIGNED == 0 {
            return Verdict::Unsigned;
        }
        if signature(&self.key, raw) != raw.signature_value() {
            return Verdict::BadSignature;
        }
        self.newest = self.newest.max(now);
        let ts = raw.signature_timestamp();
        let id = (raw.signature_link_id(), raw.system_id() as u8, raw.component_id());
        self.uses += 1;
        let uses = self.uses;
        if let Some(s) = self.streams.iter_mut().find(|s| s.key == id) {
            if ts <= s.timestamp {
                return Verdict::Replayed;
            }
            s.timestamp = ts;
            s.used = uses;
        } else {
            if ts + NEW_STREAM_SLACK < self.newest {
                return Verdict::Replayed;
            }
            let s = Stream { key: id, timestamp: ts, used: uses };
            if self.streams.is_full() {
                // Forget the least recently used stream (a full table means many senders).
                if let Some(i) = (0..self.streams.len()).min_by_key(|&i| self.streams[i].used) {
                    self.streams[i] = s;
                }
            } else {
                let _ = self.streams.push(s);
            }
        }
        self.newest = self.newest.max(ts);
        Verdict::Valid
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::ardupilotmega as apm;

    fn key(b: u8) -> SigningKey {
        SigningKey([b; 32])
    }

    fn heartbeat(signer: Option<&mut Signer>, sysid: u8, now: u64) -> MAVLinkV2MessageRaw {
        let msg = apm::MavMessage::HEARTBEAT(apm::HEARTBEAT_DATA::DEFAULT);
        let header = MavHeader { system_id: u32::from(sysid), component_id: 1, sequence: 0 };
        let mut raw = MAVLinkV2MessageRaw::new();
        match signer {
            Some(s) => s.serialize_signed(&mut raw, header, &msg, now),
            None => raw.serialize_message(header, &msg),
        }
        raw
    }

    #[test]
    fn keys_parse_from_hex_and_base64_and_bad_ones_are_refused() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";
        let k = SigningKey::parse(&format!("  {hex}\n")).unwrap();
        assert_eq!(k.0[1], 0x11);
        assert_eq!(k.to_hex(), hex);
        // The same 32 bytes in base64, with and without padding.
        let b64 = "ABEiM0RVZneImaq7zN3u/wARIjNEVWZ3iJmqu8zd7v8=";
        assert_eq!(SigningKey::parse(b64).unwrap(), k);
        assert_eq!(SigningKey::parse(b64.trim_end_matches('=')).unwrap(), k);
        assert!(SigningKey::parse("abcd").unwrap_err().contains("not 32"));
        assert!(SigningKey::parse("not a key!").unwrap_err().contains("hex"));
        assert!(SigningKey::parse(&"0".repeat(64)).unwrap_err().contains("signing off"));
        assert_eq!(format!("{k:?}"), "SigningKey(<32 bytes>)");
    }

    #[test]
    fn a_key_file_readable_by_others_is_refused() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("gril-key-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("key");
        std::fs::write(&p, key(7).to_hex()).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = SigningKey::from_file(&p).unwrap_err();
        assert!(e.to_string().contains("chmod 600"), "{e}");
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(SigningKey::from_file(&p).unwrap(), key(7));
        std::fs::write(&p, "zz").unwrap();
        assert!(matches!(SigningKey::from_file(&p), Err(SigningKeyError::Format { .. })));
        assert!(matches!(SigningKey::from_file(&dir.join("none")), Err(SigningKeyError::Io { .. })));
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn timestamps_count_from_2015_in_10_us_units() {
        assert_eq!(timestamp_from_unix_us(SIGNING_EPOCH_UNIX_S * 1_000_000 + 25), 2);
        assert_eq!(timestamp_from_unix_us(5), 0);
        let mut s = Signer::new(key(1), 0);
        assert_eq!(s.next_timestamp(100), 100);
        assert_eq!(s.next_timestamp(100), 101, "never repeats");
        assert_eq!(s.next_timestamp(50), 102, "never runs backwards");
        assert_eq!(s.next_timestamp(500), 500);
    }

    #[test]
    fn the_verifier_accepts_good_frames_and_names_every_bad_one() {
        let now = 1_000_000_000;
        let mut tx = Signer::new(key(3), 5);
        let mut rx = Verifier::new(key(3));
        let a = heartbeat(Some(&mut tx), 1, now);
        let b = heartbeat(Some(&mut tx), 1, now);
        assert_eq!(a.signature_link_id(), 5);
        assert_eq!(rx.check(&a, now), Verdict::Valid);
        assert_eq!(rx.check(&b, now), Verdict::Valid);
        // The same frame again, or an older one of the stream: a replay.
        assert_eq!(rx.check(&b, now), Verdict::Replayed);
        assert_eq!(rx.check(&a, now), Verdict::Replayed);
        // Unsigned, another key, one altered byte.
        assert_eq!(rx.check(&heartbeat(None, 1, now), now), Verdict::Unsigned);
        let mut other = Signer::new(key(4), 5);
        assert_eq!(rx.check(&heartbeat(Some(&mut other), 1, now + 10), now), Verdict::BadSignature);
        let mut c = heartbeat(Some(&mut tx), 1, now);
        c.as_mut_slice()[10] ^= 1; // the first payload byte
        assert_eq!(rx.check(&c, now), Verdict::BadSignature);
        // Another system is another stream, with its own timestamps...
        let mut tx2 = Signer::new(key(3), 5);
        assert_eq!(rx.check(&heartbeat(Some(&mut tx2), 2, now), now), Verdict::Valid);
        // ...but a new stream more than a minute in the past is refused.
        let mut old = Signer::new(key(3), 9);
        let stale = heartbeat(Some(&mut old), 1, now - NEW_STREAM_SLACK - 100);
        assert_eq!(rx.check(&stale, now), Verdict::Replayed);
    }

    #[test]
    fn the_stream_table_stays_bounded() {
        let now = 5_000_000_000;
        let mut rx = Verifier::new(key(8));
        for sys in 1..=(MAX_STREAMS as u8 + 10) {
            let mut tx = Signer::new(key(8), 0);
            assert_eq!(rx.check(&heartbeat(Some(&mut tx), sys, now), now), Verdict::Valid);
        }
        assert_eq!(rx.streams.len(), MAX_STREAMS);
    }
}
