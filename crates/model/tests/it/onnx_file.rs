//! The ONNX file: round trip, the ONNX checker, bad files, and the SqueezeNet trunk reader.

use crate::common;

use std::process::Command;

use prost::Message;
use squeezepose_model::onnx::{self, keys};
use squeezepose_model::{
    ModelError, ModelMeta, ModelSpec, ResizePolicy, Weights, read_model, write_onnx,
};
use tract_onnx::pb;

#[test]
fn a_written_model_reads_back_exactly() {
    let spec = ModelSpec::squeezenet11(160, 120);
    let weights = common::busy_weights(&spec, 3);
    let meta = ModelMeta {
        resize: ResizePolicy::Stretch,
        ..common::test_meta()
    };
    let bytes = write_onnx(&spec, &weights, &meta).unwrap();
    let back = read_model(&bytes).unwrap();
    assert_eq!(back.spec, spec);
    assert_eq!(back.weights, weights);
    assert_eq!(back.meta, meta);
    // ~1 M parameters of float32 plus a few KB of graph.
    assert!(bytes.len() > 4 * spec.num_params() && bytes.len() < 4 * spec.num_params() + 100_000);

    let columns = ModelSpec::squeezenet11(80, 60).with_rotation_columns();
    let weights = common::busy_weights(&columns, 4);
    let back = read_model(&write_onnx(&columns, &weights, &meta).unwrap()).unwrap();
    assert_eq!(back.spec, columns);
    assert_eq!(back.weights, weights);
}

#[test]
fn the_file_records_inputs_outputs_and_metadata() {
    let spec = ModelSpec::default_224();
    let bytes = write_onnx(&spec, &Weights::kaiming(&spec, 1), &common::test_meta()).unwrap();
    let proto = pb::ModelProto::decode(bytes.as_slice()).unwrap();
    assert!(
        proto
            .opset_import
            .iter()
            .any(|o| o.domain.is_empty() && o.version >= 13)
    );
    let g = proto.graph.unwrap();
    assert_eq!(g.input.len(), 1);
    assert_eq!(g.input[0].name, "image");
    let outs: Vec<_> = g.output.iter().map(|o| o.name.as_str()).collect();
    assert_eq!(outs, ["position", "orientation"]);
    let prop = |k: &str| {
        proto
            .metadata_props
            .iter()
            .find(|p| p.key == k)
            .map(|p| p.value.clone())
    };
    assert_eq!(prop(keys::INPUT_SIZE).as_deref(), Some("224x224"));
    assert_eq!(
        prop(keys::RESIZE_POLICY).as_deref(),
        Some("cover_center_crop")
    );
    assert_eq!(prop(keys::ENVIRONMENT).as_deref(), Some("test-env"));
    assert_eq!(prop(keys::MODEL_VERSION).as_deref(), Some("42"));
    let norm: serde_json::Value =
        serde_json::from_str(&prop(keys::NORMALIZATION).unwrap()).unwrap();
    assert_eq!(norm["position_scale"], 7.25);
    assert_eq!(norm["image_mean"][0].as_f64().unwrap() as f32, 0.485);
    // BatchNormalization after every convolution: 1 + 8 * 3.
    assert_eq!(g.node.iter().filter(|n| n.op_type == "Conv").count(), 25);
    assert_eq!(
        g.node
            .iter()
            .filter(|n| n.op_type == "BatchNormalization")
            .count(),
        25
    );
}

#[test]
fn the_onnx_checker_accepts_the_file_with_full_check() {
    let Some(py) = common::bench_py("the_onnx_checker_accepts_the_file_with_full_check") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    for (w, h, columns) in [(224, 224, false), (160, 120, false), (80, 60, true)] {
        let spec = ModelSpec::squeezenet11(w, h);
        let spec = if columns {
            spec.with_rotation_columns()
        } else {
            spec
        };
        let path = dir.path().join(format!("m{w}x{h}.onnx"));
        onnx::write_onnx_file(
            &path,
            &spec,
            &Weights::kaiming(&spec, 5),
            &common::test_meta(),
        )
        .unwrap();
        let out = Command::new(&py)
            .arg("-c")
            .arg(
                "import sys, onnx\n\
                 m = onnx.load(sys.argv[1])\n\
                 onnx.checker.check_model(m, full_check=True)\n\
                 i = onnx.shape_inference.infer_shapes(m, strict_mode=True)\n\
                 print([d.dim_param or d.dim_value for d in i.graph.output[0].type.tensor_type.shape.dim])",
            )
            .arg(&path)
            .output()
            .unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "checker failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        assert_eq!(stdout.trim(), "['N', 3]");
    }
}

#[test]
fn files_that_are_not_our_models_are_clear_errors() {
    let spec = ModelSpec::default_224();
    let good = write_onnx(&spec, &Weights::kaiming(&spec, 1), &ModelMeta::default()).unwrap();
    let mut rng = common::Rng::new(9);
    let noise: Vec<u8> = (0..10_000).map(|_| rng.next_u64() as u8).collect();
    let cases: Vec<(&str, Vec<u8>)> = vec![
        ("empty", vec![]),
        ("text", b"hello, I am not a model\n".to_vec()),
        ("noise", noise),
        (
            "jpeg",
            vec![0xFF, 0xD8, 0xFF, 0xE0, 0, 16, b'J', b'F', b'I', b'F', 0],
        ),
        ("truncated", good[..good.len() / 2].to_vec()),
    ];
    for (what, bytes) in cases {
        match read_model(&bytes) {
            Err(ModelError::NotOnnx(msg)) => assert!(!msg.is_empty(), "{what}"),
            other => panic!("{what}: expected NotOnnx, got {other:?}"),
        }
    }
    // A valid ONNX file that we did not write.
    let zoo = synthetic_squeezenet(false, false).encode_to_vec();
    assert!(matches!(read_model(&zoo), Err(ModelError::NotOurs(_))));
    // Ours, with the weights and the metadata tampered with.
    let mut proto = pb::ModelProto::decode(good.as_slice()).unwrap();
    proto
        .graph
        .as_mut()
        .unwrap()
        .initializer
        .retain(|t| t.name != "fire5.squeeze.weight");
    let err = read_model(&proto.encode_to_vec()).unwrap_err();
    assert!(err.to_string().contains("fire5.squeeze.weight"), "{err}");
    let mut proto = pb::ModelProto::decode(good.as_slice()).unwrap();
    proto
        .metadata_props
        .iter_mut()
        .find(|p| p.key == keys::SPEC)
        .unwrap()
        .value = "{".into();
    assert!(matches!(
        read_model(&proto.encode_to_vec()),
        Err(ModelError::Metadata(_))
    ));
    // Writing refuses inconsistent inputs.
    let mut w = Weights::kaiming(&spec, 1);
    w.get_mut("fc.weight").unwrap().data.pop();
    assert!(write_onnx(&spec, &w, &ModelMeta::default()).is_err());
    let bad_meta = ModelMeta {
        position_scale: 0.0,
        ..ModelMeta::default()
    };
    assert!(write_onnx(&spec, &Weights::kaiming(&spec, 1), &bad_meta).is_err());
}

/// Names of the zoo's `squeezenet1.1-7.onnx` (MXNet export): `squeezenet0_conv{i}_weight/_bias`.
fn synthetic_squeezenet(v10: bool, expand3x3_first: bool) -> pb::ModelProto {
    // (out, in, k) of each conv in SqueezeNet order, then the classifier.
    let mut convs: Vec<(usize, usize, usize)> = Vec::new();
    let fires: Vec<(usize, usize, usize)> = if v10 {
        convs.push((96, 3, 7));
        vec![
            (96, 16, 64),
            (128, 16, 64),
            (128, 32, 128),
            (256, 32, 128),
            (256, 48, 192),
            (384, 48, 192),
            (384, 64, 256),
            (512, 64, 256),
        ]
    } else {
        convs.push((64, 3, 3));
        vec![
            (64, 16, 64),
            (128, 16, 64),
            (128, 32, 128),
            (256, 32, 128),
            (256, 48, 192),
            (384, 48, 192),
            (384, 64, 256),
            (512, 64, 256),
        ]
    };
    for (i, s, e) in fires {
        convs.push((s, i, 1));
        if expand3x3_first {
            convs.push((e, s, 3));
            convs.push((e, s, 1));
        } else {
            convs.push((e, s, 1));
            convs.push((e, s, 3));
        }
    }
    convs.push((1000, 512, 1));
    let mut graph = pb::GraphProto {
        name: "squeezenet".into(),
        ..Default::default()
    };
    let mut x = "data".to_string();
    for (i, &(o, inp, k)) in convs.iter().enumerate() {
        let wname = format!("squeezenet0_conv{i}_weight");
        let bname = format!("squeezenet0_conv{i}_bias");
        // Values encode the conv index so the test can tell which one landed where.
        let n = o * inp * k * k;
        let wdata: Vec<f32> = (0..n).map(|j| i as f32 + j as f32 * 1e-6).collect();
        let bdata: Vec<f32> = (0..o).map(|j| -(i as f32) - j as f32 * 1e-3).collect();
        for (name, dims, data) in [
            (&wname, vec![o, inp, k, k], &wdata),
            (&bname, vec![o], &bdata),
        ] {
            graph.initializer.push(pb::TensorProto {
                name: name.clone(),
                dims: dims.iter().map(|&d| d as i64).collect(),
                data_type: 1,
                float_data: data.clone(),
                ..Default::default()
            });
        }
        let out = format!("squeezenet0_conv{i}_fwd");
        graph.node.push(pb::NodeProto {
            op_type: "Conv".into(),
            name: format!("squeezenet0_conv{i}"),
            input: vec![x.clone(), wname, bname],
            output: vec![out.clone()],
            ..Default::default()
        });
        x = out;
    }
    pb::ModelProto {
        ir_version: 3,
        producer_name: "MXNet".into(),
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: 7,
        }],
        graph: Some(graph),
        ..Default::default()
    }
}

#[test]
fn the_trunk_of_a_zoo_squeezenet11_maps_onto_ours() {
    let spec = ModelSpec::default_224();
    for expand3x3_first in [false, true] {
        let bytes = synthetic_squeezenet(false, expand3x3_first).encode_to_vec();
        let import = onnx::read_squeezenet_trunk(&bytes, &spec).unwrap();
        assert_eq!(import.mapped.len(), 25);
        assert!(import.unmapped.is_empty());
        assert_eq!(import.unused, ["squeezenet0_conv25"]);
        let first = |n: &str| import.weights.get(n).unwrap().data[0];
        // Zoo conv 0 is conv1; 1, 2, 3 are fire2's squeeze and its two expands.
        assert_eq!(first("conv1.weight"), 0.0);
        assert_eq!(first("fire2.squeeze.weight"), 1.0);
        let (e1, e3) = if expand3x3_first {
            (3.0, 2.0)
        } else {
            (2.0, 3.0)
        };
        assert_eq!(first("fire2.expand1x1.weight"), e1);
        assert_eq!(first("fire2.expand3x3.weight"), e3);
        assert_eq!(first("fire9.squeeze.weight"), 22.0);
        assert_eq!(first("fire9.squeeze.bias"), -22.0);
        let mut weights = common::busy_weights(&spec, 2);
        let fc_before = weights.get("fc.weight").unwrap().clone();
        import.apply(&spec, &mut weights).unwrap();
        assert_eq!(
            weights.get("fire4.expand3x3.weight"),
            import.weights.get("fire4.expand3x3.weight")
        );
        assert!(
            weights
                .get("fire4.expand3x3.bn.gamma")
                .unwrap()
                .data
                .iter()
                .all(|&v| v == 1.0)
        );
        assert!(
            weights
                .get("fire4.expand3x3.bn.mean")
                .unwrap()
                .data
                .iter()
                .all(|&v| v == 0.0)
        );
        assert_eq!(
            weights.get("fc.weight").unwrap(),
            &fc_before,
            "heads stay as they were"
        );
        // The result writes and reads back as a model.
        let bytes = write_onnx(&spec, &weights, &ModelMeta::default()).unwrap();
        assert_eq!(read_model(&bytes).unwrap().weights, weights);
    }
}

#[test]
fn a_squeezenet10_maps_all_but_its_first_layers() {
    let spec = ModelSpec::default_224();
    let bytes = synthetic_squeezenet(true, false).encode_to_vec();
    let import = onnx::read_squeezenet_trunk(&bytes, &spec).unwrap();
    assert_eq!(import.unmapped, ["conv1", "fire2.squeeze"]);
    assert_eq!(import.mapped.len(), 23);
    assert!(import.weights.get("conv1.weight").is_none());
    // Not a SqueezeNet at all: our own file has BN and a different layout, but its convs do match
    // by shape, so use something else — a graph without convolutions.
    let mut proto = synthetic_squeezenet(false, false);
    proto
        .graph
        .as_mut()
        .unwrap()
        .node
        .retain(|n| n.name == "squeezenet0_conv25");
    let err = onnx::read_squeezenet_trunk(&proto.encode_to_vec(), &spec).unwrap_err();
    assert!(matches!(err, ModelError::NotOurs(_)), "{err}");
    assert!(matches!(
        onnx::read_squeezenet_trunk(b"garbage", &spec),
        Err(ModelError::NotOnnx(_))
    ));
}
