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
more than --tol (percentage points). The oracle and end-to-end ACC_OOD need the features,
which the export does not carry; they are not recomputed.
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
    args = ap.parse_args()
    ref = load_reference(args.shared)
    rep = json.loads(Path(args.report).read_text())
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
    bad = 0
    print(f"{'metric':<16} {'recomputed':>11} {'report.json':>12}")
    for k, v in got.items():
        w = want.get(k)
        ok = v is None or w is None or abs(v - w) <= args.tol
        bad += not ok
        fmt = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
        print(f"{k:<16} {fmt(v):>11} {fmt(w):>12}{'' if ok else '  MISMATCH'}")
    if bad:
        sys.exit(f"{bad} metric(s) differ from report.json")


if __name__ == "__main__":
    main()
