#!/usr/bin/env python3
"""A photo-like test JPEG for the preprocessing benchmark: 1/f ("pink") colour texture at all scales,
a few hard-edged shapes (fields, roads, roofs), a vignette and mild sensor noise, encoded by OpenCV
(libjpeg-turbo, 4:2:0) at the given quality. Deterministic for a seed.
Usage: $BENCH_PY make_photo.py OUT.jpg [--size 4000x2250] [--quality 90] [--seed 1] [--noise 2.0]"""
import argparse, cv2, numpy as np
p = argparse.ArgumentParser(); p.add_argument("out"); p.add_argument("--size", default="4000x2250")
p.add_argument("--quality", type=int, default=90); p.add_argument("--seed", type=int, default=1)
p.add_argument("--noise", type=float, default=2.0); p.add_argument("--restart", type=int, default=0)
a = p.parse_args()
W, H = map(int, a.size.split("x"))
rng = np.random.default_rng(a.seed)
fy = np.fft.fftfreq(H)[:, None]; fx = np.fft.rfftfreq(W)[None, :]
f = np.sqrt(fx * fx + fy * fy); f[0, 0] = 1.0
img = np.zeros((H, W, 3), np.float32)
base = np.array([[0.9, 1.0, 0.8], [0.3, 0.5, 0.2], [0.2, 0.2, 0.4]], np.float32)  # colour mixing
for c in range(3):
    spec = (rng.standard_normal(f.shape) + 1j * rng.standard_normal(f.shape)) / f ** 1.1
    spec[0, 0] = 0
    n = np.fft.irfft2(spec, s=(H, W)).astype(np.float32)
    n /= n.std()
    img += n[:, :, None] * base[c][None, None, :]
img = 118 + 38 * img
for _ in range(60):  # hard-edged structures
    x0, y0 = rng.integers(0, W), rng.integers(0, H)
    w, h = rng.integers(20, 600), rng.integers(20, 400)
    col = rng.uniform(40, 220, 3)
    cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + w), int(y0 + h)), tuple(float(v) for v in col), -1)
for _ in range(25):
    pts = rng.integers(0, [W, H], size=(2, 2))
    cv2.line(img, tuple(int(v) for v in pts[0]), tuple(int(v) for v in pts[1]),
             tuple(float(v) for v in rng.uniform(60, 200, 3)), int(rng.integers(3, 30)), cv2.LINE_AA)
yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
vig = 1 - 0.35 * (((xx - W / 2) / W) ** 2 + ((yy - H / 2) / H) ** 2)
img = img * vig[:, :, None] + rng.normal(0, a.noise, img.shape).astype(np.float32)
img = np.clip(img, 0, 255).astype(np.uint8)
params = [cv2.IMWRITE_JPEG_QUALITY, a.quality]
if a.restart:
    params += [cv2.IMWRITE_JPEG_RST_INTERVAL, a.restart]
ok, buf = cv2.imencode(".jpg", img, params)
assert ok
open(a.out, "wb").write(buf.tobytes())
print(f"{a.out}: {W}x{H} q{a.quality} {len(buf)} bytes")
