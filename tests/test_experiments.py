"""`python -m dap.experiments --quick`: the paper's tables from a real (tiny) run, reused on a
rerun, resumed when a training was left partial.

One --quick run (module fixture, ~30 s on 2 loaded cores) feeds every check; the rerun and
resume tests run the command again on the same folder, so they come last."""

from __future__ import annotations

import contextlib
import io
import json
import math
import re
from pathlib import Path
from typing import Any

import pytest

from dap import experiments
from dap.experiments import TrainingJob, training_state

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
NUMBER = r"-?\d+\.\d+"


def run_command(argv: list[str]) -> str:
    """dap.experiments.main in this process; its stdout."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert experiments.main(argv) == 0
    return buf.getvalue()


@pytest.fixture(scope="module")
def quick(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("experiments")
    argv = ["--quick", "--out", str(out), "--quiet", "--export-models", str(out / "models"),
            "--docs", str(out / "docs" / "EXPERIMENTS.md")]
    log = run_command(argv)
    return {"out": out, "argv": argv, "log": log, "results": json.loads((out / "results.json").read_text()),
            "manifest": json.loads((out / "manifest.json").read_text()), "tables": (out / "tables.md").read_text()}


def section(text: str, title: str) -> str:
    start = text.index(title)
    end = text.find("\n## ", start + 1)
    return text[start:end if end > 0 else None]


def table_rows(text: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip("|").split("|")] for line in text.splitlines() if line.startswith("| ours:")]


def test_tables_have_every_row_filled(quick: dict[str, Any]) -> None:
    t1 = table_rows(section(quick["tables"], "## Table I"))
    assert [r[0] for r in t1] == ["ours: VIG (the paper's DAP-Pose; DTA off)", "ours: VI (the paper's Ours-VI; DTA off)",
                                  "ours: " + experiments.BASELINE_ROWS["gyro"],
                                  "ours: " + experiments.BASELINE_ROWS["gyro_gnss"]]
    t2_text = section(quick["tables"], "## Table II")
    t2 = table_rows(t2_text)
    assert len(t2) == 3 * len(experiments.TABLE2_DELAYS)
    for row in t1 + t2:
        numbers = row[1:-1]  # our cells (the last column is the paper's)
        assert numbers and all(re.search(NUMBER, c) for c in numbers), row
        assert not any("nan" in c for c in numbers), row
    # The DTA offset table: one line per delay, every cell a number.
    dta = [line for line in t2_text.splitlines() if re.match(r"\| [+-]\d\.\d s \|", line)]
    assert len(dta) == len(experiments.TABLE2_DELAYS)
    for line in dta:
        assert "nan" not in line and len(re.findall(NUMBER, line)) >= 3 * len(experiments.QUICK_TEST)


def test_cells_come_from_the_run(quick: dict[str, Any]) -> None:
    res, out = quick["results"], quick["out"]
    assert res["seeds"] == [0, 1] and res["quick"]
    row = res["table1"]["rows"]["vig-nodta"]
    # The markdown cell is the results.json number ...
    vig = table_rows(section(quick["tables"], "## Table I"))[0]
    assert vig[4] == f"{row['mean_t_rel']:.2f} ± {row['spread_t_rel']:.2f}"
    assert vig[1] == f"{row['sequences']['05']['t_rel']:.2f} / {row['sequences']['05']['r_rel']:.2f}"
    # ... which is the mean over seeds of each run's evaluator summary ...
    per_seed = [res["runs"][f"vig-nodta-seed{s}"]["evaluations"]["+0.0"]["mean_t_rel"] for s in (0, 1)]
    assert row["mean_t_rel"] == pytest.approx(sum(per_seed) / 2)
    assert row["spread_t_rel"] == pytest.approx(abs(per_seed[0] - per_seed[1]) / 2)
    # ... and that summary is the run's evaluation cache.
    for name, run in res["runs"].items():
        for key, summary in run["evaluations"].items():
            cached = json.loads((Path(run["run_dir"]) / experiments.EVAL_DIR /
                                 f"delay{int(round(float(key) * 100)):+d}.json").read_text())
            assert cached["summary"]["mean_t_rel"] == summary["mean_t_rel"], (name, key)
            assert cached["summary"]["sequences"] == summary["sequences"]
    assert Path(res["runs"]["vig-nodta-seed0"]["run_dir"]).parent == out / "runs"


def test_numbers_match_dap_evaluate(quick: dict[str, Any], tmp_path: Path) -> None:
    """An independent `dap.evaluate` of one run's best.pt gives the table's numbers."""
    from dap.evaluate import main as evaluate_main

    res = quick["results"]
    run = res["runs"]["vig-dta-seed1"]
    with contextlib.redirect_stdout(io.StringIO()):
        assert evaluate_main(["--checkpoint", str(Path(run["run_dir"]) / "best.pt"), "--data", res["data"],
                              "--sequences", *experiments.QUICK_TEST, "--imu-delay", "0.1", "--out", str(tmp_path),
                              "--quiet"]) == 0
    metrics = json.loads((tmp_path / "metrics.json").read_text())[0]
    ours = run["evaluations"]["+0.1"]
    assert metrics["mean_t_rel"] == pytest.approx(ours["mean_t_rel"], rel=1e-9)
    assert metrics["mean_r_rel"] == pytest.approx(ours["mean_r_rel"], rel=1e-9)
    for name, seq in metrics["sequences"].items():
        assert seq["shift_v_stream_10s"] == pytest.approx(ours["sequences"][name]["shift_v_stream_10s"])


def test_charts_are_png(quick: dict[str, Any]) -> None:
    for name in ("table1.png", "table2.png"):
        data = (quick["out"] / name).read_bytes()
        assert data[:8] == PNG_MAGIC and data[12:16] == b"IHDR" and len(data) > 5000, name


def test_manifest_lists_every_trained_model(quick: dict[str, Any]) -> None:
    from dap.export import load_exported

    models = quick["manifest"]["models"]
    assert sorted((m["model"], m["seed"]) for m in models) == sorted(
        (k, s) for k in ("vig-nodta", "vi-nodta", "vig-dta") for s in (0, 1))
    for m in models:
        run_dir = Path(m["run_dir"])
        assert (run_dir / "best.pt").is_file() and Path(m["config_file"]).is_file()
        assert m["config"] in ("tiny", "tiny-nodta") and m["data"] == quick["results"]["data"]
        assert re.fullmatch(r"[0-9a-f]{40}(-dirty)?|unknown", m["git_commit"])
        assert m["hash"] in run_dir.name and m["wall_s"] > 0
        assert math.isfinite(m["scores"]["+0.0"]["mean_t_rel"])
        model, cfg = load_exported(m["export"])
        assert Path(m["export"]).name == f"{m['model']}-seed{m['seed']}.safetensors"
        assert cfg["modalities"] == ("VI" if m["model"] == "vi-nodta" else "VIG")
    vi = next(m for m in models if m["model"] == "vi-nodta")
    assert json.loads(Path(vi["config_file"]).read_text())["modalities"] == "VI"


def test_paper_numbers_are_labelled(quick: dict[str, Any]) -> None:
    text = quick["tables"]
    assert "paper (real KITTI) t_rel / r_rel" in text and "paper (real KITTI) t_rel |" in text
    for number in ("1.31 / 0.46", "1.90 / 0.54", "1.99 % / r_rel 0.85", "| 1.81 |", "| 2.55 |", "| 1.39 |",
                   "| 1.37 |"):
        assert number in text, number
    assert "rendered images" in text and "simulated GNSS" in text


def test_ordering_lines(quick: dict[str, Any]) -> None:
    text = quick["tables"]
    claims = ["VIG better than VI", "without DTA t_rel degrades with the delay",
              "with DTA t_rel at 0.1/0.2 s within 1.10x of zero delay"]
    for claim, check in zip(claims, quick["results"]["checks"], strict=True):
        assert check["claim"] == claim
        line = re.search(rf"^- {re.escape(claim)}: (yes|no) \((.+)\)$", text, flags=re.M)
        assert line and line.group(1) == ("yes" if check["holds"] else "no")
    t1 = quick["results"]["table1"]["rows"]
    assert quick["results"]["checks"][0]["holds"] == (
        t1["vig-nodta"]["mean_t_rel"] < t1["vi-nodta"]["mean_t_rel"]
        and t1["vig-nodta"]["mean_r_rel"] <= t1["vi-nodta"]["mean_r_rel"])


def test_docs_copy(quick: dict[str, Any]) -> None:
    docs = quick["out"] / "docs" / "EXPERIMENTS.md"
    text = docs.read_text()
    assert text.startswith("<!-- Generated by `python -m dap.experiments --quick")
    assert "(EXPERIMENTS-table1.png)" in text and (docs.parent / "EXPERIMENTS-table2.png").is_file()


def test_training_state_and_hash(tmp_path: Path, quick: dict[str, Any]) -> None:
    run = tmp_path / "run"
    assert training_state(run) == "new"
    run.mkdir()
    (run / "best.pt").write_bytes(b"x")  # the prior's epoch-0 candidate alone: start afresh
    assert training_state(run) == "new"
    (run / "last.pt").write_bytes(b"x")
    assert training_state(run) == "partial"
    (run / experiments.DONE_FILE).write_text("{}")
    assert training_state(run) == "done"

    data = Path(quick["results"]["data"])
    spec = experiments.MODELS["vig-nodta"]
    args = dict(quick["results"]["train_args"])
    fp = experiments.data_fingerprint(data, args["train_sequences"] + args["test_sequences"])
    job = TrainingJob(spec, 0, spec.build_config(), data, fp, args, tmp_path)
    assert job.hash == TrainingJob(spec, 0, spec.build_config(), data, fp, dict(args), tmp_path).hash
    assert job.dir.name in {Path(r["run_dir"]).name for r in quick["results"]["runs"].values()}
    assert job.hash != TrainingJob(spec, 1, spec.build_config(), data, fp, args, tmp_path).hash
    assert job.hash != TrainingJob(spec, 0, spec.build_config(), data, fp, {**args, "epochs": 2}, tmp_path).hash
    vi = experiments.MODELS["vi-nodta"]
    assert job.hash != TrainingJob(vi, 0, vi.build_config(), data, fp, args, tmp_path).hash
    touched = json.loads(json.dumps(fp))
    touched["files"]["poses/05.txt"][1] += 1  # a regenerated file has another mtime
    assert job.hash != TrainingJob(spec, 0, spec.build_config(), data, touched, args, tmp_path).hash


def test_partial_training_is_resumed(quick: dict[str, Any], tmp_path: Path) -> None:
    """A training killed mid-epoch (dap.train --max-steps leaves last.pt there) continues
    from its checkpoint instead of starting again."""
    from dap.train import main as train_main

    data = Path(quick["results"]["data"])
    spec = experiments.MODELS["vig-nodta"]
    args = dict(quick["results"]["train_args"])
    fp = experiments.data_fingerprint(data, args["train_sequences"] + args["test_sequences"])
    job = TrainingJob(spec, 3, spec.build_config(), data, fp, args, tmp_path)
    job.dir.mkdir(parents=True)
    (job.dir / "input-config.json").write_text(json.dumps(job.cfg))
    with contextlib.redirect_stdout(io.StringIO()):
        assert train_main(job.train_argv(1, "cpu", True) + ["--max-steps", "1"]) == 0
    assert training_state(job.dir) == "partial" and not (job.dir / "metrics.csv").exists()
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        experiments.run_training(job, 1, "cpu", True)
    assert "resuming the partial run" in buf.getvalue() and "resuming" in buf.getvalue().split("partial run")[1]
    assert job.status == "resumed" and training_state(job.dir) == "done"
    assert len((job.dir / "metrics.csv").read_text().splitlines()) == 2  # header + the one epoch, not restarted


def _mtimes(out: Path) -> dict[str, int]:
    files = [*out.glob("runs/*/best.pt"), *out.glob("runs/*/last.pt"), *out.glob(f"runs/*/{experiments.EVAL_DIR}/*.json")]
    return {str(p): p.stat().st_mtime_ns for p in files}


def test_rerun_reuses_trainings_and_evaluations(quick: dict[str, Any]) -> None:
    out = quick["out"]
    before = _mtimes(out)
    assert len([k for k in before if k.endswith("best.pt")]) == 6
    log = run_command(quick["argv"])
    assert log.count(": reused ") == 6 and "training into" not in log and "resuming" not in log
    assert _mtimes(out) == before  # nothing trained or evaluated again
    again = json.loads((out / "results.json").read_text())
    assert again["table1"] == quick["results"]["table1"] and again["table2"] == quick["results"]["table2"]
    assert "| reused |" in (out / "tables.md").read_text()


def test_rerun_resumes_an_unfinished_run(quick: dict[str, Any]) -> None:
    """A run folder without the finished marker but with last.pt is resumed, not restarted:
    best.pt and the epoch log stay as they were."""
    out = quick["out"]
    run_dir = Path(quick["results"]["runs"]["vi-nodta-seed0"]["run_dir"])
    (run_dir / experiments.DONE_FILE).unlink()
    best = (run_dir / "best.pt").stat().st_mtime_ns
    epochs_log = (run_dir / "metrics.csv").read_text()
    log = run_command(quick["argv"])
    assert f"resuming the partial run {run_dir}" in log and log.count(": reused ") == 5
    assert (run_dir / "best.pt").stat().st_mtime_ns == best
    assert (run_dir / "metrics.csv").read_text() == epochs_log
    assert json.loads((run_dir / experiments.DONE_FILE).read_text())["status"] == "resumed"
