"""dap.model.layers: the shared blocks agree with the PyTorch layers they stand for."""

from __future__ import annotations

import pytest
import torch

from dap.config import VISUAL_LAYOUT
from dap.model.layers import ConvNormAct, causal_mask, conv_out_size, sinusoidal_position_encoding


@pytest.mark.parametrize("kernel,stride", sorted({(k, s) for _, k, s in VISUAL_LAYOUT} | {(1, 1)}))
def test_conv_out_size_matches_the_conv(kernel: int, stride: int) -> None:
    for size in (1, 2, 5, 9, 16, 37):
        block = ConvNormAct(1, 1, kernel, stride, dims=1)
        assert block.conv(torch.zeros(1, 1, size)).shape[-1] == conv_out_size(size, kernel, stride), size


def test_conv_norm_act_names_and_bias() -> None:
    assert set(ConvNormAct(2, 3, 3).state_dict()) == {
        "conv.weight", "bn.weight", "bn.bias", "bn.running_mean", "bn.running_var", "bn.num_batches_tracked"}
    assert "conv.bias" in ConvNormAct(2, 3, 3, dims=1, bias=True).state_dict()
    with pytest.raises(ValueError, match="dims=3"):
        ConvNormAct(2, 3, 3, dims=3)


def test_causal_mask_and_position_encoding() -> None:
    mask = causal_mask(4)
    assert mask.dtype == torch.bool and not mask.diagonal().any()
    assert mask[0, 1] and not mask[1, 0]
    pe = sinusoidal_position_encoding(3, 4)
    assert torch.allclose(pe[0], torch.tensor([0.0, 1.0, 0.0, 1.0]))
    assert torch.isclose(pe[2, 2], torch.sin(torch.tensor(2 * 10000.0 ** -0.5)))
