//! The pilot's MAVLink receive path (framing, CRC, MAVLink 1 and 2, signature check, takeover
//! latch, FC-id lock, source filter, telemetry), fed an arbitrary byte stream. The first byte
//! picks the link's options: signing on/off, require_signed, learned or fixed FC ids, latch armed.
#![no_main]
use gril_pilot::link::fuzzing::RxHarness;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&opts, stream)) = data.split_first() else { return };
    let key = (opts & 1 != 0).then_some([0x5a; 32]);
    let mut rx = RxHarness::new(key, opts & 2 != 0, opts & 4 != 0, (opts & 8 != 0).then_some(20));
    rx.feed(stream);
    let t = rx.telemetry();
    // Whatever came, the telemetry holds only values the link parsed (no NaN from nowhere is
    // checked by the pilot's gate; here: the state stays consistent).
    if let Some(ids) = rx.fc_ids() {
        assert!(ids.0 != 0 && ids.1 != 0, "FC ids locked to broadcast: {ids:?}");
    }
    let _ = (t, rx.stopped());
});
