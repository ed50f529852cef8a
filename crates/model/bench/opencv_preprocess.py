#!/usr/bin/env python3
"""OpenCV anchor for `squeezepose bench preprocess`: imdecode(IMREAD_REDUCED_COLOR_8) + resize to cover
224x224 + centre crop + ImageNet normalization, on one thread.
Usage: $BENCH_PY opencv_preprocess.py IMAGE [--size 224] [--iters 30]
Prints one JSON line {"bench":"opencv_preprocess","median_ms":..,"decoded":[w,h]}."""
import argparse, json, time, cv2, numpy as np
p = argparse.ArgumentParser(); p.add_argument("image"); p.add_argument("--size", type=int, default=224)
p.add_argument("--iters", type=int, default=30); p.add_argument("--flag", default="IMREAD_REDUCED_COLOR_8")
a = p.parse_args()
cv2.setNumThreads(1)
buf = np.frombuffer(open(a.image, "rb").read(), np.uint8)
MEAN, STD = np.array([0.485, 0.456, 0.406], np.float32), np.array([0.229, 0.224, 0.225], np.float32)
S = a.size
def run():
    img = cv2.imdecode(buf, getattr(cv2, a.flag))
    h, w = img.shape[:2]; s = S / min(h, w)
    img = cv2.resize(img, (max(S, round(w * s)), max(S, round(h * s))), interpolation=cv2.INTER_AREA)
    h2, w2 = img.shape[:2]; y, x = (h2 - S) // 2, (w2 - S) // 2
    t = ((img[y:y + S, x:x + S, ::-1].astype(np.float32) / 255 - MEAN) / STD).transpose(2, 0, 1)
    return np.ascontiguousarray(t), (w, h)
for _ in range(3): run()
ts = []
for _ in range(a.iters):
    t = time.perf_counter(); _, dec = run(); ts.append(time.perf_counter() - t)
print(json.dumps({"bench": "opencv_preprocess", "flag": a.flag, "decoded": list(dec), "median_ms": round(float(np.median(ts)) * 1e3, 3)}))
