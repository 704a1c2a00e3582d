"""The package's layers, read from the source with ``ast``.

- no import cycle among ``src/geoanim`` modules, function-level imports included;
- no private name (leading underscore) imported from another module;
- the decoder (``geoanim.decode``) reaches no encoder, I/O, evaluation or CLI module;
- no module over 1 000 lines (the C kernel aside), no "issue N" reference in src/ or docs/;
- importing ``geoanim.decode`` loads only decoder modules, and they decode every reference container.
"""

import ast
import os
import pathlib
import re
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
SRC = ROOT / "src"
PKG = SRC / "geoanim"

# the modules the decoder may reach: everything else is the encoder, the edges or the tools
DECODER_ALLOWED = ("geoanim.sampler", "geoanim", "geoanim.decode", "geoanim.errors", "geoanim.jsonio", "geoanim.clip", "geoanim.core",
                   "geoanim.curves", "geoanim.format")


def modules() -> dict:
    """Dotted module name -> source path (a package is named by its folder)."""
    out = {}
    for p in sorted(PKG.rglob("*.py")):
        name = ".".join(p.relative_to(SRC).with_suffix("").parts)
        out[name[:-len(".__init__")] if name.endswith(".__init__") else name] = p
    return out


MODS = modules()


def owner(name: str) -> str:
    """The module that defines dotted ``name`` (a module, or a name inside one)."""
    while name and name not in MODS:
        name = name.rpartition(".")[0]
    return name


def imports(mod: str) -> list:
    """(target module, imported name or None) for every geoanim import in ``mod``."""
    path = MODS[mod]
    parts = mod.split(".") if path.name == "__init__.py" else mod.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(parts[:len(parts) - node.level + 1] + ([node.module] if node.module else []))
            else:
                base = node.module or ""
            if not base.startswith("geoanim"):
                continue
            for a in node.names:
                full = f"{base}.{a.name}"
                out.append((full if full in MODS else owner(base), a.name))
        elif isinstance(node, ast.Import):
            out += [(owner(a.name), None) for a in node.names if a.name.startswith("geoanim")]
    return out


def related(a: str, b: str) -> bool:
    """A package and its own submodules are one unit (``__init__`` re-exports)."""
    return a == b or a.startswith(b + ".") or b.startswith(a + ".")


def edges() -> dict:
    return {m: {t for t, _ in imports(m) if t and not related(t, m)} for m in MODS}


def test_module_names_resolve():
    """The reader of imports understands the tree: every target is a module of the package."""
    for m in MODS:
        for t, _ in imports(m):
            assert t in MODS, (m, t)
    assert "geoanim.decode" in MODS and "geoanim.core.geodesic" in MODS


def test_no_import_cycle():
    g = edges()
    index, low, stack, on, comps = {}, {}, [], set(), []

    def visit(v):                       # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(g[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp))

    for v in sorted(g):
        if v not in index:
            visit(v)
    assert comps == [], f"import cycles: {comps}"


def test_no_private_name_across_modules():
    bad = []
    for m in MODS:
        for t, name in imports(m):
            if name and name.startswith("_") and not name.startswith("__") and not related(t, m):
                bad.append(f"{m} takes {name} from {t}")
    assert bad == []


def reachable(start: str) -> set:
    g, seen, todo = edges(), set(), [start]
    while todo:
        m = todo.pop()
        if m in seen:
            continue
        seen.add(m)
        todo += g[m]
        # importing a submodule runs its packages' __init__ first
        parent = m.rpartition(".")[0]
        while parent:
            todo.append(parent)
            parent = parent.rpartition(".")[0]
    return seen


def allowed_for_decoder(m: str) -> bool:
    return any(m == a or (a != "geoanim" and m.startswith(a + ".")) for a in DECODER_ALLOWED)


def test_decoder_reaches_no_encoder_module_in_source():
    bad = sorted(m for m in reachable("geoanim.decode") if not allowed_for_decoder(m))
    assert bad == [], f"geoanim.decode reaches {bad}"


def test_decoder_modules_loaded_and_decoding(tmp_path):
    """In a fresh interpreter, ``import geoanim.decode`` loads only decoder modules, and with
    only those it decodes every reference container (and blocks any other geoanim import)."""
    refs = sorted((ROOT / "tests" / "reference").glob("*.geoanim"))
    assert refs
    code = (
        "import sys, importlib.abc\n"
        "import geoanim.decode\n"
        "loaded = sorted(m for m in sys.modules if m.startswith('geoanim'))\n"
        "print(' '.join(loaded))\n"
        "class Block(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path, target=None):\n"
        "        if name.startswith('geoanim') and name not in sys.modules:\n"
        "            raise ImportError('decoder imported ' + name)\n"
        "sys.meta_path.insert(0, Block())\n"
        "from geoanim.decode import decode_bytes\n"
        "for p in sys.argv[1:]:\n"
        "    clip = decode_bytes(open(p, 'rb').read(), p)\n"
        "    assert clip.frames > 0 and clip.joints > 0, p\n"
        "print('decoded', len(sys.argv) - 1)\n")
    env = dict(os.environ, PYTHONPATH=str(SRC))
    p = subprocess.run([sys.executable, "-c", code, *map(str, refs)], capture_output=True, text=True, env=env,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    loaded, done = p.stdout.splitlines()
    bad = [m for m in loaded.split() if not allowed_for_decoder(m)]
    assert bad == [], f"import geoanim.decode loaded {bad}"
    assert done == f"decoded {len(refs)}"


def test_no_module_over_1000_lines():
    long = {str(p.relative_to(SRC)): n for p in PKG.rglob("*.py")
            if (n := len(p.read_text(encoding="utf-8").splitlines())) > 1000}
    assert long == {}


def test_no_issue_references_in_src_and_docs():
    pat = re.compile(r"\bissues?\s*#?\d+|---\s*issue", re.I)
    hits = []
    for folder, exts in ((PKG, ("*.py", "*.c")), (ROOT / "docs", ("*.md",))):
        for ext in exts:
            for p in folder.rglob(ext):
                for i, line in enumerate(p.read_text(encoding="utf-8").splitlines(), 1):
                    if pat.search(line):
                        hits.append(f"{p.relative_to(ROOT)}:{i}: {line.strip()[:80]}")
    assert hits == [], "\n".join(hits[:20])
