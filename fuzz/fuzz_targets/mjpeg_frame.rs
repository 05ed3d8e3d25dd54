//! The camera path: the MJPEG multipart parser (HTTP response, boundaries, part headers,
//! Content-Length) fed in chunks, then every JPEG part decoded and resized into the model's
//! 96 x 96 input, as the pilot's capture thread does. The first byte sets the chunk size.
#![no_main]
use gril_pilot::camera::mjpeg::MultipartParser;
use gril_pilot::camera::Preprocessor;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&chunk, stream)) = data.split_first() else { return };
    let chunk = usize::from(chunk).max(1) * 7;
    let mut parser = MultipartParser::new();
    let mut pre = Preprocessor::new(224, 224, 96, 96);
    let mut out = vec![0u8; 96 * 96 * 3];
    for piece in stream.chunks(chunk) {
        parser.feed(piece);
        loop {
            match parser.next_part() {
                Ok(Some((info, jpeg))) => {
                    if info.is_jpeg {
                        let _ = pre.process(jpeg, &mut out);
                    }
                }
                Ok(None) => break,
                Err(_) => return, // a refused response: the source reconnects
            }
        }
        assert!(parser.buffered() <= 64 * 1024 * 1024, "the parser buffers without bound");
    }
});
