#!/usr/bin/env python3
"""Where the committed cells' test error lies (docs/experiments.md section 22).

Reads the committed cells (results/cpu/cells/*.json: each test frame's predicted and true scene
count, in the order of the manifest's test split) and, for the frame covariates, the manifests of
the twins the cells were trained on (`sslcounter synth --preset B --size small --seed 0`).
Standard library only. Usage:

    python3 docs/experiments/residuals/residuals.py [--data pets=DIR citystreet=DIR cvcs=DIR]

Prints, per benchmark and variant, over the seeds:
- the scene MAE; the MAE with each seed's mean bias removed; the MAE after the best linear map of
  prediction to truth fitted on the test frames themselves (an oracle: no model can be calibrated
  on its test frames, it bounds what calibration alone could give);
- the MAE of the seeds' average prediction (an ensemble) and how much the seeds' per-frame errors
  correlate (1: every seed misses the same frames by the same amount), as they are and after each
  seed's oracle linear map (what is left once the shrinkage towards the mean is taken out);
- the Pearson r a perfectly calibrated model with Gaussian errors would need for the target MAE
  (0.25 x the constant baseline's): MAE = sqrt(2 / pi) sd(true) sqrt(1 - r^2);
and, with --data, whether what a test frame's views show explains what the seeds' mean
prediction misses once its shrinkage is mapped out (truth minus the best linear map of the
ensemble prediction): Pearson r and its t statistic (n - 2 degrees of freedom; |t| > 2 is about
p < 0.05 for one covariate, not corrected for the four) with the share of the frame's counted
heads that no view sees unoccluded (hidden), that one view alone sees unoccluded (single), that
lie within 1 m of the box's edge (edge), that have another counted head within 0.6 m (crowded).
"""

import glob
import itertools
import json
import math
import os
import statistics as st
import sys

ROOT = os.path.join(os.path.dirname(__file__), "..", "..", "..")
CELLS = os.path.join(ROOT, "results", "cpu", "cells")


def pearson(x, y):
    try:
        return st.correlation(x, y)
    except st.StatisticsError:  # a constant series
        return float("nan")


def line(x, y):
    """Least-squares intercept and slope of y on x."""
    slope, intercept = st.linear_regression(x, y)
    return intercept, slope


def cells(benchmark, variant):
    """Each seed's test scene counts, [[predicted, true], ...], in seed order."""
    pattern = os.path.join(CELLS, f"{benchmark}-*-f100-{variant}-s*.json")
    return [json.load(open(f))["eval"]["scene_counts"] for f in sorted(glob.glob(pattern))]


def covariates(data_dir, truth):
    """Per test frame, from the manifest: counted heads that no view sees unoccluded (hidden),
    that exactly one view sees unoccluded (single), within 1 m of the box's edge (edge), and
    with another counted head within 0.6 m (crowded). Checks the frames' order against the
    cells' truth."""
    m = json.load(open(os.path.join(data_dir, "manifest.json")))
    frames = {f["id"]: f for f in m["frames"]}
    boxes = {s["name"]: s["scene_box"] for s in m["scenes"]}
    # The cvcs twin counts only the heads that the frame's views have in their images.
    cvcs = "preset cvcs" in m["source"]
    out = {"hidden": [], "single": [], "edge": [], "crowded": []}
    for fid, g in zip(m["splits"]["test"], truth):
        f = frames[fid]
        assert f["scene_count"] == g, f"{data_dir}: frame {fid} counts {f['scene_count']}, cell {g}"
        lo, hi = boxes[f["scene"]]["min"], boxes[f["scene"]]["max"]
        unoccluded, in_image = {}, set()
        for v in f["views"]:
            for h in v["heads"]:
                k = h.get("world_index")
                if k is None or not h["in_image"]:
                    continue
                in_image.add(k)
                if h.get("occluded") is False:
                    unoccluded[k] = unoccluded.get(k, 0) + 1
        heads = f["heads_world"]
        counted = [
            k
            for k, p in enumerate(heads)
            if all(lo[i] <= p[i] <= hi[i] for i in range(3)) and (not cvcs or k in in_image)
        ]
        assert len(counted) == g, f"{data_dir}: frame {fid}: {len(counted)} heads in the box, {g} counted"
        out["hidden"].append(float(sum(1 for k in counted if unoccluded.get(k, 0) == 0)))
        out["single"].append(float(sum(1 for k in counted if unoccluded.get(k, 0) == 1)))
        edge = 0
        for k in counted:
            p = heads[k]
            edge += min(p[0] - lo[0], hi[0] - p[0], p[1] - lo[1], hi[1] - p[1]) < 1.0
        out["edge"].append(float(edge))
        crowded = 0
        for k in counted:
            p = heads[k]
            crowded += any(
                j != k and (p[0] - heads[j][0]) ** 2 + (p[1] - heads[j][1]) ** 2 < 0.36 for j in counted
            )
        out["crowded"].append(float(crowded))
    return out


def main():
    data = {}
    args = sys.argv[1:]
    if args and args[0] == "--data":
        for a in args[1:]:
            k, v = a.split("=", 1)
            data[k] = v
    for benchmark in ["pets", "citystreet", "cvcs"]:
        constant = json.load(open(os.path.join(ROOT, "results", "cpu", f"constant-{benchmark}.json")))
        target = 0.25 * constant["scene"]["mae"]
        for variant in ["nossl", "ssl-train"]:
            runs = cells(benchmark, variant)
            if not runs:
                continue
            truth = [g for _, g in runs[0]]
            preds = [[p for p, _ in sc] for sc in runs]
            res = [[p - g for p, g in zip(ps, truth)] for ps in preds]
            mae = [st.mean(abs(e) for e in r) for r in res]
            unbiased = [st.mean(abs(e - st.mean(r)) for e in r) for r in res]
            oracle, calibrated = [], []
            for ps in preds:
                a, b = line(ps, truth)
                calibrated.append([a + b * p - g for p, g in zip(ps, truth)])
                oracle.append(st.mean(abs(e) for e in calibrated[-1]))
            ens = [st.mean(col) for col in zip(*preds)]
            ens_res = [p - g for p, g in zip(ens, truth)]
            pairs = list(itertools.combinations(range(len(res)), 2))
            corr = [pearson(res[i], res[j]) for i, j in pairs]
            corr_cal = [pearson(calibrated[i], calibrated[j]) for i, j in pairs]
            # The r that a calibrated model with Gaussian errors needs for the target.
            sd = st.pstdev(truth)
            need = math.sqrt(max(0.0, 1.0 - (target / (math.sqrt(2 / math.pi) * sd)) ** 2))
            print(
                f"{benchmark:10} {variant:9} seeds {len(runs)}  MAE {st.mean(mae):6.2f}"
                f"  bias removed {st.mean(unbiased):6.2f}  oracle linear {st.mean(oracle):6.2f}"
                f"  ensemble {st.mean(abs(e) for e in ens_res):6.2f}"
                f"  error corr across seeds {st.mean(corr) if corr else float('nan'):4.2f}"
                f" (calibrated {st.mean(corr_cal) if corr_cal else float('nan'):4.2f})"
                f"  target {target:5.2f} needs r >= {need:5.3f}"
                f"  r {st.mean(pearson(ps, truth) for ps in preds):5.3f}"
            )
            if benchmark in data:
                cov = covariates(data[benchmark], truth)
                # What the ensemble misses once its shrinkage is mapped out (truth minus the best
                # linear map of the ensemble prediction), against each covariate as a share of the
                # frame's heads (shares, so that a covariate does not stand in for the count).
                a, b = line(ens, truth)
                missed = [g - (a + b * p) for p, g in zip(ens, truth)]
                parts = []
                for n, xs in cov.items():
                    share = [x / g if g else 0.0 for x, g in zip(xs, truth)]
                    r = pearson(share, missed)
                    t = r * math.sqrt((len(missed) - 2) / max(1e-12, 1 - r * r))
                    parts.append(f"{n} {st.mean(share):.3f} (r {r:+.2f}, t {t:+.1f})")
                print(f"{'':21}share of heads, and r with what the calibrated ensemble misses: " + ", ".join(parts))


if __name__ == "__main__":
    main()
