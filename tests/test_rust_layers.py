"""The Rust runtime's modules point one way (docs/ARCHITECTURE.md, "Rust layers"): no two
files of rust/dap-runtime/src use each other, even through others, and no file uses one
of a layer above its own, in the layer order the doc writes down (parsed from it, so the
doc and this check cannot diverge).

A static walk, the twin of tests/test_imports.py: the module tree from lib.rs (`mod x;`,
`#[path]`, inline `mod x { }`), every `use` and every `crate::` / `super::` / `self::`
path in code (and paths through a module imported by name, e.g. `gemm::gemm` after
`use crate::ops::gemm`), comments and strings left out. A path names the file that defines
its item: re-exports (`pub use`) are followed to the defining file, so
`crate::ops::Activation` is an edge to ops/activation.rs, not to ops/mod.rs. A `pub use` of
a module's own descendants is its public face, not an edge (ops/mod.rs re-exporting
ops/conv.rs's types does not make it depend on conv.rs) unless its own code uses the name
(`gemm(...)` in gemm/mod.rs after `pub use blocking::gemm` is a use of blocking.rs); any
other `pub use` is an edge. `#[cfg(test)]` modules are nodes of their own: nothing may use them (so they cannot close
a cycle), and they may use any layer (a bf16 kernel test runs the driver above it)."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

from conftest import find_cycle

REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "rust" / "dap-runtime" / "src"
ARCHITECTURE = REPO / "docs" / "ARCHITECTURE.md"

# ---------------------------------------------------------------------------------------------
# Lexing: identifiers, `::` and punctuation; comments, strings and char literals dropped.

TOKEN = re.compile(r"""
    (?P<ws>\s+)
  | (?P<line_comment>//[^\n]*)
  | (?P<block_comment>/\*)
  | (?P<raw_string>b?r(?P<hashes>\#*)")
  | (?P<string>b?")
  | (?P<char>b?'(?:\\(?:x[0-9a-fA-F]{2}|u\{[0-9a-fA-F]+\}|.)|[^\\'\n])')
  | (?P<lifetime>'[A-Za-z_][A-Za-z0-9_]*)
  | (?P<ident>[A-Za-z_][A-Za-z0-9_]*)
  | (?P<path_sep>::)
  | (?P<number>[0-9][A-Za-z0-9_]*(?:\.[0-9][A-Za-z0-9_]*)?)
  | (?P<punct>.)
""", re.X | re.S)


def tokens(text: str) -> list[str]:
    out: list[str] = []
    i, n = 0, len(text)
    while i < n:
        m = TOKEN.match(text, i)
        assert m, f"cannot lex at {i}"
        kind = next(k for k in ("ws", "line_comment", "block_comment", "raw_string", "string", "char", "lifetime",
                                "ident", "path_sep", "number", "punct") if m.group(k) is not None)
        end = m.end()
        if kind == "block_comment":
            depth, j = 1, end
            while depth:
                nxt = min((p for p in (text.find("/*", j), text.find("*/", j)) if p >= 0), default=-1)
                assert nxt >= 0, "unterminated block comment"
                depth += 1 if text.startswith("/*", nxt) else -1
                j = nxt + 2
            end = j
        elif kind == "raw_string":
            close = '"' + (m.group("hashes") or "")
            j = text.find(close, end)
            assert j >= 0, "unterminated raw string"
            end = j + len(close)
        elif kind == "string":
            j = end
            while text[j] != '"':
                j += 2 if text[j] == "\\" else 1
            end = j + 1
        elif kind in ("ident", "path_sep", "punct"):
            out.append(m.group())
        i = end
    return out


# ---------------------------------------------------------------------------------------------
# The module tree, each module's imports and the paths its code writes.

KEYWORDS = {"as", "break", "const", "continue", "else", "enum", "extern", "false", "fn", "for", "if", "impl", "in",
            "let", "loop", "match", "mod", "move", "mut", "pub", "ref", "return", "static", "struct", "trait",
            "true", "type", "unsafe", "use", "where", "while", "dyn", "async", "await", "Self"}
IDENT = re.compile(r"[A-Za-z_]\w*")

Path_ = tuple[str, ...]  # a module path: ("ops", "gemm", "pack"); () is the crate root


@dataclass
class Use:
    segs: list[str]          # as written, e.g. ["super", "blocking", "KC"]
    alias: str | None        # `as` name, "*" for a glob
    reexport: bool           # `pub use` / `pub(crate) use`


@dataclass
class Module:
    path: Path_
    file: Path
    test: bool                                                # #[cfg(test)], or inside such a module
    children: dict[str, Path_] = field(default_factory=dict)
    uses: list[Use] = field(default_factory=list)
    code_paths: list[list[str]] = field(default_factory=list)  # `a::b::c` in code, as written
    code_names: set[str] = field(default_factory=set)          # every bare name in code (`gemm(`, `Rhs`)

    def names(self) -> dict[str, Use]:
        out = {}
        for u in self.uses:
            if u.alias != "*":
                out[u.alias or (u.segs[-1] if u.segs[-1] != "self" else u.segs[-2])] = u
        return out


def attrs_before(toks: list[str], i: int) -> str:
    """The outer attributes of the item whose keyword is toks[i] (a `pub(...)` skipped)."""
    j = i - 1
    if j >= 0 and toks[j] == ")":
        while toks[j] != "(":
            j -= 1
        j -= 1
    if j >= 0 and toks[j] == "pub":
        j -= 1
    found = []
    while j >= 1 and toks[j] == "]":
        depth, k = 0, j
        while True:
            depth += {"]": 1, "[": -1}.get(toks[k], 0)
            if depth == 0:
                break
            k -= 1
        if toks[k - 1] != "#":
            break
        found.append(" ".join(toks[k - 1:j + 1]))
        j = k - 2
    return " ".join(reversed(found))


def is_pub(toks: list[str], i: int) -> bool:
    j = i - 1
    if j >= 0 and toks[j] == ")":
        while toks[j] != "(":
            j -= 1
        j -= 1
    return j >= 0 and toks[j] == "pub"


def parse_use_tree(toks: list[str], i: int, reexport: bool) -> tuple[list[Use], int]:
    """The use tree starting at toks[i], up to its `;`: one Use per leaf; index after the `;`."""
    found: list[Use] = []

    def tree(j: int, prefix: list[str]) -> int:
        segs = list(prefix)
        while True:
            t = toks[j]
            if t == "{":
                j += 1
                while toks[j] != "}":
                    j = tree(j, segs)
                    if toks[j] == ",":
                        j += 1
                return j + 1
            if t == "*":
                found.append(Use(segs, "*", reexport))
                return j + 1
            if t == "::":
                j += 1
                continue
            assert IDENT.fullmatch(t), f"use tree: unexpected {t!r}"
            segs.append(t)
            j += 1
            if toks[j] == "::":
                continue
            alias = None
            if toks[j] == "as":
                alias, j = toks[j + 1], j + 2
            found.append(Use(segs, alias, reexport))
            return j

    j = tree(i, [])
    assert toks[j] == ";", f"use tree not closed: {' '.join(toks[i:j + 1])}"
    return found, j + 1


class Crate:
    """The module tree of one crate, read from its lib.rs."""

    def __init__(self, src: Path = SRC):
        self.src = src
        self.modules: dict[Path_, Module] = {}
        self.included: set[Path] = set()  # files pulled in by include!()
        self.load(src / "lib.rs", (), False)

    def load(self, file: Path, mpath: Path_, test: bool) -> None:
        text = file.read_text()
        toks = tokens(text)
        self.included.update((file.parent / f).resolve() for f in re.findall(r'\binclude!\s*\(\s*"([^"]+)"', text))
        # where `mod x;` looks for x.rs / x/mod.rs: beside lib.rs and mod.rs, else in a folder named after the file
        own_dir = file.parent if file.name in ("lib.rs", "mod.rs") else file.parent / file.stem
        self.modules[mpath] = Module(mpath, file, test)
        stack: list[tuple[Path_, int]] = [(mpath, -1)]  # (module, brace depth its block closes at)
        opening: Path_ | None = None
        depth, i = 0, 0
        while i < len(toks):
            t, prev = toks[i], toks[i - 1] if i else ""
            mod = self.modules[stack[-1][0]]
            if t == "{":
                if opening is not None:
                    stack.append((opening, depth))
                    opening = None
                depth += 1
            elif t == "}":
                depth -= 1
                if stack[-1][1] == depth:
                    stack.pop()
            elif t == "mod" and prev != "::" and i + 2 < len(toks) and toks[i + 2] in (";", "{"):
                name, attrs = toks[i + 1], attrs_before(toks, i)
                child = mod.path + (name,)
                child_test = mod.test or re.search(r"# \[ cfg \( (?:[^\]]*\W)?test\b", attrs) is not None
                mod.children[name] = child
                if toks[i + 2] == "{":
                    self.modules[child] = Module(child, file, child_test)
                    opening = child
                else:
                    # #[path = "..."]: the lexer drops the string, so read it from the text
                    where = None
                    if "# [ path =" in attrs:
                        where = re.search(r'#\[path\s*=\s*"([^"]+)"\]\s*(?:#\[[^\]]*\]\s*)*(?:pub(?:\([^)]*\))?\s+)?mod\s+'
                                          + name + r'\s*;', text)
                        assert where, f"{file}: cannot read the #[path] of mod {name}"
                    base = own_dir.joinpath(*mod.path[len(mpath):])
                    target = file.parent / where.group(1) if where else base / f"{name}.rs"
                    if not where and not target.is_file():
                        target = base / name / "mod.rs"
                    assert target.is_file(), f"{file}: mod {name}: no {target}"
                    self.load(target, child, child_test)
                i += 2  # on to the `;` or the `{`
                continue
            elif t == "use" and prev != "::":
                found, i = parse_use_tree(toks, i + 1, is_pub(toks, i))
                mod.uses.extend(found)
                continue
            elif (t in ("crate", "super", "self") or (IDENT.fullmatch(t) and t not in KEYWORDS)) and prev != "::":
                segs, j = [t], i
                while j + 2 < len(toks) and toks[j + 1] == "::" and IDENT.fullmatch(toks[j + 2]):
                    segs.append(toks[j + 2])
                    j += 2
                if len(segs) >= 2:
                    mod.code_paths.append(segs)
                if prev != ".":
                    mod.code_names.add(t)
                i = j + 1
                continue
            i += 1

    # paths -----------------------------------------------------------------------------------
    def absolute(self, mod: Module, segs: list[str], seen: frozenset = frozenset()) -> Path_ | None:
        """The crate-absolute path of `segs` written in `mod`; None for another crate's."""
        if segs and segs[-1] == "self":  # `use x::{self}`
            segs = segs[:-1]
        head = segs[0]
        if head == "crate":
            return tuple(segs[1:])
        if head in ("super", "self"):
            base, k = list(mod.path), 0
            while k < len(segs) and segs[k] in ("super", "self"):
                if segs[k] == "super":
                    assert base, f"{mod.file}: super:: above the crate root"
                    base.pop()
                k += 1
            return tuple(base + segs[k:])
        if head in mod.children:
            return mod.children[head] + tuple(segs[1:])
        key = (mod.path, head)
        if key in seen:
            return None
        use = mod.names().get(head)
        if use is not None:
            target = self.absolute(mod, use.segs, seen | {key})
            return None if target is None else target + tuple(segs[1:])
        for glob in (u for u in mod.uses if u.alias == "*"):  # `use super::*` brings the parent's names
            base = self.absolute(mod, glob.segs, seen | {key})
            if base is not None and base in self.modules:
                found = self.absolute(self.modules[base], segs, seen | {key})
                if found is not None:
                    return found
        return None  # another crate (std, rayon, ...), or a local item's path (Tensor::new)

    def defining(self, path: Path_, seen: frozenset = frozenset()) -> Path_:
        """The module whose file defines what `path` names, re-exports and imports followed."""
        cur: Path_ = ()
        for k, seg in enumerate(path):
            mod = self.modules[cur]
            if seg in mod.children:
                cur = mod.children[seg]
                continue
            use = mod.names().get(seg)
            if use is not None and (cur, seg) not in seen:
                target = self.absolute(mod, use.segs)
                if target is not None:
                    return self.defining(target + path[k + 1:], seen | {(cur, seg)})
            return cur
        return cur

    # the graph -------------------------------------------------------------------------------
    def node(self, mpath: Path_) -> str:
        """A module's node: its file (relative to src), or `file::name` for an inline test module."""
        k = len(mpath)
        while k > 0 and self.modules[mpath[:k - 1]].test:
            k -= 1  # the outermost test module
        m = self.modules[mpath[:k]]
        rel = m.file.relative_to(self.src).as_posix()
        if m.test and k and self.modules[mpath[:k - 1]].file == m.file:
            return f"{rel}::{mpath[k - 1]}"
        return rel

    def test_nodes(self) -> set[str]:
        return {self.node(p) for p, m in self.modules.items() if m.test}

    def edges_of(self, mod: Module) -> list[tuple[Path_, str]]:
        """(defining module, how it is reached) for every use and path in `mod`."""
        out: list[tuple[Path_, str]] = []
        for u in mod.uses:
            target = self.absolute(mod, u.segs)
            if target is None:
                continue
            if u.alias == "*":
                out.append((self.defining(target), "use " + "::".join(u.segs) + "::*"))
                continue
            where = self.defining(target)
            name = u.alias or (u.segs[-1] if u.segs[-1] != "self" else u.segs[-2])
            if u.reexport and where[:len(mod.path)] == mod.path and name not in mod.code_names:
                continue  # a module's public face: re-exporting its own descendants (and not using them)
            if where == target and target in self.modules and not u.reexport:
                continue  # `use crate::pose;`: the paths through it (pose::x) are the edges
            out.append((where, "use " + "::".join(u.segs)))
        for segs in mod.code_paths:
            target = self.absolute(mod, segs)
            if target is not None:
                out.append((self.defining(target), "::".join(segs)))
        return out

    def graph(self, why: dict[tuple[str, str], str] | None = None) -> dict[str, set[str]]:
        g: dict[str, set[str]] = {self.node(p): set() for p in self.modules}
        for mpath, mod in self.modules.items():
            src = self.node(mpath)
            for target, how in self.edges_of(mod):
                dst = self.node(target)
                if dst != src:
                    g[src].add(dst)
                    if why is not None:
                        why.setdefault((src, dst), how)
        return g

    def module_of_node(self) -> dict[str, Path_]:
        """Each node's module path (a file's outermost module)."""
        out: dict[str, Path_] = {}
        for p in sorted(self.modules, key=len):
            out.setdefault(self.node(p), p)
        return out


# ---------------------------------------------------------------------------------------------
# The layer order, as docs/ARCHITECTURE.md writes it.

def layer_order(text: str | None = None) -> list[list[str]]:
    """The lines of the "Rust layers" list, top to bottom: each a list of module paths."""
    text = ARCHITECTURE.read_text() if text is None else text
    section = re.search(r"^## Rust layers\n(.*?)(?=^## |\Z)", text, flags=re.M | re.S)
    assert section, 'docs/ARCHITECTURE.md has no "## Rust layers" section'
    block = re.search(r"^```text\n(.*?)^```", section.group(1), flags=re.M | re.S)
    assert block, 'the "Rust layers" section has no ```text block'
    layers = []
    for line in block.group(1).splitlines():
        entries = [e.strip() for e in line.split("#", 1)[0].split(",") if e.strip()]
        for e in entries:
            assert re.fullmatch(r"[a-z_][a-z0-9_]*(::[a-z_][a-z0-9_]*)*", e), f"layer entry {e!r} is not a module path"
        if entries:
            layers.append(entries)
    return layers


def entry_of(mpath: Path_, entries: list[Path_]) -> Path_ | None:
    """The longest entry that is `mpath` or one of its ancestors."""
    best = None
    for e in entries:
        if mpath[:len(e)] == e and (best is None or len(e) > len(best)):
            best = e
    return best


def layer_violations(crate: Crate, layers: list[list[str]]) -> list[str]:
    """Every edge against the order (upwards, or between peers), and files the list misses."""
    rank: dict[Path_, int] = {}
    for r, line in enumerate(layers):  # rank 0 = the top line
        for e in line:
            assert tuple(e.split("::")) not in rank, f"layer entry {e} listed twice"
            rank[tuple(e.split("::"))] = r
    entries = list(rank)
    why: dict[tuple[str, str], str] = {}
    graph = crate.graph(why)
    tests = crate.test_nodes()
    module = crate.module_of_node()
    problems = []
    placed: dict[str, Path_] = {}
    for node, mpath in module.items():
        if node in tests:
            continue
        if mpath == ():
            if graph[node]:
                problems.append(f"lib.rs must only declare and re-export, it uses {sorted(graph[node])}")
            continue
        e = entry_of(mpath, entries)
        if e is None:
            problems.append(f"{node} ({'::'.join(mpath)}) is on no line of the layer list")
        else:
            placed[node] = e
    for e in entries:
        if e not in placed.values():
            problems.append(f"layer entry {'::'.join(e)} holds no file")
    for src, dsts in sorted(graph.items()):
        if src in tests:
            continue
        for dst in sorted(dsts):
            assert dst not in tests, f"{src} uses the test module {dst}"
            if src not in placed or dst not in placed or placed[src] == placed[dst]:
                continue
            a, b = placed[src], placed[dst]
            if rank[b] < rank[a]:
                problems.append(f"{src} ({'::'.join(a)}) uses {dst} ({'::'.join(b)}), a layer above it: {why[(src, dst)]}")
            elif rank[b] == rank[a]:
                problems.append(f"{src} ({'::'.join(a)}) uses its peer {dst} ({'::'.join(b)}): {why[(src, dst)]}")
    return problems


# ---------------------------------------------------------------------------------------------
# The tests.

def test_graph_is_read_from_the_tree() -> None:
    crate = Crate()
    graph = crate.graph()
    files = {p.relative_to(SRC).as_posix() for p in SRC.rglob("*.rs")}
    seen = {crate.node(p).split("::")[0] for p in crate.modules}
    included = {p.relative_to(SRC.resolve()).as_posix() for p in crate.included}
    assert files == seen | included, f"files outside the module tree: {sorted(files - seen - included)}"
    # plain uses, paths in code, re-exports followed to the defining file, module aliases
    assert "tensor.rs" in graph["ops/activation.rs"]
    assert "ops/activation.rs" in graph["model/bcf.rs"]            # crate::ops::Activation, through ops/mod.rs
    assert "error.rs" in graph["model/motion_prior.rs"]            # crate::{Error, Result}, through lib.rs
    assert "pose.rs" in graph["model/motion_prior.rs"]             # crate::pose::euler_to_rotation in code
    assert "ops/gemm/blocking.rs" in graph["ops/attention.rs"]     # gemm::linear_into after `use ...::gemm::{self}`
    assert "input/mod.rs" in graph["input/image.rs"]               # super::Event
    assert not graph["ops/mod.rs"] and not graph["lib.rs"]         # re-exports of their own files
    assert "ops/activation.rs::tests" in crate.test_nodes()


def test_no_module_cycle() -> None:
    cycle = find_cycle(Crate().graph())
    assert cycle is None, "module cycle in rust/dap-runtime/src: " + " -> ".join(cycle or [])


def test_dependencies_follow_the_documented_layers() -> None:
    problems = layer_violations(Crate(), layer_order())
    assert not problems, "against docs/ARCHITECTURE.md, \"Rust layers\":\n  " + "\n  ".join(problems)


def test_the_checks_catch_a_planted_cycle_and_an_upward_edge(tmp_path: Path) -> None:
    """A copy of the tree with one edge added: error.rs using weights.rs closes
    error -> weights -> error (the circle this check was written after) and points up."""
    import shutil

    src = tmp_path / "src"
    shutil.copytree(SRC, src)
    error = src / "error.rs"
    error.write_text(error.read_text() + "\n#[allow(unused)]\nuse crate::weights::Weights;\n")
    planted = Crate(src)
    cycle = find_cycle(planted.graph())
    assert cycle is not None and {"error.rs", "weights.rs"} <= set(cycle), cycle
    problems = layer_violations(planted, layer_order())
    assert any(p.startswith("error.rs (error) uses weights.rs (weights), a layer above it") for p in problems), problems
    # a path in code, not a `use`, through a module alias of a child folder
    kernel = src / "ops" / "gemm" / "kernel.rs"
    kernel.write_text(kernel.read_text() + "\n#[allow(unused)]\nfn planted() { let _ = super::blocking::gemm; }\n")
    problems = layer_violations(Crate(src), layer_order())
    assert any("ops/gemm/kernel.rs (ops::gemm::kernel) uses ops/gemm/blocking.rs" in p for p in problems), problems


def test_cycle_finder_and_layer_parser() -> None:
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None
    doc = "## Rust layers\n\n```text\nstream   # top\nmodel::dap_pose, input\n\nerror\n```\n## Folders\n"
    assert layer_order(doc) == [["stream"], ["model::dap_pose", "input"], ["error"]]
    assert entry_of(("model", "gnss_frame"), [("model",), ("model", "gnss")]) == ("model",)
    assert entry_of(("model", "gnss"), [("model",), ("model", "gnss")]) == ("model", "gnss")


def test_lexer_drops_comments_strings_and_chars() -> None:
    text = 'a /* crate::x /* nested */ */ b // crate::y\n"crate::z \\" q" r#"crate::w"# \'{\' \'a c::d'
    assert tokens(text) == ["a", "b", "c", "::", "d"]
