"""Section 28 of docs/experiments.md: per-tensor gradient clipping on against off, paired by seed.

Usage: python3 compare.py RUNS_DIR
RUNS_DIR holds run-base-sN and run-noclip-sN (any of seeds 0-7), each trained with this folder's config of
that name and evaluated with `sslcounter eval --split test` and `--split train` (eval-test.json,
eval-train.json). Prints the table rows and the paired Student-t intervals.
"""
import json, math, os, statistics as st, sys

T975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365}
BANDS = [(0, 20), (20, 30), (30, 40), (40, 1e9)]


def stats(e):
    """scene MAE, bias, r, slope of prediction on truth, per-view MAE, mean error per count band."""
    sc = e["scene_counts"]
    p, g = [a for a, _ in sc], [b for _, b in sc]
    bands = []
    for lo, hi in BANDS:
        d = [a - b for a, b in sc if lo <= b < hi]
        bands.append(f"{st.mean(d):+.2f}" if d else "-")
    return [e["scene"]["mae"], e["scene"]["bias"], e["scene"]["r"], st.linear_regression(g, p).slope,
            e["view_mean"]["mae"], bands]


def main(root):
    rows = {}
    for arm in ("base", "noclip"):
        for s in range(8):
            for split in ("test", "train"):
                path = os.path.join(root, f"run-{arm}-s{s}", f"eval-{split}.json")
                if os.path.exists(path):
                    rows[(arm, s, split)] = stats(json.load(open(path)))
    for split in ("test", "train"):
        for s in range(8):
            for arm in ("base", "noclip"):
                if (arm, s, split) in rows:
                    r = rows[(arm, s, split)]
                    print(f"| {arm} | {s} | {split} | {r[0]:.2f} | {r[1]:+.2f} | {r[2]:.3f} | {r[3]:.2f} | "
                          f"{r[4]:.2f} | " + " | ".join(r[5]) + " |")
    for name, split, idx in [("scene MAE", "test", 0), ("per-view MAE", "test", 4), ("r", "test", 2),
                             ("slope", "test", 3), ("scene MAE", "train", 0), ("slope", "train", 3)]:
        seeds = [s for s in range(8) if ("noclip", s, split) in rows and ("base", s, split) in rows]
        d = [rows[("noclip", s, split)][idx] - rows[("base", s, split)][idx] for s in seeds]
        if len(d) < 2:
            continue
        n, m, sd = len(d), st.mean(d), st.stdev(d)
        se = sd / math.sqrt(n)
        need = math.ceil((2 * sd / abs(m)) ** 2) if m else float("inf")
        print(f"{name} ({split}), off minus on, seeds {seeds}: {', '.join(f'{x:+.2f}' for x in d)}; "
              f"mean {m:+.2f}, t({n - 1}) interval {m - T975[n - 1] * se:+.2f} to {m + T975[n - 1] * se:+.2f}; "
              f"about {need} seeds to decide")


if __name__ == "__main__":
    main(sys.argv[1])
