//! Steady-state heap allocations of the per-frame path (policy inference, JPEG decode + resize,
//! latest-frame hand-over), counted with a global allocator on the test's own thread.
//! Run with `--nocapture` to see the figures.


use gril_pilot::camera::preprocess::{encode_jpeg, synthetic_scene};
use gril_pilot::camera::{Frame, LatestFrame, Preprocessor};
use gril_pilot::policy::testmodel::{build_test_model, TestModelSpec};
use gril_pilot::policy::{Method, Policy, PolicyOptions};

#[path = "common/counting_alloc.rs"]
mod counting_alloc;
use counting_alloc::counts;

/// (allocations, bytes) made on this thread by `f`.
fn count(f: impl FnOnce()) -> (u64, u64) {
    let (a0, b0) = counts();
    f();
    let (a1, b1) = counts();
    (a1 - a0, b1 - b0)
}

const TICKS: u64 = 300;

#[test]
fn latest_frame_hand_over_does_not_allocate() {
    let slot = LatestFrame::new(224, 224);
    let mut producer = Frame::new(224, 224);
    let mut consumer = Frame::new(224, 224);
    let (allocs, _) = count(|| {
        for i in 0..TICKS {
            producer.seq = i;
            slot.publish(&mut producer);
            if i % 3 != 0 {
                assert!(slot.take_newer(&mut consumer));
            }
        }
    });
    assert_eq!(
        allocs, 0,
        "publish/take_newer allocated {allocs} times over {TICKS} ticks"
    );
}

#[test]
fn policy_inference_allocations_per_frame() {
    for (h, w) in [(64u32, 64u32), (224, 224)] {
        let spec = TestModelSpec::new(Method::Gril, h, w);
        let mut policy = Policy::from_bytes(
            &build_test_model(&spec),
            "alloc-test",
            PolicyOptions::default(),
        )
        .unwrap();
        let frame = synthetic_scene(w, h, 1);
        for _ in 0..20 {
            policy.infer(&frame).unwrap();
        }
        let (allocs, bytes) = count(|| {
            for _ in 0..TICKS {
                std::hint::black_box(policy.infer(&frame).unwrap());
            }
        });
        let per = allocs as f64 / TICKS as f64;
        println!(
            "policy.infer {h}x{w} ({} plan nodes): {per:.2} allocations, {:.0} bytes per frame",
            policy.node_count(),
            bytes as f64 / TICKS as f64
        );
        // Steady state: the same small number every frame (tract allocates each node's output
        // tensor and its Arc per run), never the thousands a rebuilt plan would cost. The bytes
        // are those intermediates (the test model's f32 cast of the image is 4x the frame).
        assert_eq!(
            allocs % TICKS,
            0,
            "allocations vary between frames: {allocs} over {TICKS}"
        );
        assert!(
            per <= 2.0 * policy.node_count() as f64 + 2.0,
            "{per} allocations per frame"
        );
    }
}

/// Warms `pre` on `jpeg`, then counts 50 decodes and 50 resizes: (decode allocations per frame,
/// decode bytes per frame, resize allocations per frame).
fn decode_and_resize_counts(pre: &mut Preprocessor, jpeg: &[u8], out: &mut [u8]) -> (f64, f64, f64) {
    for _ in 0..5 {
        pre.process(jpeg, out).unwrap();
    }
    let (dec_allocs, dec_bytes) = count(|| {
        for _ in 0..50 {
            pre.decode(jpeg).unwrap();
        }
    });
    let (res_allocs, _) = count(|| {
        for _ in 0..50 {
            pre.resize_decoded(out).unwrap();
        }
    });
    (dec_allocs as f64 / 50.0, dec_bytes as f64 / 50.0, res_allocs as f64 / 50.0)
}

#[test]
fn jpeg_decode_and_resize_allocations_per_frame() {
    let jpeg = encode_jpeg(&synthetic_scene(640, 480, 2), 640, 480, 85).unwrap();
    let mut pre = Preprocessor::new(640, 480, 224, 224);
    let mut out = vec![0u8; 224 * 224 * 3];
    let (dec_allocs, dec_bytes, res_allocs) = decode_and_resize_counts(&mut pre, &jpeg, &mut out);
    println!(
        "jpeg decode 640x480: {dec_allocs:.1} allocations ({dec_bytes:.0} bytes) per frame inside zune-jpeg; resize to 224x224: {res_allocs:.1} allocations per frame"
    );
    assert_eq!(res_allocs, 0.0, "resize allocated");
    // The decoder's own scratch (tables, one MCU row) is small next to the frame it decodes.
    assert!(dec_bytes < (640 * 480 * 3) as f64, "decode copies frame-sized buffers");

    // DCT-scaled decode (640x480 -> 160x120 for a 96 px model): the Rust side allocates only the
    // wrapper's small per-frame state; libjpeg's own pools come from libc's malloc, which this
    // counter does not see (a few per frame, freed at the end of the frame).
    let mut pre = Preprocessor::new(640, 480, 96, 96);
    pre.set_dct_min_ratio(3.0);
    let mut out = vec![0u8; 96 * 96 * 3];
    let (dec_allocs, dec_bytes, res_allocs) = decode_and_resize_counts(&mut pre, &jpeg, &mut out);
    println!(
        "jpeg decode 640x480 at 1/{} DCT scale: {dec_allocs:.1} Rust allocations ({dec_bytes:.0} bytes) per frame; resize 160x120 -> 96x96: {res_allocs:.1}",
        pre.last_dct_denominator()
    );
    assert_eq!(res_allocs, 0.0, "resize allocated");
    assert!(dec_bytes < (160 * 120 * 3) as f64, "scaled decode copies frame-sized buffers");
}
