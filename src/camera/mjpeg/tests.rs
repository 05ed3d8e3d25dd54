use super::*;
use crate::camera::preprocess::{encode_jpeg, synthetic_scene};
use crate::camera::spawn_capture;
use std::net::TcpListener;
use std::sync::atomic::AtomicUsize;
use std::sync::Arc;

const HEAD: &[u8] = b"HTTP/1.1 200 OK\r\nContent-Type: multipart/x-mixed-replace; boundary=grilframe\r\nCache-Control: no-cache\r\n\r\n";

fn part(seq: u64, t: &str, body: &[u8], with_len: bool) -> Vec<u8> {
    let mut v = Vec::new();
    v.extend_from_slice(b"--grilframe\r\nContent-Type: image/jpeg\r\n");
    if with_len {
        v.extend_from_slice(format!("Content-Length: {}\r\n", body.len()).as_bytes());
    }
    v.extend_from_slice(format!("X-Timestamp: {t}\r\nX-Frame-Seq: {seq}\r\n\r\n").as_bytes());
    v.extend_from_slice(body);
    v.extend_from_slice(b"\r\n");
    v
}

fn bodies() -> Vec<Vec<u8>> {
    // Bodies that contain CR/LF, dashes and bytes that look like a boundary prefix.
    vec![
        b"\xff\xd8first\r\n--grilfram\xff\xd9".to_vec(),
        b"second body\r\n\r\n-".to_vec(),
        vec![0xAB; 3000],
    ]
}

fn stream(with_len: bool) -> Vec<u8> {
    let mut s = HEAD.to_vec();
    for (i, b) in bodies().iter().enumerate() {
        s.extend(part(
            10 + i as u64,
            &format!("{}.{:06}", 5 + i, 250_000),
            b,
            with_len,
        ));
    }
    s
}

fn drain(p: &mut MultipartParser, out: &mut Vec<(PartInfo, Vec<u8>)>) {
    while let Some((info, body)) = p.next_part().unwrap() {
        out.push((info, body.to_vec()));
    }
}

fn parse_in_chunks(data: &[u8], chunk: usize) -> (Vec<(PartInfo, Vec<u8>)>, MultipartParser) {
    let mut p = MultipartParser::new();
    let mut out = Vec::new();
    for c in data.chunks(chunk.max(1)) {
        p.feed(c);
        drain(&mut p, &mut out);
    }
    (out, p)
}

fn check(parts: &[(PartInfo, Vec<u8>)], n: usize) {
    let b = bodies();
    assert_eq!(parts.len(), n, "parts: {parts:?}");
    for (i, (info, body)) in parts.iter().enumerate() {
        assert_eq!(info.seq, Some(10 + i as u64));
        assert_eq!(info.timestamp_s, Some(5.25 + i as f64));
        assert!(info.is_jpeg);
        assert_eq!(body, &b[i]);
    }
}

#[test]
fn parses_whole_and_split_streams() {
    let data = stream(true);
    for chunk in [data.len(), 1, 2, 3, 7, 64, 1000] {
        let (parts, p) = parse_in_chunks(&data, chunk);
        check(&parts, 3);
        assert_eq!(p.skipped_bytes, 0, "chunk {chunk}");
    }
}

#[test]
fn parses_without_content_length() {
    let mut data = stream(false);
    // The last part only ends when the next boundary shows up.
    data.extend_from_slice(b"--grilframe\r\n");
    for chunk in [data.len(), 1, 5, 333] {
        let (parts, _) = parse_in_chunks(&data, chunk);
        check(&parts, 3);
    }
}

#[test]
fn skips_garbage_between_parts() {
    let b = bodies();
    let mut data = HEAD.to_vec();
    data.extend_from_slice(b"garbage before the first boundary \x00\x01\x02\r\n");
    data.extend(part(10, "5.250000", &b[0], true));
    data.extend_from_slice(b"\r\n#### line noise ####\r\n-- -grilfram\r\n");
    data.extend(part(11, "6.250000", &b[1], true));
    data.extend(part(12, "7.250000", &b[2], true));
    for chunk in [data.len(), 1, 4, 50] {
        let (parts, p) = parse_in_chunks(&data, chunk);
        check(&parts, 3);
        assert!(p.skipped_bytes > 20, "{}", p.skipped_bytes);
    }
}

#[test]
fn bad_content_length_drops_the_part_only() {
    let b = bodies();
    let mut data = HEAD.to_vec();
    data.extend_from_slice(
        b"--grilframe\r\nContent-Type: image/jpeg\r\nContent-Length: lots\r\n\r\nxxxx\r\n",
    );
    data.extend(part(10, "5.250000", &b[0], true));
    let (parts, p) = parse_in_chunks(&data, 9);
    assert_eq!(parts.len(), 1);
    assert_eq!(parts[0].1, b[0]);
    assert_eq!(p.bad_parts, 1);
}

#[test]
fn random_garbage_never_panics() {
    // A fixed-seed byte soup with boundaries sprinkled in.
    let mut x: u64 = 0x9E3779B97F4A7C15;
    let mut data = HEAD.to_vec();
    for i in 0..20_000 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        data.push((x & 0xFF) as u8);
        if i % 1500 == 0 {
            data.extend_from_slice(b"\r\n--grilframe\r\nContent-Length: 99999999999\r\n\r\n");
        }
        if i % 2100 == 0 {
            data.extend_from_slice(b"\r\n--grilframe\r\nX-Frame-Seq: x\r\n\r\n");
        }
    }
    let (_parts, _p) = parse_in_chunks(&data, 17);
}

#[test]
fn http_errors() {
    let mut p = MultipartParser::new();
    p.feed(b"HTTP/1.1 404 Not Found\r\nContent-Type: text/html\r\n\r\n");
    assert!(matches!(p.next_part(), Err(CameraError::Http(m)) if m.contains("404")));
    let mut p = MultipartParser::new();
    p.feed(b"HTTP/1.1 200 OK\r\nContent-Type: image/jpeg\r\nContent-Length: 3\r\n\r\nabc");
    assert!(matches!(p.next_part(), Err(CameraError::Http(m)) if m.contains("multipart")));
    let mut p = MultipartParser::new();
    p.feed(b"not http at all\r\n\r\n");
    assert!(matches!(p.next_part(), Err(CameraError::Http(_))));
}

#[test]
fn boundary_variants() {
    assert_eq!(
        boundary_of(b"multipart/x-mixed-replace; boundary=grilframe").unwrap(),
        b"grilframe"
    );
    assert_eq!(
        boundary_of(b"multipart/x-mixed-replace;boundary=\"--myboundary\"").unwrap(),
        b"myboundary"
    );
    assert_eq!(
        boundary_of(b"Multipart/X-Mixed-Replace; charset=x; BOUNDARY=b1").unwrap(),
        b"b1"
    );
    assert!(boundary_of(b"image/jpeg").is_none());
    assert!(boundary_of(b"multipart/x-mixed-replace").is_none());
    // A body that uses the declared-with-dashes boundary.
    let mut p = MultipartParser::with_boundary(b"--myboundary");
    p.feed(b"--myboundary\r\nContent-Length: 2\r\n\r\nhi\r\n--myboundary\r\n");
    let (info, body) = p.next_part().unwrap().unwrap();
    assert_eq!(body, b"hi");
    assert_eq!(info.seq, None);
}

#[test]
fn urls() {
    assert_eq!(
        parse_http_url("http://127.0.0.1:5600/stream").unwrap(),
        ("127.0.0.1".into(), 5600, "/stream".into())
    );
    assert_eq!(
        parse_http_url("http://cam.local").unwrap(),
        ("cam.local".into(), 80, "/".into())
    );
    assert!(matches!(
        parse_http_url("rtsp://x/y"),
        Err(CameraError::Config(_))
    ));
    assert!(matches!(
        parse_http_url("http://x:notaport/"),
        Err(CameraError::Config(_))
    ));
}

/// A one-shot server: serves `conns` connections, each with `frames` parts (the second part of
/// the first connection is a corrupt JPEG), then closes it.
fn serve(conns: usize, frames: u64) -> (String, std::thread::JoinHandle<()>) {
    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/stream", listener.local_addr().unwrap());
    let good = encode_jpeg(&synthetic_scene(96, 72, 1), 96, 72, 85).unwrap();
    let h = std::thread::spawn(move || {
        let mut seq = 0u64;
        for c in 0..conns {
            let Ok((mut s, _)) = listener.accept() else {
                return;
            };
            let mut req = [0u8; 1024];
            let _ = s.read(&mut req);
            let _ = s.write_all(HEAD);
            for f in 0..frames {
                let body: &[u8] = if c == 0 && f == 1 {
                    b"\xff\xd8\xff\xe0 broken jpeg"
                } else {
                    &good
                };
                let _ = s.write_all(&part(seq, &format!("{}.{:06}", seq, 500_000), body, true));
                seq += 1;
                std::thread::sleep(Duration::from_millis(5));
            }
        }
    });
    (url, h)
}

#[test]
fn source_reads_frames_skips_bad_jpeg_and_reconnects() {
    let (url, server) = serve(2, 4);
    let timing = MjpegTiming {
        read_timeout_s: 0.05,
        stall_timeout_s: 1.0,
        backoff_initial_s: 0.02,
        backoff_max_s: 0.1,
    };
    let mut src = MjpegSource::new(&url, 96, 72, 48, 36, timing).unwrap();
    let mut frame = Frame::new(48, 36);
    let mut seqs = Vec::new();
    let (mut decode_errors, mut disconnects) = (0, 0);
    let t0 = Instant::now();
    while seqs.len() < 7 && t0.elapsed() < Duration::from_secs(10) {
        match src.next_frame(&mut frame) {
            Ok(()) => {
                assert!((frame.capture_time_s - (frame.seq as f64 + 0.5)).abs() < 1e-9);
                assert!(frame.received_mono_s > 0.0);
                assert!(frame.rgb.iter().any(|&b| b != 0));
                seqs.push(frame.seq);
            }
            Err(CameraError::Decode(_)) => decode_errors += 1,
            Err(CameraError::Disconnected(_)) => disconnects += 1,
            Err(CameraError::Timeout) => {}
            Err(e) => panic!("unexpected {e}"),
        }
    }
    assert_eq!(seqs, vec![0, 2, 3, 4, 5, 6, 7]);
    assert_eq!(decode_errors, 1);
    assert!(disconnects >= 1);
    server.join().unwrap();
}

#[test]
fn capture_thread_over_tcp() {
    let (url, server) = serve(1, 3);
    let timing = MjpegTiming {
        read_timeout_s: 0.05,
        stall_timeout_s: 1.0,
        backoff_initial_s: 0.02,
        backoff_max_s: 0.05,
    };
    let src = MjpegSource::new(&url, 96, 72, 32, 32, timing).unwrap();
    let cap = spawn_capture(Box::new(src), 32, 32).unwrap();
    let mut frame = Frame::new(32, 32);
    let t0 = Instant::now();
    let mut last = None;
    while t0.elapsed() < Duration::from_secs(5) {
        if cap
            .latest()
            .wait_newer(&mut frame, Duration::from_millis(100))
        {
            last = Some(frame.seq);
            if frame.seq == 2 {
                break;
            }
        }
    }
    assert_eq!(last, Some(2));
    server.join().unwrap();
    // The server is gone: the source keeps retrying, counting stream errors, without ending.
    std::thread::sleep(Duration::from_millis(200));
    let s = cap.latest().stats();
    assert_eq!(s.decode_errors, 1);
    assert!(s.stream_errors >= 1, "{s:?}");
    assert!(!s.ended);
    cap.stop();
}

#[cfg(feature = "sitl")]
#[test]
fn reads_the_simulator_camera_server() {
    use gril_sim::camera_server::{CameraServer, EncodedFrame};
    let server = CameraServer::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/stream", server.local_addr());
    let jpeg = encode_jpeg(&synthetic_scene(64, 48, 5), 64, 48, 85).unwrap();
    let timing = MjpegTiming {
        read_timeout_s: 0.05,
        ..Default::default()
    };
    let mut src = MjpegSource::new(&url, 64, 48, 64, 48, timing).unwrap();
    let mut frame = Frame::new(64, 48);
    let t0 = Instant::now();
    let mut got = None;
    let mut k = 0u64;
    while got.is_none() && t0.elapsed() < Duration::from_secs(5) {
        server.publish(EncodedFrame {
            seq: k,
            t_s: 1.25 + k as f64,
            jpeg: jpeg.clone(),
        });
        k += 1;
        match src.next_frame(&mut frame) {
            Ok(()) => got = Some((frame.seq, frame.capture_time_s)),
            Err(CameraError::Timeout | CameraError::Disconnected(_)) => {}
            Err(e) => panic!("{e}"),
        }
    }
    let (seq, t) = got.expect("no frame from the simulator's camera server");
    assert!((t - (1.25 + seq as f64)).abs() < 1e-6, "{seq} {t}");
}

/// A server whose every connection sends `prefix`, then `chunk` every 10 ms until the client
/// goes away; returns the URL and a connection counter.
fn trickle_server(prefix: Vec<u8>, chunk: Vec<u8>) -> (String, Arc<AtomicUsize>) {

    let listener = TcpListener::bind("127.0.0.1:0").unwrap();
    let url = format!("http://{}/stream", listener.local_addr().unwrap());
    let conns = Arc::new(AtomicUsize::new(0));
    let c2 = Arc::clone(&conns);
    std::thread::spawn(move || {
        for s in listener.incoming() {
            let Ok(mut s) = s else { return };
            c2.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let (prefix, chunk) = (prefix.clone(), chunk.clone());
            std::thread::spawn(move || {
                let mut req = [0u8; 1024];
                let _ = s.read(&mut req);
                if s.write_all(&prefix).is_err() {
                    return;
                }
                while s.write_all(&chunk).is_ok() {
                    std::thread::sleep(Duration::from_millis(10));
                }
            });
        }
    });
    (url, conns)
}

/// Drives `src` for `secs`: (frames, "no frame" disconnects, longest single call).
fn drive(src: &mut MjpegSource, secs: f64) -> (usize, usize, Duration) {
    let mut frame = Frame::new(48, 36);
    let (mut frames, mut stalls, mut longest) = (0, 0, Duration::ZERO);
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < secs {
        let t = Instant::now();
        match src.next_frame(&mut frame) {
            Ok(()) => frames += 1,
            Err(CameraError::Disconnected(m)) if m.contains("no frame") => stalls += 1,
            Err(_) => {}
        }
        longest = longest.max(t.elapsed());
    }
    (frames, stalls, longest)
}

fn stall_timing() -> MjpegTiming {
    MjpegTiming { read_timeout_s: 0.05, stall_timeout_s: 0.4, backoff_initial_s: 0.02, backoff_max_s: 0.05 }
}

#[test]
fn bytes_that_never_complete_a_frame_trip_the_stall_watchdog() {
    // A part that announces a huge Content-Length, then a trickle that never completes it; and a
    // stream with no boundary at all.
    let mut lying = HEAD.to_vec();
    lying.extend_from_slice(b"--grilframe\r\nContent-Type: image/jpeg\r\nContent-Length: 900000000\r\n\r\n");
    for prefix in [lying, HEAD.to_vec()] {
        let (url, conns) = trickle_server(prefix, b"\x00\x11garbage".to_vec());
        let mut src = MjpegSource::new(&url, 96, 72, 48, 36, stall_timing()).unwrap();
        let (frames, stalls, longest) = drive(&mut src, 1.5);
        assert_eq!(frames, 0);
        // Reconnected for want of frames although bytes kept coming.
        assert!(stalls >= 2, "{stalls} stall reconnects");
        assert!(conns.load(std::sync::atomic::Ordering::SeqCst) >= 2);
        // Every call returns within about a read timeout, so a stop request is seen.
        assert!(longest < Duration::from_millis(300), "{longest:?}");
    }
}

#[test]
fn a_camera_of_half_frames_is_bad_frames_then_a_reconnect() {
    let good = encode_jpeg(&synthetic_scene(96, 72, 1), 96, 72, 85).unwrap();
    let half = good[..good.len() / 2].to_vec();
    let (url, _conns) = trickle_server(HEAD.to_vec(), part(1, "1.0", &half, true));
    let mut src = MjpegSource::new(&url, 96, 72, 48, 36, stall_timing()).unwrap();
    let mut frame = Frame::new(48, 36);
    let (mut decode_errors, mut frames, mut stalls) = (0, 0, 0);
    let t0 = Instant::now();
    while t0.elapsed().as_secs_f64() < 1.0 {
        match src.next_frame(&mut frame) {
            Ok(()) => frames += 1,
            Err(CameraError::Decode(m)) => {
                assert!(m.contains("end-of-image"), "{m}");
                decode_errors += 1;
            }
            Err(CameraError::Disconnected(m)) if m.contains("no frame") => stalls += 1,
            Err(_) => {}
        }
    }
    assert_eq!(frames, 0);
    assert!(decode_errors > 10, "{decode_errors}");
    assert!(stalls >= 1, "{stalls}");
}

/// Found by fuzz/ mjpeg_frame: a non-ASCII character across the 9th byte of a Content-Type
/// parameter panicked the parser (a str slice inside a character). Every reproducer in
/// fuzz/regressions/mjpeg_frame/ (first byte: the fuzzer's chunk size) now parses without a
/// panic.
#[test]
fn fuzzer_found_streams_do_not_panic_the_parser() {
    assert!(boundary_of("multipart/x-mixed-replace; boundaryə=frame".as_bytes()).is_none());
    assert!(boundary_of("multipart/x-mixed-replace; ə".as_bytes()).is_none());
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions/mjpeg_frame");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let bytes = std::fs::read(entry.unwrap().path()).unwrap();
        let Some((&chunk, stream)) = bytes.split_first() else { continue };
        let mut p = MultipartParser::new();
        let mut pre = Preprocessor::new(224, 224, 96, 96);
        let mut out = vec![0u8; 96 * 96 * 3];
        for piece in stream.chunks(usize::from(chunk).max(1) * 7) {
            p.feed(piece);
            while let Ok(Some((_, jpeg))) = p.next_part() {
                let _ = pre.process(jpeg, &mut out);
            }
        }
        n += 1;
    }
    assert!(n >= 1);
}
