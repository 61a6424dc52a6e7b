"""dap.data.combine: several data roots linked into one, loadable by the project's loader."""

from __future__ import annotations

import json

import numpy as np
import pytest

from dap.cli import UserError
from dap.data import combine, generate
from dap.data.gnss_sim import profile_config
from dap.data.kitti import load_sequence

SMALL = dict(height=16, width=32, supersample=1, quiet=True)


def test_two_profiles_of_the_same_sequences_load_under_their_names(tmp_path):
    generate.generate_dataset(tmp_path / "open", ["00", "01"], seed=2, frames=14, **SMALL)
    generate.generate_dataset(tmp_path / "urban", ["00"], seed=2, frames=14,
                              gnss=profile_config("urban"), **SMALL)
    out = tmp_path / "mix"
    assert combine.main(["--out", str(out), str(tmp_path / "open"), f"{tmp_path / 'urban'}=u"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert sorted(summary["sequences"]) == ["00", "01", "u00"]
    assert summary["combined_from"][1]["prefix"] == "u"
    mixed, open_sky, urban = load_sequence(out, "u00"), load_sequence(tmp_path / "open", "00"), \
        load_sequence(tmp_path / "urban", "00")
    assert mixed.name == "u00"
    np.testing.assert_array_equal(mixed.poses, open_sky.poses)
    np.testing.assert_array_equal(mixed.gnss_lla, urban.gnss_lla)
    assert (out / "sequences" / "u00").is_symlink()
    # running it again is harmless; a clash of names is refused
    assert combine.main(["--out", str(out), str(tmp_path / "open"), f"{tmp_path / 'urban'}=u"]) == 0
    with pytest.raises(UserError, match="comes from both"):
        combine.combine(tmp_path / "clash", [(tmp_path / "open", ""), (tmp_path / "urban", "")])
    with pytest.raises(UserError, match="prefix"):
        combine.parse_source(f"{tmp_path / 'urban'}=../x")
