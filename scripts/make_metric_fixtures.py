#!/usr/bin/env python3
"""Writes tests/fixtures/metrics/reference.json: seeded random inputs and the values that the
reference metrics (shared/reference/metrics.py: numpy, scipy, scikit-learn) give on them.
tests/metrics.rs checks the Rust metrics against these numbers.

    scripts/setup_metrics_venv.sh            # venv at /work/venvs/metrics (pinned versions)
    /work/venvs/metrics/bin/python scripts/make_metric_fixtures.py [--shared DIR] [--out FILE]
    /work/venvs/metrics/bin/python scripts/make_metric_fixtures.py --check   # exit 1 if stale

The reference runs with its defaults (mstcn_quirk=True, bg_class=()) unless a case says
otherwise; some cases use the other settings to cover both branches.  K-means differs between
implementations, so the K-means cases use well-separated blobs whose best clustering is
unambiguous.  The `evaluate` cases compose the reference functions in the way documented on
owas::metrics::evaluate (open-set labels, unknown = -2).
"""
import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np

UNKNOWN = -2
REPO = Path(__file__).resolve().parent.parent


def find_shared(arg):
    for cand in [arg, os.environ.get("OWAS_SHARED"), REPO / "shared", REPO.parent / "shared", "/work/shared"]:
        if cand and (Path(cand) / "reference" / "metrics.py").is_file():
            return Path(cand)
    sys.exit("cannot find shared/reference/metrics.py (pass --shared)")


def label_sequence(rng, n_classes, length, pad_p=0.3):
    """runs of random classes (lengths 1..25), sometimes a 1-frame last run, sometimes -1 padding."""
    out = []
    while len(out) < length:
        out += [int(rng.integers(n_classes))] * int(rng.integers(1, 26))
    out = out[:length]
    if rng.random() < 0.4:
        out[-1] = (out[-2] + 1) % n_classes  # a one-frame last segment (exercises the quirk)
    if rng.random() < pad_p:
        k = int(rng.integers(1, 6))
        out[-k:] = [-1] * k
    if rng.random() < pad_p:
        out[0] = -1
    return out


def perturb(rng, gt, n_classes):
    """a plausible prediction: shifted boundaries, relabelled runs, spurious short segments."""
    p = [g if g >= 0 else int(rng.integers(n_classes)) for g in gt]
    for i in range(1, len(p)):
        if p[i] != p[i - 1] and rng.random() < 0.5:
            s = int(rng.integers(-3, 4))
            j = min(max(i + s, 0), len(p) - 1)
            lo, hi = sorted((i, j))
            p[lo:hi] = [p[i - 1] if s > 0 else p[i]] * (hi - lo)
    for _ in range(int(rng.integers(0, 4))):
        i, n, c = int(rng.integers(len(p))), int(rng.integers(1, 4)), int(rng.integers(n_classes))
        p[i : i + n] = [c] * len(p[i : i + n])
    if rng.random() < 0.3:
        p[int(rng.integers(len(p)))] = int(rng.integers(n_classes))
    return p[: len(gt)]


def segment_cases(M, rng):
    cases = []
    for labels in ([1, 1, 2], [5], [], [0, 0, 0], [3, 4, 3, 3, 4]):
        for quirk in (True, False):
            for bg in ((), (0,), (3,)):
                l, s, e = M.segments(labels, bg_class=bg, mstcn_quirk=quirk)
                cases.append(dict(labels=labels, quirk=quirk, bg=list(bg),
                                  out=[[int(a), int(b), int(c)] for a, b, c in zip(l, s, e)]))
    for _ in range(10):
        labels = label_sequence(rng, 4, int(rng.integers(1, 40)), pad_p=0)
        quirk = bool(rng.random() < 0.5)
        bg = (0,) if rng.random() < 0.3 else ()
        l, s, e = M.segments(labels, bg_class=bg, mstcn_quirk=quirk)
        cases.append(dict(labels=labels, quirk=quirk, bg=list(bg),
                          out=[[int(a), int(b), int(c)] for a, b, c in zip(l, s, e)]))
    return cases


def segmental_cases(M, rng):
    cases = []
    # hand-picked: the reference's own demo and the zero-length-last-segment NaN path
    fixed = [([[0, 0, 1, 1, 1, 1, 2, 2, 2, 2]], [[0, 0, 0, 1, 1, 1, 1, 2, 2, 2]]),
             ([[1, 1, 2]], [[1, 1, 2]]),
             ([[1, 1, 2], [3, 3, 3, 3]], [[1, 2, 2], [3, 3, 4, 4]]),
             ([[-1, -1]], [[-1, -1]])]
    for preds, gts in fixed:
        cases.append((preds, gts, (), True))
    for i in range(40):
        n_seq = int(rng.integers(1, 5))
        n_classes = int(rng.integers(2, 7))
        gts = [label_sequence(rng, n_classes, int(rng.integers(5, 120))) for _ in range(n_seq)]
        preds = [perturb(rng, g, n_classes) for g in gts]
        quirk = i % 4 != 3
        bg = (0,) if i % 5 == 4 else ()
        cases.append((preds, gts, bg, quirk))
    out = []
    for preds, gts, bg, quirk in cases:
        f1 = M.f1_at_k(preds, gts, bg_class=bg, mstcn_quirk=quirk)
        # the reference's edit_score always cuts segments with its default (quirk on); only the
        # labels of the segments matter there, so the quirk does not change it
        out.append(dict(preds=preds, gts=gts, bg=list(bg), quirk=quirk,
                        acc=M.frame_accuracy(preds, gts),
                        f1=[f1[0.10], f1[0.25], f1[0.50]],
                        edit=M.edit_score(preds, gts, bg_class=bg)))
    return out


def auroc_cases(M, rng):
    out = [dict(is_ood=[0, 0, 1, 1], score=[0.1, 0.4, 0.35, 0.8])]
    for i in range(20):
        n = int(rng.integers(4, 300))
        y = rng.random(n) < rng.uniform(0.1, 0.9)
        y[0], y[1] = True, False
        s = rng.normal(size=n) + y * rng.uniform(0, 2)
        if i % 2:
            s = np.round(s, 1)  # many ties
        out.append(dict(is_ood=[int(v) for v in y], score=[float(np.float32(v)) for v in s]))
    for c in out:
        c["auroc"] = M.auroc(c["is_ood"], np.asarray(c["score"], dtype=np.float32))
    return out


def hungarian_cases(M, rng):
    out = [dict(clusters=[5, 5, 7, 7, 7, 9], truth=[1, 1, 2, 2, 3, 3]),
           dict(clusters=[7, 7, 7, 8, 8, 9, 9, 9], truth=[0, 0, 1, 1, 1, 2, 2, 0]),
           dict(clusters=[0, 1, 2, 3, 0, 1], truth=[4, 4, 5, 5, 4, 5])]
    for _ in range(15):
        n = int(rng.integers(1, 200))
        kc, kt = int(rng.integers(1, 6)), int(rng.integers(1, 6))
        t = rng.integers(kt, size=n) + 10
        c = np.where(rng.random(n) < 0.6, t - 10, rng.integers(kc, size=n)) % kc
        out.append(dict(clusters=[int(v) for v in c], truth=[int(v) for v in t]))
    for c in out:
        acc, mapping = M.hungarian_accuracy(c["clusters"], c["truth"])
        c["acc"] = acc
        c["mapping"] = sorted([int(k), int(v)] for k, v in mapping.items())
    return out


def blobs(rng, classes, n_per, dim, spread=10.0, noise=0.5):
    centres = {c: rng.normal(size=dim) * spread for c in classes}
    feats, truth = [], []
    for c in classes:
        n = int(rng.integers(max(2, n_per // 2), n_per + 1))
        feats.append(centres[c] + rng.normal(size=(n, dim)) * noise)
        truth += [c] * n
    perm = rng.permutation(len(truth))
    return np.concatenate(feats)[perm].astype(np.float32), np.asarray(truth)[perm], centres


def kmeans_cases(M, rng):
    out = []
    for i in range(6):
        k = int(rng.integers(2, 6))
        dim = int(rng.integers(2, 17))
        feats, truth, _ = blobs(rng, list(range(20, 20 + k)), 40, dim)
        acc, _ = M.kmeans_ood_accuracy(feats.astype(np.float64), truth, seed=0, n_init=10)
        out.append(dict(features=[float(v) for v in feats.reshape(-1)], dim=dim, k=k,
                        truth=[int(v) for v in truth], acc=acc))
    return out


def evaluate_cases(M, rng):
    from sklearn.cluster import KMeans
    out = []
    for case in range(4):
        known = [0, 1, 2, 3, 5]
        novel = [4, 6, 7]
        dim = 6
        centres = {c: rng.normal(size=dim) * 10 for c in known + novel}
        seqs = []
        for s in range(int(rng.integers(2, 5))):
            gt = label_sequence(rng, 8, int(rng.integers(30, 150)))
            frames = []
            pred_seq = perturb(rng, gt, 8)
            for g, p in zip(gt, pred_seq):
                is_novel_truth = g in novel
                # the detector: mostly right, sometimes wrong both ways
                flag = (rng.random() < 0.85) if is_novel_truth else (rng.random() < 0.1)
                pred = known.index(p) if p in known else int(rng.integers(len(known)))
                novelty = float(np.float32(np.clip(0.6 * is_novel_truth + rng.normal(0.2, 0.2), 0, 1)))
                if case == 1:
                    novelty = float(np.float32(np.round(novelty, 1)))
                # known frames the detector flagged look like some novel class, so the flagged
                # set still has exactly len(novel) well-separated blobs
                c = g if g >= 0 else known[0]
                if flag and not is_novel_truth:
                    c = novel[int(rng.integers(len(novel)))]
                feat = centres[c] + rng.normal(size=dim) * 0.3
                pseudo = int(rng.integers(len(novel))) if flag else None
                if flag and is_novel_truth and rng.random() < 0.8:
                    pseudo = novel.index(g)
                frames.append(dict(truth=int(g), pred=pred, novelty=novelty, novel=bool(flag),
                                   feat=[float(np.float32(v)) for v in feat], pseudo=pseudo))
            seqs.append(dict(name=f"seq{s}", frames=frames))

        lab = [f for s in seqs for f in s["frames"] if f["truth"] != -1]
        kf = [f for f in lab if f["truth"] in known]
        nf = [f for f in lab if f["truth"] in novel]
        acc_close = M.frame_accuracy([known[f["pred"]] for f in kf], [f["truth"] for f in kf])
        ot = [[UNKNOWN if f["truth"] in novel else f["truth"] for f in s["frames"]] for s in seqs]
        op = [[UNKNOWN if f["novel"] else known[f["pred"]] for f in s["frames"]] for s in seqs]
        acc_open = M.frame_accuracy(op, ot)
        f1 = M.f1_at_k(op, ot)
        edit = M.edit_score(op, ot)
        kn = kf + nf
        auroc = M.auroc([f["truth"] in novel for f in kn], np.asarray([f["novelty"] for f in kn], np.float32))
        feats = np.asarray([f["feat"] for f in nf], np.float64)
        acc_ood, _ = M.kmeans_ood_accuracy(feats, [f["truth"] for f in nf], seed=0, n_init=10)
        fl = [f for f in lab if f["novel"]]
        ids = KMeans(n_clusters=len(novel), n_init=10, random_state=0).fit_predict(
            np.asarray([f["feat"] for f in fl], np.float64))
        sel = [(c, f["truth"]) for c, f in zip(ids, fl) if f["truth"] in novel]
        a, _ = M.hungarian_accuracy([c for c, _ in sel], [t for _, t in sel])
        acc_e2e = a * len(sel) / len(nf)
        sel = [(f["pseudo"], f["truth"]) for f in fl if f["truth"] in novel]
        a, _ = M.hungarian_accuracy([c for c, _ in sel], [t for _, t in sel])
        acc_online = a * len(sel) / len(nf)
        expected = dict(frames=len(lab), known_frames=len(kf), novel_frames=len(nf),
                        flagged_frames=len(fl), acc_close=acc_close, acc_open=acc_open,
                        f1_10=f1[0.10], f1_25=f1[0.25], f1_50=f1[0.50], edit=edit, auroc=auroc,
                        acc_ood=acc_ood, acc_ood_e2e=acc_e2e, acc_ood_online=acc_online,
                        h_score=M.h_score(auroc, acc_ood), h_score_e2e=M.h_score(auroc, acc_e2e))
        out.append(dict(known=known, novel=novel, seqs=seqs, expected=expected))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", help="the shared/ folder (default: searched)")
    ap.add_argument("--out", default=str(REPO / "tests" / "fixtures" / "metrics" / "reference.json"))
    ap.add_argument("--seed", type=int, default=20240611)
    ap.add_argument("--check", action="store_true",
                    help="do not write; exit 1 unless the regenerated fixture equals --out")
    args = ap.parse_args()
    sys.path.insert(0, str(find_shared(args.shared) / "reference"))
    import metrics as M  # noqa: E402  (the reference implementation)
    import scipy
    import sklearn

    rng = np.random.default_rng(args.seed)
    doc = dict(
        generator="scripts/make_metric_fixtures.py",
        seed=args.seed,
        versions=dict(numpy=np.__version__, scipy=scipy.__version__, sklearn=sklearn.__version__),
        unknown_label=UNKNOWN,
        segments=segment_cases(M, rng),
        segmental=segmental_cases(M, rng),
        auroc=auroc_cases(M, rng),
        hungarian=hungarian_cases(M, rng),
        kmeans=kmeans_cases(M, rng),
        h_score=[dict(a=a, b=b, h=M.h_score(a, b)) for a, b in [(84.62, 84.69), (50, 100), (0, 10), (72.97, 84.28)]],
        evaluate=evaluate_cases(M, rng),
    )
    out = Path(args.out)
    text = json.dumps(doc, separators=(",", ":")) + "\n"
    if args.check:
        same = out.is_file() and out.read_text() == text
        print(f"{out}: {'up to date' if same else 'differs from the reference output'}")
        sys.exit(0 if same else 1)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    print(f"wrote {out} ({out.stat().st_size} bytes)")


if __name__ == "__main__":
    main()
