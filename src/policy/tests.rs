use super::testmodel::{
    build_test_model, build_test_model_proto, encode, set_metadata, value_info, TestModelSpec,
};
use super::*;

fn opts() -> PolicyOptions {
    PolicyOptions::default()
}

fn load(bytes: &[u8]) -> Result<Policy, PolicyError> {
    Policy::from_bytes(bytes, "test.onnx", opts())
}

/// A deterministic test frame with uneven channel means.
fn frame(h: u32, w: u32) -> Vec<u8> {
    let mut v = Vec::with_capacity((h * w * 3) as usize);
    for y in 0..h {
        for x in 0..w {
            v.push(((x * 7 + y * 3) % 256) as u8);
            v.push(((x * 2 + 40) % 256) as u8);
            v.push(((y * 5 + x) % 200) as u8);
        }
    }
    v
}

fn mixed_spec(method: Method) -> TestModelSpec {
    let mut s = TestModelSpec::new(method, 48, 64);
    s.action_weights = [
        [0.8, -1.2, 0.3, 2.0],
        [-0.5, 0.7, -1.9, 0.1],
        [1.5, 0.2, 0.6, -2.2],
    ];
    s.action_bias = [0.1, -0.2, 0.05, 0.3];
    s.gaze_weights = [[1.1, -0.4], [0.3, 2.1], [-1.7, 0.9]];
    s.gaze_bias = [-0.3, 0.2];
    s
}

#[test]
fn loads_and_matches_hand_computation() {
    for method in [Method::Gril, Method::Agil, Method::Bc, Method::Cgl] {
        let spec = mixed_spec(method);
        let mut p = load(&build_test_model(&spec)).unwrap();
        assert_eq!(p.input_hw(), (48, 64));
        assert_eq!(p.method(), method);
        assert_eq!(p.quantization(), Quantization::None);
        assert_eq!(p.has_gaze(), method.has_gaze());
        assert_eq!(p.metadata().input, "rgb8_nhwc_48x64");
        for k in 0..3u8 {
            let mut f = frame(48, 64);
            f.iter_mut().for_each(|b| *b = b.wrapping_add(k * 50));
            let out = p.infer(&f).unwrap();
            let (a, g) = spec.expected(&f);
            for j in 0..4 {
                assert!(
                    (out.action[j] as f64 - a[j]).abs() < 1e-5,
                    "{method} action[{j}]: {} vs {}",
                    out.action[j],
                    a[j]
                );
            }
            match (out.gaze, g) {
                (Some(og), Some(eg)) => {
                    for j in 0..2 {
                        assert!(
                            (og[j] as f64 - eg[j]).abs() < 1e-5,
                            "gaze[{j}]: {} vs {}",
                            og[j],
                            eg[j]
                        );
                    }
                }
                (None, None) => {}
                other => panic!("gaze presence mismatch: {other:?}"),
            }
            assert!(out.is_finite());
        }
    }
}

#[test]
fn constant_action_model_flies_forward_and_climbs() {
    let spec = TestModelSpec::constant_action(Method::Bc, 32, 32, [0.0, 0.4, 0.0, 0.6]);
    let mut p = load(&build_test_model(&spec)).unwrap();
    let out = p.infer(&frame(32, 32)).unwrap();
    assert!(out.action[0].abs() < 1e-6 && out.action[2].abs() < 1e-6);
    assert!((out.action[1] - 0.4f32.tanh()).abs() < 1e-6);
    assert!((out.action[3] - 0.6f32.tanh()).abs() < 1e-6);
    assert_eq!(out.gaze, None);
}

#[test]
fn nan_model_outputs_non_finite_values() {
    let mut spec = mixed_spec(Method::Gril);
    spec.nan_output = true;
    let mut p = load(&build_test_model(&spec)).unwrap();
    let out = p.infer(&frame(48, 64)).unwrap();
    assert!(out.action.iter().all(|v| v.is_nan()));
    assert!(out.gaze.unwrap().iter().all(|v| v.is_nan()));
    assert!(!out.is_finite());
}

#[test]
fn tract_activations_squash_nan() {
    // A NaN before the output activations of a float model comes out finite (-1 for tanh, 0 for
    // sigmoid) from tract 0.23's x86_64 kernels: the failsafe cannot rely on NaN reaching the
    // outputs. tract's aarch64 kernels let it through instead (seen under qemu-aarch64,
    // docs/arm.md), which the loop's non-finite check then catches. This pins both behaviours.
    // (int8 models run the heads in `ExactActivation`, the same on every CPU.)
    let mut spec = mixed_spec(Method::Gril);
    spec.nan_before_activation = true;
    let mut p = load(&build_test_model(&spec)).unwrap();
    let out = p.infer(&frame(48, 64)).unwrap();
    if cfg!(target_arch = "aarch64") {
        assert!(out.action.iter().chain(out.gaze.iter().flatten()).all(|v| v.is_nan()), "{out:?}");
        assert!(!out.is_finite());
        return;
    }
    assert!(out.is_finite(), "{out:?}");
    assert!(
        out.action.iter().all(|v| (*v + 1.0).abs() < 1e-5),
        "{out:?}"
    );
    assert!(out.gaze.unwrap().iter().all(|v| v.abs() < 1e-5), "{out:?}");
    let (a, g) = spec.expected(&frame(48, 64));
    assert_eq!(a, [-1.0; 4]);
    assert_eq!(g, Some([0.0; 2]));
}

#[test]
fn sha256_is_verified() {
    let bytes = build_test_model(&TestModelSpec::default());
    let good = sha256_hex(&bytes);
    let p = Policy::from_bytes(
        &bytes,
        "m.onnx",
        PolicyOptions {
            expected_sha256: Some(good.to_uppercase()),
            ..opts()
        },
    )
    .unwrap();
    assert_eq!(p.sha256(), good);
    let wrong = "0".repeat(64);
    let err = Policy::from_bytes(
        &bytes,
        "m.onnx",
        PolicyOptions {
            expected_sha256: Some(wrong.clone()),
            ..opts()
        },
    )
    .unwrap_err();
    let msg = err.to_string();
    assert!(matches!(err, PolicyError::HashMismatch { .. }), "{err}");
    assert!(msg.contains(&wrong) && msg.contains(&good), "{msg}");
    let err = Policy::from_bytes(
        &bytes,
        "m.onnx",
        PolicyOptions {
            expected_sha256: Some("abc".into()),
            ..opts()
        },
    )
    .unwrap_err();
    assert!(matches!(err, PolicyError::BadExpectedHash(_)), "{err}");
}

#[test]
fn load_from_file_and_missing_file() {
    let dir = std::env::temp_dir().join(format!("gril-policy-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("m.onnx");
    std::fs::write(&path, build_test_model(&TestModelSpec::default())).unwrap();
    let p = Policy::load(&path, opts()).unwrap();
    assert_eq!(p.path(), path.as_path());
    assert!(p.load_time_s() > 0.0);
    let err = Policy::load(dir.join("absent.onnx"), opts()).unwrap_err();
    assert!(matches!(err, PolicyError::Io { .. }), "{err}");
    assert!(err.to_string().contains("absent.onnx"));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn truncated_or_garbage_file_is_refused() {
    let bytes = build_test_model(&TestModelSpec::default());
    let err = load(&bytes[..bytes.len() / 2]).unwrap_err();
    assert!(matches!(err, PolicyError::Protobuf(_)), "{err}");
    let err = load(b"\x00\xffnot an onnx file at all\xff\xff\xff\xff").unwrap_err();
    assert!(matches!(err, PolicyError::Protobuf(_)), "{err}");
    let err = load(b"").unwrap_err();
    assert!(matches!(err, PolicyError::Protobuf(_)), "{err}");
}

#[test]
fn wrong_input_dtype_or_layout_is_refused() {
    use pb::tensor_proto::DataType;
    let spec = TestModelSpec::default();
    let mut proto = build_test_model_proto(&spec);
    proto.graph.as_mut().unwrap().input[0] = value_info("image", DataType::Float, &[1, 64, 64, 3]);
    let err = load(&encode(&proto)).unwrap_err();
    assert!(matches!(err, PolicyError::Input(_)), "{err}");
    assert!(err.to_string().contains("float, not uint8"), "{err}");

    let mut proto = build_test_model_proto(&spec);
    proto.graph.as_mut().unwrap().input[0] = value_info("image", DataType::Uint8, &[1, 3, 64, 64]);
    let err = load(&encode(&proto)).unwrap_err();
    assert!(matches!(err, PolicyError::Input(_)), "{err}");
    assert!(err.to_string().contains("[1, 3, 64, 64]"), "{err}");

    let mut proto = build_test_model_proto(&spec);
    proto.graph.as_mut().unwrap().input[0].name = "input".into();
    let err = load(&encode(&proto)).unwrap_err();
    assert!(matches!(err, PolicyError::Input(_)), "{err}");
}

#[test]
fn missing_or_wrong_outputs_are_refused() {
    use pb::tensor_proto::DataType;
    let spec = TestModelSpec::default();
    let mut proto = build_test_model_proto(&spec);
    proto
        .graph
        .as_mut()
        .unwrap()
        .output
        .retain(|o| o.name != "action");
    let err = load(&encode(&proto)).unwrap_err();
    assert!(matches!(err, PolicyError::MissingOutput("action")), "{err}");

    let mut proto = build_test_model_proto(&spec);
    proto.graph.as_mut().unwrap().output[0] = value_info("action", DataType::Double, &[1, 4]);
    let err = load(&encode(&proto)).unwrap_err();
    assert!(
        matches!(&err, PolicyError::Output { name, .. } if name == "action"),
        "{err}"
    );

    let mut proto = build_test_model_proto(&spec);
    proto.graph.as_mut().unwrap().output[0] = value_info("action", DataType::Float, &[1, 3]);
    let err = load(&encode(&proto)).unwrap_err();
    assert!(
        matches!(&err, PolicyError::Output { name, .. } if name == "action"),
        "{err}"
    );
}

#[test]
fn gaze_must_match_method() {
    let mut spec = TestModelSpec::new(Method::Bc, 32, 32);
    spec.with_gaze = true;
    let err = load(&build_test_model(&spec)).unwrap_err();
    assert!(
        matches!(
            err,
            PolicyError::GazeContract {
                method: Method::Bc,
                has_gaze: true
            }
        ),
        "{err}"
    );
    let mut spec = TestModelSpec::new(Method::Gril, 32, 32);
    spec.with_gaze = false;
    let err = load(&build_test_model(&spec)).unwrap_err();
    assert!(
        matches!(
            err,
            PolicyError::GazeContract {
                method: Method::Gril,
                has_gaze: false
            }
        ),
        "{err}"
    );
    assert!(err.to_string().contains("must have a `gaze` output"));
}

#[test]
fn metadata_is_checked() {
    let spec = TestModelSpec::default();
    let tamper = |key: &str, value: &str| {
        let mut proto = build_test_model_proto(&spec);
        set_metadata(&mut proto, key, value);
        load(&encode(&proto)).unwrap_err()
    };
    let err = tamper("gril.method", "dagger");
    assert!(
        matches!(
            err,
            PolicyError::BadMetadata {
                key: "gril.method",
                ..
            }
        ),
        "{err}"
    );
    let err = tamper("gril.action_order", "throttle,roll,pitch,yaw_rate");
    assert!(
        matches!(
            err,
            PolicyError::BadMetadata {
                key: "gril.action_order",
                ..
            }
        ),
        "{err}"
    );
    let err = tamper("gril.input", "rgb8_nhwc_224x224");
    assert!(
        matches!(
            err,
            PolicyError::BadMetadata {
                key: "gril.input",
                ..
            }
        ),
        "{err}"
    );
    let err = tamper("gril.quantization", "fp16");
    assert!(
        matches!(
            err,
            PolicyError::BadMetadata {
                key: "gril.quantization",
                ..
            }
        ),
        "{err}"
    );
    let err = tamper("gril.train_config", "not json");
    assert!(
        matches!(
            err,
            PolicyError::BadMetadata {
                key: "gril.train_config",
                ..
            }
        ),
        "{err}"
    );

    let mut proto = build_test_model_proto(&spec);
    proto.metadata_props.retain(|e| e.key != "gril.dataset");
    let err = load(&encode(&proto)).unwrap_err();
    assert!(
        matches!(err, PolicyError::MissingMetadata("gril.dataset")),
        "{err}"
    );

    let mut proto = build_test_model_proto(&spec);
    set_metadata(&mut proto, "gril.quantization", "int8");
    set_metadata(&mut proto, "other.key", "kept");
    let p = load(&encode(&proto)).unwrap();
    assert_eq!(p.quantization(), Quantization::Int8);
    assert_eq!(
        p.metadata().all.get("other.key").map(String::as_str),
        Some("kept")
    );
}

#[test]
fn expected_method_is_enforced() {
    let bytes = build_test_model(&TestModelSpec::default());
    let err = Policy::from_bytes(
        &bytes,
        "m",
        PolicyOptions {
            expect_method: Some("bc".into()),
            ..opts()
        },
    )
    .unwrap_err();
    assert!(
        matches!(&err, PolicyError::MethodMismatch { expected, found } if expected == "bc" && found == "gril"),
        "{err}"
    );
    Policy::from_bytes(
        &bytes,
        "m",
        PolicyOptions {
            expect_method: Some("gril".into()),
            ..opts()
        },
    )
    .unwrap();
    let err = Policy::from_bytes(
        &bytes,
        "m",
        PolicyOptions {
            expect_method: Some("x".into()),
            ..opts()
        },
    )
    .unwrap_err();
    assert!(matches!(err, PolicyError::BadMetadata { .. }), "{err}");
}

#[test]
fn wrong_frame_size_is_an_error() {
    let mut p = load(&build_test_model(&TestModelSpec::default())).unwrap();
    let err = p.infer(&[0u8; 10]).unwrap_err();
    assert!(
        matches!(
            err,
            PolicyError::FrameSize {
                expected: 12288,
                got: 10
            }
        ),
        "{err}"
    );
    // Still usable afterwards.
    p.infer(&frame(64, 64)).unwrap();
}

#[test]
fn two_threads_give_the_same_outputs() {
    let spec = mixed_spec(Method::Gril);
    let bytes = build_test_model(&spec);
    let mut a = load(&bytes).unwrap();
    let mut b = Policy::from_bytes(
        &bytes,
        "m",
        PolicyOptions {
            threads: 2,
            ..opts()
        },
    )
    .unwrap();
    let f = frame(48, 64);
    assert_eq!(a.infer(&f).unwrap(), b.infer(&f).unwrap());
}

/// A context model whose yaw follows its memory: constant pre-tanh yaw 0.8 (yaw 0.66, which sets
/// the memory) and a context weight of -1.6 on yaw (memory +1 turns the output to tanh(-0.8)).
fn context_spec() -> TestModelSpec {
    let mut s = mixed_spec(Method::Gril);
    s.action_weights = [[0.0; 4]; 3];
    s.action_bias = [0.1, 0.2, 0.8, 0.0];
    s.context_weights = Some(vec![[0.0, 0.5, -1.6, 0.0]]);
    s
}

#[test]
fn context_model_feeds_back_its_own_yaw_and_resets() {
    let spec = context_spec();
    let mut p = load(&build_test_model(&spec)).unwrap();
    assert_eq!(
        p.context_spec(),
        Some(ContextSpec {
            kind: ContextKind::TurnMemory,
            threshold: 0.25
        })
    );
    // Cleared after the load-time warm-up run.
    assert_eq!(p.context_value(), Some(0.0));
    let f = frame(48, 64);
    let mut ctx = 0.0f32;
    let mut seen = vec![];
    for _ in 0..4 {
        assert_eq!(p.context_value(), Some(ctx));
        let out = p.infer(&f).unwrap();
        let (a, _) = spec.expected_with_context(&f, ctx);
        for j in 0..4 {
            assert!(
                (out.action[j] as f64 - a[j]).abs() < 1e-5,
                "action[{j}] with context {ctx}"
            );
        }
        seen.push(out.action[2]);
        if out.action[2].abs() > 0.25 {
            ctx = out.action[2].signum();
        }
    }
    // 0 -> +0.66 (memory +1) -> tanh(-0.8) = -0.66 (memory -1) -> tanh(2.4) -> ...
    assert!(seen[0] > 0.6 && seen[1] < -0.6 && seen[2] > 0.9, "{seen:?}");
    p.reset_context();
    assert_eq!(p.context_value(), Some(0.0));
    let out = p.infer(&f).unwrap();
    assert!((out.action[2] as f64 - spec.expected_with_context(&f, 0.0).0[2]).abs() < 1e-5);
}

#[test]
fn image_only_models_have_no_context() {
    let mut p = load(&build_test_model(&mixed_spec(Method::Bc))).unwrap();
    assert_eq!(p.context_spec(), None);
    assert_eq!(p.context_value(), None);
    p.reset_context(); // no-op
    p.infer(&frame(48, 64)).unwrap();
    assert_eq!(p.context_value(), None);
}

#[test]
fn context_contract_is_checked() {
    use tract_onnx::pb::tensor_proto::DataType;
    let spec = context_spec();
    // Declared in the metadata but no such input.
    let mut proto = build_test_model_proto(&mixed_spec(Method::Gril));
    set_metadata(&mut proto, "gril.context", "turn_memory");
    set_metadata(&mut proto, "gril.context_threshold", "0.25");
    let e = load(&encode(&proto)).unwrap_err();
    assert!(matches!(e, PolicyError::Context(_)), "{e}");
    assert!(e.to_string().contains("no `context` input"), "{e}");
    // An input without the metadata.
    let mut proto = build_test_model_proto(&spec);
    proto.metadata_props.retain(|m| m.key != "gril.context");
    let e = load(&encode(&proto)).unwrap_err();
    assert!(e.to_string().contains("lack `gril.context`"), "{e}");
    // Unknown kind, missing or bad threshold.
    for (k, v, want) in [
        ("gril.context", "prev_action", "gril.context"),
        ("gril.context_threshold", "1.5", "(0, 1)"),
        ("gril.context_threshold", "NaN", "(0, 1)"),
    ] {
        let mut proto = build_test_model_proto(&spec);
        set_metadata(&mut proto, k, v);
        let e = load(&encode(&proto)).unwrap_err();
        assert!(e.to_string().contains(want), "{k}={v}: {e}");
    }
    let mut proto = build_test_model_proto(&spec);
    proto
        .metadata_props
        .retain(|m| m.key != "gril.context_threshold");
    let e = load(&encode(&proto)).unwrap_err();
    assert!(
        matches!(e, PolicyError::MissingMetadata("gril.context_threshold")),
        "{e}"
    );
    // Wrong type or shape of the context input.
    for (dt, dims, want) in [
        (DataType::Uint8, vec![1i64, 1], "not float32"),
        (DataType::Float, vec![1i64, 4], "not [1, 1]"),
    ] {
        let mut proto = build_test_model_proto(&spec);
        let g = proto.graph.as_mut().unwrap();
        let ix = g.input.iter().position(|i| i.name == "context").unwrap();
        g.input[ix] = value_info("context", dt, &dims);
        let e = load(&encode(&proto)).unwrap_err();
        assert!(e.to_string().contains(want), "{e}");
    }
}

#[test]
fn velocity_context_model_gets_the_body_velocity() {
    // Context [memory, forward / 4, right / 4]: pitch follows forward speed, roll the sideslip.
    let mut spec = mixed_spec(Method::Gril);
    spec.action_weights = [[0.0; 4]; 3];
    spec.action_bias = [0.0; 4];
    spec.context_weights = Some(vec![[0.0; 4], [0.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]]);
    let mut p = load(&build_test_model(&spec)).unwrap();
    assert_eq!(
        p.context_spec().unwrap().kind,
        ContextKind::TurnMemoryVelocity
    );
    let f = frame(48, 64);
    // Heading east, moving east at 2 m/s and south at 1 m/s: forward 0.5, right 0.25 (scaled).
    p.set_velocity(Some((-1.0, 2.0, std::f32::consts::FRAC_PI_2)));
    let out = p.infer(&f).unwrap();
    let (a, _) = spec.expected_with_contexts(&f, &[0.0, 0.5, 0.25]);
    assert!(
        (out.action[1] as f64 - a[1]).abs() < 1e-5 && (out.action[0] as f64 - a[0]).abs() < 1e-5,
        "{out:?}"
    );
    assert!((out.action[1] - 0.5f32.tanh()).abs() < 1e-5);
    // Unknown velocity: zeros.
    p.set_velocity(None);
    let out = p.infer(&f).unwrap();
    assert!(
        out.action[0].abs() < 1e-6 && out.action[1].abs() < 1e-6,
        "{out:?}"
    );
}

#[test]
fn a_fresh_copy_on_the_same_plan_flies_like_a_new_load() {
    for spec in [mixed_spec(Method::Gril), context_spec()] {
        let bytes = build_test_model(&spec);
        let mut used = load(&bytes).unwrap();
        let f = frame(48, 64);
        // Run the original a few times first (its context memory moves), then copy it.
        for _ in 0..3 {
            used.infer(&f).unwrap();
        }
        let proto = used.prototype();
        assert_eq!(proto.sha256(), used.sha256());
        let mut copy = used.fresh_copy().unwrap();
        let mut fresh = load(&bytes).unwrap();
        assert_eq!(copy.context_value(), fresh.context_value());
        let g = frame(48, 64).into_iter().rev().collect::<Vec<_>>();
        for input in [&f, &g, &f, &f] {
            let (a, b) = (copy.infer(input).unwrap(), fresh.infer(input).unwrap());
            assert_eq!(a.action.map(f32::to_bits), b.action.map(f32::to_bits));
            assert_eq!(a.gaze.map(|g| g.map(f32::to_bits)), b.gaze.map(|g| g.map(f32::to_bits)));
            assert_eq!(copy.context_value(), fresh.context_value());
        }
        // Instances are independent: the copy's runs did not move the original's memory.
        let mut second = proto.instantiate().unwrap();
        let mut third = load(&bytes).unwrap();
        assert_eq!(second.infer(&f).unwrap().action, third.infer(&f).unwrap().action);
    }
}

/// Every model the fuzzer (fuzz/ model_onnx) found a crash with is refused with an error, not
/// a panic: fuzz/regressions/model_onnx/.
#[test]
fn fuzzer_found_models_are_refused_cleanly() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions/model_onnx");
    let mut n = 0;
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path();
        let bytes = std::fs::read(&path).unwrap();
        let r = std::panic::catch_unwind(|| load(&bytes).map(|_| ()));
        match r {
            Ok(Err(e)) => eprintln!("{}: refused: {e}", path.display()),
            Ok(Ok(())) => panic!("{}: a corrupt model loaded", path.display()),
            Err(_) => panic!("{} panicked the loader", path.display()),
        }
        n += 1;
    }
    assert!(n >= 1, "the regression seeds are in {}", dir.display());
}
