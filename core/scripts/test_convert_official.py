"""Self-test of convert_official.py on a small synthetic official-style state
dict (numpy only, no torch).

    python core/scripts/test_convert_official.py            # run the tests
    python core/scripts/test_convert_official.py --out DIR  # just write the
        converted synthetic checkpoint (80x120 images, 2 heads) into DIR
"""

import contextlib
import io
import json
import os
import sys
import tempfile
import unittest

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import convert_official  # noqa: E402
from safetensors_np import read_safetensors  # noqa: E402

D, HEADS, FF, WIDTH, ENC, DEC, CHUNK, STATE, ACTION = 32, 2, 64, 8, 1, 3, 20, 14, 14
BODY = "model.backbones.0.0.body."
EXTRAS = [  # tensors the converter must skip
    BODY + "bn1.num_batches_tracked",
    BODY + "layer2.0.downsample.1.num_batches_tracked",
    "model.encoder.layers.0.linear1.weight",
    "model.cls_embed.weight",
    "model.encoder_action_proj.weight",
    "model.encoder_joint_proj.weight",
    "model.latent_proj.weight",
    "model.pos_table",
    "model.is_pad_head.weight",
    BODY + "fc.weight",
    "tokenizer.encoder.conv.weight",
]


def synthetic(seed=0):
    """An official-style state dict (the kept tensors, then EXTRAS)."""
    rng = np.random.default_rng(seed)
    shapes = {}

    def bn(prefix, c):
        for b in ("weight", "bias", "running_mean", "running_var"):
            shapes[prefix + b] = (c,)

    shapes[BODY + "conv1.weight"] = (WIDTH, 3, 7, 7)
    bn(BODY + "bn1.", WIDTH)
    c_in = WIDTH
    for layer in range(1, 5):
        c = WIDTH * 2 ** (layer - 1)
        for block in range(2):
            p = f"{BODY}layer{layer}.{block}."
            shapes[p + "conv1.weight"] = (c, c_in if block == 0 else c, 3, 3)
            shapes[p + "conv2.weight"] = (c, c, 3, 3)
            bn(p + "bn1.", c)
            bn(p + "bn2.", c)
        if layer > 1:
            shapes[f"{BODY}layer{layer}.0.downsample.0.weight"] = (c, c_in, 1, 1)
            bn(f"{BODY}layer{layer}.0.downsample.1.", c)
        c_in = c

    def linear(name, out, inp):
        shapes[name + ".weight"], shapes[name + ".bias"] = (out, inp), (out,)

    shapes["model.input_proj.weight"], shapes["model.input_proj.bias"] = (D, WIDTH * 8, 1, 1), (D,)
    linear("model.input_proj_robot_state", D, STATE)
    linear("model.latent_out_proj", D, 32)
    shapes["model.additional_pos_embed.weight"] = (2, D)
    shapes["model.denoise_step_pos_embed.weight"] = (1, D)
    shapes["model.query_embed.weight"] = (CHUNK, D)

    def layer(p, attns, norms):
        for a in attns:
            shapes[f"{p}{a}.in_proj_weight"], shapes[f"{p}{a}.in_proj_bias"] = (3 * D, D), (3 * D,)
            linear(f"{p}{a}.out_proj", D, D)
        linear(p + "linear1", FF, D)
        linear(p + "linear2", D, FF)
        for i in range(1, norms + 1):
            shapes[f"{p}norm{i}.weight"], shapes[f"{p}norm{i}.bias"] = (D,), (D,)

    for n in range(ENC):
        layer(f"model.transformer.encoder.layers.{n}.", ["self_attn"], 2)
    for n in range(DEC):
        layer(f"model.transformer.decoder.layers.{n}.", ["self_attn", "multihead_attn"], 3)
    shapes["model.transformer.decoder.norm.weight"] = shapes["model.transformer.decoder.norm.bias"] = (D,)
    for name, first_in, out in [("transformer.time_embed", D, D), ("transformer.action_embed", ACTION, D),
                                ("transformer.token_embed", 150, D), ("token_head", D, 150)]:
        linear(f"model.{name}.0", D, first_in)
        linear(f"model.{name}.2", out, D)
    linear("model.action_head", ACTION, D)

    sd = {k: rng.standard_normal(s).astype(np.float32) for k, s in shapes.items()}
    for name in EXTRAS:
        sd[name] = np.array(7, dtype=np.int64) if name.endswith("num_batches_tracked") \
            else rng.standard_normal((4, 3)).astype(np.float32)
    return sd, shapes


def stats():
    return {"qpos_mean": np.zeros(STATE), "qpos_std": np.ones(STATE), "action_min": -np.ones(ACTION),
            "action_max": np.ones(ACTION), "action_mean": np.zeros(ACTION), "example_qpos": np.zeros((5, STATE))}


def run(sd, st, out, **kw):
    kw = {"heads": HEADS, "image_size": (80, 120), **kw}
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
        return convert_official.convert(sd, st, out, **kw)


class ConvertTest(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.out = self.tmp.name
        self.sd, self.shapes = synthetic()

    def tearDown(self):
        self.tmp.cleanup()

    def test_converts(self):
        self.sd["model.something_new.weight"] = np.ones(3, np.float32)
        skipped = run(self.sd, stats(), self.out)
        names = [s.split(":")[0] for s in skipped]
        for extra in EXTRAS:
            self.assertIn(extra, names)
        self.assertTrue(any(s.startswith("model.something_new.weight: UNKNOWN") for s in skipped))

        n, header, data = read_safetensors(os.path.join(self.out, "model.safetensors"))
        self.assertEqual((8 + n) % 8, 0)
        self.assertEqual(set(header), set(self.shapes))
        for name, shape in self.shapes.items():
            self.assertEqual(header[name]["dtype"], "F32")
            self.assertEqual(tuple(header[name]["shape"]), shape, name)
        self.assertEqual(max(h["data_offsets"][1] for h in header.values()), len(data))
        for name in ["model.transformer.decoder.layers.2.multihead_attn.in_proj_weight", BODY + "conv1.weight"]:
            begin, end = header[name]["data_offsets"]
            back = np.frombuffer(data[begin:end], dtype="<f4").reshape(header[name]["shape"])
            np.testing.assert_array_equal(back, self.sd[name])

        with open(os.path.join(self.out, "config.json")) as f:
            config = json.load(f)
        self.assertEqual(config["decoder_output_layer"], 0)
        self.assertEqual(config["timestep_embedding"], "official")
        self.assertEqual((config["decoder_layers"], config["encoder_layers"]), (DEC, ENC))
        self.assertEqual((config["hidden_dim"], config["chunk"], config["feedforward_dim"]), (D, CHUNK, FF))
        self.assertEqual((config["state_dim"], config["action_dim"], config["backbone_width"]), (STATE, ACTION, WIDTH))
        self.assertEqual((config["image_height"], config["image_width"], config["heads"]), (80, 120, HEADS))
        self.assertEqual(config["video"]["predict_frames"], 20)
        with open(os.path.join(self.out, "stats.json")) as f:
            self.assertEqual(sorted(json.load(f)), ["action_max", "action_min", "qpos_mean", "qpos_std"])
        self.assertEqual([f for f in os.listdir(self.out) if f.endswith(".tmp")], [])

    def test_strips_module_prefix(self):
        run({"module." + k: v for k, v in self.sd.items()}, stats(), self.out)
        _, header, _ = read_safetensors(os.path.join(self.out, "model.safetensors"))
        self.assertEqual(set(header), set(self.shapes))

    def test_missing_tensor_is_named(self):
        for name in ["model.transformer.decoder.layers.1.norm3.bias", BODY + "layer3.0.downsample.0.weight",
                     "model.query_embed.weight"]:
            sd = dict(self.sd)
            del sd[name]
            with self.assertRaisesRegex(convert_official.ConvertError, name.replace(".", r"\.")):
                run(sd, stats(), self.out)

    def test_bad_token_dim_is_named(self):
        self.sd["model.transformer.token_embed.0.weight"] = np.zeros((D, 96), np.float32)
        with self.assertRaisesRegex(convert_official.ConvertError, r"token_embed\.0\.weight"):
            run(self.sd, stats(), self.out)

    def test_bad_stats(self):
        st = stats()
        st["qpos_std"] = np.ones(STATE + 1)
        with self.assertRaisesRegex(convert_official.ConvertError, "qpos_std"):
            run(self.sd, st, self.out)
        st = stats()
        del st["action_min"]
        with self.assertRaisesRegex(convert_official.ConvertError, "action_min"):
            run(self.sd, st, self.out)


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--out":
        run(synthetic()[0], stats(), sys.argv[2])
        sys.exit(0)
    unittest.main()
