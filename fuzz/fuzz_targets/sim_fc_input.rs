//! The simulator's MAVLink input: whatever a client sends (framed by the mavlink crate as the
//! FC server reads it) goes to gril-sim's ArduCopter-like flight stack, which steps on; a
//! client sending garbage must not stop the world (no panic, no NaN in the vehicle state).
#![no_main]
use gril_sim::fc::FlightStack;
use gril_sim::vehicle::FlatGround;
use libfuzzer_sys::fuzz_target;
use mavlink::dialects::ardupilotmega::MavMessage;
use nalgebra::Vector3;

fuzz_target!(|data: &[u8]| {
    let mut fc = FlightStack::new(1, Vector3::new(0.0, 0.0, 0.0), 0.0, 0.0);
    let ground = FlatGround::default();
    let mut reader = mavlink::MavlinkReader::new(data);
    let mut now_s = 0.0;
    loop {
        match reader.read_any_message::<MavMessage>() {
            Ok((hdr, msg)) => {
                fc.handle(&hdr, &msg, now_s);
                let _ = fc.take_signing_key();
                fc.step(0.01, &ground, now_s);
                now_s += 0.01;
                let _ = fc.drain_outgoing();
            }
            Err(mavlink::error::MessageReadError::Io(_)) => break,
            Err(_) => {}
        }
    }
    for _ in 0..20 {
        fc.step(0.01, &ground, now_s);
        now_s += 0.01;
    }
    let s = fc.state();
    assert!(s.pos_ned.iter().all(|v| v.is_finite()), "vehicle position went non-finite");
});
