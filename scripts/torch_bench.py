"""PyTorch side of `owas bench --with-pytorch`: times the reference model (shared/reference,
PyTorch eager, fp32, 2 threads) on request, so that owas can interleave its own runs with these
in one process lifetime on the same machine.

    python torch_bench.py REFERENCE_DIR

Reads one JSON request per line on stdin, answers one JSON line on stdout:
    {"cmd": "forward", "decoder": "teu"|"pgcn", "V": 26|50, "runs": 20, "warmup": 3}
        -> {"times_ms": [...]}            eval + no_grad, N=1, T=120
    {"cmd": "train", "runs": 3, "warmup": 1}
        -> {"times_ms": [...]}            EPGCN, N=16, T=120, V=26, mixup + CE + TC, SGD step
    {"cmd": "sgemm", "n": 2048, "runs": 5} -> {"gflops_best": x, "gflops_median": y}
    {"cmd": "replay", "decoder": "teu"|"pgcn", "V": 26, "K": 11, "widths": [8, 16, 32],
     "teu_width": 16, "jpu_width": 8, "windows": n, "batch": b, "T": 120}
        -> {"seconds": s}                 eval + no_grad over n windows in batches of b
    {"cmd": "quit"}
The first line written is {"ready": true, "torch": version, "threads": n}.
"""
import json
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, sys.argv[1])
from epgcn import Model  # noqa: E402
from losses import TemporalClusteringLoss, epgcn_loss, mixup  # noqa: E402

torch.set_num_threads(2)
torch.manual_seed(0)
T = 120
K_FOR_V = {26: 14, 50: 37}
models = {}


def timed(fn, warmup, runs):
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ts.append(1e3 * (time.perf_counter() - t0))
    return ts


def forward(req):
    key = (req["decoder"], req["V"])
    if key not in models:
        V = req["V"]
        models[key] = (Model(num_class=K_FOR_V[V], num_point=V, decoder=req["decoder"]).eval(),
                       torch.randn(1, 3, T, V))
    model, x = models[key]
    with torch.no_grad():
        return {"times_ms": timed(lambda: model(x), req.get("warmup", 3), req["runs"])}


train_state = {}


def train(req):
    if not train_state:
        N, V = 16, 26
        model = Model(num_class=14, num_point=V, decoder="teu").train()
        x = torch.randn(N, 3, T, V)
        y = torch.randint(0, 14, (N, T))
        opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9, nesterov=True, weight_decay=1e-3)
        tc = TemporalClusteringLoss(14, model.decoder.out_channels)
        rng = np.random.default_rng(0)

        def step():
            opt.zero_grad(set_to_none=True)
            xm, ya, yb, lam = mixup(x, y, 0.2, rng=rng)
            loss, _ = epgcn_loss(model(xm), ya, yb, lam, tc, beta=1.0)
            loss.backward()
            opt.step()
        train_state["step"] = step
    return {"times_ms": timed(train_state["step"], req.get("warmup", 1), req["runs"])}


def sgemm(req):
    n = req.get("n", 2048)
    a, b = torch.randn(n, n), torch.randn(n, n)
    ts = timed(lambda: a @ b, 2, req.get("runs", 5))
    fl = 2 * n ** 3 / 1e6
    return {"gflops_best": fl / min(ts), "gflops_median": fl / statistics.median(ts)}


def replay(req):
    model = Model(num_class=req["K"], num_point=req["V"], decoder=req["decoder"],
                  teu_width=req["teu_width"], widths=tuple(req["widths"]),
                  jpu_width=req["jpu_width"]).eval()
    n, b, t = req["windows"], max(1, req["batch"]), req.get("T", T)
    xb = torch.randn(b, 3, t, req["V"])
    with torch.no_grad():
        model(xb[:1])  # first-call allocations out of the timing
        t0 = time.perf_counter()
        left = n
        while left > 0:
            k = min(b, left)
            model(xb[:k])
            left -= k
        return {"seconds": time.perf_counter() - t0}


def main():
    print(json.dumps({"ready": True, "torch": torch.__version__, "threads": torch.get_num_threads()}), flush=True)
    for line in sys.stdin:
        line = line.strip()
        if not line:
            continue
        req = json.loads(line)
        cmd = req.get("cmd")
        if cmd == "quit":
            break
        try:
            out = {"forward": forward, "train": train, "sgemm": sgemm, "replay": replay}[cmd](req)
        except Exception as e:  # reported to the caller, which prints it
            out = {"error": f"{type(e).__name__}: {e}"}
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
