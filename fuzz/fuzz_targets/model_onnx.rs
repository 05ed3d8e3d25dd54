//! The model loader: arbitrary bytes as an ONNX model (protobuf decode, tract's graph
//! building, the model contract: inputs, outputs, metadata, the int8 rewrite). It must refuse
//! without panicking; a model that loads must run one frame.
#![no_main]
use gril_pilot::policy::{Policy, PolicyOptions};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(mut p) = Policy::from_bytes(data, "fuzz.onnx", PolicyOptions::default()) {
        let (h, w) = p.input_hw();
        if h * w <= 256 * 256 {
            let frame = vec![128u8; (h * w * 3) as usize];
            let _ = p.infer(&frame);
        }
    }
});
