#!/usr/bin/env python3
"""Scores a replay's or an evaluation's per-frame export independently of owas.

    owas replay BAGS... --model M --out OUT --export-frames OUT/frames.csv
    /path/to/venv/bin/python scripts/score_frames.py OUT/frames.csv OUT/report.json

The metrics come from the reference implementation (shared/reference/metrics.py: numpy,
scipy, scikit-learn; `scripts/setup_metrics_venv.sh` makes the environment), applied to the
exported columns only: classes are matched by name, so nothing of owas's own label handling
is reused. It prints every metric it can recompute from the export (ACC_close, ACC_open,
F1@10/25/50, edit, AUROC, ID and novel recall, online ACC_OOD from the published
pseudo-classes and its h-score) next to report.json's value and exits 1 when one differs by
more than --tol (percentage points).

With the run's feature export and its model file,

    owas replay ... --export-frames OUT/frames.csv --export-features OUT/features.safetensors
    python scripts/score_frames.py OUT/frames.csv OUT/report.json \
        --features OUT/features.safetensors [--model MODEL]

it also recomputes the metrics that cluster features: the oracle ACC_OOD (K-means with the
report's number of clusters on the frames whose truth is novel), the end-to-end ACC_OOD
(K-means on the flagged frames, scored on the novel ones among them) and their h-scores,
in the space the report clustered in (`kmeans_space`: whitened by the model's
`novelty.whiten`, or raw). Its K-means is scikit-learn's (reference.metrics), not owas's, so
the two may stop in different local optima of the same objective: it takes the best of
--kmeans-restarts k-means++ starts (default 200, four times owas's 50: on the H2O benchmark's
eight novel classes the objective has many near-equal optima, and scikit-learn's best of 50
stopped 5 points of ACC_OOD away from the lowest inertia), and those four figures are
compared with their own tolerance, --tol-kmeans.
"""
import argparse
import csv
import json
import os
import sys
from collections import OrderedDict
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent


def load_reference(arg):
    for cand in [arg, os.environ.get("OWAS_SHARED"), REPO / "shared", REPO.parent / "shared"]:
        if cand and (Path(cand) / "reference" / "metrics.py").is_file():
            sys.path.insert(0, str(Path(cand) / "reference"))
            import metrics  # noqa: E402

            return metrics
    sys.exit("shared/reference/metrics.py not found (use --shared DIR)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("frames", help="frames.csv from --export-frames")
    ap.add_argument("report", help="report.json of the same run")
    ap.add_argument("--shared", help="folder holding reference/metrics.py")
    ap.add_argument("--tol", type=float, default=0.01, help="largest accepted difference")
    ap.add_argument("--features", help="features.safetensors of the same run (--export-features)")
    ap.add_argument(
        "--model",
        help="the run's model file, for its whitening (default: the path report.json names)",
    )
    ap.add_argument(
        "--tol-kmeans",
        type=float,
        default=2.0,
        help="largest accepted difference of the K-means figures (ACC_OOD, h-scores)",
    )
    ap.add_argument(
        "--kmeans-restarts", type=int, default=200, help="k-means++ starts of each K-means"
    )
    args = ap.parse_args()
    ref = load_reference(args.shared)
    rep = json.loads(Path(args.report).read_text())
    model = args.model or (rep.get("model") or {}).get("path")
    if args.features and not model:
        ap.error("--features needs --model (the whitening the report clustered with)")
    if args.features and not Path(model).is_file():
        ap.error(
            f"model file {model} not found (report.json names it relative to where owas ran); "
            "pass --model"
        )
    classes = rep["model"]["classes"]
    novel = set(rep["model"]["novel_classes"])

    seqs = OrderedDict()
    with open(args.frames, newline="") as f:
        for row in csv.DictReader(f):
            seqs.setdefault(row["sequence"], []).append(row)

    # Open-set labels as names: a novel-class truth and a flagged frame are both "unknown".
    names = {}

    def code(name):
        return names.setdefault(name, len(names))

    unknown = code("<unknown>")
    truth_seqs, pred_seqs = [], []
    close_right = close_n = 0
    id_kept = novel_n = novel_flagged = 0
    is_ood, scores = [], []
    online_ids, online_gt = [], []
    for rows in seqs.values():
        t, p = [], []
        for r in rows:
            labelled = int(r["truth"]) >= 0
            flagged = r["novel"] == "1"
            tn = r["truth_name"]
            if not labelled:
                t.append(-1)
            elif tn in novel:
                t.append(unknown)
            else:
                t.append(code(tn))
            p.append(unknown if flagged else code(r["prediction_name"]))
            if not labelled:
                continue
            if tn in novel:
                novel_n += 1
                novel_flagged += flagged
                is_ood.append(1)
                scores.append(float(r["score"]))
                # A flagged frame of no pseudo-class (cluster.m: auto) is a miss.
                if flagged and int(r["pseudo_class"]) >= 0:
                    online_ids.append(int(r["pseudo_class"]))
                    online_gt.append(tn)
            elif tn in classes:
                close_n += 1
                close_right += classes[int(r["closed_set"])] == tn
                id_kept += not flagged
                is_ood.append(0)
                scores.append(float(r["score"]))
        truth_seqs.append(np.array(t))
        pred_seqs.append(np.array(p))

    got = {
        "acc_close": 100.0 * close_right / close_n if close_n else None,
        "acc_open": ref.frame_accuracy(pred_seqs, truth_seqs),
        "edit": ref.edit_score(pred_seqs, truth_seqs),
        "id_recall": 100.0 * id_kept / close_n if close_n else None,
        "novel_recall": 100.0 * novel_flagged / novel_n if novel_n else None,
    }
    f1 = ref.f1_at_k(pred_seqs, truth_seqs)
    got["f1_10"], got["f1_25"], got["f1_50"] = (float(f1[k]) for k in (0.10, 0.25, 0.50))
    if novel_n and close_n:
        got["auroc"] = ref.auroc(is_ood, scores)
    if novel_n:
        if online_ids:
            gt_ids = [sorted(set(online_gt)).index(g) for g in online_gt]
            acc, _ = ref.hungarian_accuracy(online_ids, gt_ids)
            got["acc_ood_online"] = acc * len(online_ids) / novel_n
        else:
            got["acc_ood_online"] = 0.0

    want = rep.get("metrics") or {}
    tol = {}
    if args.features:
        for k, v in clustered(
            ref, args.features, model, want, got.get("auroc"), args.kmeans_restarts
        ).items():
            got[k] = v
            tol[k] = args.tol_kmeans
    bad = 0
    print(f"{'metric':<16} {'recomputed':>11} {'report.json':>12}")
    for k, v in got.items():
        w = want.get(k)
        ok = v is None or w is None or abs(v - w) <= tol.get(k, args.tol)
        bad += not ok
        fmt = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
        print(f"{k:<16} {fmt(v):>11} {fmt(w):>12}{'' if ok else '  MISMATCH'}")
    if bad:
        sys.exit(f"{bad} metric(s) differ from report.json")


def clustered(ref, features, model, want, auroc, restarts):
    """The ACC_OOD variants and their h-scores from an --export-features file."""
    from safetensors import safe_open

    with safe_open(features, "np") as f:
        meta = f.metadata() or {}
        if meta.get("format", "").split("/")[0] != "owas-features":
            sys.exit(f"{features}: not an owas feature export")
        exp = {k: f.get_tensor(k) for k in ("feat", "truth", "novel")}
    classes = json.loads(meta["classes"])
    novel = set(json.loads(meta["novel_classes"]))
    x = exp["feat"].astype(np.float64)
    if want.get("kmeans_space") == "whitened":
        with safe_open(model, "np") as f:
            if "novelty.whiten" not in f.keys():
                sys.exit(f"{model}: no novelty.whiten, but the report clustered whitened features")
            w = f.get_tensor("novelty.whiten").astype(np.float64)
        w = w.reshape(x.shape[1], x.shape[1])
        x = x @ w.T
    truth = exp["truth"].astype(np.int64)
    is_novel = np.array([t >= 0 and classes[t] in novel for t in truth])
    flagged = exp["novel"].astype(bool)
    n_novel = int(is_novel.sum())
    out = {}
    m = want.get("clusters")
    if not n_novel or not m:
        return out
    if n_novel >= m:
        out["acc_ood"], _ = ref.kmeans_ood_accuracy(
            x[is_novel], truth[is_novel], n_clusters=m, n_init=restarts
        )
    n_flagged = int(flagged.sum())
    if n_flagged == 0:
        out["acc_ood_e2e"] = 0.0
    else:
        # The reference K-means's cluster ids of the flagged frames, scored on the novel ones.
        _, ids = ref.kmeans_ood_accuracy(
            x[flagged], truth[flagged], n_clusters=min(m, n_flagged), n_init=restarts
        )
        hit = is_novel[flagged]
        if hit.any():
            acc, _ = ref.hungarian_accuracy(ids[hit], truth[flagged][hit])
            out["acc_ood_e2e"] = acc * int(hit.sum()) / n_novel
        else:
            out["acc_ood_e2e"] = 0.0
    if auroc is not None:
        if "acc_ood" in out:
            out["h_score"] = ref.h_score(auroc, out["acc_ood"])
        out["h_score_e2e"] = ref.h_score(auroc, out["acc_ood_e2e"])
    return out


if __name__ == "__main__":
    main()
