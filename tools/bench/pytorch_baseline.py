#!/usr/bin/env python3
"""PyTorch's time for one prediction of the same network (issue #15's baseline), and its
outputs against the fixture the Rust kernels are tested with.

Builds torch.nn.LSTM + nn.Linear/ReLU from a model file (default: the bundled
services/predict/models/default.safetensors; a format-2 model's IMU calibration folded into the
input weights and its load scaling into the outputs, as exo-predict does), then

* checks them on the windows of services/predict/tests/fixtures/pytorch_reference.json (made
  with numpy from PyTorch's documented equations, make_reference.py): the largest difference,
  N, says whether that fixture is what PyTorch computes;
* times one prediction at batch 1 (a window of n frames, normalised, through the LSTM and the
  FC layers, scaled to N), as a Python caller would run it: torch.no_grad(), one thread and all
  threads, median over many calls after a warm-up.

    python3 tools/bench/pytorch_baseline.py [--model FILE] [--n 20] [--calls 3000] [--json]

`exo-bench --only table1 --pytorch` runs it and prints the ratio to its own kernels. Needs
Python 3 with torch and numpy (`pip install torch numpy`).
"""

import argparse
import importlib.util
import json
import os
import statistics
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, "..", ".."))
FIXTURES = os.path.join(ROOT, "services", "predict", "tests", "fixtures")


def fixture_module():
    spec = importlib.util.spec_from_file_location("make_reference", os.path.join(FIXTURES, "make_reference.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def fold_calibration(meta, t):
    """A format-2 model's IMU calibration folded into the input weights and normalisation, as
    exo-predict's Model does when it loads one (W_ih' = W_ih diag(1/s) R, mean' = R^T m,
    std' = 1, R block-diagonal over sites and acc/gyr triples), so PyTorch runs the same network
    on raw sensor axes; and the load scaling (wearer_n / reference_n) as an output factor."""
    t = dict(t)
    mean = np.array(meta["input_norm"]["mean"], np.float64)
    std = np.array(meta["input_norm"]["std"], np.float64)
    rots = (meta.get("align") or {}).get("rotations", [])
    if rots:
        ni = len(mean)
        r = np.zeros((ni, ni))
        for k, rk in enumerate(rots):
            for b in (6 * k, 6 * k + 3):
                r[b : b + 3, b : b + 3] = np.array(rk, np.float64)
        w = np.array(t["lstm.weight_ih_l0"], np.float64)
        t["lstm.weight_ih_l0"] = ((w / std) @ r).astype(np.float32)
        mean, std = r.T @ mean, np.ones_like(std)
    load = meta.get("load")
    factor = load["wearer_n"] / load["reference_n"] if load else 1.0
    return t, mean.astype(np.float32), std.astype(np.float32), factor


class Net(torch.nn.Module):
    def __init__(self, meta, t):
        super().__init__()
        t, mean, std, factor = fold_calibration(meta, t)
        w_ih = torch.from_numpy(np.array(t["lstm.weight_ih_l0"]))
        hidden = w_ih.shape[0] // 4
        self.lstm = torch.nn.LSTM(w_ih.shape[1], hidden, batch_first=True)
        with torch.no_grad():
            for name in ("weight_ih_l0", "weight_hh_l0", "bias_ih_l0", "bias_hh_l0"):
                getattr(self.lstm, name).copy_(torch.from_numpy(np.array(t[f"lstm.{name}"])))
        idx = sorted({int(k.split(".")[1]) for k in t if k.startswith("fc.")})
        layers = []
        for j in idx:
            w = torch.from_numpy(np.array(t[f"fc.{j}.weight"]))
            lin = torch.nn.Linear(w.shape[1], w.shape[0])
            with torch.no_grad():
                lin.weight.copy_(w)
                lin.bias.copy_(torch.from_numpy(np.array(t[f"fc.{j}.bias"])))
            layers += [torch.nn.ReLU(), lin]
        self.fc = torch.nn.Sequential(*layers)
        self.mean = torch.from_numpy(mean)
        self.std = torch.from_numpy(std)
        scale = meta["output_scale"]
        if "mean" in scale:
            self.off = factor * torch.tensor(scale["mean"], dtype=torch.float32)
            self.gain = factor * torch.tensor(scale["std"], dtype=torch.float32)
        else:
            self.gain = factor * torch.tensor(scale["scale"], dtype=torch.float32)
            self.off = torch.zeros_like(self.gain)

    def forward(self, x):  # x: [B, n, I] raw inputs
        _, (h, _) = self.lstm((x - self.mean) / self.std)
        return self.off + self.gain * self.fc(h[-1])


def time_calls(net, x, calls):
    with torch.no_grad():
        for _ in range(calls // 10 + 50):
            net(x)
        ts = []
        for _ in range(calls):
            t0 = time.perf_counter_ns()
            net(x)
            ts.append(time.perf_counter_ns() - t0)
    return statistics.median(ts) / 1000.0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default=os.path.join(ROOT, "services", "predict", "models", "default.safetensors"))
    ap.add_argument("--n", type=int, default=None, help="window (default: the model's n)")
    ap.add_argument("--calls", type=int, default=3000)
    ap.add_argument("--json", action="store_true", help="one JSON object on stdout")
    a = ap.parse_args()
    ref = fixture_module()
    _, meta, t = ref.load(a.model)
    net = Net(meta, t).eval()
    n = a.n or meta["n"]
    # the fixture's windows, when the model is the one it was made from
    diff = None
    fx_path = os.path.join(FIXTURES, "pytorch_reference.json")
    fx = json.load(open(fx_path))
    if os.path.abspath(a.model) == os.path.abspath(os.path.join(ROOT, fx["model"])):
        with torch.no_grad():
            diff = 0.0
            for w, want in zip(fx["windows"], fx["expected_n"]):
                got = net(torch.tensor([w], dtype=torch.float32))[0].numpy()
                diff = max(diff, float(np.max(np.abs(got.astype(np.float64) - np.array(want)))))
    rng = np.random.default_rng(1)
    mean, std = net.mean.numpy(), np.array(meta["input_norm"]["std"], np.float32)
    x = torch.from_numpy((mean + std * rng.standard_normal((1, n, len(mean)))).astype(np.float32))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    one = time_calls(net, x, a.calls)
    torch.set_num_threads(threads)
    all_threads = time_calls(net, x, a.calls)
    out = {
        "torch": torch.__version__,
        "model": a.model,
        "n": n,
        "calls": a.calls,
        "median_us_1_thread": one,
        "median_us_all_threads": all_threads,
        "threads": threads,
        "max_abs_diff_from_fixture_n": diff,
    }
    if a.json:
        print(json.dumps(out))
    else:
        print(f"PyTorch {torch.__version__}, batch 1, n = {n}: {one:.1f} us per prediction on 1 thread, "
              f"{all_threads:.1f} us on {threads}")
        if diff is not None:
            print(f"outputs against {os.path.relpath(fx_path, ROOT)}: largest difference {diff:.2e} N")


if __name__ == "__main__":
    main()
