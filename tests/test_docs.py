"""The specification lives in the repository: references point to docs/DESIGN.md and name
sections it has; docs/ARCHITECTURE.md names folders and modules that exist."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCANNED = [*REPO.glob("python/**/*.py"), *REPO.glob("tests/*.py"), *REPO.glob("scripts/*"), *REPO.glob("docs/*.md"),
           *REPO.glob("rust/*/src/**/*.rs"), REPO / "README.md"]


def design_sections() -> set[int]:
    text = (REPO / "docs" / "DESIGN.md").read_text()
    return {int(n) for n in re.findall(r"^## (\d+)\.", text, flags=re.M)}


def test_no_reference_outside_the_repository() -> None:
    offenders = [str(p.relative_to(REPO)) for p in SCANNED
                 if p.is_file() and p != Path(__file__) and "../shared/DESIGN.md" in p.read_text(errors="replace")]
    assert not offenders, f"cite docs/DESIGN.md instead of ../shared/DESIGN.md: {offenders}"


def test_cited_sections_exist() -> None:
    sections = design_sections()
    assert sections == set(range(1, 8))
    for path in SCANNED:
        if path.is_file():
            for n in re.findall(r"DESIGN\.md\)? section (\d+)", path.read_text(errors="replace")):
                assert int(n) in sections, f"{path.relative_to(REPO)} cites DESIGN.md section {n}"


def test_architecture_names_real_paths() -> None:
    text = (REPO / "docs" / "ARCHITECTURE.md").read_text()
    folders = re.findall(r"^\*\*([\w./-]+)/\*\*", text, flags=re.M)
    assert len(folders) >= 9
    for folder in folders:
        assert (REPO / folder).is_dir(), folder
    # In a Python folder's paragraph, every `name` or `name.Symbol` is a module of that folder.
    for folder, body in re.findall(r"^\*\*(python/[\w/]+)/\*\* (.*?)(?=^\*\*|\Z)", text, flags=re.M | re.S):
        names = re.findall(r"`([a-z_]+)(?:\.[A-Za-z_]+)?`", body)
        assert len(names) >= 5, folder
        for name in names:
            assert (REPO / folder / f"{name}.py").is_file() or (REPO / folder / name).is_dir(), f"{folder}: {name}"
