#!/usr/bin/env python3
"""PyTorch counterpart of `hint bench` (issue 8): the same items with the same shapes,
on the same thread count, each item in its own Python process so that its peak resident
set (ru_maxrss) is that item's. Prints one JSON document {"items": [...]} on stdout in
the layout `hint bench` reads (src/hint/bench.rs); `hint bench --torch` runs this and
prints the hint/PyTorch ratios.

Usage: python3 benches/torch/bench.py [--threads 2] [--only gemm,encoder_d512,...] [--quick]
Needs only `pip install torch` (CPU is enough). Not part of CI.

Models mirror src/hint/denoiser.rs and src/hint/vae.rs layer for layer (the parameter
counts are printed on stderr to check against `hint`). What the Rust trainer computes
beyond these graphs (the joint-position and interaction losses of Eq. 10, a few
elementwise ops on [128, 16, 22, 3]) is left out here, which favours PyTorch slightly.
"""
import argparse
import json
import math
import resource
import subprocess
import sys
import time

ITEMS = [
    "gemm", "encoder_d512", "encoder_d128", "vae_train_small", "vae_train_paper",
    "denoiser_train_small", "denoiser_train_paper", "generate_small", "generate_paper",
]
GEMM_SHAPES = [
    ("N", 32, 128, 128), ("N", 64, 512, 512), ("N", 256, 512, 1024), ("N", 1024, 1024, 1024),
    ("T", 32, 128, 128), ("T", 64, 512, 512), ("T", 256, 512, 1024), ("T", 1024, 1024, 1024),
]
H, K, D, TEXT_DIM, WORDS = 4, 16, 262, 384, 16
# (latent, hidden, ff, layers, heads) of VaeConfig::preset; (hidden, blocks, heads, ff) of
# DenoiserConfig::preset; dropout 0.1 for both presets.
VAE = {"paper": (256, 512, 1024, 5, 4), "small": (128, 128, 256, 3, 4)}
DEN = {"paper": (512, 8, 4, 1024), "small": (128, 4, 4, 256)}
MAX_PARTNERS, STEPS = 3, 10


def measure(warm, reps, f, threads):
    """(median wall seconds, CPU seconds per repetition / threads)."""
    for _ in range(warm):
        f()
    walls = []
    c0 = time.process_time()
    for _ in range(reps):
        t = time.perf_counter()
        f()
        walls.append(time.perf_counter() - t)
    cpu = (time.process_time() - c0) / reps / threads
    walls.sort()
    return walls[len(walls) // 2], cpu


def timed(key, unit, t):
    scale = 1e3 if unit == "ms" else 1.0
    return {"key": key, "unit": unit, "wall": t[0] * scale, "cpu": t[1] * scale}


def run_item(name, quick, threads):
    import torch
    from torch import nn

    torch.manual_seed(0)
    r = (lambda full: max(1, full // 3)) if quick else (lambda full: full)

    class SkipTransformer(nn.Module):
        """src/nn/skip_transformer.rs: (L-1)/2 input blocks, a middle block, (L-1)/2
        output blocks each behind Linear(2C -> C) over [x ; skip], a final LayerNorm."""

        def __init__(self, c, ff, layers, heads):
            super().__init__()
            layer = lambda: nn.TransformerEncoderLayer(c, heads, ff, 0.1, activation="gelu", batch_first=True)
            n = (layers - 1) // 2
            self.inp = nn.ModuleList(layer() for _ in range(n))
            self.mid = layer()
            self.out = nn.ModuleList(layer() for _ in range(n))
            self.lin = nn.ModuleList(nn.Linear(2 * c, c) for _ in range(n))
            self.norm = nn.LayerNorm(c)

        def forward(self, x):
            skips = []
            for b in self.inp:
                x = b(x)
                skips.append(x)
            x = self.mid(x)
            for b, l in zip(self.out, self.lin):
                x = b(l(torch.cat([x, skips.pop()], 2)))
            return self.norm(x)

    class MotionVae(nn.Module):
        """src/hint/vae.rs (CLS, W = D)."""

        def __init__(self, preset):
            super().__init__()
            dz, c, ff, layers, heads = VAE[preset]
            self.dz, self.c = dz, c
            self.skel = nn.Linear(D, c)
            self.tokens = nn.Parameter(torch.randn(2, c))
            self.pe_enc = nn.Parameter(torch.rand(2 + H + K, c))
            self.pe_dec = nn.Parameter(torch.rand(1 + H + K, c))
            self.encoder = SkipTransformer(c, ff, layers, heads)
            self.enc_proj = nn.Linear(c, dz)
            self.dec_proj = nn.Linear(dz, c)
            self.decoder = SkipTransformer(c, ff, layers, heads)
            self.final = nn.Linear(c, D)

        def encode(self, h, f):
            b = h.shape[0]
            x = torch.cat([self.tokens.expand(b, 2, self.c), self.skel(torch.cat([h, f], 1))], 1)
            y = self.enc_proj(self.encoder(x + self.pe_enc)[:, :2])
            return y[:, 0], y[:, 1].clamp(-10, 10)

        def decode(self, z, h):
            b = h.shape[0]
            q = torch.zeros(b, K, self.c)
            x = torch.cat([self.dec_proj(z).unsqueeze(1), self.skel(h), q], 1) + self.pe_dec
            return self.final(self.decoder(x)[:, 1 + H:])

    class TimestepEmbedder(nn.Module):
        def __init__(self, d, max_t):
            super().__init__()
            pos = torch.arange(max_t).float().unsqueeze(1)
            div = torch.exp(torch.arange(0, d, 2).float() * (-math.log(10000.0) / d))
            table = torch.zeros(max_t, d)
            table[:, 0::2], table[:, 1::2] = torch.sin(pos * div), torch.cos(pos * div)
            self.register_buffer("table", table)
            self.fc1, self.fc2 = nn.Linear(d, d), nn.Linear(d, d)

        def forward(self, t):
            return self.fc2(nn.functional.silu(self.fc1(self.table[t])))

    class AdaLN(nn.Module):
        def __init__(self, d):
            super().__init__()
            self.mod = nn.Linear(d, 3 * d)
            self.norm = nn.LayerNorm(d, eps=1e-6, elementwise_affine=False)

        def forward(self, x, cond):
            shift, scale, gate = self.mod(nn.functional.silu(cond)).unsqueeze(1).chunk(3, 2)
            return self.norm(x) * (1 + scale) + shift, gate

    class Block(nn.Module):
        def __init__(self, d, heads, ff):
            super().__init__()
            mha = lambda: nn.MultiheadAttention(d, heads, dropout=0.1, batch_first=True)
            self.n1, self.n2, self.n3, self.n4 = AdaLN(d), AdaLN(d), AdaLN(d), AdaLN(d)
            self.sa, self.pa, self.ta = mha(), mha(), mha()
            self.l1, self.l2 = nn.Linear(d, ff), nn.Linear(ff, d)
            self.drop = nn.Dropout(0.1)

        def forward(self, x, cond, mp, mp_mask, mt, mt_mask):
            y, g = self.n1(x, cond)
            x = x + g * self.sa(y, y, y, need_weights=False)[0]
            y, g = self.n2(x, cond)
            x = x + g * self.pa(y, mp, mp, key_padding_mask=mp_mask, need_weights=False)[0]
            y, g = self.n3(x, cond)
            x = x + g * self.ta(y, mt, mt, key_padding_mask=mt_mask, need_weights=False)[0]
            y, g = self.n4(x, cond)
            h = self.drop(nn.functional.gelu(self.l1(y)))
            return x + g * self.drop(self.l2(h))

    class Denoiser(nn.Module):
        """src/hint/denoiser.rs with every condition switched on."""

        def __init__(self, preset, dz):
            super().__init__()
            d, blocks, heads, ff = DEN[preset]
            self.d = d
            self.latent_in, self.history_in = nn.Linear(dz, d), nn.Linear(D, d)
            self.step_index = nn.Parameter(torch.rand(H + 1, d))
            self.time = TimestepEmbedder(d, STEPS)
            self.seq = TimestepEmbedder(d, 1024)
            self.length = TimestepEmbedder(d, 8192)
            self.partner_in, self.relative_in = nn.Linear(D, d), nn.Linear(9, d)
            self.slots = nn.Parameter(torch.rand(MAX_PARTNERS * H, d))
            self.text_in = nn.Linear(TEXT_DIM, d)
            self.blocks = nn.ModuleList(Block(d, heads, ff) for _ in range(blocks))
            self.final_norm = nn.LayerNorm(d, eps=1e-6)
            self.out = nn.Linear(d, dz)

        def forward(self, xt, t, c):
            b = xt.shape[0]
            x = torch.cat([self.history_in(c["history"]), self.latent_in(xt).unsqueeze(1)], 1)
            x = x + self.step_index
            cond = self.time(t) + self.seq(c["seq"]) + self.length(c["len"])
            mp = self.partner_in(c["partners"]) + self.relative_in(c["relative"]) + self.slots
            mt = self.text_in(c["text"])
            for blk in self.blocks:
                x = blk(x, cond, mp, c["pmask"], mt, c["tmask"])
            return self.out(self.final_norm(x[:, -1]))

    def conditions(b):
        pmask = torch.ones(b, MAX_PARTNERS * H, dtype=torch.bool)
        pmask[:, :H] = False  # two persons: one partner slot of H tokens
        return {
            "history": torch.randn(b, H, D), "partners": torch.randn(b, MAX_PARTNERS * H, D),
            "relative": torch.randn(b, MAX_PARTNERS * H, 9), "pmask": pmask,
            "text": torch.randn(b, WORDS + 1, TEXT_DIM),
            "tmask": torch.zeros(b, WORDS + 1, dtype=torch.bool),
            "seq": torch.zeros(b, dtype=torch.long), "len": torch.full((b,), 299, dtype=torch.long),
        }

    def count(m):
        return sum(p.numel() for p in m.parameters())

    if name == "gemm":
        out = []
        for tb, m, k, n in GEMM_SHAPES:
            a = torch.randn(m, k)
            b = torch.randn(k, n) if tb == "N" else torch.randn(n, k)
            c = torch.empty(m, n)
            call = (lambda: torch.mm(a, b, out=c)) if tb == "N" else (lambda: torch.mm(a, b.t(), out=c))
            t = time.perf_counter()
            call()
            call()
            one = max(time.perf_counter() - t, 1e-7) / 2
            batch = min(10000, max(1, int(4e-3 / one)))

            def rep():
                for _ in range(batch):
                    call()
            wall, cpu = measure(1, 5 if quick else 15, rep, threads)
            gflop = 2.0 * m * k * n / 1e9 * batch
            out.append({"key": f"gemm.N{tb}.{m}x{k}x{n}", "unit": "GFLOP/s", "wall": gflop / wall, "cpu": gflop / cpu})
        return out

    if name.startswith("encoder_d"):
        d = int(name[len("encoder_d"):])
        layer = nn.TransformerEncoderLayer(d, 4, 2 * d, 0.1, activation="gelu", batch_first=True)
        x = torch.randn(64, 24, d)

        def step():
            for p in layer.parameters():
                p.grad = None
            layer(x).square().mean().backward()
        print(f"encoder d={d}: {count(layer)} params", file=sys.stderr)
        return [timed(f"encoder.d{d}", "ms", measure(3, r(15 if d == 512 else 40), step, threads))]

    preset = name.rsplit("_", 1)[1]
    dz = VAE[preset][0]
    if name.startswith("vae_train"):
        vae = MotionVae(preset)
        opt = torch.optim.AdamW(vae.parameters(), lr=1e-4)
        h, f = torch.randn(64, H, D), torch.randn(64, K, D)
        print(f"vae {preset}: {count(vae)} params", file=sys.stderr)

        def step():
            opt.zero_grad(set_to_none=True)
            mu, lv = vae.encode(h, f)
            z = mu + (0.5 * lv).exp() * torch.randn_like(mu)
            pred = vae.decode(z, h)
            kl = -0.5 * (1 + lv - mu.square() - lv.exp()).mean()
            loss = (pred - f).square().mean() + 1e-4 * kl
            loss.backward()
            torch.nn.utils.clip_grad_norm_(vae.parameters(), 1.0)
            opt.step()
        return [timed(f"vae_train.{preset}", "ms", measure(1, r(10 if preset == "small" else 4), step, threads))]

    vae = MotionVae(preset)
    den = Denoiser(preset, dz)
    print(f"denoiser {preset}: {count(den)} params, vae {count(vae)} params", file=sys.stderr)
    alphas = torch.cos(torch.linspace(0, 1, STEPS + 1)[1:] * math.pi / 2).clamp(min=1e-4)
    if name.startswith("denoiser_train"):
        for p in vae.parameters():
            p.requires_grad_(False)
        vae.eval()
        den.train()
        opt = torch.optim.AdamW(den.parameters(), lr=1e-4)
        b = 128  # 64 scenes x 2 persons
        c = conditions(b)
        fut = torch.randn(b, K, D)

        def step():
            opt.zero_grad(set_to_none=True)
            with torch.no_grad():
                mu, lv = vae.encode(c["history"], fut)
                x0 = mu + (0.5 * lv).exp() * torch.randn_like(mu)
            t = torch.randint(0, STEPS, (b,))
            a = alphas[t].unsqueeze(1)
            xt = a.sqrt() * x0 + (1 - a).sqrt() * torch.randn_like(x0)
            x0_hat = den(xt, t, c)
            dec = vae.decode(x0_hat, c["history"])
            loss = (x0_hat - x0).square().mean() + (dec - fut).square().mean()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(den.parameters(), 1.0)
            opt.step()
        return [timed(f"denoiser_train.{preset}", "ms", measure(1, r(6 if preset == "small" else 3), step, threads))]

    # generate: 2 persons, both guidance branches in one batch of 4, 10 steps, decode.
    den.eval()
    vae.eval()
    c = conditions(4)
    c["text"][2:] = 0.0
    hist = c["history"][:2]

    def window():
        with torch.no_grad():
            x = torch.randn(2, dz)
            for s in reversed(range(STEPS)):
                out = den(torch.cat([x, x]), torch.full((4,), s, dtype=torch.long), c)
                x0 = out[2:] + 5.0 * (out[:2] - out[2:])
                a = alphas[s]
                x = x0 * a.sqrt() + (1 - a).sqrt() * torch.randn_like(x0) if s > 0 else x0
            vae.decode(x, hist)
    return [timed(f"generate.{preset}", "s", measure(1, r(9 if preset == "small" else 5), window, threads))]


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--only", default=",".join(ITEMS))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--item", help="internal: run one item in this process")
    a = ap.parse_args()
    if a.item:
        import torch
        torch.set_num_threads(a.threads)
        metrics = run_item(a.item, a.quick, a.threads)
        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
        print(json.dumps({"item": a.item, "metrics": metrics, "peak_rss_mib": peak, "error": None}))
        return
    items = []
    for name in [s for s in a.only.split(",") if s]:
        if name not in ITEMS:
            sys.exit(f"--only: unknown item {name!r}; expected some of {', '.join(ITEMS)}")
        cmd = [sys.executable, __file__, "--item", name, "--threads", str(a.threads)] + (["--quick"] if a.quick else [])
        p = subprocess.run(cmd, capture_output=True, text=True)
        sys.stderr.write(p.stderr)
        if p.returncode != 0:
            last = (p.stderr.strip().splitlines() or [""])[-1]
            items.append({"item": name, "metrics": [], "peak_rss_mib": None, "error": f"exit {p.returncode}: {last}"})
        else:
            items.append(json.loads(p.stdout.strip().splitlines()[-1]))
    print(json.dumps({"items": items}))


if __name__ == "__main__":
    main()
