"""Convert NVIDIA's public Cosmos discrete video tokenizer (DV4x8x8) into a
tokenizer checkpoint directory this project loads (`model.safetensors`,
`config.json`).

Run where you have the public checkpoint (Cosmos-0.1-Tokenizer-DV4x8x8: its
`encoder.jit` and `decoder.jit`, or `autoencoder.jit`, or a torch state dict):

    python core/scripts/convert_cosmos.py OUT_DIR --encoder encoder.jit --decoder decoder.jit
    python core/scripts/convert_cosmos.py OUT_DIR --autoencoder autoencoder.jit
    python core/scripts/convert_cosmos.py OUT_DIR --state-dict tokenizer.pt [--preset dv4x8x8]

Reading .jit/.pt files needs torch; `convert` itself needs numpy alone. The
project's names are the public ones, so the mapping only merges the encoder
and decoder halves, drops wrapper prefixes (`module.`, `model.`, `network.`),
casts to float32 and checks every name and shape against the architecture.
"""

import argparse
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from safetensors_np import safetensors_bytes, state_dict_arrays, write_atomic  # noqa: E402

DV4X8X8 = {
    "preset": "dv4x8x8",
    "in_channels": 3,
    "channels": 128,
    "channels_mult": [2, 4, 4],
    "num_res_blocks": 2,
    "attn_resolutions": [32],
    "resolution": 1024,
    "patch_size": 4,
    "z_channels": 16,
    "levels": [8, 8, 8, 5, 5, 5],
    "spatial_compression": 8,
    "temporal_compression": 4,
}
PREFIXES = ("module.", "model.", "network.", "_orig_mod.")


class ConvertError(ValueError):
    pass


def log2(n):
    return n.bit_length() - 1


def expected_shapes(cfg):
    """Every tensor of the tokenizer, name -> shape (Cosmos's module tree)."""
    out = {}

    def conv(name, c_in, c_out, k):
        out[name + ".conv3d.weight"] = (c_out, c_in) + tuple(k)
        out[name + ".conv3d.bias"] = (c_out,)

    def factorized(name, c_in, c_out):
        conv(name + ".0", c_in, c_out, (1, 3, 3))
        conv(name + ".1", c_out, c_out, (3, 1, 1))

    def norm(name, c):
        out[name + ".norm.weight"] = (c,)
        out[name + ".norm.bias"] = (c,)

    def resblock(name, c_in, c_out):
        norm(name + ".norm1", c_in)
        factorized(name + ".conv1", c_in, c_out)
        norm(name + ".norm2", c_out)
        factorized(name + ".conv2", c_out, c_out)
        if c_in != c_out:
            conv(name + ".nin_shortcut", c_in, c_out, (1, 1, 1))

    def attention(name, c):
        for part in ("0", "1"):  # spatial, then causal temporal
            norm(f"{name}.{part}.norm", c)
            for p in ("q", "k", "v", "proj_out"):
                conv(f"{name}.{part}.{p}", c, c, (1, 1, 1))

    def resample(name, c, up):
        if up:
            conv(name + ".conv1", c, c, (3, 1, 1))
            conv(name + ".conv2", c, c, (1, 3, 3))
        else:
            conv(name + ".conv1", c, c, (1, 3, 3))
            conv(name + ".conv2", c, c, (3, 1, 1))
        conv(name + ".conv3", c, c, (1, 1, 1))

    def middle(name, c):
        resblock(name + ".block_1", c, c)
        attention(name + ".attn_1", c)
        resblock(name + ".block_2", c, c)

    ch, mult, blocks, p = cfg["channels"], cfg["channels_mult"], cfg["num_res_blocks"], cfg["patch_size"]
    levels, z, emb = len(mult), cfg["z_channels"], len(cfg["levels"])
    patched = cfg["in_channels"] * p ** 3

    def has_attention(level):
        return (cfg["resolution"] // p) >> level in cfg["attn_resolutions"]

    factorized("encoder.conv_in", patched, ch)
    c_in = ch
    for i in range(levels):
        for j in range(blocks):
            resblock(f"encoder.down.{i}.block.{j}", c_in, ch * mult[i])
            c_in = ch * mult[i]
            if has_attention(i):
                attention(f"encoder.down.{i}.attn.{j}", c_in)
        if i != levels - 1:
            resample(f"encoder.down.{i}.downsample", c_in, up=False)
    middle("encoder.mid", c_in)
    norm("encoder.norm_out", c_in)
    factorized("encoder.conv_out", c_in, z)
    conv("quant_conv", z, emb, (1, 1, 1))
    conv("post_quant_conv", emb, z, (1, 1, 1))

    c_in = ch * mult[-1]
    factorized("decoder.conv_in", z, c_in)
    middle("decoder.mid", c_in)
    for i in reversed(range(levels)):
        for j in range(blocks + 1):
            resblock(f"decoder.up.{i}.block.{j}", c_in, ch * mult[i])
            c_in = ch * mult[i]
            if has_attention(i):
                attention(f"decoder.up.{i}.attn.{j}", c_in)
        if i != 0:
            resample(f"decoder.up.{i}.upsample", c_in, up=True)
    norm("decoder.norm_out", c_in)
    factorized("decoder.conv_out", c_in, patched)
    return out


def strip_prefix(name):
    changed = True
    while changed:
        changed = False
        for p in PREFIXES:
            if name.startswith(p):
                name, changed = name[len(p):], True
    return name


def convert(state_dicts, out_dir, cfg=None):
    """Merges the halves, checks them against `cfg` and writes OUT_DIR.
    Returns the names that were skipped (buffers such as the wavelets)."""
    cfg = dict(cfg or DV4X8X8)
    want = expected_shapes(cfg)
    merged, skipped, problems = {}, [], []
    for sd in state_dicts:
        for raw, value in sd.items():
            name = strip_prefix(raw)
            if name.startswith(("inv_quant.", "quantizer.")) or name.endswith(("wavelets", "_arange")):
                skipped.append(raw)  # quantiser and patcher constants, rebuilt here
                continue
            if name in merged:
                problems.append(f"tensor `{name}` appears twice (as `{raw}` too)")
            merged[name] = np.asarray(value, dtype=np.float32)
    for name, shape in sorted(want.items()):
        if name not in merged:
            problems.append(f"tensor `{name}` is missing (the tokenizer expects shape {list(shape)})")
        elif tuple(merged[name].shape) != shape:
            problems.append(
                f"tensor `{name}` has shape {list(merged[name].shape)}, the tokenizer expects {list(shape)}")
    for name in sorted(set(merged) - set(want)):
        problems.append(f"tensor `{name}` is not part of the tokenizer")
    if problems:
        raise ConvertError(f"{len(problems)} problem(s):\n  " + "\n  ".join(problems))
    os.makedirs(out_dir, exist_ok=True)
    write_atomic(os.path.join(out_dir, "model.safetensors"),
                 safetensors_bytes(merged, {"source": "Cosmos-Tokenizer " + cfg["preset"]}))
    write_atomic(os.path.join(out_dir, "config.json"), (json.dumps(cfg, indent=2) + "\n").encode())
    return skipped


def load_torch(path):
    try:
        import torch
    except ImportError:
        sys.exit("reading .jit or .pt files needs PyTorch: pip install torch (convert() itself needs numpy only)")
    if path.endswith(".jit"):
        obj = torch.jit.load(path, map_location="cpu")
    else:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    return state_dict_arrays(obj, ("state_dict", "model", "ema"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out_dir")
    ap.add_argument("--encoder", help="encoder.jit")
    ap.add_argument("--decoder", help="decoder.jit")
    ap.add_argument("--autoencoder", help="autoencoder.jit")
    ap.add_argument("--state-dict", help="a torch state dict of the whole tokenizer")
    ap.add_argument("--config", help="a config.json for another width (default: DV4x8x8)")
    a = ap.parse_args(argv)
    paths = [p for p in (a.encoder, a.decoder, a.autoencoder, a.state_dict) if p]
    if not paths:
        ap.error("give --encoder and --decoder, --autoencoder or --state-dict")
    if bool(a.encoder) != bool(a.decoder):
        ap.error("--encoder and --decoder go together (the tokenizer needs both halves)")
    cfg = None
    if a.config:
        with open(a.config) as f:
            cfg = json.load(f)
    try:
        skipped = convert([load_torch(p) for p in paths], a.out_dir, cfg)
    except ConvertError as e:
        sys.exit(f"error: {', '.join(paths)}: {e}")
    if skipped:
        print(f"skipped {len(skipped)} constant buffer(s): {', '.join(skipped[:4])}{' …' if len(skipped) > 4 else ''}")
    print(f"wrote {a.out_dir}")


if __name__ == "__main__":
    main()
