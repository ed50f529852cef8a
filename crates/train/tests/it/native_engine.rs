//! The native engine ([`squeezepose_train::native`]) against candle: the forward pass (BatchNorm in
//! training and inference mode, batch statistics) and every parameter gradient match candle's
//! autograd through [`Net`] + [`posenet_loss`] for the same weights and batch; the native gradient
//! matches central finite differences of the native loss in f64; repeated steps are bit-identical;
//! and a training run with either engine learns.

use candle_core::{DType, Device, Tensor};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use squeezepose_model::{ConvLayer, FcLayer, FireLayer, Layer, MaxPoolLayer, ModelSpec, Weights};
use squeezepose_train::native::{self, Real};
use squeezepose_train::{
    BnMode, Init, Mode, Net, TrainConfig, TrainData, TrainEngine, posenet_loss,
};

/// Kaiming weights with every BatchNorm parameter, statistic and bias moved off its initial value.
fn perturbed_weights(spec: &ModelSpec, seed: u64) -> Weights {
    let mut weights = Weights::kaiming(spec, seed);
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 100);
    for (name, t) in weights.clone().iter() {
        let mut t = t.clone();
        if name.ends_with("bn.var") {
            for v in &mut t.data {
                *v = rng.random_range(0.5f32..2.0);
            }
        } else if name.ends_with("bn.gamma")
            || name.ends_with("bn.beta")
            || name.ends_with("bn.mean")
            || name.ends_with(".bias")
        {
            for v in &mut t.data {
                *v += rng.random_range(-0.3f32..0.3);
            }
        } else {
            continue;
        }
        weights.insert(name, t);
    }
    weights
}

struct Batch {
    n: usize,
    images: Vec<f64>,
    positions: Vec<f64>,
    rotations: Vec<f64>,
}

fn batch(spec: &ModelSpec, n: usize, seed: u64) -> Batch {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let images = (0..n * 3 * spec.input_width * spec.input_height)
        .map(|_| rng.random_range(-2.0..2.0))
        .collect();
    let positions = (0..n * 3).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut rotations = Vec::new();
    for _ in 0..n {
        let q: [f64; 4] = std::array::from_fn(|_| rng.random_range(-1.0..1.0));
        let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
        let s = if q[0] < 0.0 { -1.0 } else { 1.0 };
        rotations.extend(q.map(|v| s * v / norm));
    }
    Batch {
        n,
        images,
        positions,
        rotations,
    }
}

fn cast<T: Real>(v: &[f64]) -> Vec<T> {
    v.iter().map(|&x| T::from_f64(x)).collect()
}

fn flat(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()
}

fn norm(v: &[f64]) -> f64 {
    v.iter().map(|x| x * x).sum::<f64>().sqrt()
}

/// `‖a − b‖ / ‖b‖`.
fn rel_err(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let d: Vec<f64> = a.iter().zip(b).map(|(x, y)| x - y).collect();
    norm(&d) / norm(b).max(1e-300)
}

/// Candle's outputs, batch statistics, loss and autograd gradients for the batch.
struct CandleRun {
    position: Vec<f64>,
    rotation: Vec<f64>,
    stats: Vec<(String, Vec<f64>, Vec<f64>)>,
    loss: f64,
    grads: Vec<(String, Vec<f64>)>,
}

fn candle_run(net: &Net, b: &Batch, beta: f64) -> CandleRun {
    let dev = Device::Cpu;
    let spec = net.spec();
    let dt = net.dtype();
    let x = Tensor::from_vec(
        b.images.clone(),
        (b.n, 3, spec.input_height, spec.input_width),
        &dev,
    )
    .unwrap()
    .to_dtype(dt)
    .unwrap();
    let p = Tensor::from_vec(b.positions.clone(), (b.n, 3), &dev)
        .unwrap()
        .to_dtype(dt)
        .unwrap();
    let q = Tensor::from_vec(b.rotations.clone(), (b.n, 4), &dev)
        .unwrap()
        .to_dtype(dt)
        .unwrap();
    let fw = net.forward(&x, BnMode::Train).unwrap();
    let loss = posenet_loss(&fw.position, &fw.rotation, &p, &q, beta).unwrap();
    let grads = loss.backward().unwrap();
    CandleRun {
        position: flat(&fw.position),
        rotation: flat(&fw.rotation),
        stats: fw
            .batch_stats
            .iter()
            .map(|s| (s.layer.clone(), flat(&s.mean), flat(&s.var)))
            .collect(),
        loss: flat(&loss)[0],
        grads: net
            .trainable(false)
            .into_iter()
            .map(|(name, var)| {
                let g = grads.get(var.as_tensor()).expect("gradient");
                (name, flat(g))
            })
            .collect(),
    }
}

/// Compares the native engine with candle in `T` on `spec`; returns the worst relative error over
/// the forward outputs, statistics and gradients.
fn compare<T: Real>(spec: &ModelSpec, n: usize, dtype: DType, tol: f64) -> f64 {
    let weights = perturbed_weights(spec, 5);
    let net = Net::new(spec, &weights, &Device::Cpu, dtype).unwrap();
    let b = batch(spec, n, 17);
    let beta = 7.0;
    let images: Vec<T> = cast(&b.images);
    let mut worst = 0f64;
    let mut failures = Vec::new();
    // Gradients that are exactly zero in exact arithmetic (a shift BatchNorm cancels further on)
    // are compared against this floor instead of their own, rounding-noise size.
    let floor = 1e-6
        * candle_run(&net, &b, beta)
            .grads
            .iter()
            .map(|(_, g)| norm(g))
            .fold(0.0, f64::max);
    let mut check = |what: &str, ours: &[f64], theirs: &[f64]| {
        let e = rel_err(ours, theirs) * norm(theirs) / norm(theirs).max(floor);
        if e.is_nan() || e > tol {
            failures.push(format!(
                "{what}: relative error {e:e} (|ours| {:e}, |candle| {:e})",
                norm(ours),
                norm(theirs)
            ));
        }
        worst = worst.max(e);
    };

    // Inference-mode BatchNorm (running statistics).
    let x = Tensor::from_vec(
        b.images.clone(),
        (n, 3, spec.input_height, spec.input_width),
        &Device::Cpu,
    )
    .unwrap()
    .to_dtype(dtype)
    .unwrap();
    let theirs = net.forward(&x, BnMode::Inference).unwrap();
    let ours = native::forward(&net, &images, n, BnMode::Inference).unwrap();
    assert!(ours.batch_stats.is_empty());
    let to64 = |v: &[T]| v.iter().map(|x| x.to_f64()).collect::<Vec<_>>();
    check(
        "inference position",
        &to64(&ours.position),
        &flat(&theirs.position),
    );
    check(
        "inference rotation",
        &to64(&ours.rotation),
        &flat(&theirs.rotation),
    );
    // Trunk features (head-mode cache).
    let f_ours = flat(&native::trunk_features(&net, &images, n).unwrap());
    let f_theirs = flat(&net.trunk_features(&x).unwrap());
    check("trunk features", &f_ours, &f_theirs);
    let (hp, hr) = native::head_forward(&net, &cast::<T>(&f_theirs), n).unwrap();
    check("head position", &to64(&hp), &flat(&theirs.position));
    check("head rotation", &to64(&hr), &flat(&theirs.rotation));

    // Training-mode BatchNorm: outputs, batch statistics, loss, gradients.
    let c = candle_run(&net, &b, beta);
    let ours = native::forward(&net, &images, n, BnMode::Train).unwrap();
    check("train position", &to64(&ours.position), &c.position);
    check("train rotation", &to64(&ours.rotation), &c.rotation);
    assert_eq!(ours.batch_stats.len(), c.stats.len());
    assert_eq!(ours.batch_stats.len(), spec.convs().len());
    for (s, (layer, mean, var)) in ours.batch_stats.iter().zip(&c.stats) {
        assert_eq!(&s.layer, layer);
        check(&format!("{layer} batch mean"), &flat(&s.mean), mean);
        check(&format!("{layer} batch var"), &flat(&s.var), var);
    }
    let step = native::train_step(
        &net,
        &images,
        n,
        &cast::<T>(&b.positions),
        &cast::<T>(&b.rotations),
        beta,
    )
    .unwrap();
    check("loss", &[step.loss], &[c.loss]);
    for (s, (layer, mean, var)) in step.batch_stats.iter().zip(&c.stats) {
        check(&format!("{layer} step mean"), &flat(&s.mean), mean);
        check(&format!("{layer} step var"), &flat(&s.var), var);
    }
    assert_eq!(
        step.grads.len(),
        c.grads.len(),
        "one gradient per parameter"
    );
    let conv_names: Vec<String> = spec.convs().into_iter().map(|l| l.name).collect();
    for (name, g) in &c.grads {
        let ours = step
            .grads
            .get(name)
            .unwrap_or_else(|| panic!("no native gradient for {name}"));
        assert_eq!(
            ours.dims(),
            net.var(name).unwrap().as_tensor().dims(),
            "{name}"
        );
        let ours = flat(ours);
        let layer = name.rsplit_once('.').unwrap().0;
        if name.ends_with(".bias") && conv_names.iter().any(|c| c == layer) {
            // A convolution bias right before training-mode BatchNorm cancels: its true gradient
            // is zero, so both engines must give rounding noise, small against the layer's
            // gamma gradient.
            let gamma = flat(&step.grads[&format!("{layer}.bn.gamma")]);
            let scale = norm(&gamma).max(1e-12);
            let eps = if dtype == DType::F32 { 1e-3 } else { 1e-9 };
            assert!(norm(&ours) <= eps * scale, "{name}: {}", norm(&ours));
            assert!(norm(g) <= eps * scale, "{name} (candle): {}", norm(g));
        } else {
            assert!(norm(g) > 0.0, "{name}: candle's gradient is zero");
            check(&format!("gradient {name}"), &ours, g);
        }
    }
    assert!(
        failures.is_empty(),
        "tolerance {tol:e}:\n{}",
        failures.join("\n")
    );
    worst
}

#[test]
fn the_native_engine_matches_candle_autograd_on_squeezenet11_in_f32() {
    // 42×36: every max pool meets a ceil-mode partial window on one axis, and the last fire
    // modules still see 2×2 maps (BatchNorm over 12 values).
    let spec = ModelSpec::squeezenet11(42, 36);
    spec.validate().unwrap();
    let worst = compare::<f32>(&spec, 3, DType::F32, 1e-3);
    eprintln!("f32 worst relative error {worst:e}");
}

#[test]
fn the_native_engine_matches_candle_autograd_with_the_spatial_descriptor() {
    // 56 x 40 ends on a 3 x 2 map (W x H): a transposed flattening would be caught.
    let spec = ModelSpec::squeezenet11(56, 40).with_spatial_descriptor();
    assert_eq!(spec.activation_shapes()[11], [512, 2, 3]);
    assert_eq!(spec.pooled_features(), 512 * 6);
    let worst = compare::<f32>(&spec, 3, DType::F32, 1e-3);
    eprintln!("f32 worst relative error {worst:e}");
}

#[test]
fn the_native_engine_matches_candle_autograd_with_the_rotation_columns() {
    // The hand-derived Gram–Schmidt backward against candle's autograd of the same loss.
    let spec = ModelSpec::squeezenet11(42, 36).with_rotation_columns();
    let worst = compare::<f64>(&spec, 3, DType::F64, 1e-9);
    eprintln!("f64 worst relative error {worst:e}");
}

#[test]
fn the_native_engine_matches_candle_autograd_on_squeezenet11_in_f64() {
    let spec = ModelSpec::squeezenet11(32, 32);
    let worst = compare::<f64>(&spec, 3, DType::F64, 1e-9);
    eprintln!("f64 worst relative error {worst:e}");
}

/// conv 3→6 (3×3/2, pad 1) → maxpool 3/2 → fire(6; 3, 4) → GAP → FC 8 → heads.
fn tiny_spec() -> ModelSpec {
    let mut spec = ModelSpec::squeezenet11(33, 33);
    spec.layers = vec![
        Layer::Conv(ConvLayer {
            name: "conv1".into(),
            in_channels: 3,
            out_channels: 6,
            kernel: 3,
            stride: 2,
            pad: 1,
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

#[test]
fn the_native_gradient_matches_finite_differences_in_f64() {
    gradient_matches_finite_differences(tiny_spec());
}

#[test]
fn the_native_gradient_matches_finite_differences_with_the_spatial_descriptor() {
    let spec = tiny_spec().with_spatial_descriptor();
    // 33 -> conv 17 -> pool 8: the FC reads 8 channels x 8 x 8.
    assert_eq!(spec.pooled_features(), 8 * 8 * 8);
    gradient_matches_finite_differences(spec);
}

#[test]
fn the_native_gradient_matches_finite_differences_with_the_rotation_columns() {
    gradient_matches_finite_differences(tiny_spec().with_rotation_columns());
}

fn gradient_matches_finite_differences(spec: ModelSpec) {
    let weights = perturbed_weights(&spec, 3);
    let net = Net::new(&spec, &weights, &Device::Cpu, DType::F64).unwrap();
    let b = batch(&spec, 3, 4);
    let beta = 3.0;
    let loss = |net: &Net| {
        native::train_step(net, &b.images, b.n, &b.positions, &b.rotations, beta)
            .unwrap()
            .loss
    };
    let step = native::train_step(&net, &b.images, b.n, &b.positions, &b.rotations, beta).unwrap();
    let h = 1e-6;
    let mut checked = 0;
    for (name, var) in net.trainable(false) {
        let g = flat(&step.grads[&name]);
        let base = flat(var.as_tensor());
        let shape = var.as_tensor().shape().clone();
        for k in [0, base.len() / 2, base.len() - 1] {
            let at = |delta: f64| {
                let mut w = base.clone();
                w[k] += delta;
                var.set(&Tensor::from_vec(w, shape.clone(), &Device::Cpu).unwrap())
                    .unwrap();
                loss(&net)
            };
            let fd = (at(h) - at(-h)) / (2.0 * h);
            var.set(&Tensor::from_vec(base.clone(), shape.clone(), &Device::Cpu).unwrap())
                .unwrap();
            let tol = 1e-6 * (1.0 + fd.abs().max(g[k].abs()));
            assert!(
                (fd - g[k]).abs() < tol,
                "{name}[{k}]: native {} vs finite difference {fd}",
                g[k]
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 3 * (4 * 4 + 3 * 2));
}

#[test]
fn native_steps_are_bit_identical_when_repeated() {
    let spec = ModelSpec::squeezenet11(48, 40);
    let net = Net::new(
        &spec,
        &perturbed_weights(&spec, 8),
        &Device::Cpu,
        DType::F32,
    )
    .unwrap();
    let b = batch(&spec, 4, 9);
    let run = || {
        native::train_step(
            &net,
            &cast::<f32>(&b.images),
            b.n,
            &cast::<f32>(&b.positions),
            &cast::<f32>(&b.rotations),
            5.0,
        )
        .unwrap()
    };
    let (a, c) = (run(), run());
    assert_eq!(a.loss.to_bits(), c.loss.to_bits());
    for (name, g) in &a.grads {
        let (x, y) = (
            g.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            c.grads[name]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
        );
        assert!(
            x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
            "{name}"
        );
    }
}

#[test]
fn both_engines_train_and_the_native_engine_is_reproducible() {
    let spec = ModelSpec::squeezenet11(40, 32);
    let pre = squeezepose_model::Preprocessor::new(
        40,
        32,
        squeezepose_model::ResizePolicy::CoverCenterCrop,
    );
    let samples = squeezepose_train::bench::synthetic_samples(40, 32, 12, 3);
    let data = TrainData::split(&pre, samples, None, 0.0, 1).unwrap();
    let config = TrainConfig {
        mode: Mode::Full,
        epochs: 8,
        batch_size: 6,
        lr: 3e-3,
        patience: None,
        seed: 21,
        ..TrainConfig::default()
    };
    assert_eq!(config.engine, TrainEngine::Native, "native is the default");
    let a = squeezepose_train::train(&spec, &config, &data, &Init::Scratch).unwrap();
    let b = squeezepose_train::train(&spec, &config, &data, &Init::Scratch).unwrap();
    assert_eq!(a.weights, b.weights, "same seed, same weights");
    let c = squeezepose_train::train(
        &spec,
        &TrainConfig {
            engine: TrainEngine::Candle,
            ..config.clone()
        },
        &data,
        &Init::Scratch,
    )
    .unwrap();
    for out in [&a, &c] {
        let first = out.history.first().unwrap().loss;
        let last = out.history.last().unwrap().loss;
        assert!(last < 0.8 * first, "{first} -> {last}");
    }
    // Both engines start from the same weights: their first epochs' losses agree closely (later
    // ones drift apart as Adam amplifies rounding differences).
    let (la, lc) = (a.history[0].loss, c.history[0].loss);
    assert!((la - lc).abs() <= 1e-2 * lc.abs(), "{la} vs {lc}");
    assert!(a.meta.training_summary.contains("\"engine\":\"native\""));
    assert!(c.meta.training_summary.contains("\"engine\":\"candle\""));
}
