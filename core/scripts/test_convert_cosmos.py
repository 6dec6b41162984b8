"""Self-test of convert_cosmos.py on synthetic state dicts laid out like the
public Cosmos DV checkpoint (numpy only, no torch).

    python core/scripts/test_convert_cosmos.py             # run the tests
    python core/scripts/test_convert_cosmos.py --out DIR   # write a converted
        synthetic checkpoint of a narrow config (channels 8) into DIR
    python core/scripts/test_convert_cosmos.py --shapes    # print the public
        DV4x8x8 tree's tensor shapes as JSON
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
import convert_cosmos  # noqa: E402
from safetensors_np import read_safetensors  # noqa: E402

NARROW = dict(convert_cosmos.DV4X8X8, preset="narrow", channels=8, num_res_blocks=1, z_channels=8,
              resolution=128)  # resolution 128: level 0 (32 px nominal) gets attention blocks


class Module:
    """Just enough of torch.nn.Module to name parameters the way it does."""

    def __init__(self, **children):
        self.children = dict(children)
        self.params = {}

    def state_dict(self, prefix=""):
        out = {prefix + k: v for k, v in self.params.items()}
        for name, child in self.children.items():
            out.update(child.state_dict(f"{prefix}{name}."))
        return out


def seq(*mods):
    return Module(**{str(i): m for i, m in enumerate(mods)})


def conv3d(c_in, c_out, k):
    k = (k, k, k) if isinstance(k, int) else k
    inner = Module()
    inner.params = {"weight": (c_out, c_in) + k, "bias": (c_out,)}
    return Module(conv3d=inner)  # CausalConv3d wraps nn.Conv3d as `conv3d`


def group_norm(c):
    inner = Module()
    inner.params = {"weight": (c,), "bias": (c,)}
    return Module(norm=inner)  # CausalNormalize wraps nn.GroupNorm as `norm`


def res_block(c_in, c_out):
    m = Module(norm1=group_norm(c_in), conv1=seq(conv3d(c_in, c_out, (1, 3, 3)), conv3d(c_out, c_out, (3, 1, 1))),
               norm2=group_norm(c_out), conv2=seq(conv3d(c_out, c_out, (1, 3, 3)), conv3d(c_out, c_out, (3, 1, 1))))
    if c_in != c_out:
        m.children["nin_shortcut"] = conv3d(c_in, c_out, 1)
    return m


def attn_block(c):
    return Module(norm=group_norm(c), q=conv3d(c, c, 1), k=conv3d(c, c, 1), v=conv3d(c, c, 1), proj_out=conv3d(c, c, 1))


def public_tree(cfg):
    """The module tree of CausalDiscreteVideoTokenizer with the factorized
    encoder and decoder, built the way their constructors build it."""
    ch, mult, nres, p = cfg["channels"], cfg["channels_mult"], cfg["num_res_blocks"], cfg["patch_size"]
    n, z = len(mult), cfg["z_channels"]
    in_ch = cfg["in_channels"] * p * p * p
    s_downs = convert_cosmos.log2(cfg["spatial_compression"]) - convert_cosmos.log2(p)
    t_downs = convert_cosmos.log2(cfg["temporal_compression"]) - convert_cosmos.log2(p)

    enc = Module(conv_in=seq(conv3d(in_ch, ch, (1, 3, 3)), conv3d(ch, ch, (3, 1, 1))))
    res = cfg["resolution"] // p
    down = Module()
    block_in = ch
    for i in range(n):
        blocks, attn = Module(), Module()
        for j in range(nres):
            blocks.children[str(j)] = res_block(block_in, ch * mult[i])
            block_in = ch * mult[i]
            if res in cfg["attn_resolutions"]:
                attn.children[str(j)] = seq(attn_block(block_in), attn_block(block_in))
        level = Module(block=blocks, attn=attn)
        if i != n - 1:
            level.children["downsample"] = Module(conv1=conv3d(block_in, block_in, (1, 3, 3)),
                                                  conv2=conv3d(block_in, block_in, (3, 1, 1)),
                                                  conv3=conv3d(block_in, block_in, 1))
            res //= 2
        down.children[str(i)] = level
    enc.children["down"] = down
    enc.children["mid"] = Module(block_1=res_block(block_in, block_in),
                                 attn_1=seq(attn_block(block_in), attn_block(block_in)),
                                 block_2=res_block(block_in, block_in))
    enc.children["norm_out"] = group_norm(block_in)
    enc.children["conv_out"] = seq(conv3d(block_in, z, (1, 3, 3)), conv3d(z, z, (3, 1, 1)))

    block_in = ch * mult[-1]
    res = cfg["resolution"] // p // 2 ** (n - 1)
    dec = Module(conv_in=seq(conv3d(z, block_in, (1, 3, 3)), conv3d(block_in, block_in, (3, 1, 1))))
    dec.children["mid"] = Module(block_1=res_block(block_in, block_in),
                                 attn_1=seq(attn_block(block_in), attn_block(block_in)),
                                 block_2=res_block(block_in, block_in))
    ups = {}
    for i in reversed(range(n)):
        blocks, attn = Module(), Module()
        for j in range(nres + 1):
            blocks.children[str(j)] = res_block(block_in, ch * mult[i])
            block_in = ch * mult[i]
            if res in cfg["attn_resolutions"]:
                attn.children[str(j)] = seq(attn_block(block_in), attn_block(block_in))
        level = Module(block=blocks, attn=attn)
        if i != 0:
            level.children["upsample"] = Module(conv1=conv3d(block_in, block_in, (3, 1, 1)),
                                                conv2=conv3d(block_in, block_in, (1, 3, 3)),
                                                conv3=conv3d(block_in, block_in, 1))
            res *= 2
        ups[i] = level
    dec.children["up"] = Module(**{str(i): ups[i] for i in range(n)})
    dec.children["norm_out"] = group_norm(block_in)
    dec.children["conv_out"] = seq(conv3d(block_in, in_ch, (1, 3, 3)), conv3d(in_ch, in_ch, (3, 1, 1)))
    assert s_downs <= n and t_downs <= n
    emb = len(cfg["levels"])
    return Module(encoder=enc, decoder=dec, quant_conv=conv3d(z, emb, 1), post_quant_conv=conv3d(emb, z, 1))


def synthetic_halves(cfg, seed=0):
    """(encoder.jit state dict, decoder.jit state dict) with random values."""
    rng = np.random.default_rng(seed)
    full = {k: rng.standard_normal(s).astype(np.float32) * 0.05 for k, s in public_tree(cfg).state_dict().items()}
    enc = {k: v for k, v in full.items() if k.startswith(("encoder.", "quant_conv."))}
    dec = {k: v for k, v in full.items() if k.startswith(("decoder.", "post_quant_conv."))}
    enc["encoder.patcher3d.wavelets"] = np.array([0.7071, 0.7071], np.float32)
    return enc, dec, full


def run(state_dicts, out, cfg=NARROW):
    with contextlib.redirect_stdout(io.StringIO()):
        return convert_cosmos.convert(state_dicts, out, cfg)


class ConvertTest(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.out = self.tmp.name

    def tearDown(self):
        self.tmp.cleanup()

    def test_full_size_tree_matches_the_expected_shapes(self):
        tree = {k: tuple(v) for k, v in public_tree(convert_cosmos.DV4X8X8).state_dict().items()}
        self.assertEqual(tree, convert_cosmos.expected_shapes(convert_cosmos.DV4X8X8))
        self.assertEqual(tree["encoder.conv_in.0.conv3d.weight"], (128, 192, 1, 3, 3))
        self.assertEqual(tree["quant_conv.conv3d.weight"], (6, 16, 1, 1, 1))
        self.assertEqual(tree["decoder.conv_out.1.conv3d.weight"], (192, 192, 3, 1, 1))
        self.assertNotIn("encoder.down.0.attn.0.0.q.conv3d.weight", tree)

    def test_narrow_tree_has_attention_where_the_config_says(self):
        tree = public_tree(NARROW).state_dict()
        self.assertIn("encoder.down.0.attn.0.1.proj_out.conv3d.weight", tree)
        self.assertNotIn("encoder.down.1.attn.0.0.q.conv3d.weight", tree)
        self.assertIn("decoder.up.0.attn.1.0.q.conv3d.bias", tree)
        self.assertEqual(tree.keys(), convert_cosmos.expected_shapes(NARROW).keys())

    def test_converts_the_two_jit_halves(self):
        enc, dec, full = synthetic_halves(NARROW)
        enc = {"module." + k: v for k, v in enc.items()}
        dec = {k: v.astype(np.float16) for k, v in dec.items()}
        skipped = run([enc, dec], self.out)
        self.assertEqual(skipped, ["module.encoder.patcher3d.wavelets"])
        _, header, body = read_safetensors(os.path.join(self.out, "model.safetensors"))
        self.assertEqual(set(header), set(full))
        for name, meta in header.items():
            start, end = meta["data_offsets"]
            got = np.frombuffer(body[start:end], "<f4").reshape(meta["shape"])
            tol = 1e-3 if name.startswith(("decoder.", "post_quant")) else 0.0
            np.testing.assert_allclose(got, full[name], atol=tol, err_msg=name)
        with open(os.path.join(self.out, "config.json")) as f:
            self.assertEqual(json.load(f), NARROW)

    def test_missing_and_mis_shaped_tensors_are_named(self):
        enc, dec, _ = synthetic_halves(NARROW)
        del enc["encoder.mid.block_1.norm1.norm.weight"]
        dec["decoder.conv_in.0.conv3d.weight"] = np.zeros((3, 3), np.float32)
        dec["decoder.extra.weight"] = np.zeros(1, np.float32)
        with self.assertRaises(convert_cosmos.ConvertError) as e:
            run([enc, dec], self.out)
        text = str(e.exception)
        self.assertIn("`encoder.mid.block_1.norm1.norm.weight` is missing (the tokenizer expects shape [32])", text)
        self.assertIn("`decoder.conv_in.0.conv3d.weight` has shape [3, 3], the tokenizer expects [32, 8, 1, 3, 3]", text)
        self.assertIn("`decoder.extra.weight` is not part of the tokenizer", text)
        self.assertFalse(os.path.exists(os.path.join(self.out, "model.safetensors")))

    def test_only_one_half_is_an_error(self):
        enc, _, _ = synthetic_halves(NARROW)
        with self.assertRaises(convert_cosmos.ConvertError) as e:
            run([enc], self.out)
        self.assertIn("`decoder.conv_in.0.conv3d.weight` is missing", str(e.exception))


if __name__ == "__main__":
    if sys.argv[1:2] == ["--out"]:
        enc, dec, _ = synthetic_halves(NARROW)
        run([enc, dec], sys.argv[2])
    elif sys.argv[1:2] == ["--shapes"]:
        tree = public_tree(convert_cosmos.DV4X8X8).state_dict()
        print(json.dumps({k: list(v) for k, v in sorted(tree.items())}))
    else:
        unittest.main()
