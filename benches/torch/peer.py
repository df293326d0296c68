#!/usr/bin/env python3
"""The PyTorch benchmark peer of `sight bench --peer torch` (benchmarks only, never tests).

A re-implementation in PyTorch (CPU) of what a sight request computes per denoising step, with
random weights: the embedded default's denoiser forward (models/default/config.json: the
ReMoDiffuse-style decoder with efficient attention, FFN and the temporal convolution, each with
its stylization block; src/denoiser/) and the penetration guidance's hand forward + backward
(the built-in hand's shape blend, forward kinematics and linear blend skinning over F x 952
vertices, part-frame transform, trilinear signed-distance lookup, L_pen over inside vertices,
gradient back to the standardised rows; src/guidance/penetration.rs).

It creates its own venv on first use (default target/torch-venv, or $SIGHT_TORCH_VENV) with
`pip install torch numpy` from the package registry: about 5 GB, since the registry's wheel
brings CUDA libraries. Kept out of .ci/run and the test .venv on purpose.

Modes:
  peer.py --frames 196 [--rounds 5]   prints one JSON object per round (eager, compiled, matmul)
  peer.py --serve                     reads "F" lines on stdin, answers each with one JSON line
                                      (what `sight bench --peer torch` uses to interleave rounds)
"""

import json
import math
import os
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def ensure_venv():
    """Re-executes this script inside the peer's venv, creating it first when missing."""
    venv = os.environ.get("SIGHT_TORCH_VENV", os.path.join(ROOT, "target", "torch-venv"))
    py = os.path.join(venv, "bin", "python")
    if os.path.realpath(sys.prefix) == os.path.realpath(venv):
        return
    if not os.path.exists(os.path.join(venv, ".sight-ready")):
        print(f"torch peer: creating {venv} (pip install torch numpy: ~5 GB, minutes)", file=sys.stderr)
        subprocess.check_call([sys.executable, "-m", "venv", venv])
        subprocess.check_call([py, "-m", "pip", "install", "--quiet", "torch", "numpy"])
        open(os.path.join(venv, ".sight-ready"), "w").close()
    os.execv(py, [py, os.path.abspath(__file__)] + sys.argv[1:])


ensure_venv()

import torch  # noqa: E402
import torch.nn as nn  # noqa: E402
import torch.nn.functional as F  # noqa: E402

torch.set_num_threads(int(os.environ.get("SIGHT_TORCH_THREADS", os.cpu_count() or 1)))


def load_config():
    with open(os.path.join(ROOT, "models", "default", "config.json")) as f:
        return json.load(f)


class Stylization(nn.Module):
    """h = LN(y) (1 + scale) + shift, (scale, shift) = Linear(SiLU(emb)); SiLU -> Linear."""

    def __init__(self, c, e):
        super().__init__()
        self.emb = nn.Linear(e, 2 * c)
        self.norm = nn.LayerNorm(c)
        self.out = nn.Linear(c, c)

    def forward(self, y, emb):
        scale, shift = self.emb(F.silu(emb)).unsqueeze(1).chunk(2, dim=-1)
        return self.out(F.silu(self.norm(y) * (1 + scale) + shift))


class EfficientAttention(nn.Module):
    def __init__(self, c, heads, e):
        super().__init__()
        self.norm, self.cond_norm = nn.LayerNorm(c), nn.LayerNorm(c)
        self.query, self.key, self.value = nn.Linear(c, c), nn.Linear(c, c), nn.Linear(c, c)
        self.heads = heads
        self.style = Stylization(c, e)

    def forward(self, x, x_mask, cond, cond_mask, emb):
        b, t, c = x.shape
        h = self.heads
        xn = self.norm(x)
        kv = torch.cat([self.cond_norm(cond), xn], 1)
        mask = torch.cat([cond_mask, x_mask], 1).unsqueeze(-1)
        n = kv.shape[1]
        q = F.softmax(self.query(xn).view(b, t, h, -1), dim=-1)
        k = F.softmax((self.key(kv) + (mask - 1) * 1e6).view(b, n, h, -1), dim=1)
        v = (self.value(kv) * mask).view(b, n, h, -1)
        attn = torch.einsum("bnhd,bnhl->bhdl", k, v)
        y = torch.einsum("bthd,bhdl->bthl", q, attn).reshape(b, t, c)
        return x + self.style(y, emb)


class TemporalConv(nn.Module):
    def __init__(self, c, k, e):
        super().__init__()
        self.conv = nn.Conv1d(c, c, k, padding=k // 2, groups=c)
        self.style = Stylization(c, e)

    def forward(self, x, x_mask, emb):
        y = self.conv((x * x_mask.unsqueeze(-1)).transpose(1, 2)).transpose(1, 2)
        return x + self.style(y, emb)


class Ffn(nn.Module):
    def __init__(self, c, ff, e):
        super().__init__()
        self.l1, self.l2 = nn.Linear(c, ff), nn.Linear(ff, c)
        self.style = Stylization(c, e)

    def forward(self, x, emb):
        return x + self.style(self.l2(F.gelu(self.l1(x), approximate="tanh")), emb)


class Denoiser(nn.Module):
    """forward_encoded of src/denoiser/mod.rs: the per-step part (conditions encoded once)."""

    def __init__(self, d, feats, max_frames):
        super().__init__()
        c, e = d["latent"], d["time_embed"]
        self.c = c
        self.time1, self.time2 = nn.Linear(c, e), nn.Linear(e, e)
        self.joint_embed = nn.Linear(feats, c)
        self.pos = nn.Parameter(torch.randn(max_frames, c))
        self.attn = nn.ModuleList(EfficientAttention(c, d["heads"], e) for _ in range(d["layers"]))
        k = d.get("temporal_kernel", 0)
        self.conv = nn.ModuleList(TemporalConv(c, k, e) for _ in range(d["layers"] if k else 0))
        self.ffn = nn.ModuleList(Ffn(c, d["ff"], e) for _ in range(d["layers"]))
        self.out = nn.Linear(c, feats)
        half = c // 2
        self.register_buffer(
            "freqs", torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
        )

    def forward(self, x, t, cond, cond_mask, cond_emb, frame_mask):
        args = t.float().unsqueeze(1) * self.freqs.unsqueeze(0)
        te = self.time2(F.silu(self.time1(torch.cat([args.cos(), args.sin()], 1))))
        emb = te + cond_emb
        h = self.joint_embed(x) + self.pos[: x.shape[1]].unsqueeze(0)
        for i, (a, ff) in enumerate(zip(self.attn, self.ffn)):
            h = a(h, frame_mask, cond, cond_mask, emb)
            if self.conv:
                h = self.conv[i](h, frame_mask, emb)
            h = ff(h, emb)
        return self.out(h)


def six_d_to_matrix(d6):
    """Gram-Schmidt of the first two rows (src/motion/rotation.rs, PyTorch3D's convention)."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = F.normalize(a1, dim=-1)
    b2 = F.normalize(a2 - (b1 * a2).sum(-1, keepdim=True) * b1, dim=-1)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-2)


class HandGuidance:
    """L_pen of standardised rows (F, feats) through a MANO-like hand of V vertices, 16 joints."""

    PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]

    def __init__(self, feats, verts=952, grid=40, cell=0.008):
        g = torch.Generator().manual_seed(0)
        self.scale = torch.rand(feats, generator=g) * 0.1 + 0.05
        self.mean = torch.randn(feats, generator=g) * 0.01
        self.v_template = torch.randn(verts, 3, generator=g) * 0.03
        self.shapedirs = torch.randn(10, verts * 3, generator=g) * 1e-3
        self.j_regressor = torch.softmax(torch.randn(16, verts, generator=g), dim=1)
        self.weights = torch.softmax(torch.randn(verts, 16, generator=g) * 4, dim=1)
        self.betas = torch.zeros(1, 10)
        # A sphere of radius 5 cm as the part's signed distance, on a grid of `grid`^3 points.
        ax = (torch.arange(grid) - grid / 2) * cell
        zz, yy, xx = torch.meshgrid(ax, ax, ax, indexing="ij")
        self.sdf = ((xx**2 + yy**2 + zz**2).sqrt() - 0.05).view(1, 1, grid, grid, grid)
        self.half = grid / 2 * cell

    def loss(self, rows):
        n = rows.shape[0]
        raw = (rows * self.scale + self.mean).view(n, -1, 9)
        rot = six_d_to_matrix(raw[:, :16, :6])  # right hand's 16 joints
        wrist = raw[:, 0, 6:]
        v = self.v_template + (self.betas @ self.shapedirs).view(-1, 3)
        j = self.j_regressor @ v
        rel = j.clone()
        rel[1:] = j[1:] - j[self.PARENTS[1:]]
        glob = [None] * 16
        top = torch.cat([rot, rel.expand(n, 16, 3).unsqueeze(-1)], -1)
        bottom = torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(n, 16, 1, 4)
        local = torch.cat([top, bottom], -2)  # (N, 16, 4, 4)
        for i, p in enumerate(self.PARENTS):
            glob[i] = local[:, i] if p < 0 else glob[p] @ local[:, i]
        g = torch.stack(glob, 1)
        # Remove the rest joint positions (LBS), blend per vertex, pose.
        rest = torch.cat([j, torch.zeros(16, 1)], -1).unsqueeze(-1)
        corr = g[..., :3, 3:] - (g @ rest)[..., :3, :]
        g = torch.cat([g[..., :3, :3], corr], -1)  # (N, 16, 3, 4)
        blended = torch.einsum("vj,njab->nvab", self.weights, g)
        posed = (blended[..., :3] @ v.unsqueeze(-1)).squeeze(-1) + blended[..., 3]
        posed = posed - j[0] + wrist.unsqueeze(1)
        # Part frame (object part 0 relative to the wrist), trilinear SDF lookup.
        part = raw[:, 32, :]
        r_o = rot[:, 0] @ six_d_to_matrix(part[:, :6])
        t_o = (rot[:, 0] @ part[:, 6:].unsqueeze(-1)).squeeze(-1) + wrist
        local_v = (posed - t_o.unsqueeze(1)) @ r_o
        grid = (local_v / self.half).view(1, n, -1, 1, 3)
        d = F.grid_sample(self.sdf, grid, align_corners=True).view(n, -1)
        inside = (d < 0).float().detach()
        nearest = (local_v * 0.05 / local_v.norm(dim=-1, keepdim=True).clamp_min(1e-6)).detach()
        return (((local_v - nearest) ** 2).sum(-1) * inside).sum()

    def gradient(self, rows):
        x = rows.detach().requires_grad_(True)
        self.loss(x).backward()
        return x.grad


def median_ms(fn, reps):
    for _ in range(3):
        fn()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    ts.sort()
    return ts[len(ts) // 2]


class Peer:
    def __init__(self):
        cfg = load_config()
        d = cfg["denoiser"]
        slots = 16 * len(cfg["layout"]["hands"]) + cfg["layout"]["object_parts"]
        self.feats = slots * 9
        self.tokens = cfg["encoders"]["text"]["max_tokens"] + 1
        self.d = d
        torch.manual_seed(0)
        self.net = Denoiser(d, self.feats, d["max_frames"]).eval()
        self.compiled = torch.compile(self.net)
        self.hand = HandGuidance(self.feats)
        self.cases = {}

    def case(self, f):
        if f not in self.cases:
            c = self.d["latent"]
            x = torch.randn(1, f, self.feats)
            args = (
                x,
                torch.full((1,), 500.0),
                torch.randn(1, self.tokens, c),
                torch.ones(1, self.tokens),
                torch.randn(1, self.d["time_embed"]),
                torch.ones(1, f),
            )
            from torch.utils.flop_counter import FlopCounterMode

            with torch.inference_mode(), FlopCounterMode(display=False) as fc:
                self.net(*args)
            flops = fc.get_total_flops()
            rows = max(1, math.ceil(flops / 2 / (c * c)))
            mm = (torch.randn(rows, c), torch.randn(c, c))
            with torch.inference_mode():
                for _ in range(3):  # compile outside the timed part
                    self.compiled(*args)
            self.cases[f] = (args, flops, mm, torch.randn(f, self.feats) * 0.5)
        return self.cases[f]

    def round(self, f, reps=30):
        args, flops, (a, b), rows = self.case(f)
        with torch.inference_mode():
            eager = median_ms(lambda: self.net(*args), reps)
            compiled = median_ms(lambda: self.compiled(*args), reps)
            matmul = median_ms(lambda: a @ b, reps)
        guidance = median_ms(lambda: self.hand.gradient(rows), max(5, reps // 3))
        return {
            "frames": f,
            "mflop": flops / 1e6,
            "eager_ms": eager,
            "compiled_ms": compiled,
            "matmul_ms": matmul,
            "matmul_shape": [a.shape[0], a.shape[1], b.shape[1]],
            "guidance_ms": guidance,
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
        }


def main():
    peer = Peer()
    if "--serve" in sys.argv:
        print(json.dumps({"ready": True, "torch": torch.__version__}), flush=True)
        for line in sys.stdin:
            if line.strip():
                print(json.dumps(peer.round(int(line))), flush=True)
        return
    f = int(sys.argv[sys.argv.index("--frames") + 1]) if "--frames" in sys.argv else 196
    rounds = int(sys.argv[sys.argv.index("--rounds") + 1]) if "--rounds" in sys.argv else 3
    for _ in range(rounds):
        print(json.dumps(peer.round(f)), flush=True)


if __name__ == "__main__":
    main()
