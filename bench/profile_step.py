#!/usr/bin/env python3
"""Where a training step's time goes: folds a `perf script` dump of `sslcounter train`.

Record and fold (Linux `perf`; our crates carry line tables, dependencies only symbols, and
`--call-graph dwarf` unwinds through both with the binaries' unwind tables):

    perf record -F 300 --call-graph dwarf,16384 -o perf.data \
        sslcounter train --data DATA --out RUN --steps 16 --model small
    perf script -i perf.data -F ip,sym --no-inline > perf.txt
    python3 bench/profile_step.py perf.txt

Every sample is one stack. Three tables, each in percent of all samples (every thread):
- the nearest frame of this project's crates (`F` forward or `B` inside burn's backward pass);
- the nearest burn-ndarray / burn-autodiff operation;
- the backward step (burn's per-op `Backward` impl) that a backward sample is in.
Samples with no frame of ours are mostly matrixmultiply's and rayon's worker threads.
"""

import collections
import re
import sys


def stacks(path):
    """Yields each sample's frames, leaf first (symbol names only)."""
    with open(path, encoding="utf-8", errors="replace") as f:
        text = f.read()
    for block in text.split("\n\n"):
        frames = []
        for line in block.strip().split("\n"):
            parts = line.strip().split(" ", 1)
            if len(parts) == 2:
                frames.append(parts[1])
        if frames:
            yield frames


def short(name, width=100):
    """Drops generic arguments and burn's long trait paths."""
    name = re.sub(r"burn_backend::backend::ops::", "", name)
    # `<Type as Trait>::method` reads as `Type::method`.
    name = re.sub(r"^<([\w:]+)(?:<[^ ]*>)? as [^>]*(?:<[^>]*>)*>::", r"\1::", name)
    while True:
        stripped = re.sub(r"<[^<>]*>", "", name)
        if stripped == name:
            break
        name = stripped
    return name[:width]


def main():
    if len(sys.argv) != 2:
        sys.exit("usage: profile_step.py PERF_SCRIPT_OUTPUT")
    ours, ops, steps = collections.Counter(), collections.Counter(), collections.Counter()
    total = 0
    for frames in stacks(sys.argv[1]):
        total += 1
        backward = any("AutodiffServer::backward" in f for f in frames)
        tag = "B" if backward else "F"
        mine = next((f for f in frames if "sslcounter" in f.split("::")[0]), "(none of ours)")
        ours[f"{tag} {short(mine)}"] += 1
        op = next((f for f in frames if "burn_ndarray" in f or "burn_autodiff::ops" in f), "(none)")
        ops[f"{tag} {short(op)}"] += 1
        if backward:
            at = next((i for i, f in enumerate(frames) if "graph::base::Step>::step" in f), None)
            step = frames[at - 1] if at else "(none)"
            m = re.search(r"::(\w+) as burn_autodiff::ops::backward::Backward", step)
            steps[m.group(1) if m else short(step, 80)] += 1
    if total == 0:
        sys.exit(f"{sys.argv[1]}: no samples")
    print(f"{total} samples")
    for title, counter in [
        ("nearest frame of ours", ours),
        ("nearest burn operation", ops),
        ("backward step", steps),
    ]:
        print(f"\n{title}:")
        for key, n in counter.most_common(20):
            print(f"{100 * n / total:5.1f} %  {key}")


if __name__ == "__main__":
    main()
