#![allow(clippy::type_complexity)]
//! The loss's analytic gradient (candle autograd through the whole network, BatchNorm in training
//! mode, ceil-mode max pooling) against central finite differences on a tiny network in f64; and the
//! `--init` paths: a SqueezeNet classification ONNX in the model zoo's layout (built here with
//! tract's protobuf types) mapped into the trunk, and one of our models continued.

use candle_core::{DType, Device, Tensor};
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use squeezepose_model::{
    ConvLayer, FcLayer, FireLayer, Layer, MaxPoolLayer, ModelMeta, ModelSpec, Weights, write_onnx,
};
use squeezepose_train::{BnMode, Init, Net, load_init, posenet_loss};
use tract_onnx::pb;

/// conv 3→6 (3×3/2) → maxpool 3/2 → fire(6; 3, 4) → GAP → FC 8 → heads.
fn tiny_spec() -> ModelSpec {
    let mut spec = ModelSpec::squeezenet11(33, 33);
    spec.layers = vec![
        Layer::Conv(ConvLayer {
            name: "conv1".into(),
            in_channels: 3,
            out_channels: 6,
            kernel: 3,
            stride: 2,
            pad: 0,
        }),
        Layer::MaxPool(MaxPoolLayer {
            name: "pool1".into(),
            kernel: 3,
            stride: 2,
        }),
        Layer::Fire(FireLayer {
            name: "fire2".into(),
            in_channels: 6,
            squeeze: 3,
            expand: 4,
        }),
        Layer::GlobalAvgPool,
        Layer::Fc(FcLayer {
            name: "fc".into(),
            in_features: 8,
            out_features: 8,
            leaky_relu: true,
        }),
    ];
    spec.position_head.in_features = 8;
    spec.rotation_head.in_features = 8;
    spec.validate().unwrap();
    spec
}

fn loss_of(net: &Net, x: &Tensor, p: &Tensor, q: &Tensor, beta: f64) -> Tensor {
    let fw = net.forward(x, BnMode::Train).unwrap();
    posenet_loss(&fw.position, &fw.rotation, p, q, beta).unwrap()
}

#[test]
fn the_analytic_gradient_matches_finite_differences_on_a_tiny_network() {
    let spec = tiny_spec();
    let mut weights = Weights::kaiming(&spec, 3);
    // Non-trivial BatchNorm parameters.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    for (name, t) in weights.clone().iter() {
        if name.ends_with("bn.gamma") || name.ends_with("bn.beta") || name.ends_with(".bias") {
            let mut t = t.clone();
            for v in &mut t.data {
                *v += rng.random_range(-0.3f32..0.3);
            }
            weights.insert(name, t);
        }
    }
    let dev = Device::Cpu;
    let net = Net::new(&spec, &weights, &dev, DType::F64).unwrap();
    let n = 3;
    let x: Vec<f64> = (0..n * 3 * 33 * 33)
        .map(|_| rng.random_range(-1.5..1.5))
        .collect();
    let x = Tensor::from_vec(x, (n, 3, 33, 33), &dev).unwrap();
    let p = Tensor::from_vec(
        vec![0.3, -0.2, 0.5, -1.0, 0.4, 0.1, 0.0, 0.8, -0.6],
        (n, 3),
        &dev,
    )
    .unwrap();
    let q: Vec<f64> = [
        [0.9f64, 0.1, -0.3, 0.2],
        [0.5, -0.5, 0.5, 0.5],
        [0.2, 0.9, 0.1, -0.3],
    ]
    .iter()
    .flat_map(|q| {
        let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        q.map(|v| v / n)
    })
    .collect();
    let q = Tensor::from_vec(q, (n, 4), &dev).unwrap();
    let beta = 3.0;
    let grads = loss_of(&net, &x, &p, &q, beta).backward().unwrap();
    let h = 1e-6;
    let mut checked = 0;
    for (name, var) in net.trainable(false) {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("no gradient for {name}"));
        let g = g.flatten_all().unwrap().to_vec1::<f64>().unwrap();
        let base = var
            .as_tensor()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap();
        let shape = var.as_tensor().shape().clone();
        for k in [0, base.len() / 2, base.len() - 1] {
            let at = |delta: f64| {
                let mut w = base.clone();
                w[k] += delta;
                var.set(&Tensor::from_vec(w, shape.clone(), &dev).unwrap())
                    .unwrap();
                loss_of(&net, &x, &p, &q, beta).to_scalar::<f64>().unwrap()
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            var.set(&Tensor::from_vec(base.clone(), shape.clone(), &dev).unwrap())
                .unwrap();
            let tol = 1e-5 * (1.0 + fd.abs().max(g[k].abs()));
            assert!(
                (fd - g[k]).abs() < tol,
                "{name}[{k}]: autograd {} vs finite difference {fd}",
                g[k]
            );
            checked += 1;
        }
    }
    // Every trainable tensor (6 per conv minus 2 statistics, 4 convs; 2 per FC, 3 FCs) was checked.
    assert_eq!(checked, 3 * (4 * 4 + 3 * 2));
}

fn initializer(name: &str, shape: &[usize], data: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims: shape.iter().map(|&d| d as i64).collect(),
        data_type: pb::tensor_proto::DataType::Float as i32,
        raw_data: data.iter().flat_map(|v| v.to_le_bytes()).collect(),
        ..Default::default()
    }
}

/// A SqueezeNet 1.1 classification model in the ONNX model zoo's layout (`squeezenet0_conv{i}`
/// names, expand 1×1 before 3×3, the 1000-class classifier conv at the end), random weights.
fn zoo_squeezenet11(seed: u64) -> (Vec<u8>, Vec<(Vec<usize>, Vec<f32>, Vec<f32>)>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let spec = ModelSpec::default_224();
    let mut shapes: Vec<Vec<usize>> = spec
        .convs()
        .iter()
        .map(|c| vec![c.out_channels, c.in_channels, c.kernel, c.kernel])
        .collect();
    shapes.push(vec![1000, 512, 1, 1]);
    let mut convs = Vec::new();
    let mut nodes = Vec::new();
    let mut inits = Vec::new();
    let mut x = "data".to_string();
    for (i, shape) in shapes.iter().enumerate() {
        let n: usize = shape.iter().product();
        let w: Vec<f32> = (0..n).map(|_| rng.random_range(-0.1f32..0.1)).collect();
        let b: Vec<f32> = (0..shape[0])
            .map(|_| rng.random_range(-0.1f32..0.1))
            .collect();
        let (wn, bn) = (
            format!("squeezenet0_conv{i}_weight"),
            format!("squeezenet0_conv{i}_bias"),
        );
        inits.push(initializer(&wn, shape, &w));
        inits.push(initializer(&bn, &shape[..1], &b));
        let out = format!("squeezenet0_conv{i}_fwd");
        nodes.push(pb::NodeProto {
            op_type: "Conv".into(),
            name: format!("squeezenet0_conv{i}"),
            input: vec![x.clone(), wn, bn],
            output: vec![out.clone()],
            ..Default::default()
        });
        x = out;
        convs.push((shape.clone(), w, b));
    }
    let model = pb::ModelProto {
        ir_version: 3,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: 7,
        }],
        producer_name: "MXNet".into(),
        graph: Some(pb::GraphProto {
            name: "squeezenet1.1".into(),
            node: nodes,
            initializer: inits,
            ..Default::default()
        }),
        ..Default::default()
    };
    (model.encode_to_vec(), convs)
}

#[test]
fn a_zoo_squeezenet_maps_onto_the_trunk_with_identity_batchnorm_and_fresh_heads() {
    let spec = ModelSpec::squeezenet11(64, 48);
    let (bytes, convs) = zoo_squeezenet11(4);
    let Init::Trunk(import) = load_init(&bytes, &spec).unwrap() else {
        panic!("expected a trunk import");
    };
    assert_eq!(import.mapped.len(), 25);
    assert!(import.unmapped.is_empty());
    assert_eq!(import.unused, vec!["squeezenet0_conv25".to_string()]);
    let mut w = Weights::kaiming(&spec, 1);
    let fresh = w.clone();
    import.apply(&spec, &mut w).unwrap();
    // Each of our convolutions got the file's convolution at the same position of SqueezeNet 1.1.
    for (c, (shape, wf, bf)) in spec.convs().iter().zip(&convs) {
        let ours = w.get(&format!("{}.weight", c.name)).unwrap();
        assert_eq!(&ours.shape, shape, "{}", c.name);
        assert_eq!(&ours.data, wf, "{}", c.name);
        assert_eq!(
            &w.get(&format!("{}.bias", c.name)).unwrap().data,
            bf,
            "{}",
            c.name
        );
        assert!(
            w.get(&format!("{}.bn.gamma", c.name))
                .unwrap()
                .data
                .iter()
                .all(|&v| v == 1.0)
        );
        assert!(
            w.get(&format!("{}.bn.var", c.name))
                .unwrap()
                .data
                .iter()
                .all(|&v| v == 1.0)
        );
    }
    for head in ["fc.weight", "position.weight", "rotation.bias"] {
        assert_eq!(w.get(head), fresh.get(head), "{head}");
    }
    // And the candle trunk computes with those weights: the first conv's output equals a direct
    // evaluation of the file's conv1 at one pixel (BN identity, LeakyReLU).
    let net = Net::new(&spec, &w, &Device::Cpu, DType::F32).unwrap();
    let x: Vec<f32> = (0..3 * 48 * 64)
        .map(|i| ((i * 37) % 17) as f32 / 8.0 - 1.0)
        .collect();
    let t = Tensor::from_vec(x.clone(), (1, 3, 48, 64), &Device::Cpu).unwrap();
    let conv1 = t
        .conv2d(net.var("conv1.weight").unwrap().as_tensor(), 0, 2, 1, 1)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let (shape, wf, bf) = &convs[0];
    let (o, r, c) = (5usize, 3usize, 7usize);
    let mut direct = bf[o];
    for ci in 0..3 {
        for ky in 0..3 {
            for kx in 0..3 {
                direct += wf[((o * shape[1] + ci) * 3 + ky) * 3 + kx]
                    * x[(ci * 48 + 2 * r + ky) * 64 + 2 * c + kx];
            }
        }
    }
    let (oh, ow) = (23, 31);
    assert!((conv1[(o * oh + r) * ow + c] + bf[o] - direct).abs() < 1e-4);
}

#[test]
fn our_own_model_continues_with_its_weights_and_normalization() {
    let spec = ModelSpec::squeezenet11(64, 48);
    let w = Weights::kaiming(&spec, 8);
    let meta = ModelMeta {
        position_centre: [1.0, 2.0, 3.0],
        position_scale: 4.5,
        ..Default::default()
    };
    let bytes = write_onnx(&spec, &w, &meta).unwrap();
    // Even at another input size (the weights do not depend on it).
    let other = ModelSpec::squeezenet11(96, 64);
    let Init::Model(m) = load_init(&bytes, &other).unwrap() else {
        panic!("expected our model");
    };
    assert_eq!(m.weights, w);
    assert_eq!(m.meta.position_scale, 4.5);
    assert!(load_init(b"garbage", &spec).is_err());

    // A quaternion model initializes a columns-head run: everything but that head is handed on.
    let columns = ModelSpec::squeezenet11(64, 48).with_rotation_columns();
    let Init::Model(m) = load_init(&bytes, &columns).unwrap() else {
        panic!("expected our model");
    };
    assert_eq!(m.spec, columns);
    m.weights.validate(&columns).unwrap();
    for (name, t) in w.iter() {
        if name.starts_with("rotation.") {
            assert_ne!(m.weights.get(name).unwrap().shape, t.shape, "{name}");
        } else {
            assert_eq!(m.weights.get(name), Some(t), "{name}");
        }
    }
    assert_eq!(m.weights.get("rotation.weight").unwrap().shape, [6, 500]);
}
