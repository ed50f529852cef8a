//! Training end to end on a generated textured-plane dataset (see `common`): the network fits its
//! training views and beats the mean pose on held-out interpolated views; the exported ONNX file run
//! by tract agrees with candle's forward pass; runs are reproducible and resumable; bad inputs give
//! clear errors.

use crate::common;

use std::ops::ControlFlow;
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use squeezepose_geom::{ErrorSummary, Pose, PoseError};
use squeezepose_model::{EngineOptions, ModelSpec, PoseModel, Preprocessor, ResizePolicy, Weights};
use squeezepose_train::eval::{EvalReport, pose_from};
use squeezepose_train::{
    Augment, AugmentContext, BnMode, Init, Mode, Net, Sample, TrainConfig, TrainData, TrainError,
    load_samples, train, train_observed,
};

fn pre() -> Preprocessor {
    Preprocessor::new(
        common::W as u32,
        common::H as u32,
        ResizePolicy::CoverCenterCrop,
    )
}

fn spec() -> ModelSpec {
    ModelSpec::squeezenet11(common::W, common::H)
}

fn plane_samples(dir: &std::path::Path, prefix: &str, poses: &[Pose]) -> Vec<Sample> {
    let ds = common::make_dataset(dir, prefix, poses);
    load_samples(&ds, &pre()).unwrap()
}

/// Candle's inference-mode predictions in world units (independent of the crate's own helper).
fn candle_predict(
    net: &Net,
    samples: &[Sample],
    centre: [f32; 3],
    scale: f32,
) -> (Vec<f32>, Vec<Pose>) {
    let mut buf = Vec::new();
    for s in samples {
        buf.extend_from_slice(&s.image);
    }
    let x = Tensor::from_vec(
        buf.clone(),
        (samples.len(), 3, common::H, common::W),
        &Device::Cpu,
    )
    .unwrap();
    let fw = net.forward(&x, BnMode::Inference).unwrap();
    let p = fw.position.to_vec2::<f32>().unwrap();
    let q = fw.rotation.to_vec2::<f32>().unwrap();
    let poses = p
        .iter()
        .zip(&q)
        .map(|(p, q)| {
            let pos = [0, 1, 2].map(|i| (centre[i] + scale * p[i]) as f64);
            let n = q.iter().map(|v| v * v).sum::<f32>().sqrt();
            pose_from(pos, [0, 1, 2, 3].map(|i| (q[i] / n) as f64))
        })
        .collect();
    (buf, poses)
}

fn summary(est: &[Pose], truth: &[Pose]) -> ErrorSummary {
    let e: Vec<PoseError> = est
        .iter()
        .zip(truth)
        .map(|(e, t)| PoseError::between(e, t))
        .collect();
    ErrorSummary::of(&e)
}

#[test]
fn head_training_fits_the_plane_beats_the_mean_pose_and_exports_what_candle_computes() {
    let dir = tempfile::tempdir().unwrap();
    let (train_poses, test_poses) = common::grid_poses(6);
    let train_samples = plane_samples(dir.path(), "train", &train_poses);
    let test_samples = plane_samples(dir.path(), "test", &test_poses);
    let data = TrainData::split(&pre(), train_samples.clone(), None, 0.0, 7).unwrap();
    // Head mode (random trunk, cached features) keeps this test fast on 2 cores; full mode is
    // covered by the reproducibility, resume and NaN tests and by the gradient check.
    let config = TrainConfig {
        mode: Mode::Head,
        epochs: 600,
        batch_size: 12,
        lr: 3e-3,
        patience: None,
        seed: 7,
        ..TrainConfig::default()
    };
    let out = train(&spec(), &config, &data, &Init::Scratch).unwrap();
    let net = Net::new(&out.spec, &out.weights, &Device::Cpu, DType::F32).unwrap();
    let (c, s) = (out.meta.position_centre, out.meta.position_scale);

    // Fits its training images: mean error within 5 % of the 4 m scene and 3°.
    let (_, fit) = candle_predict(&net, &train_samples, c, s);
    let fit = summary(&fit, &train_poses);
    eprintln!("train fit: {fit:?}");
    assert!(fit.position_error_m.mean <= 0.05 * 4.0, "{fit:?}");
    assert!(fit.rotation_error_deg.mean <= 3.0, "{fit:?}");

    // Held-out interpolated poses: better than always answering the mean training pose.
    let (test_input, est) = candle_predict(&net, &test_samples, c, s);
    let ours = summary(&est, &test_poses);
    let mean_pose = {
        let n = train_poses.len() as f64;
        let p = train_poses
            .iter()
            .map(|p| p.position)
            .sum::<squeezepose_geom::Vector3<f64>>()
            / n;
        // Quaternion mean with signs aligned to the first pose (q and -q are the same rotation).
        let q0 = train_poses[0].orientation.into_inner().coords;
        let q = train_poses
            .iter()
            .map(|p| p.orientation.into_inner().coords)
            .map(|q| if q.dot(&q0) < 0.0 { -q } else { q })
            .sum::<nalgebra::Vector4<f64>>()
            / n;
        pose_from([p.x, p.y, p.z], [q.w, q.x, q.y, q.z].map(|v| v / q.norm()))
    };
    let baseline = summary(&vec![mean_pose; test_poses.len()], &test_poses);
    eprintln!("held out: {ours:?}\nmean pose: {baseline:?}");
    assert!(
        ours.position_error_m.mean < baseline.position_error_m.mean,
        "{ours:?} vs {baseline:?}"
    );
    assert!(
        ours.rotation_error_deg.mean < baseline.rotation_error_deg.mean,
        "{ours:?} vs {baseline:?}"
    );

    // The exported file, run by tract, gives candle's numbers (world metres, unit quaternions).
    let bytes = out.to_onnx().unwrap();
    let model = PoseModel::load(&bytes, &EngineOptions::default()).unwrap();
    let tract = model.engine.infer(&test_input, test_samples.len()).unwrap();
    for (t, e) in tract.iter().zip(&est) {
        for i in 0..3 {
            assert!(
                (t.position[i] as f64 - e.position[i]).abs() < 1e-4 * (1.0 + e.position[i].abs()),
                "{t:?} vs {e:?}"
            );
        }
        let q = e.orientation;
        let sign = if (t.orientation[0] as f64) * q.w < 0.0 {
            -1.0
        } else {
            1.0
        };
        for (a, b) in t.orientation.iter().zip([q.w, q.i, q.j, q.k]) {
            assert!((*a as f64 - sign * b).abs() < 1e-4, "{t:?} vs {e:?}");
        }
    }

    // Evaluating the file on the held-out dataset gives the same errors and a DESIGN §9 report.
    let test_ds = squeezepose_dataset::Dataset {
        images: test_samples
            .iter()
            .zip(&test_poses)
            .map(|(s, p)| squeezepose_dataset::PosedImage {
                name: s.name.clone(),
                camera_id: 1,
                pose: *p,
                path: Some(dir.path().join(&s.name)),
            })
            .collect(),
        ..Default::default()
    };
    let report: EvalReport = squeezepose_train::evaluate_model(&model, &test_ds).unwrap();
    assert_eq!(report.summary.count, test_poses.len());
    assert!((report.summary.position_error_m.mean - ours.position_error_m.mean).abs() < 1e-3);
    let json = serde_json::to_value(&report).unwrap();
    for key in [
        "count",
        "position_error_m",
        "rotation_error_deg",
        "within",
        "per_image",
    ] {
        assert!(json.get(key).is_some(), "{key} missing in {json}");
    }
    assert!(json["within"]["0.5m_5deg"].is_number());
    let plots = dir.path().join("plots");
    let train_positions: Vec<_> = train_poses.iter().map(|p| p.position).collect();
    let files =
        squeezepose_train::plots::write_plots(&report, &train_positions, &plots, None).unwrap();
    assert_eq!(files.len(), 8);
    for f in &files {
        assert!(
            std::fs::metadata(f).unwrap().len() > 1000,
            "{}",
            f.display()
        );
    }
    if let Ok(keep) = std::env::var("SQUEEZEPOSE_TEST_KEEP_PLOTS") {
        for f in &files {
            std::fs::copy(f, std::path::Path::new(&keep).join(f.file_name().unwrap())).unwrap();
        }
    }
}

fn small_run(
    dir: &std::path::Path,
    mode: Mode,
    epochs: usize,
    seed: u64,
) -> (TrainData, TrainConfig) {
    let (poses, _) = common::grid_poses(3);
    let samples = plane_samples(dir, "small", &poses);
    let data = TrainData::split(&pre(), samples, None, 0.2, seed).unwrap();
    let config = TrainConfig {
        mode,
        epochs,
        batch_size: 4,
        seed,
        patience: None,
        ..TrainConfig::default()
    };
    (data, config)
}

#[test]
fn the_same_seed_and_data_give_identical_weights_and_another_seed_does_not() {
    let dir = tempfile::tempdir().unwrap();
    let (data, config) = small_run(dir.path(), Mode::Full, 3, 11);
    let a = train(&spec(), &config, &data, &Init::Scratch).unwrap();
    let b = train(&spec(), &config, &data, &Init::Scratch).unwrap();
    assert_eq!(a.weights, b.weights);
    assert_eq!(
        a.history.iter().map(|r| r.loss).collect::<Vec<_>>(),
        b.history.iter().map(|r| r.loss).collect::<Vec<_>>()
    );
    let c = train(
        &spec(),
        &TrainConfig { seed: 12, ..config },
        &data,
        &Init::Scratch,
    )
    .unwrap();
    assert_ne!(a.weights, c.weights);
}

/// The protocols train their plain and augmented models side by side in one process (each run's
/// steps on a rayon worker of the shared pool): each ends with the weights it gives alone.
#[test]
fn two_runs_at_once_end_with_the_weights_each_gives_alone() {
    let dir = tempfile::tempdir().unwrap();
    let (data_a, config_a) = small_run(dir.path(), Mode::Full, 3, 21);
    let (data_b, config_b) = small_run(dir.path(), Mode::Full, 4, 22);
    let alone_a = train(&spec(), &config_a, &data_a, &Init::Scratch).unwrap();
    let alone_b = train(&spec(), &config_b, &data_b, &Init::Scratch).unwrap();
    let (both_a, both_b) = std::thread::scope(|s| {
        let a = s.spawn(|| train(&spec(), &config_a, &data_a, &Init::Scratch).unwrap());
        let b = s.spawn(|| train(&spec(), &config_b, &data_b, &Init::Scratch).unwrap());
        (a.join().unwrap(), b.join().unwrap())
    });
    assert_eq!(both_a.weights, alone_a.weights);
    assert_eq!(both_b.weights, alone_b.weights);
    assert_ne!(alone_a.weights, alone_b.weights);
}

#[test]
fn a_resumed_run_ends_with_the_weights_of_an_uninterrupted_one() {
    let dir = tempfile::tempdir().unwrap();
    let (data, config) = small_run(dir.path(), Mode::Full, 4, 5);
    let config = TrainConfig {
        precise_bn: false,
        ..config
    };
    let straight = train(&spec(), &config, &data, &Init::Scratch).unwrap();
    let ck = dir.path().join("run.ckpt");
    let with_ck = TrainConfig {
        checkpoint: Some(ck.clone()),
        ..config.clone()
    };
    // Interrupt after two epochs (the observer cancels), then resume.
    let first = train_observed(&spec(), &with_ck, &data, &Init::Scratch, &mut |r| {
        if r.epoch == 2 {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    })
    .unwrap();
    assert_eq!(first.history.len(), 2);
    let resumed = train(&spec(), &with_ck, &data, &Init::Scratch).unwrap();
    assert_eq!(resumed.history.len(), 4);
    // (History goes through JSON in the checkpoint: compare to f32 precision; weights exactly.)
    let losses = |h: &[squeezepose_train::EpochRecord]| {
        h.iter()
            .map(|r| (r.epoch, r.loss as f32, r.val.map(|v| v.score as f32)))
            .collect::<Vec<_>>()
    };
    assert_eq!(losses(&resumed.history), losses(&straight.history));
    assert_eq!(resumed.weights, straight.weights);
    // A checkpoint of another run is refused: another seed, another loss weighting, another
    // real/rendered mix, or the same run without its augmentation.
    for other in [
        TrainConfig {
            seed: 99,
            ..with_ck.clone()
        },
        TrainConfig {
            beta: Some(3.0),
            ..with_ck.clone()
        },
        TrainConfig {
            real_share: 0.5,
            ..with_ck.clone()
        },
    ] {
        let err = train(&spec(), &other, &data, &Init::Scratch).unwrap_err();
        assert!(matches!(err, TrainError::Checkpoint { .. }), "{err}");
    }
    let augmented = TrainData {
        augment: Some(Arc::new(squeezepose_train::pipeline::Photometric::default())),
        ..data.clone()
    };
    let err = train(&spec(), &with_ck, &augmented, &Init::Scratch).unwrap_err();
    assert!(matches!(err, TrainError::Checkpoint { .. }), "{err}");
}

#[test]
fn head_mode_trains_only_the_heads_on_cached_features() {
    let dir = tempfile::tempdir().unwrap();
    let (data, config) = small_run(dir.path(), Mode::Head, 30, 3);
    let out = train(
        &spec(),
        &TrainConfig { lr: 1e-2, ..config },
        &data,
        &Init::Scratch,
    )
    .unwrap();
    let init = Weights::kaiming(&spec(), 3);
    for (name, t) in out.weights.iter() {
        let trunk = !(name.starts_with("fc.")
            || name.starts_with("position.")
            || name.starts_with("rotation."));
        assert_eq!(trunk, t == init.get(name).unwrap(), "{name}");
    }
    let first = out.history.first().unwrap().loss;
    let last = out.history.last().unwrap().loss;
    assert!(last < 0.7 * first, "{first} -> {last}");
    assert!(out.best_epoch.is_some());
}

struct NanAt(usize);

impl Augment for NanAt {
    fn augment(&self, batch: &mut [f32], _rendered: &[bool], ctx: &AugmentContext) {
        assert_eq!(batch.len(), ctx.n * 3 * ctx.width * ctx.height);
        if ctx.epoch == self.0 {
            batch[0] = f32::NAN;
        }
    }
}

#[test]
fn a_loss_that_turns_nan_stops_naming_the_epoch_and_keeps_the_last_good_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let (mut data, config) = small_run(dir.path(), Mode::Full, 5, 1);
    data.augment = Some(Arc::new(NanAt(3)));
    let ck = dir.path().join("nan.ckpt");
    let config = TrainConfig {
        checkpoint: Some(ck.clone()),
        ..config
    };
    let err = train(&spec(), &config, &data, &Init::Scratch).unwrap_err();
    match &err {
        TrainError::NonFinite {
            epoch, checkpoint, ..
        } => {
            assert_eq!(*epoch, 3);
            assert_eq!(checkpoint.as_deref(), Some(ck.as_path()));
        }
        other => panic!("unexpected {other}"),
    }
    let message = err.to_string();
    assert!(
        message.contains("epoch 3") && message.contains("epoch 2"),
        "{message}"
    );
    let kept = squeezepose_train::checkpoint::load(&ck, &Device::Cpu).unwrap();
    assert_eq!(kept.epoch, 2);
    kept.weights.validate(&spec()).unwrap();
}

#[test]
fn bad_inputs_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    // Empty dataset.
    let err = TrainData::split(&pre(), Vec::new(), None, 0.1, 1).unwrap_err();
    assert!(matches!(err, TrainError::EmptyDataset("training")), "{err}");
    // Missing image file: the error names the image.
    let (poses, _) = common::grid_poses(3);
    let mut ds = common::make_dataset(dir.path(), "m", &poses[..3]);
    ds.images[1].path = Some(dir.path().join("nope.png"));
    let err = load_samples(&ds, &pre()).unwrap_err();
    assert!(matches!(err, TrainError::MissingImage { .. }), "{err}");
    assert!(err.to_string().contains("m_001.png"), "{err}");
    // A file that is not an image.
    ds.images[1].path = Some(dir.path().join("m_001.png"));
    std::fs::write(dir.path().join("m_002.png"), b"not a png").unwrap();
    let err = load_samples(&ds, &pre()).unwrap_err();
    assert!(err.to_string().contains("m_002.png"), "{err}");
    // Too small to hold out a validation split.
    let samples = plane_samples(dir.path(), "few", &poses[..3]);
    let err = TrainData::split(&pre(), samples.clone(), None, 0.1, 1).unwrap_err();
    assert!(
        matches!(err, TrainError::TooSmallForValidation { images: 3, .. }),
        "{err}"
    );
    assert!(err.to_string().contains("--val"), "{err}");
    // An explicit empty validation set, wrong input size.
    assert!(TrainData::split(&pre(), samples.clone(), Some(Vec::new()), 0.1, 1).is_err());
    let data = TrainData::split(&pre(), samples, None, 0.0, 1).unwrap();
    let err = train(
        &ModelSpec::squeezenet11(96, 96),
        &TrainConfig::default(),
        &data,
        &Init::Scratch,
    )
    .unwrap_err();
    assert!(err.to_string().contains("64x48"), "{err}");
}

#[test]
fn precise_batchnorm_statistics_do_not_depend_on_the_order_of_the_images() {
    // Two halves of very different images one after the other, as a survey flies one part of a
    // scene and then another: statistics averaged over batches taken in that order would miss the
    // variance between the halves.
    let spec = ModelSpec::squeezenet11(32, 32);
    let n = 64;
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let train_samples: Vec<Sample> = (0..n)
        .map(|i| {
            let offset = if i < n / 2 { 1.5 } else { -1.5 };
            Sample {
                name: format!("{i}"),
                image: (0..3 * 32 * 32)
                    .map(|_| offset + rng.random_range(-0.3..0.3))
                    .collect(),
                pose: common::grid_pose(i as f64, 0.0, n),
                rendered: false,
                intrinsics: None,
            }
        })
        .collect();
    let data = TrainData {
        width: 32,
        height: 32,
        resize: ResizePolicy::CoverCenterCrop,
        train: train_samples.clone(),
        val: Vec::new(),
        augment: None,
        turn: None,
    };
    // A vanishing rate: the weights stay the initial ones, so only the statistics change.
    let config = TrainConfig {
        epochs: 1,
        batch_size: 16,
        lr: 1e-12,
        patience: None,
        precise_bn: true,
        ..TrainConfig::default()
    };
    let out = train(&spec, &config, &data, &Init::Scratch).unwrap();
    // The reference: the initial network's statistics over all 64 images as one batch.
    let net = Net::new(
        &spec,
        &Weights::kaiming(&spec, config.seed),
        &Device::Cpu,
        DType::F32,
    )
    .unwrap();
    let images: Vec<f32> = train_samples.iter().flat_map(|s| s.image.clone()).collect();
    let whole = squeezepose_train::native::forward(&net, &images, n, BnMode::Train).unwrap();
    let conv1 = whole
        .batch_stats
        .iter()
        .find(|s| s.layer == "conv1")
        .unwrap();
    let reference = conv1.var.to_vec1::<f32>().unwrap();
    let got = &out.weights.get("conv1.bn.var").unwrap().data;
    let ratio: f64 = got
        .iter()
        .zip(&reference)
        .map(|(&g, &r)| g as f64 / r.max(1e-12) as f64)
        .sum::<f64>()
        / reference.len() as f64;
    assert!(
        (0.8..1.2).contains(&ratio),
        "precise BN variance / whole-set variance: {ratio}"
    );
}

#[test]
fn a_turned_view_is_the_view_from_the_turned_pose() {
    // The warp against an independent computation: the plane drawn in closed form (`common`) from
    // the pose the turned label gives.
    use squeezepose_train::turn::{ViewTurn, input_intrinsics, turned_orientation, warp};
    let dir = tempfile::tempdir().unwrap();
    let camera = squeezepose_geom::Camera::pinhole(
        common::F,
        common::F,
        common::W as f64 / 2.0,
        common::H as f64 / 2.0,
        common::W as u32,
        common::H as u32,
    );
    let base = common::nadir_pose(0.3, -0.2, 3.0, 0.4, 0.05);
    let turn = ViewTurn {
        probability: 1.0,
        ..ViewTurn::default()
    };
    let k = input_intrinsics(&camera, &pre());
    let turns: Vec<_> = (0..6)
        .map(|i| turn.draw(&k, common::H, 11, i).unwrap())
        .collect();
    let mut poses = vec![base];
    poses.extend(
        turns
            .iter()
            .map(|r| Pose::new(base.position, turned_orientation(&base.orientation, r))),
    );
    let mut ds = common::make_dataset(dir.path(), "turn", &poses);
    ds.cameras.insert(1, camera);
    let samples = load_samples(&ds, &pre()).unwrap();
    assert_eq!(samples[0].intrinsics, Some(k));
    let (w, h) = (common::W, common::H);
    // Compared away from the borders, where the turned view sees what the original did not.
    let inner = |a: &[f32], b: &[f32]| {
        let (mut sum, mut n) = (0.0f64, 0usize);
        for c in 0..3 {
            for v in h / 4..3 * h / 4 {
                for u in w / 4..3 * w / 4 {
                    let i = c * w * h + v * w + u;
                    sum += (a[i] - b[i]).abs() as f64;
                    n += 1;
                }
            }
        }
        sum / n as f64
    };
    let mut warped = vec![0.0; samples[0].image.len()];
    for (r, truth) in turns.iter().zip(&samples[1..]) {
        assert!(r.angle() > 0.01, "a turn worth checking: {}", r.angle());
        warp(&samples[0].image, &mut warped, w, h, &k, r);
        let (turned, unturned) = (
            inner(&warped, &truth.image),
            inner(&samples[0].image, &truth.image),
        );
        // ImageNet-normalized units (about 4 per full range): off by a few 8-bit levels.
        assert!(
            turned < 0.08 && turned < unturned / 4.0,
            "warped {turned:.4}, unwarped {unturned:.4} (turn {:.2}°)",
            r.angle().to_degrees()
        );
    }
}
