#!/usr/bin/env python3
"""Write tests/fixtures/ops_golden.safetensors: torch reference outputs for the Rust ops.

Each case stores its module's real `state_dict` under a prefix (e.g. `enc.self_attn.in_proj_weight`),
so the Rust tests load weights through the same names and layouts a DAP-Pose export uses, plus
inputs and outputs under `io.<case>.*`. CPU, fixed seed, no dropout: running it again gives the
same bytes (dap.weights.write_safetensors fixes the byte layout). Consumed by
rust/dap-runtime/tests/ops_golden.rs.

    .venv/bin/python scripts/make_op_golden.py [--out PATH]
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file

from dap.weights import write_safetensors

OUT = Path(__file__).resolve().parent.parent / "tests" / "fixtures" / "ops_golden.safetensors"

E, H, FF = 16, 4, 32  # embed width, heads, feed-forward width of the attention cases


def causal(lq: int, lk: int, offset: int = 0) -> torch.Tensor:
    """Bool mask, True = blocked: query i may see key j iff j <= i + offset."""
    i = torch.arange(lq)[:, None]
    j = torch.arange(lk)[None, :]
    return j > i + offset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", type=Path, default=OUT, help=f"output file (default {OUT})")
    out = parser.parse_args().out
    torch.manual_seed(0)
    torch.use_deterministic_algorithms(True)
    torch.set_num_threads(1)
    t: dict[str, torch.Tensor] = {}

    def put_module(prefix: str, m: nn.Module) -> None:
        for k, v in m.state_dict().items():
            t[f"{prefix}.{k}"] = v.detach().clone().contiguous()

    def io(case: str, **tensors: torch.Tensor) -> None:
        for k, v in tensors.items():
            t[f"io.{case}.{k}"] = v.detach().clone().contiguous()

    def randomize_bn(bn: nn.modules.batchnorm._BatchNorm) -> None:
        c = bn.num_features
        with torch.no_grad():
            bn.weight.copy_(1.0 + 0.2 * torch.randn(c))
            bn.bias.copy_(0.1 * torch.randn(c))
            bn.running_mean.copy_(0.1 * torch.randn(c))
            bn.running_var.copy_(0.5 + torch.rand(c))
        bn.num_batches_tracked.fill_(7)

    with torch.no_grad():
        # conv2d: FlowNetS-style Conv(bias=False) -> BN -> LeakyReLU(0.1), k7/k5 stride 2.
        for case, cin, cout, k, s, shape in [
            ("conv7", 6, 8, 7, 2, (2, 6, 16, 20)),
            ("conv5", 8, 12, 5, 2, (2, 8, 9, 11)),
        ]:
            m = nn.Sequential(nn.Conv2d(cin, cout, k, s, (k - 1) // 2, bias=False), nn.BatchNorm2d(cout), nn.LeakyReLU(0.1))
            randomize_bn(m[1])
            m.eval()
            x = torch.rand(shape) - 0.5
            put_module(case, m)
            io(case, input=x, output=m(x))
        # conv2d k3 stride 1 with bias and LeakyReLU, no BN; and a 1x1 conv (direct gemm path).
        m = nn.Conv2d(12, 16, 3, 1, 1, bias=True)
        x = torch.randn(2, 12, 6, 7)
        put_module("conv3", m)
        io("conv3", input=x, output=F.leaky_relu(m(x), 0.1))
        m = nn.Conv2d(4, 5, 1, 1, 0, bias=True)
        x = torch.randn(1, 4, 5, 6)
        put_module("conv1x1", m)
        io("conv1x1", input=x, output=m(x))

        # conv1d + BN1d (+ LeakyReLU): the inertial encoder block.
        m = nn.Sequential(nn.Conv1d(6, 16, 3, 1, 1), nn.BatchNorm1d(16), nn.LeakyReLU(0.1))
        randomize_bn(m[1])
        m.eval()
        x = torch.randn(3, 6, 11)
        put_module("conv1d_bn", m)
        io("conv1d_bn", input=x, bn_output=m[1](m[0](x)), output=m(x))

        m = nn.Linear(24, 10)
        x = torch.randn(2, 5, 24)
        put_module("linear", m)
        io("linear", input=x, output=m(x))

        m = nn.LayerNorm(E)
        with torch.no_grad():
            m.weight.copy_(1.0 + 0.3 * torch.randn(E))
            m.bias.copy_(0.2 * torch.randn(E))
        x = 2.0 * torch.randn(2, 5, E) + 3.0
        put_module("layernorm", m)
        io("layernorm", input=x, output=m(x))

        x = 3.0 * torch.randn(4, 9)
        x[1, 2] = -math.inf
        x[1, 5] = -math.inf
        x[2] = x[2] + 80.0
        io("softmax", input=x, output=torch.softmax(x, dim=-1))

        # MultiheadAttention (batch_first): causal self, cross with key padding, float mask,
        # and a causal mask with offset (query i sees keys <= i + 4).
        mha = nn.MultiheadAttention(E, H, batch_first=True).eval()
        with torch.no_grad():
            mha.in_proj_bias.copy_(0.1 * torch.randn(3 * E))
            mha.out_proj.bias.copy_(0.1 * torch.randn(E))
        put_module("mha", mha)
        x = torch.randn(2, 6, E)
        y, _ = mha(x, x, x, attn_mask=causal(6, 6), need_weights=False)
        io("mha_self_causal", input=x, output=y)
        q, mem = torch.randn(2, 3, E), torch.randn(2, 7, E)
        kpm = torch.zeros(2, 7, dtype=torch.bool)
        kpm[0, 5:] = True
        kpm[1, 0] = True
        y, _ = mha(q, mem, mem, key_padding_mask=kpm, need_weights=False)
        io("mha_cross", query=q, memory=mem, key_padding_mask=kpm, output=y)
        fmask = torch.randn(3, 7)
        y, _ = mha(q, mem, mem, attn_mask=fmask, need_weights=False)
        io("mha_additive", attn_mask=fmask, output=y)
        y, _ = mha(q, mem, mem, attn_mask=causal(3, 7, 4), need_weights=False)
        io("mha_offset", output=y)

        def enc_layer(norm_first: bool = False) -> nn.TransformerEncoderLayer:
            return nn.TransformerEncoderLayer(E, H, FF, dropout=0.0, batch_first=True, norm_first=norm_first)

        def dec_layer() -> nn.TransformerDecoderLayer:
            return nn.TransformerDecoderLayer(E, H, FF, dropout=0.0, batch_first=True)

        x = torch.randn(2, 6, E)
        for case, norm_first in [("enc", False), ("enc_nf", True)]:
            m = enc_layer(norm_first).eval()
            put_module(case, m)
            io(case, input=x, output=m(x, src_mask=causal(6, 6)))
        m = nn.TransformerEncoder(enc_layer(), 2, norm=nn.LayerNorm(E), enable_nested_tensor=False).eval()
        put_module("encstack", m)
        io("encstack", input=x, output=m(x, mask=causal(6, 6)))

        # Decoder: DTA-like (target length 1, no masks), causal (equal lengths, causal tgt and
        # memory masks), and a 2-layer stack with final norm and memory key padding.
        m = dec_layer().eval()
        put_module("dec1", m)
        tgt, mem = torch.randn(2, 1, E), torch.randn(2, 9, E)
        io("dec1", tgt=tgt, memory=mem, output=m(tgt, mem))
        m = dec_layer().eval()
        put_module("dec_causal", m)
        tgt, mem = torch.randn(2, 5, E), torch.randn(2, 5, E)
        io("dec_causal", tgt=tgt, memory=mem, output=m(tgt, mem, tgt_mask=causal(5, 5), memory_mask=causal(5, 5)))
        m = nn.TransformerDecoder(dec_layer(), 2, norm=nn.LayerNorm(E)).eval()
        put_module("decstack", m)
        tgt, mem = torch.randn(2, 1, E), torch.randn(2, 9, E)
        mkpm = torch.zeros(2, 9, dtype=torch.bool)
        mkpm[1, 6:] = True
        io("decstack", tgt=tgt, memory=mem, memory_key_padding_mask=mkpm, output=m(tgt, mem, memory_key_padding_mask=mkpm))

        # Sinusoidal position encoding as the standard PyTorch module builds its buffer.
        max_len, d = 60, E
        pe = torch.zeros(max_len, d)
        position = torch.arange(0, max_len, dtype=torch.float).unsqueeze(1)
        div_term = torch.exp(torch.arange(0, d, 2).float() * (-math.log(10000.0) / d))
        pe[:, 0::2] = torch.sin(position * div_term)
        pe[:, 1::2] = torch.cos(position * div_term)
        io("posenc", output=pe)

        # Cosine similarity of a target against J references, incl. a zero reference, a tiny
        # target (eps clamp) and an exact match.
        a, b = torch.randn(3, E), torch.randn(3, 7, E)
        b[0, 0] = 0.0
        a[1] = 1e-10 * torch.randn(E)
        b[2, 3] = 2.0 * a[2]
        io("cosine", target=a, refs=b, output=F.cosine_similarity(a[:, None, :], b, dim=-1))

        # argmax: ties go to the lowest index, NaN wins (first NaN), -inf rows.
        v = torch.randn(6, 9)
        v[1, 3] = v[1, 7] = v[1].max() + 1.0
        v[2] = 0.5
        v[3, 4] = math.nan
        v[3, 6] = math.nan
        v[4] = -math.inf
        v[5, 8] = math.inf
        io("argmax", input=v)
        t["io.argmax.output"] = torch.argmax(v, dim=-1)

    write_safetensors(out, t, {"format": "dap-pose-ops-golden", "version": "1", "seed": "0"})
    back = load_file(str(out))  # the official reader must accept the file
    assert back.keys() == t.keys()
    print(f"wrote {out} ({out.stat().st_size} bytes, {len(t)} tensors)")


if __name__ == "__main__":
    main()
