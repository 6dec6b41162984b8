"""Convert a checkpoint of the paper's public PyTorch implementation into a
checkpoint directory this project loads (`model.safetensors`, `config.json`,
`stats.json`).

Run by users who trained with the public code and have its `policy_*.ckpt`
(a torch state dict, or a dict holding one under "state_dict", "model" or
"policy") and the `dataset_stats.pkl` written beside it:

    python core/scripts/convert_official.py OFFICIAL.ckpt DATASET_STATS.pkl OUT_DIR \
        [--heads 8] [--image-size 480x640] [--cameras top[,left_wrist,...]] \
        [--video-camera top] [--preset-name imported]

Only reading the .ckpt needs torch; `convert` itself needs numpy alone.
Tensors the policy does not use (ACT's CVAE encoder, BatchNorm counters, the
video tokenizer, ...) are skipped and listed with the reason.
"""

import argparse
import json
import os
import pickle
import re
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from safetensors_np import safetensors_bytes, state_dict_arrays, write_atomic  # noqa: E402

BODY = "model.backbones.0.0.body."
BN = ("weight", "bias", "running_mean", "running_var")
ATTN = ("in_proj_weight", "in_proj_bias", "out_proj.weight", "out_proj.bias")
TOKEN_DIM = 6 * 5 * 5  # latent channels x patch x patch
SKIP = [  # (prefix, reason); a prefix matches the name itself or "prefix.*"
    ("model.encoder", "ACT's unused CVAE encoder"),
    ("model.cls_embed", "ACT's unused CVAE encoder"),
    ("model.encoder_action_proj", "ACT's unused CVAE encoder"),
    ("model.encoder_joint_proj", "ACT's unused CVAE encoder"),
    ("model.latent_proj", "ACT's unused CVAE encoder"),
    ("model.pos_table", "ACT's unused CVAE encoder"),
    ("model.is_pad_head", "padding head, unused"),
    (BODY + "fc", "ResNet classifier, unused"),
]


class ConvertError(ValueError):
    pass


def backbone_names():
    names = [BODY + "conv1.weight"] + [BODY + "bn1." + b for b in BN]
    for layer in range(1, 5):
        for block in range(2):
            p = f"{BODY}layer{layer}.{block}."
            names += [p + "conv1.weight", p + "conv2.weight"]
            names += [p + f"bn{i}.{b}" for i in (1, 2) for b in BN]
        if layer > 1:
            p = f"{BODY}layer{layer}.0.downsample."
            names += [p + "0.weight"] + [p + "1." + b for b in BN]
    return names


def expected_shapes(d, ff, c, state, action, chunk, enc, dec):
    """Names and shapes of every non-backbone tensor the policy needs."""
    s = {"model.input_proj.weight": (d, c, 1, 1), "model.input_proj.bias": (d,),
         "model.input_proj_robot_state.weight": (d, state), "model.input_proj_robot_state.bias": (d,),
         "model.latent_out_proj.weight": (d, 32), "model.latent_out_proj.bias": (d,),
         "model.additional_pos_embed.weight": (2, d), "model.denoise_step_pos_embed.weight": (1, d),
         "model.query_embed.weight": (chunk, d),
         "model.transformer.decoder.norm.weight": (d,), "model.transformer.decoder.norm.bias": (d,),
         "model.action_head.weight": (action, d), "model.action_head.bias": (action,)}
    for name, first_in, out in [("transformer.time_embed", d, d), ("transformer.action_embed", action, d),
                                ("transformer.token_embed", TOKEN_DIM, d), ("token_head", d, TOKEN_DIM)]:
        s[f"model.{name}.0.weight"], s[f"model.{name}.0.bias"] = (d, first_in), (d,)
        s[f"model.{name}.2.weight"], s[f"model.{name}.2.bias"] = (out, d), (out,)

    def layer(p, attns, norms):
        for a in attns:
            s[f"{p}{a}.in_proj_weight"], s[f"{p}{a}.in_proj_bias"] = (3 * d, d), (3 * d,)
            s[f"{p}{a}.out_proj.weight"], s[f"{p}{a}.out_proj.bias"] = (d, d), (d,)
        s[p + "linear1.weight"], s[p + "linear1.bias"] = (ff, d), (ff,)
        s[p + "linear2.weight"], s[p + "linear2.bias"] = (d, ff), (d,)
        for i in range(1, norms + 1):
            s[f"{p}norm{i}.weight"], s[f"{p}norm{i}.bias"] = (d,), (d,)

    for n in range(enc):
        layer(f"model.transformer.encoder.layers.{n}.", ["self_attn"], 2)
    for n in range(dec):
        layer(f"model.transformer.decoder.layers.{n}.", ["self_attn", "multihead_attn"], 3)
    return s


def skip_reason(name):
    if name.endswith("num_batches_tracked"):
        return "BatchNorm counter"
    if "tokenizer" in name:
        return "tokenizer weights stored beside the policy"
    if not name.startswith("model."):
        return "not part of the policy (no `model.` prefix)"
    for prefix, reason in SKIP:
        if name == prefix or name.startswith(prefix + "."):
            return reason
    return None


def count_layers(names, stack):
    pattern = re.compile(rf"^model\.transformer\.{stack}\.layers\.(\d+)\.")
    return len({m.group(1) for m in map(pattern.match, names) if m})


def predict_frames(chunk):
    return 40 if chunk >= 40 else max(20, chunk // 20 * 20)


def convert(state_dict, stats, out_dir, heads=8, image_size=(480, 640), cameras=("top",),
            video_camera="top", preset="imported"):
    """Write the project checkpoint into `out_dir`; return the skipped names with reasons."""
    sd = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state_dict.items()}
    skipped, kept = [], {}
    for name in sorted(sd):
        reason = skip_reason(name)
        if reason:
            skipped.append(f"{name}: {reason}")
        else:
            kept[name] = np.asarray(sd[name], dtype=np.float32)

    def need(name, dims=2):
        if name not in kept:
            raise ConvertError(f"required tensor `{name}` is missing from the checkpoint")
        if kept[name].ndim < dims:
            raise ConvertError(f"`{name}` has shape {list(kept[name].shape)}, expected {dims} dimensions")
        return kept[name].shape

    chunk, d = need("model.query_embed.weight")
    state_dim = need("model.input_proj_robot_state.weight")[1]
    action_dim = need("model.action_head.weight")[0]
    width = need(BODY + "conv1.weight", 4)[0]
    ff = need("model.transformer.decoder.layers.0.linear1.weight")[0]
    enc, dec = count_layers(kept, "encoder"), count_layers(kept, "decoder")
    token_shape = need("model.transformer.token_embed.0.weight")
    if tuple(token_shape) != (d, TOKEN_DIM):
        raise ConvertError(f"`model.transformer.token_embed.0.weight` has shape {list(token_shape)}, "
                           f"expected [{d}, {TOKEN_DIM}] (6 latent channels x 5 x 5 patch)")
    if heads < 1 or d % heads:
        raise ConvertError(f"hidden_dim {d} is not divisible by --heads {heads}")
    if video_camera not in cameras:
        raise ConvertError(f"video camera `{video_camera}` is not one of the cameras {list(cameras)}")

    shapes = expected_shapes(d, ff, width * 8, state_dim, action_dim, chunk, enc, dec)
    for name in backbone_names():
        need(name, 1)
    for name, shape in shapes.items():
        need(name, 1)
        if tuple(kept[name].shape) != shape:
            raise ConvertError(f"`{name}` has shape {list(kept[name].shape)}, expected {list(shape)}")
    required = set(shapes) | set(backbone_names())
    for name in [n for n in kept if n not in required]:
        skipped.append(f"{name}: UNKNOWN tensor, not used by this project")
        print(f"WARNING: unknown tensor `{name}` {list(kept[name].shape)} is skipped", file=sys.stderr)
        del kept[name]

    out_stats = {}
    for field, n in [("qpos_mean", state_dim), ("qpos_std", state_dim),
                     ("action_min", action_dim), ("action_max", action_dim)]:
        if field not in stats:
            extra = " (it was written by a version without min/max action normalisation)" \
                if field.startswith("action") else ""
            raise ConvertError(f"the dataset stats lack `{field}`{extra}")
        values = np.asarray(stats[field], dtype=np.float64).ravel().tolist()
        if len(values) != n:
            raise ConvertError(f"stats field `{field}` has {len(values)} values, expected {n}")
        out_stats[field] = values

    config = {
        "preset": preset, "cameras": list(cameras), "video_camera": video_camera,
        "image_height": int(image_size[0]), "image_width": int(image_size[1]),
        "state_dim": int(state_dim), "action_dim": int(action_dim), "chunk": int(chunk),
        "backbone_width": int(width), "hidden_dim": int(d), "heads": int(heads),
        "feedforward_dim": int(ff), "dropout": 0.1, "encoder_layers": enc, "decoder_layers": dec,
        "decoder_output_layer": 0, "timestep_embedding": "official", "attention": "unidirectional",
        "video": {"predict_frames": predict_frames(int(chunk)), "frame_stride": 5, "temporal_compression": 4,
                  "spatial_compression": 8, "latent_channels": 6, "patch": 5},
        "diffusion": {"train_steps": 100, "inference_steps": 10},
        "train": {"lr": 5e-5, "lr_backbone": 1e-5, "weight_decay": 1e-4, "batch_size": 32,
                  "warmup_steps": 500, "steps": 100000, "token_loss_weight": 0.2,
                  "shift_pad": [15, 20], "checkpoint_every": 5000},
    }
    os.makedirs(out_dir, exist_ok=True)
    write_atomic(os.path.join(out_dir, "model.safetensors"),
                 safetensors_bytes(kept, {"converted_by": "convert_official.py"}))
    write_atomic(os.path.join(out_dir, "config.json"), (json.dumps(config, indent=2) + "\n").encode())
    write_atomic(os.path.join(out_dir, "stats.json"), (json.dumps(out_stats, indent=2) + "\n").encode())
    for line in skipped:
        print("skipped", line)
    return skipped


def load_ckpt(path):
    try:
        import torch
    except ImportError:
        sys.exit("reading the official .ckpt needs PyTorch: pip install torch (convert() itself needs numpy only)")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=False)
    except TypeError:  # torch < 1.13 has no weights_only
        obj = torch.load(path, map_location="cpu")
    return state_dict_arrays(obj, ("state_dict", "model", "policy"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("ckpt")
    ap.add_argument("stats")
    ap.add_argument("out_dir")
    ap.add_argument("--heads", type=int, default=8)
    ap.add_argument("--image-size", default="480x640", help="HEIGHTxWIDTH")
    ap.add_argument("--cameras", default="top", help="comma-separated, in the order used in training")
    ap.add_argument("--video-camera", default="top")
    ap.add_argument("--preset-name", default="imported")
    a = ap.parse_args(argv)
    try:
        h, w = (int(x) for x in a.image_size.lower().split("x"))
    except ValueError:
        ap.error(f"--image-size must look like 480x640, not {a.image_size!r}")
    with open(a.stats, "rb") as f:
        stats = pickle.load(f)
    try:
        convert(load_ckpt(a.ckpt), stats, a.out_dir, heads=a.heads, image_size=(h, w),
                cameras=tuple(c for c in a.cameras.split(",") if c), video_camera=a.video_camera,
                preset=a.preset_name)
    except ConvertError as e:
        sys.exit(f"error: {e}")
    print(f"wrote {a.out_dir}")


if __name__ == "__main__":
    main()
