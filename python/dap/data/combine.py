"""One data root from several: `python -m dap.data.combine --out DIR SRC[=PREFIX] ...`.

Training on more than one set at once (e.g. the same rendered sequences under open-sky and
urban GNSS) needs one KITTI-layout root, since `dap.train --data` takes one and sequences
are known by name. This writes DIR/sequences/<PREFIX><name>, DIR/poses/<PREFIX><name>.txt,
DIR/imus/..., DIR/gnss/... as symbolic links to each source's files (nothing is copied),
and DIR/summary.json naming the sources. A source's prefix defaults to none; two sources
must not give the same name.

    python -m dap.data.combine --out data/semireal-64x128-mix \\
        data/semireal-64x128 data/semireal-64x128-urban=u
    python -m dap.train --data data/semireal-64x128-mix --train-sequences 00 01 ... u00 u01 ...
"""

from __future__ import annotations

import argparse
import json
import re
from pathlib import Path

from dap.cli import UserError, add_debug_flag, command
from dap.data.kitti import gnss_path, imu_path, list_sequences, poses_path, sequence_dir

PREFIX_PATTERN = re.compile(r"[A-Za-z0-9_-]*")


def parse_source(text: str) -> tuple[Path, str]:
    """"SRC" or "SRC=PREFIX" -> (source root, prefix)."""
    root, _, prefix = text.partition("=")
    if not PREFIX_PATTERN.fullmatch(prefix):
        raise UserError(f"{text}: a prefix is letters, digits, '_' or '-' (it becomes part of file names)")
    return Path(root), prefix


def _link(target: Path, link: Path) -> None:
    link.parent.mkdir(parents=True, exist_ok=True)
    if link.is_symlink() or link.exists():
        if link.is_symlink() and link.resolve() == target.resolve():
            return
        raise UserError(f"{link} exists already and is not a link to {target}")
    link.symlink_to(target.resolve(), target_is_directory=target.is_dir())


def combine(out: Path, sources: list[tuple[Path, str]]) -> dict:
    """Links every sequence of every source into `out` under its prefixed name; returns the
    summary (also written to out/summary.json)."""
    plan: dict[str, tuple[Path, str]] = {}
    for root, prefix in sources:
        for name in list_sequences(root):
            combined = prefix + name
            if combined in plan:
                raise UserError(f"sequence {combined} comes from both {plan[combined][0]} and {root}: give a prefix")
            plan[combined] = (root, name)
    if not plan:
        raise UserError("the sources hold no sequence")
    for combined, (root, name) in sorted(plan.items()):
        _link(sequence_dir(root, name), sequence_dir(out, combined))
        for path_of in (poses_path, imu_path, gnss_path):
            if path_of(root, name).exists():
                _link(path_of(root, name), path_of(out, combined))
    summary = {"combined_from": [
        {"root": str(root), "prefix": prefix,
         "summary": json.loads((root / "summary.json").read_text()) if (root / "summary.json").is_file() else None}
        for root, prefix in sources],
        "sequences": {combined: {"root": str(root), "name": name} for combined, (root, name) in sorted(plan.items())}}
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    return summary


@command
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m dap.data.combine", description=__doc__.split("\n\n")[0])
    p.add_argument("--out", type=Path, required=True, help="the combined data root (created)")
    p.add_argument("sources", nargs="+", metavar="SRC[=PREFIX]", help="data roots, each with an optional name prefix")
    add_debug_flag(p)
    args = p.parse_args(argv)
    summary = combine(args.out, [parse_source(s) for s in args.sources])
    print(f"{args.out}: {len(summary['sequences'])} sequences ({', '.join(summary['sequences'])})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
