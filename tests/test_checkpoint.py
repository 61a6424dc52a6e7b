"""dap.checkpoint: the one checkpoint reader (weights_only) and writer, RNG state round trip,
and one-line errors for hostile or broken files in every entry point that reads one."""

from __future__ import annotations

import os
import pickle
import random
from collections import OrderedDict
from pathlib import Path

import numpy as np
import pytest
import torch

from dap import checkpoint as C
from dap.evaluate import main as evaluate_main
from dap.export import main as export_main
from dap.golden import fixture_config, random_model
from dap.train import main as train_main


class _RunsCode:
    """Unpickling this would create `marker`: proof that code from the file ran."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):  # noqa: ANN204 - pickle protocol
        return (os.mkdir, (str(self.marker),))


def _model_state() -> dict:
    model = random_model(fixture_config("tiny_vi"), 0)
    return {"config": model.config, "model": model.state_dict(), "run": {"seed": 0}}


def test_rng_state_round_trip_restores_every_generator() -> None:
    random.seed(1), np.random.seed(2), torch.manual_seed(3)
    random.gauss(0, 1)  # leaves a cached gaussian in Python's state
    np.random.standard_normal()
    state = C.rng_state()
    want = (random.random(), random.gauss(0, 1), np.random.standard_normal(3).tolist(), torch.rand(3))
    random.seed(9), np.random.seed(9), torch.manual_seed(9)
    C.set_rng_state(state)
    got = (random.random(), random.gauss(0, 1), np.random.standard_normal(3).tolist(), torch.rand(3))
    assert got[:3] == want[:3] and torch.equal(got[3], want[3])


def test_save_load_round_trip_with_training_state(tmp_path: Path) -> None:
    model = random_model(fixture_config("tiny_vi"), 0)
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3)
    for param in model.parameters():  # one step gives AdamW per-parameter state to save
        param.grad = torch.full_like(param, 0.1)
    optimizer.step()
    scheduler = torch.optim.lr_scheduler.CosineAnnealingWarmRestarts(optimizer, T_0=3)
    scheduler.step(0.5)
    path = tmp_path / "last.pt"
    C.save_checkpoint(path, {**_model_state(), "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                             "epoch": 1, "batches_done": 2, "global_step": 3, "best_val": float("inf"),
                             "rng": [C.rng_state()]})
    assert not list(tmp_path.glob("*.tmp*"))
    state = C.load_checkpoint(path, require=("config", "model", *C.TRAINING_KEYS))
    assert state["format"] == C.CHECKPOINT_FORMAT and state["version"] == C.CHECKPOINT_VERSION
    assert state["optimizer"]["param_groups"] == optimizer.state_dict()["param_groups"]
    with pytest.raises(C.CheckpointError, match="best.pt: checkpoint not found"):
        C.load_checkpoint_model(tmp_path)  # a run folder means its best.pt, absent here


def test_run_folder_means_best_pt(tmp_path: Path) -> None:
    C.save_checkpoint(tmp_path / "best.pt", _model_state())
    model, cfg, run = C.load_checkpoint_model(tmp_path)
    assert cfg == fixture_config("tiny_vi") and run == {"seed": 0} and not model.training


def _bad_files(tmp_path: Path, marker: Path) -> dict[str, Path]:
    good = tmp_path / "good.pt"
    C.save_checkpoint(good, _model_state())
    raw = good.read_bytes()
    files = {
        "truncated": raw[: len(raw) // 2],
        "empty": b"",
        "text": b"not a checkpoint at all\n",
    }
    out = {}
    for name, data in files.items():
        out[name] = tmp_path / f"{name}.pt"
        out[name].write_bytes(data)
    out["keyless"] = tmp_path / "keyless.pt"
    torch.save({"format": C.CHECKPOINT_FORMAT, "version": C.CHECKPOINT_VERSION}, out["keyless"])
    out["foreign"] = tmp_path / "foreign.pt"
    torch.save([1, 2, 3], out["foreign"])
    out["future"] = tmp_path / "future.pt"
    torch.save({**_model_state(), "format": C.CHECKPOINT_FORMAT, "version": 99}, out["future"])
    # Code in the file: through torch.save's zip container and as a bare pickle.
    out["crafted_zip"] = tmp_path / "crafted_zip.pt"
    torch.save({"format": C.CHECKPOINT_FORMAT, "version": 2, "config": _RunsCode(marker), "model": {}},
               out["crafted_zip"])
    out["crafted_pickle"] = tmp_path / "crafted_pickle.pt"
    with open(out["crafted_pickle"], "wb") as f:
        pickle.dump(_RunsCode(marker), f, protocol=2)
    # The numpy allow-list of version-1 files must not let anything else through.
    out["crafted_numpy"] = tmp_path / "crafted_numpy.pt"
    torch.save({"format": C.CHECKPOINT_FORMAT, "version": 1, "rng": [{"numpy": np.random.get_state()}],
                "config": _RunsCode(marker), "model": {}}, out["crafted_numpy"])
    return out


EXPECTED = {
    "truncated": "cannot be read as a PyTorch checkpoint",
    "empty": "empty file",
    "text": "cannot be read as a PyTorch checkpoint",
    "keyless": "has no 'config', 'model' entry",
    "foreign": "not a dap-pose training checkpoint",
    "future": "unsupported checkpoint version 99",
    "crafted_zip": "refused: the file names posix.mkdir",
    "crafted_pickle": "refused: the file names posix.mkdir",
    "crafted_numpy": "refused: the file names posix.mkdir",
}


def test_bad_checkpoints_give_one_line_errors_and_run_no_code(tmp_path: Path) -> None:
    marker = tmp_path / "code-ran"
    for name, path in _bad_files(tmp_path, marker).items():
        with pytest.raises(C.CheckpointError) as info:
            C.load_checkpoint_model(path)
        message = str(info.value)
        assert EXPECTED[name] in message, (name, message)
        assert message.startswith(str(path)) and "\n" not in message, (name, message)
        assert not marker.exists(), f"{name}: unpickling ran code from the file"


def test_every_entry_point_reports_bad_checkpoints_in_one_line(tmp_path: Path, capsys) -> None:
    marker = tmp_path / "code-ran"
    files = _bad_files(tmp_path, marker)
    for name in ("truncated", "crafted_zip"):
        path = files[name]
        # train --resume reads RUN/last.pt
        run = tmp_path / f"run-{name}"
        run.mkdir()
        (run / "last.pt").write_bytes(path.read_bytes())
        with pytest.raises(SystemExit) as info:
            train_main(["--resume", str(run)])
        assert str(run / "last.pt") in str(info.value) and "\n" not in str(info.value)
        capsys.readouterr()
        assert evaluate_main(["--checkpoint", str(path), "--data", str(tmp_path), "--sequences", "00"]) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"error: {path}") and len(err.splitlines()) == 1, err
        assert export_main(["--checkpoint", str(path), "--out", str(tmp_path / "o")]) == 1
        err = capsys.readouterr().err.strip()
        assert err.startswith(f"error: {path}") and len(err.splitlines()) == 1, err
        assert not marker.exists()


def test_version_1_checkpoints_still_load_and_resume_their_rng(tmp_path: Path) -> None:
    """What dap.train wrote before version 2: the raw getstate() tuples, a numpy array inside."""
    random.seed(5), np.random.seed(6), torch.manual_seed(7)
    legacy_rng = {"python": random.getstate(), "numpy": np.random.get_state(), "torch": torch.get_rng_state()}
    want = (random.random(), float(np.random.rand()), torch.rand(2))
    path = tmp_path / "v1.pt"
    torch.save({"format": C.CHECKPOINT_FORMAT, "version": 1, **_model_state(), "rng": [legacy_rng]}, path)
    model, cfg, _ = C.load_checkpoint_model(path)
    assert cfg == fixture_config("tiny_vi") and not model.training
    state = C.load_checkpoint(path, require=("config", "model", "rng"))
    random.seed(0), np.random.seed(0), torch.manual_seed(0)
    C.set_rng_state(state["rng"][0])
    got = (random.random(), float(np.random.rand()), torch.rand(2))
    assert got[:2] == want[:2] and torch.equal(got[2], want[2])


@pytest.mark.parametrize("protocol", [0, 2, 4, 5])
def test_the_pickle_scan_names_every_global_without_running_it(tmp_path: Path, protocol: int) -> None:
    """The refusal is ours, not torch's wording: GLOBAL (protocols 0-3) and STACK_GLOBAL with
    memoised operands (4-5) are both resolved to module.name."""
    marker = tmp_path / "code-ran"
    data = pickle.dumps({"a": _RunsCode(marker), "b": [_RunsCode(marker)], "c": OrderedDict()}, protocol=protocol)
    names = C.pickle_globals(data)
    assert names.count("posix.mkdir") >= 1 and "collections.OrderedDict" in names, names
    path = tmp_path / f"p{protocol}.pt"
    path.write_bytes(data)
    assert C.refused_global(path) == "posix.mkdir"
    assert not marker.exists()
    with pytest.raises(ValueError):
        C.pickle_globals(b"\x80\x04not a pickle")


def test_a_saved_checkpoint_names_only_allowed_globals(tmp_path: Path) -> None:
    C.save_checkpoint(tmp_path / "good.pt", {**_model_state(), "rng": [C.rng_state()]})
    assert C.refused_global(tmp_path / "good.pt") is None
