//! The model loader: arbitrary bytes as an ONNX model (protobuf decode, tract's graph
//! building, the model contract: inputs, outputs, metadata, the int8 rewrite). It must refuse
//! without crashing; a model that loads must run one frame.
//!
//! tract's importer panics on some malformed graphs (an axis beyond the rank in ReduceMean,
//! found here; a dangling output name, found here and now refused by the contract check): the
//! loader catches a panic inside the importer and refuses the model with an error. So this
//! target lets a panic unwind (libfuzzer-sys's hook would abort at once) and counts as a crash
//! only what gets past the loader.
#![no_main]
use gril_pilot::policy::{Policy, PolicyOptions};
use libfuzzer_sys::fuzz_target;

static QUIET: std::sync::Once = std::sync::Once::new();

fuzz_target!(|data: &[u8]| {
    QUIET.call_once(|| std::panic::set_hook(Box::new(|_| {})));
    if let Ok(mut p) = Policy::from_bytes(data, "fuzz.onnx", PolicyOptions::default()) {
        let (h, w) = p.input_hw();
        if h * w <= 256 * 256 {
            let frame = vec![128u8; (h * w * 3) as usize];
            let _ = p.infer(&frame);
        }
    }
});
