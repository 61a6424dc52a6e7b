"""The committed stream fixture (scripts/make_stream_golden.py) is what the evaluator gives
now: rust/dap-runtime/tests/stream_evaluator.rs compares the Rust engine with it, so a stale
fixture would compare the engine with an evaluator that no longer exists."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("name", ["tiny_rot", "tiny_fuse"])
def test_stream_fixture_is_the_evaluators_output(name: str) -> None:
    spec = importlib.util.spec_from_file_location("make_stream_golden", ROOT / "scripts" / "make_stream_golden.py")
    assert spec is not None and spec.loader is not None
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert name in script.NAMES
    committed = load_file(str(script.FIXTURES / f"stream_{name}.safetensors"))
    now = script.evaluator_outputs(script.FIXTURES / f"stream_{name}" / "kitti", name)
    assert set(now) == set(committed)
    for key, want in committed.items():
        # float round-off of another CPU's kernels only; shifts and margins' inf/NaN exactly
        np.testing.assert_allclose(now[key], want, rtol=0, atol=1e-6, err_msg=key)
    np.testing.assert_array_equal(now["shift_v"], committed["shift_v"])
    np.testing.assert_array_equal(now["shift_g"], committed["shift_g"])
