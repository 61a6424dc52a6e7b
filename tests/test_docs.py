"""The specification lives in the repository: references point to docs/DESIGN.md and name
sections it has; docs/ARCHITECTURE.md names folders and modules that exist, and every
folder and top-level file git tracks (and the files its paragraphs list one by one)."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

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


# ---------------------------------------------------------------------------------------------
# docs/ARCHITECTURE.md leaves nothing out: every folder and top-level file git tracks.

# Folders below these hold data (fixture sequences, fuzz inputs), not code: the folder itself
# must be named, its subfolders need not be.
DATA_FOLDERS = ("tests/fixtures/stream", "rust/dap-runtime/fuzz/corpus")


def tracked() -> list[str]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [p for p in out.decode().split("\0") if p]


def bold_paragraphs(text: str) -> dict[str, str]:
    """`**folder/**` paragraph heads of ARCHITECTURE.md -> their text."""
    return {f: body for f, body in re.findall(r"^\*\*([\w./-]+)/\*\* (.*?)(?=^\*\*|^## |\Z)", text, flags=re.M | re.S)}


def named(text: str, name: str) -> bool:
    """`name` appears as a whole path element, not inside a longer name (`folder/` may be
    followed by a path in it)."""
    end = "" if name.endswith("/") else r"(?![\w-])"
    return re.search(r"(?<![\w.-])" + re.escape(name) + end, text) is not None


def folder_named(folder: str, text: str, paragraphs: dict[str, str]) -> bool:
    if folder in paragraphs or named(text, folder + "/"):
        return True
    # inside the paragraph of its nearest named ancestor, by a trailing part of its path
    parents = [p for p in paragraphs if folder.startswith(p + "/")]
    if not parents:
        return False
    body = paragraphs[max(parents, key=len)]
    parts = folder[len(max(parents, key=len)) + 1:].split("/")
    return any(named(body, "/".join(parts[k:]) + "/") for k in range(len(parts)))


def test_architecture_names_every_folder_and_top_level_file() -> None:
    text = (REPO / "docs" / "ARCHITECTURE.md").read_text()
    paragraphs = bold_paragraphs(text)
    files = tracked()
    folders = {str(Path(f).parents[k]) for f in files for k in range(len(Path(f).parents) - 1)}
    folders = {f for f in folders
               if not any(Path(f).parent.as_posix().startswith(d) for d in DATA_FOLDERS)}
    assert {"rust/dap-runtime/src/ops/gemm", "models/ablations", "rust/dap-runtime/fuzz"} <= folders
    missing = sorted(f for f in folders if not folder_named(f, text, paragraphs))
    assert not missing, f"docs/ARCHITECTURE.md names no folder {missing}"
    top = [f for f in files if "/" not in f]
    assert {"README.md", "Cargo.toml", "pyproject.toml"} <= set(top)
    missing = [f for f in top if not named(text, f)]
    assert not missing, f"docs/ARCHITECTURE.md names no top-level file {missing}"


def test_architecture_names_every_rust_source_script_doc_and_model() -> None:
    """The files the folder paragraphs describe one by one: the runtime's sources (by file
    name or, for the model files that twin a Python module, by module name), scripts, the
    docs pages and the model files."""
    text = (REPO / "docs" / "ARCHITECTURE.md").read_text()
    body = bold_paragraphs(text)
    files = tracked()
    missing = []
    for f in files:
        p = Path(f)
        if f.startswith("rust/dap-runtime/src/"):
            if not (named(body["rust/dap-runtime/src"], p.name) or f"`{p.stem}`" in body["rust/dap-runtime/src"]):
                missing.append(f)
        elif f.startswith("rust/dap-pose/src/") or f.startswith("rust/dap-py/src/"):
            if not named(text, "src/" + p.name):
                missing.append(f)
        elif p.parent.as_posix() in ("scripts", "models") or (p.parent.as_posix() == "docs" and p.suffix == ".md"
                                                                and p.name[0].isupper()):  # the pages, not raw results
            if p.name != "ARCHITECTURE.md" and not named(text, p.name):
                missing.append(f)
    assert not missing, f"docs/ARCHITECTURE.md does not name {missing}"


def test_architecture_check_sees_a_missing_folder() -> None:
    text = "**rust/dap-runtime/** — `src/` and `fuzz/` (`corpus/`).\n\n**docs/** — pages.\n"
    paragraphs = bold_paragraphs(text)
    assert folder_named("rust/dap-runtime/fuzz/corpus", text, paragraphs)
    assert folder_named("docs", text, paragraphs)
    assert not folder_named("rust/dap-runtime/benches", text, paragraphs)
    assert not folder_named("models/ablations", text, paragraphs)
    assert not named("`tiny-nodta.json`", "tiny.json") and named("`models/tiny.json`", "tiny.json")
