#!/usr/bin/env python3
"""PyTorch peer of the decoder and lifting benchmarks: the same shapes, forward + backward.

Usage: python3 bench/torch_peer.py OUT.json [--quick]

`cargo xtask bench --peer` runs it after the Rust harnesses, so that its numbers come from the
same sitting on the same machine; `bench/results.md` then shows them beside ours. It needs only
`torch` (CPU build, any recent version): `pip install torch`.

What it times, mirroring `crates/sslcounter-bench`:

- decoder step (`src/decoder.rs`): K = 1024 rays through a 16 m x 16 m x 2 m box, M = 32
  jittered stratified samples per ray, trilinear lookup in a 16-channel 8 x 48 x 48 volume
  (`grid_sample`, bilinear, `align_corners=False`, border padding: the Rust lookup's
  convention), positional encodings of the normalised point (6 octaves, 39 values) and of the
  direction (4 octaves, 27 values), the model's fields (one 64-wide ReLU trunk layer over
  [PE(p), f], SDF and density heads of one 64-wide hidden layer each, the colour head reading
  [trunk, PE(d)]; SDF plane term, softplus density, sigmoid colour), NeuS compositing (the
  discrete opacity from the sigmoid at consecutive samples, transmittance by a cumulative sum of
  logs, values at interval midpoints) with a learnable sharpness, one MSE loss each on depth,
  colour and density, then backward into every parameter and the volume;
- lifting step (`benches/pipeline.rs`): 3 views, 32-channel feature maps at strides 4, 8 and 16
  of 96 x 128 images (24 x 32, 12 x 16, 6 x 8), 48 x 48 x 8 voxel centres, bilinear sampling of
  every level at the centres' projections, masked mean and variance over the views, a learned
  empty feature where no view sees a voxel, the levels concatenated to [1, 2 F L, N]; backward
  of the sum into the feature maps. The projections here are random map coordinates with a
  random 70 % visibility instead of the Rust harness's camera rig: the sampling and the
  statistics cost the same for any coordinates, since both implementations compute every
  voxel-view whether it is visible or not.

Medians of wall-clock time after warm-up, with torch's intra-op threads set to the machine's
logical cores (as burn's CPU backends use them).
"""

import json
import math
import os
import platform
import statistics
import sys
import time
from datetime import datetime, timezone

import torch
import torch.nn.functional as F

DECODER = dict(rays=1024, samples=32, channels=16, z=8, y=48, x=48, point_frequencies=6,
               direction_frequencies=4, hidden=64)
LIFTING = dict(views=3, channels=32, image=[96, 128], strides=[4, 8, 16], grid=[48, 48, 8])
BOX_MIN = torch.tensor([-8.0, -8.0, 0.0])
BOX_MAX = torch.tensor([8.0, 8.0, 2.0])


def positional_encoding(x, levels):
    """[N, 3] -> [N, 3 + 6 L]: x, then sin(2^k pi x) for every k, then cos (blocks of 3)."""
    if levels == 0:
        return x
    freqs = (2.0 ** torch.arange(levels, dtype=x.dtype)) * math.pi  # [L]
    scaled = (x.unsqueeze(1) * freqs.view(1, levels, 1)).reshape(x.shape[0], 3 * levels)
    return torch.cat([x, torch.sin(scaled), torch.cos(scaled)], dim=1)


class Fields(torch.nn.Module):
    def __init__(self, channels, hidden, lp, ld):
        super().__init__()
        pe_p, pe_d = 3 + 6 * lp, 3 + 6 * ld
        self.lp, self.ld = lp, ld
        self.trunk = torch.nn.Linear(pe_p + channels, hidden)
        self.sdf = torch.nn.Sequential(torch.nn.Linear(hidden, hidden), torch.nn.ReLU(), torch.nn.Linear(hidden, 1))
        self.density = torch.nn.Sequential(torch.nn.Linear(hidden, hidden), torch.nn.ReLU(),
                                           torch.nn.Linear(hidden, 1))
        self.rgb = torch.nn.Sequential(torch.nn.Linear(hidden + pe_d, hidden), torch.nn.ReLU(),
                                       torch.nn.Linear(hidden, 3))
        self.v = torch.nn.Parameter(torch.tensor([0.3]))  # beta = exp(10 v), about 20

    def forward(self, u, features, dirs):
        h = torch.relu(self.trunk(torch.cat([positional_encoding(u, self.lp), features], dim=1)))
        sdf = (u[:, 2:3] + 1.0) + self.sdf(h)  # plane term at the box floor, normalised units
        density = F.softplus(self.density(h))
        rgb = torch.sigmoid(self.rgb(torch.cat([h, positional_encoding(dirs, self.ld)], dim=1)))
        return sdf, density, rgb

    def beta(self):
        return torch.exp(10.0 * self.v).clamp(1e-6, 1e6)


def interval_values(v):
    """[K, M, ...]: midpoints of consecutive samples, the last sample's own value last."""
    return torch.cat([(v[:, :-1] + v[:, 1:]) * 0.5, v[:, -1:]], dim=1)


def composite(t, sdf, rgb, density, beta):
    phi = torch.sigmoid(sdf * beta)  # [K, M]
    prev, nxt = phi[:, :-1], phi[:, 1:]
    alpha = ((prev - nxt + 1e-5) / (prev + 1e-5)).clamp(0.0, 1.0)
    alpha = torch.cat([alpha, torch.zeros_like(alpha[:, :1])], dim=1)  # [K, M]
    log_keep = torch.log((1.0 - alpha).clamp_min(1e-7))
    trans = torch.exp(torch.cat([torch.zeros_like(log_keep[:, :1]), torch.cumsum(log_keep[:, :-1], dim=1)], dim=1))
    w = trans * alpha
    depth = (w * interval_values(t)).sum(1)
    colour = (w.unsqueeze(2) * interval_values(rgb)).sum(1)
    dens = (w * interval_values(density)).sum(1)
    return depth, colour, dens


def decoder_inputs(gen):
    k = DECODER["rays"]
    angle = torch.rand(4 * k, generator=gen) * 2 * math.pi
    origin = torch.stack([12 * torch.cos(angle), 12 * torch.sin(angle), 6 + 4 * torch.rand(4 * k, generator=gen)], 1)
    target = torch.stack([-7 + 14 * torch.rand(4 * k, generator=gen), -7 + 14 * torch.rand(4 * k, generator=gen),
                          0.2 + 1.6 * torch.rand(4 * k, generator=gen)], 1)
    d = target - origin
    d = d / d.norm(dim=1, keepdim=True)
    # Slab intersection with the box.
    inv = 1.0 / d
    t0, t1 = (BOX_MIN - origin) * inv, (BOX_MAX - origin) * inv
    near = torch.minimum(t0, t1).amax(1).clamp_min(0.0)
    far = torch.maximum(t0, t1).amin(1)
    keep = far > near
    origin, d, near, far = origin[keep][:k], d[keep][:k], near[keep][:k], far[keep][:k]
    c, z, y, x = DECODER["channels"], DECODER["z"], DECODER["y"], DECODER["x"]
    volume = torch.rand(1, c, z, y, x, generator=gen) * 2 - 1
    targets = (6 + 8 * torch.rand(k, generator=gen), torch.rand(k, 3, generator=gen),
               0.1 * torch.rand(k, generator=gen))
    return origin, d, near, far, volume, targets


def decoder_step(fields, inputs, gen):
    origin, d, near, far, volume, (t_depth, t_colour, t_density) = inputs
    k, m = origin.shape[0], DECODER["samples"]
    volume = volume.clone().requires_grad_(True)
    jitter = torch.rand(k, m, generator=gen)
    t = near[:, None] + (torch.arange(m)[None, :] + jitter) / m * (far - near)[:, None]  # [K, M]
    points = origin[:, None, :] + t[..., None] * d[:, None, :]  # [K, M, 3]
    u = ((points - BOX_MIN) / (BOX_MAX - BOX_MIN) * 2 - 1).reshape(k * m, 3)
    grid = u.view(1, 1, 1, k * m, 3)
    feats = F.grid_sample(volume, grid, mode="bilinear", padding_mode="border", align_corners=False)
    feats = feats.view(DECODER["channels"], k * m).t()  # [N, C]
    dirs = d[:, None, :].expand(k, m, 3).reshape(k * m, 3)
    sdf, density, rgb = fields(u, feats, dirs)
    depth, colour, dens = composite(t, sdf.view(k, m), rgb.view(k, m, 3), density.view(k, m), fields.beta())
    loss = F.mse_loss(depth, t_depth) + F.mse_loss(colour, t_colour) + F.mse_loss(dens, t_density)
    fields.zero_grad(set_to_none=True)
    loss.backward()
    return float(volume.grad[0, 0, 0, 0, 0])


def lifting_inputs(gen):
    v, f = LIFTING["views"], LIFTING["channels"]
    h, w = LIFTING["image"]
    n = math.prod(LIFTING["grid"])
    maps = [torch.rand(v, f, h // s, w // s, generator=gen) * 2 - 1 for s in LIFTING["strides"]]
    points = [torch.rand(v, n, 2, generator=gen) * 2.1 - 1.05 for _ in LIFTING["strides"]]
    masks = [(torch.rand(v, n, 1, generator=gen) < 0.7).float() for _ in LIFTING["strides"]]
    empty = torch.zeros(len(LIFTING["strides"]), 2 * f, requires_grad=True)
    return maps, points, masks, empty


def lifting_step(inputs):
    maps, points, masks, empty = inputs
    levels = [m.clone().requires_grad_(True) for m in maps]
    fused = []
    for level, (feat, pts, mask) in enumerate(zip(levels, points, masks)):
        v, f = feat.shape[:2]
        n = pts.shape[1]
        s = F.grid_sample(feat, pts.view(v, 1, n, 2), mode="bilinear", padding_mode="border", align_corners=False)
        s = s.view(v, f, n).transpose(1, 2)  # [V, N, F]
        count = mask.sum(0)  # [N, 1]
        denom = count.clamp_min(1.0)
        mean = (s * mask).sum(0) / denom
        var = (((s - mean) ** 2) * mask).sum(0) / denom
        seen = (count > 0.5).float()
        fused.append(torch.cat([mean, var], 1) * seen + empty[level] * (1 - seen))
    out = torch.cat(fused, 1).t().unsqueeze(0)  # [1, 2 F L, N]
    out.sum().backward()
    return float(levels[0].grad[0, 0, 0, 0])


def time_runs(warmup, repetitions, step):
    for _ in range(warmup):
        step()
    times = []
    for _ in range(repetitions):
        start = time.perf_counter()
        step()
        times.append((time.perf_counter() - start) * 1e3)
    return dict(median_ms=statistics.median(times), min_ms=min(times), max_ms=max(times), warmup=warmup,
                repetitions=repetitions)


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    quick = "--quick" in sys.argv
    out = args[0] if args else "bench/peer.json"
    threads = os.cpu_count() or 1
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    gen = torch.Generator().manual_seed(0)
    warmup, reps = (1, 3) if quick else (3, 20)
    fields = Fields(DECODER["channels"], DECODER["hidden"], DECODER["point_frequencies"],
                    DECODER["direction_frequencies"])
    inputs = decoder_inputs(gen)
    decoder = time_runs(warmup, reps, lambda: decoder_step(fields, inputs, gen))
    k, m = DECODER["rays"], DECODER["samples"]
    decoder["samples_per_s"] = k * m / (decoder["median_ms"] * 1e-3)
    print(f"torch decoder step: {decoder['median_ms']:.1f} ms", file=sys.stderr)
    lift_in = lifting_inputs(gen)
    lifting = time_runs(warmup, reps, lambda: lifting_step(lift_in))
    voxel_views = math.prod(LIFTING["grid"]) * LIFTING["views"]
    lifting["voxel_views_per_s"] = voxel_views / (lifting["median_ms"] * 1e-3)
    print(f"torch lifting step: {lifting['median_ms']:.1f} ms", file=sys.stderr)
    report = dict(
        schema="sslcounter-bench/torch-peer/v1",
        torch=torch.__version__,
        python=platform.python_version(),
        threads=threads,
        measured=datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
        quick=quick,
        decoder=dict(shape=DECODER, **decoder),
        lifting=dict(shape=LIFTING, **lifting),
    )
    with open(out, "w") as fh:
        json.dump(report, fh, indent=2)
        fh.write("\n")


if __name__ == "__main__":
    main()
