//! Helpers shared by the integration tests: an independent reference forward pass, the Python bench
//! environment (skipped loudly when absent) and `.npy` writing.

#![allow(dead_code, unreachable_pub)]

use std::path::{Path, PathBuf};
use std::process::Command;

use squeezepose_geom::rotation_from_columns;
use squeezepose_model::{Layer, ModelMeta, ModelSpec, RotationOutput, Tensor, Weights};

/// A small deterministic generator (xorshift) for test data.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Self(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    /// Uniform in [0, 1).
    pub fn f32(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 / (1u64 << 24) as f32
    }
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.f32()
    }
}

/// Kaiming weights with BatchNorm statistics and biases made non-trivial, so the tests exercise
/// every parameter.
pub fn busy_weights(spec: &ModelSpec, seed: u64) -> Weights {
    let mut w = Weights::kaiming(spec, seed);
    let mut rng = Rng::new(seed + 1000);
    for p in spec.params() {
        let t = w.get_mut(&p.name).unwrap();
        let name = p.name.as_str();
        if name.ends_with(".bn.gamma") {
            t.data.iter_mut().for_each(|v| *v = rng.range(0.5, 1.5));
        } else if name.ends_with(".bn.var") {
            t.data.iter_mut().for_each(|v| *v = rng.range(0.5, 2.0));
        } else if name.ends_with(".bn.beta")
            || name.ends_with(".bn.mean")
            || name.ends_with(".bias")
        {
            t.data.iter_mut().for_each(|v| *v = rng.range(-0.2, 0.2));
        }
    }
    w
}

pub fn test_meta() -> ModelMeta {
    ModelMeta {
        position_centre: [10.0, -20.0, 3.5],
        position_scale: 7.25,
        environment: "test-env".into(),
        version: "42".into(),
        training_summary: r#"{"epochs":3,"loss":0.5}"#.into(),
        ..ModelMeta::default()
    }
}

pub fn random_input(n: usize, spec: &ModelSpec, seed: u64) -> Vec<f32> {
    let mut rng = Rng::new(seed);
    (0..n * 3 * spec.input_width * spec.input_height)
        .map(|_| rng.range(-2.0, 2.0))
        .collect()
}

/// Activation `[C, H, W]` in f64.
struct Act {
    c: usize,
    h: usize,
    w: usize,
    v: Vec<f64>,
}

fn param<'a>(w: &'a Weights, name: &str) -> &'a Tensor {
    w.get(name).unwrap_or_else(|| panic!("missing {name}"))
}

fn conv_bn_leaky(x: &Act, c: &squeezepose_model::ConvLayer, w: &Weights, spec: &ModelSpec) -> Act {
    let k = c.kernel;
    let (oh, ow) = (c.output_size(x.h), c.output_size(x.w));
    let wt = &param(w, &format!("{}.weight", c.name)).data;
    let b = &param(w, &format!("{}.bias", c.name)).data;
    let g = &param(w, &format!("{}.bn.gamma", c.name)).data;
    let be = &param(w, &format!("{}.bn.beta", c.name)).data;
    let m = &param(w, &format!("{}.bn.mean", c.name)).data;
    let var = &param(w, &format!("{}.bn.var", c.name)).data;
    let mut out = vec![0f64; c.out_channels * oh * ow];
    for o in 0..c.out_channels {
        for y in 0..oh {
            for xx in 0..ow {
                let mut s = b[o] as f64;
                for i in 0..c.in_channels {
                    for ky in 0..k {
                        for kx in 0..k {
                            let iy = (y * c.stride + ky) as isize - c.pad as isize;
                            let ix = (xx * c.stride + kx) as isize - c.pad as isize;
                            if iy < 0 || ix < 0 || iy >= x.h as isize || ix >= x.w as isize {
                                continue;
                            }
                            let xv = x.v[(i * x.h + iy as usize) * x.w + ix as usize];
                            s += xv * wt[((o * c.in_channels + i) * k + ky) * k + kx] as f64;
                        }
                    }
                }
                let bn = g[o] as f64 * (s - m[o] as f64)
                    / (var[o] as f64 + spec.bn_epsilon as f64).sqrt()
                    + be[o] as f64;
                out[(o * oh + y) * ow + xx] = leaky(bn, spec);
            }
        }
    }
    Act {
        c: c.out_channels,
        h: oh,
        w: ow,
        v: out,
    }
}

fn leaky(v: f64, spec: &ModelSpec) -> f64 {
    if v >= 0.0 {
        v
    } else {
        spec.leaky_slope as f64 * v
    }
}

/// Max pooling in PyTorch's ceil mode, written from its definition (windows clipped to the input).
fn maxpool_ceil(x: &Act, k: usize, s: usize) -> Act {
    let out_len = |l: usize| {
        let mut o = (l - k).div_ceil(s) + 1;
        if (o - 1) * s >= l {
            o -= 1;
        }
        o
    };
    let (oh, ow) = (out_len(x.h), out_len(x.w));
    let mut out = vec![f64::NEG_INFINITY; x.c * oh * ow];
    for c in 0..x.c {
        for y in 0..oh {
            for xx in 0..ow {
                let mut m = f64::NEG_INFINITY;
                for ky in 0..k {
                    for kx in 0..k {
                        let (iy, ix) = (y * s + ky, xx * s + kx);
                        if iy < x.h && ix < x.w {
                            m = m.max(x.v[(c * x.h + iy) * x.w + ix]);
                        }
                    }
                }
                out[(c * oh + y) * ow + xx] = m;
            }
        }
    }
    Act {
        c: x.c,
        h: oh,
        w: ow,
        v: out,
    }
}

fn fc(x: &[f64], name: &str, w: &Weights) -> Vec<f64> {
    let wt = param(w, &format!("{name}.weight"));
    let b = &param(w, &format!("{name}.bias")).data;
    let (o, i) = (wt.shape[0], wt.shape[1]);
    assert_eq!(i, x.len());
    (0..o)
        .map(|r| {
            b[r] as f64
                + (0..i)
                    .map(|c| wt.data[r * i + c] as f64 * x[c])
                    .sum::<f64>()
        })
        .collect()
}

/// The network's forward pass for one image, written independently of the ONNX builder (f64).
pub fn reference_forward(
    spec: &ModelSpec,
    w: &Weights,
    meta: &ModelMeta,
    image: &[f32],
) -> ([f64; 3], [f64; 4]) {
    let mut x = Act {
        c: 3,
        h: spec.input_height,
        w: spec.input_width,
        v: image.iter().map(|&v| v as f64).collect(),
    };
    let mut flat: Option<Vec<f64>> = None;
    for layer in &spec.layers {
        match layer {
            Layer::Conv(c) => x = conv_bn_leaky(&x, c, w, spec),
            Layer::MaxPool(p) => x = maxpool_ceil(&x, p.kernel, p.stride),
            Layer::Fire(f) => {
                let s = conv_bn_leaky(&x, &f.squeeze_conv(), w, spec);
                let e1 = conv_bn_leaky(&s, &f.expand1x1_conv(), w, spec);
                let e3 = conv_bn_leaky(&s, &f.expand3x3_conv(), w, spec);
                let mut v = e1.v;
                v.extend(e3.v);
                x = Act {
                    c: e1.c + e3.c,
                    h: s.h,
                    w: s.w,
                    v,
                };
            }
            Layer::GlobalAvgPool => {
                let hw = (x.h * x.w) as f64;
                flat = Some(
                    (0..x.c)
                        .map(|c| x.v[c * x.h * x.w..(c + 1) * x.h * x.w].iter().sum::<f64>() / hw)
                        .collect(),
                );
            }
            // Channel-major, as the activations are stored.
            Layer::Flatten => flat = Some(x.v.clone()),
            Layer::Fc(f) => {
                let y = fc(flat.as_ref().unwrap(), &f.name, w);
                flat = Some(if f.leaky_relu {
                    y.into_iter().map(|v| leaky(v, spec)).collect()
                } else {
                    y
                });
            }
        }
    }
    let d = flat.unwrap();
    let p = fc(&d, &spec.position_head.name, w);
    let q = fc(&d, &spec.rotation_head.name, w);
    let q = match spec.rotation_output() {
        RotationOutput::Quaternion => q,
        RotationOutput::Columns => {
            let r = rotation_from_columns([q[0], q[1], q[2]], [q[3], q[4], q[5]]).unwrap();
            vec![r.w, r.i, r.j, r.k]
        }
    };
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    let s = meta.position_scale as f64;
    let c = meta.position_centre;
    (
        [
            c[0] as f64 + s * p[0],
            c[1] as f64 + s * p[1],
            c[2] as f64 + s * p[2],
        ],
        [q[0] / n, q[1] / n, q[2] / n, q[3] / n],
    )
}

/// Set to `1` (CI does, once the bench environment is set up) to make a missing bench Python
/// environment or onnxruntime library fail the tests that need it instead of skipping them.
pub const REQUIRE_ENV: &str = "SQUEEZEPOSE_REQUIRE_ONNX";

/// Whether `SQUEEZEPOSE_REQUIRE_ONNX=1`.
pub fn onnx_required() -> bool {
    std::env::var(REQUIRE_ENV).as_deref() == Ok("1")
}

/// Skips `test` loudly for `why`, or fails it when [`onnx_required`]. The SKIP line goes straight
/// to the stderr stream, not through `eprintln!`, which the test harness would capture.
pub fn skip(test: &str, why: &str) {
    if onnx_required() {
        panic!("{REQUIRE_ENV}=1 but {test} cannot run: {why}");
    }
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "\n*** SKIP {test}: {why} ***\n");
}

/// `$BENCH_PY` when it points at an existing interpreter; otherwise a loud [`skip`] (or a failure
/// when the environment is required).
pub fn bench_py(test: &str) -> Option<PathBuf> {
    match std::env::var_os("BENCH_PY").map(PathBuf::from) {
        Some(p) if p.is_file() => Some(p),
        _ => {
            skip(
                test,
                "BENCH_PY is not set or missing (eval \"$(../shared/bench/setup.sh)\")",
            );
            None
        }
    }
}

/// Folder of `/work/shared/bench` (or `$SQUEEZEPOSE_BENCH_DIR`).
pub fn bench_dir() -> PathBuf {
    std::env::var_os("SQUEEZEPOSE_BENCH_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/bench"))
}

/// `libonnxruntime.so`: `$ORT_DYLIB_PATH`, or the one inside the bench venv's onnxruntime wheel.
pub fn ort_library(py: Option<&Path>) -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("ORT_DYLIB_PATH").map(PathBuf::from)
        && p.is_file()
    {
        return Some(p);
    }
    let py = py?;
    let out = Command::new(py)
        .args(["-c", "import onnxruntime, os; print(os.path.join(os.path.dirname(onnxruntime.__file__), 'capi'))"])
        .output()
        .ok()?;
    let dir = PathBuf::from(String::from_utf8(out.stdout).ok()?.trim());
    let mut libs: Vec<PathBuf> = std::fs::read_dir(&dir)
        .ok()?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libonnxruntime.so"))
        })
        .collect();
    libs.sort();
    libs.pop()
}

/// Writes a float32 `.npy` file.
pub fn write_npy(path: &Path, shape: &[usize], data: &[f32]) {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_str = if dims.len() == 1 {
        format!("({},)", dims[0])
    } else {
        format!("({})", dims.join(", "))
    };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_str}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    bytes.extend_from_slice(&(header.len() as u16).to_le_bytes());
    bytes.extend_from_slice(header.as_bytes());
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    std::fs::write(path, bytes).unwrap();
}
