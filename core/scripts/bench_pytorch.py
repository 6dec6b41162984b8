"""PyTorch reference for `foresight bench policy`: the policy network built
from a Foresight policy config (config.json, or what `foresight bench policy
--compare-pytorch` writes), in plain PyTorch, timed the way the Rust bench
times it.

What is timed, per call (batch 1, fp32, random weights, one camera):
  encode            ResNet-18 (torchvision, eval mode) + input projections +
                    the transformer encoder, and each decoder layer's
                    cross-attention keys and values of the memory
  predict           encode once, then the DDIM steps over the decoder with
                    the action queries only
  imagine           the same with the video-token queries beside them
                    (the config's attention mask)
  predict_imported  predict with only decoder layer 0 (decoder_output_layer = 0)
  train             with --train-steps: optimiser steps per second of the
                    joint loss (L1 on the actions, MSE on the video tokens
                    when train.token_loss_weight > 0) on random batches,
                    AdamW with the backbone's own learning rate, dropout on
                    the layers' residual branches, as `foresight train`

The backbone is torchvision's ResNet-18 at width 64 with frozen BatchNorm
(eval-mode BatchNorm2d, no gradient to its affine); at other widths, or with
`backbone_norm = "group_norm"`, the same network written here (GroupNorm
with a group per 16 channels).

Layers are DETR's post-norm ones (positions on queries and keys, not values)
written with F.scaled_dot_product_attention, so the memory's keys and values
are projected once per chunk as Foresight does; the diffusion-step token is
one more key and value. Timing: one warm-up call, then `runs` calls; p50 and
p90 by the same rank rule as the Rust bench.

Usage: python bench_pytorch.py --config CONFIG.json [--threads N] [--runs N]
       [--train-steps N --train-batch B] [--json]
Needs torch and torchvision (scripts/bench-pytorch.sh installs them in a
virtual environment of their own).
"""

import argparse
import json
import math
import platform
import re
import sys
import time

import torch
import torch.nn.functional as F
from torch import nn


def derived(c):
    """The sizes Foresight derives from a config (core/src/policy/config.rs)."""
    v = c["video"]
    fh, fw = -(-c["image_height"] // 32), -(-c["image_width"] // 32)
    s = v["spatial_compression"] * v["patch"]
    per_latent = (c["image_height"] // s) * (c["image_width"] // s)
    latents = v["predict_frames"] // (v["frame_stride"] * v["temporal_compression"])
    layers = c["decoder_layers"] if c.get("decoder_output_layer") is None else c["decoder_output_layer"] + 1
    return {
        "memory": 2 + fh * fw * len(c["cameras"]),
        "video_tokens": latents * per_latent,
        "per_latent": per_latent,
        "latents": latents,
        "token_dim": v["latent_channels"] * v["patch"] ** 2,
        "decoder_layers_run": layers,
    }


class Attention(nn.Module):
    """Multi-head attention with PyTorch's packed in-projection (q; k; v)."""

    def __init__(self, d, heads):
        super().__init__()
        self.heads = heads
        self.in_proj = nn.Linear(d, 3 * d)
        self.out_proj = nn.Linear(d, d)

    def project(self, x, part):
        d = self.out_proj.in_features
        w, b = self.in_proj.weight[part * d:(part + 1) * d], self.in_proj.bias[part * d:(part + 1) * d]
        return F.linear(x, w, b)

    def split(self, x):
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    def attend(self, q, k, v, mask=None):
        out = F.scaled_dot_product_attention(self.split(q), self.split(k), self.split(v), attn_mask=mask)
        b, h, n, e = out.shape
        return self.out_proj(out.transpose(1, 2).reshape(b, n, h * e))


class FeedForward(nn.Module):
    def __init__(self, d, ff, dropout=0.0):
        super().__init__()
        self.linear1, self.linear2 = nn.Linear(d, ff), nn.Linear(ff, d)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x):
        return self.dropout(self.linear2(self.dropout(F.relu(self.linear1(x)))))


class EncoderLayer(nn.Module):
    def __init__(self, d, heads, ff, dropout=0.0):
        super().__init__()
        self.self_attn, self.ff = Attention(d, heads), FeedForward(d, ff, dropout)
        self.norm1, self.norm2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)

    def forward(self, x, pos):
        qk = x + pos
        a = self.self_attn.attend(self.self_attn.project(qk, 0), self.self_attn.project(qk, 1),
                                  self.self_attn.project(x, 2))
        x = self.norm1(x + self.dropout(a))
        return self.norm2(x + self.ff(x))


class DecoderLayer(nn.Module):
    def __init__(self, d, heads, ff, dropout=0.0):
        super().__init__()
        self.self_attn, self.cross_attn, self.ff = Attention(d, heads), Attention(d, heads), FeedForward(d, ff, dropout)
        self.norm1, self.norm2, self.norm3 = nn.LayerNorm(d), nn.LayerNorm(d), nn.LayerNorm(d)
        self.dropout = nn.Dropout(dropout)

    def memory_kv(self, memory, memory_pos):
        return self.cross_attn.project(memory + memory_pos, 1), self.cross_attn.project(memory, 2)

    def forward(self, tgt, query_pos, memory_kv, step_kv, mask):
        qk = tgt + query_pos
        a = self.self_attn.attend(self.self_attn.project(qk, 0), self.self_attn.project(qk, 1),
                                  self.self_attn.project(tgt, 2), mask)
        tgt = self.norm1(tgt + self.dropout(a))
        k = torch.cat([memory_kv[0], step_kv[0]], 1)
        v = torch.cat([memory_kv[1], step_kv[1]], 1)
        c = self.cross_attn.attend(self.cross_attn.project(tgt + query_pos, 0), k, v)
        tgt = self.norm2(tgt + self.dropout(c))
        return self.norm3(tgt + self.ff(tgt))


def mlp(i, h, o):
    return nn.Sequential(nn.Linear(i, h), nn.SiLU(), nn.Linear(h, o))


def timestep_embedding(t, d):
    """`t`: one step, or a list of them (one per sample)."""
    half = d // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, dtype=torch.float32) / half)
    steps = [float(x) for x in t] if isinstance(t, (list, tuple)) else [float(t)]
    args = torch.tensor(steps)[:, None] * freqs[None]
    return torch.cat([torch.sin(args), torch.cos(args)], -1)


class FrozenBatchNorm(nn.Module):
    """DETR's: statistics and affine as buffers."""

    def __init__(self, c):
        super().__init__()
        for name, value in [("weight", 1.0), ("bias", 0.0), ("running_mean", 0.0), ("running_var", 1.0)]:
            self.register_buffer(name, torch.full((c,), value))

    def forward(self, x):
        scale = self.weight * (self.running_var + 1e-5).rsqrt()
        return x * scale.view(1, -1, 1, 1) + (self.bias - self.running_mean * scale).view(1, -1, 1, 1)


def norm_layer(kind):
    if kind == "group_norm":
        return lambda c: nn.GroupNorm(c // 16 if c % 16 == 0 else 1, c, eps=1e-5)
    return FrozenBatchNorm


class BasicBlock(nn.Module):
    def __init__(self, c_in, c_out, stride, norm):
        super().__init__()
        self.conv1, self.bn1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False), norm(c_out)
        self.conv2, self.bn2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False), norm(c_out)
        self.downsample = None
        if stride != 1 or c_in != c_out:
            self.downsample = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), norm(c_out))

    def forward(self, x):
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + (x if self.downsample is None else self.downsample(x)))


def resnet18(width, kind):
    """ResNet-18 to layer4 at any base width, with the config's normalisation."""
    norm = norm_layer(kind)
    layers = [nn.Conv2d(3, width, 7, 2, 3, bias=False), norm(width), nn.ReLU(), nn.MaxPool2d(3, 2, 1)]
    c_in = width
    for i, mult in enumerate([1, 2, 4, 8]):
        c_out = width * mult
        layers += [BasicBlock(c_in, c_out, 1 if i == 0 else 2, norm), BasicBlock(c_out, c_out, 1, norm)]
        c_in = c_out
    return nn.Sequential(*layers)


def squaredcos_cap_v2(steps):
    f = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    out, cum = [], 1.0
    for i in range(steps):
        cum *= 1.0 - min(1.0 - f((i + 1) / steps) / f(i / steps), 0.999)
        out.append(cum)
    return out


class Policy(nn.Module):
    def __init__(self, c):
        super().__init__()
        import torchvision

        self.c, self.n = c, derived(c)
        d = c["hidden_dim"]
        width = c["backbone_width"]
        kind = c.get("backbone_norm", "frozen_batch_norm")
        if width == 64 and kind == "frozen_batch_norm":
            resnet = torchvision.models.resnet18(weights=None)
            self.backbone = nn.Sequential(*list(resnet.children())[:-2])
            for m in self.backbone.modules():
                if isinstance(m, nn.BatchNorm2d):
                    m.requires_grad_(False)
        else:
            self.backbone = resnet18(width, kind)
        self.input_proj = nn.Conv2d(8 * width, d, 1)
        self.input_proj_robot_state = nn.Linear(c["state_dim"], d)
        self.latent_token = nn.Parameter(torch.randn(d))
        self.memory_pos = nn.Parameter(torch.randn(self.n["memory"], d))
        self.step_pos = nn.Parameter(torch.randn(1, d))
        self.query_embed = nn.Parameter(torch.randn(c["chunk"], d))
        self.video_pos = nn.Parameter(torch.randn(self.n["video_tokens"], d))
        p = c.get("dropout", 0.0)
        self.encoder = nn.ModuleList(
            EncoderLayer(d, c["heads"], c["feedforward_dim"], p) for _ in range(c["encoder_layers"]))
        self.decoder = nn.ModuleList(
            DecoderLayer(d, c["heads"], c["feedforward_dim"], p) for _ in range(self.n["decoder_layers_run"]))
        self.decoder_norm = nn.LayerNorm(d)
        self.time_embed = mlp(d, d, d)
        self.action_embed = mlp(c["action_dim"], d, d)
        self.token_embed = mlp(self.n["token_dim"], d, d)
        self.action_head = nn.Linear(d, c["action_dim"])
        self.token_head = mlp(d, d, self.n["token_dim"])
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))
        self.alphas = squaredcos_cap_v2(c["diffusion"]["train_steps"])
        n = c["diffusion"]["inference_steps"]
        stride = c["diffusion"]["train_steps"] // n
        self.timesteps = [stride * i for i in reversed(range(n))]

    def encode(self, images, qpos):
        b, cams = images.shape[:2]
        x = (images.flatten(0, 1) - self.mean) / self.std
        f = self.input_proj(self.backbone(x))
        _, d, fh, fw = f.shape
        image_tokens = f.view(b, cams, d, fh, fw).permute(0, 3, 1, 4, 2).reshape(b, fh * cams * fw, d)
        latent = self.latent_token.expand(b, 1, d)
        proprio = self.input_proj_robot_state(qpos).unsqueeze(1)
        src = torch.cat([latent, proprio, image_tokens], 1)
        for layer in self.encoder:
            src = layer(src, self.memory_pos)
        return [layer.memory_kv(src, self.memory_pos) for layer in self.decoder]

    def mask(self, with_video):
        """Additive self-attention mask: actions never see the video queries
        (unidirectional, decoupled, causal); under full attention, none."""
        a = self.c["chunk"]
        n = a + (self.n["video_tokens"] if with_video else 0)
        if not with_video or self.c["attention"] == "full":
            return None
        m = torch.zeros(n, n)
        m[:a, a:] = float("-inf")
        if self.c["attention"] == "unidirectional":
            m[a:, min(self.c["video"]["predict_frames"], a):a] = float("-inf")
        elif self.c["attention"] == "decoupled":
            m[a:, :a] = float("-inf")
        return m

    def sample(self, memory_kv, with_video):
        c, n = self.c, self.n
        actions = torch.randn(1, c["chunk"], c["action_dim"])
        tokens = torch.randn(1, n["video_tokens"], n["token_dim"]) if with_video else None
        query_pos = torch.cat([self.query_embed, self.video_pos], 0) if with_video else self.query_embed
        mask = self.mask(with_video)
        for i, t in enumerate(self.timesteps):
            time_value = self.time_embed(timestep_embedding(t, c["hidden_dim"])).unsqueeze(1)
            step_kv_in = time_value + self.step_pos
            tgt = self.action_embed(actions)
            if with_video:
                tgt = torch.cat([tgt, self.token_embed(tokens)], 1)
            for layer, kv in zip(self.decoder, memory_kv):
                step_kv = (layer.cross_attn.project(step_kv_in, 1), layer.cross_attn.project(time_value, 2))
                tgt = layer(tgt, query_pos, kv, step_kv, mask)
            out = self.decoder_norm(tgt)
            ab = self.alphas[t]
            ab_prev = self.alphas[self.timesteps[i + 1]] if i + 1 < len(self.timesteps) else 1.0

            def ddim(x0, x):
                eps = (x - x0 * math.sqrt(ab)) / math.sqrt(1 - ab)
                return x0.clamp(-1, 1) * math.sqrt(ab_prev) + eps * math.sqrt(1 - ab_prev)

            actions = ddim(self.action_head(out[:, :c["chunk"]]), actions)
            if with_video:
                tokens = ddim(self.token_head(out[:, c["chunk"]:]), tokens)
        return actions, tokens

    def loss(self, images, qpos, actions, tokens, steps):
        """The joint denoising loss at one diffusion step per sample (x0 targets)."""
        c, n = self.c, self.n
        memory_kv = self.encode(images, qpos)
        ab = torch.tensor([self.alphas[k] for k in steps]).view(-1, 1, 1)
        noisy = lambda x0: ab.sqrt() * x0 + (1 - ab).sqrt() * torch.randn_like(x0)
        time_value = self.time_embed(timestep_embedding(steps, c["hidden_dim"])).unsqueeze(1)
        step_kv_in = time_value + self.step_pos
        with_video = tokens is not None
        tgt = self.action_embed(noisy(actions))
        query_pos = self.query_embed
        if with_video:
            tgt = torch.cat([tgt, self.token_embed(noisy(tokens))], 1)
            query_pos = torch.cat([self.query_embed, self.video_pos], 0)
        mask = self.mask(with_video)
        for layer, kv in zip(self.decoder, memory_kv):
            step_kv = (layer.cross_attn.project(step_kv_in, 1), layer.cross_attn.project(time_value, 2))
            tgt = layer(tgt, query_pos, kv, step_kv, mask)
        out = self.decoder_norm(tgt)
        loss = (self.action_head(out[:, :c["chunk"]]) - actions).abs().mean()
        if with_video:
            loss = loss + c["train"]["token_loss_weight"] * (self.token_head(out[:, c["chunk"]:]) - tokens).pow(2).mean()
        return loss

    def predict(self, images, qpos):
        return self.sample(self.encode(images, qpos), False)

    def imagine(self, images, qpos):
        return self.sample(self.encode(images, qpos), True)


def time_ms(runs, f):
    f()
    ms = []
    for _ in range(runs):
        t = time.perf_counter()
        f()
        ms.append((time.perf_counter() - t) * 1e3)
    ms.sort()
    pick = lambda q: ms[round((len(ms) - 1) * q)]
    return {"p50": pick(0.5), "p90": pick(0.9), "runs": runs}


def train_rate(c, steps, batch):
    """Optimiser steps per second on random batches (after two warm-up steps)."""
    p = Policy(c).train()
    n, t = p.n, c["train"]
    backbone = [q for q in p.backbone.parameters() if q.requires_grad]
    ids = {id(q) for q in backbone}
    main = [q for q in p.parameters() if q.requires_grad and id(q) not in ids]
    opt = torch.optim.AdamW(
        [{"params": main, "lr": t["lr"]}, {"params": backbone, "lr": t["lr_backbone"]}], weight_decay=t["weight_decay"])
    video = t["token_loss_weight"] > 0

    def step():
        images = torch.rand(batch, len(c["cameras"]), 3, c["image_height"], c["image_width"])
        qpos, actions = torch.randn(batch, c["state_dim"]), torch.rand(batch, c["chunk"], c["action_dim"]) * 2 - 1
        tokens = torch.rand(batch, n["video_tokens"], n["token_dim"]) * 2 - 1 if video else None
        ks = [int(k) for k in torch.randint(0, c["diffusion"]["train_steps"], (batch,))]
        opt.zero_grad(set_to_none=True)
        p.loss(images, qpos, actions, tokens, ks).backward()
        opt.step()

    for _ in range(2):
        step()
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
    return steps / (time.perf_counter() - t0)


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--train-steps", type=int, default=0, help="time training too (0: no)")
    ap.add_argument("--train-batch", type=int, default=8)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_num_interop_threads(1)
    torch.manual_seed(0)
    with open(args.config) as f:
        c = json.load(f)
    say = (lambda what: None) if args.json else (lambda what: print(f"{what} …", file=sys.stderr))
    with torch.inference_mode():
        p = Policy(c).eval()
        c0 = p.c
        images = torch.rand(1, len(c0["cameras"]), 3, c0["image_height"], c0["image_width"])
        qpos = torch.randn(1, c0["state_dim"])
        say("encode")
        encode = time_ms(args.runs, lambda: p.encode(images, qpos))
        say("predict")
        predict = time_ms(args.runs, lambda: p.predict(images, qpos))
        say("imagine")
        imagine = time_ms(-(-args.runs // 2), lambda: p.imagine(images, qpos))
        del p
        say("predict, imported checkpoint (decoder_output_layer = 0)")
        pi = Policy(dict(c, decoder_output_layer=0)).eval()
        predict_imported = time_ms(args.runs, lambda: pi.predict(images, qpos))
    train = None
    if args.train_steps > 0:
        say("training")
        train = {"steps_per_s": train_rate(c, args.train_steps, args.train_batch), "batch": args.train_batch}
    settings = torch.__config__.show()
    blas = re.search(r"BLAS_INFO=([^,\s]+)", settings)
    build = {
        "blas": blas.group(1) if blas else "unknown",
        "onednn": torch.backends.mkldnn.is_available(),
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
    }
    out = {
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "cpu": cpu_model(),
        "build": build,
        "encode_ms": encode,
        "predict_ms": predict,
        "imagine_ms": imagine,
        "predict_imported_ms": predict_imported,
        "train": train,
    }
    print(json.dumps(out) if args.json else json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
