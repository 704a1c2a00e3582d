"""benchmarks/compare_glb.py: the generated table and the page it writes."""

import sys

from conftest import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))

import compare_glb  # noqa: E402


def _row(name, ga, pk, ok=True):
    return {"name": name, "x": 1000, "y": 900, "p": 500, "anims": 1, "src_anim": 400,
            "ga_anim": ga, "pk_anim": pk, "pk_plain": 2 * pk, "ga_vv": 0.001, "pk_vv": 0.002,
            "pk_vv_min": 0.002, "ok": ok, "seconds": 0.1}


def test_table_counts_and_markers():
    t = compare_glb.table([_row("A", 100, 200), _row("B", 300, 200, ok=False)])
    assert t.startswith(compare_glb.BEGIN) and t.endswith(compare_glb.END)
    assert "| A | 1 | 1,000 | 900 | 500 | 400 | 100 | 200 | 50 % | 400 |" in t
    assert "fewer than gltfpack -cc's on 1 of 2 models" in t
    assert "at most gltfpack's on 1 of 2" in t


def test_table_meshopt_columns():
    r = dict(_row("A", 100, 200), z=800, mo_anim=50, mo_vv=0.0015, mo_seconds=0.2, mo_ok=True)
    t = compare_glb.table([r, _row("B", 300, 200)])
    assert "| 0.1 | 50 | 25 % | 0.0015 | yes | 0.2 |" in t
    assert "fewer than gltfpack -cc's on 1 of 1 models" in t


def test_table_cubic_columns():
    r = dict(_row("A", 100, 200), z=800, mo_anim=50, mo_vv=0.0015, mo_seconds=0.2, mo_ok=True,
             c=850, cu_anim=80, cu_vv=0.0012, cu_seconds=0.3, cu_ok=True)
    t = compare_glb.table([r, _row("B", 300, 200)])
    assert "| 0.2 | 80 | 40 % | 0.0012 | yes | 0.3 |" in t
    assert "CUBICSPLINE" in t and "fewer than the default's on 1 of 1" in t


def test_page_is_generated():
    text = (ROOT / "docs" / "glb-output.md").read_text(encoding="utf-8")
    assert compare_glb.BEGIN in text and compare_glb.END in text
    assert "python benchmarks/compare_glb.py" in text


def test_table_counts_corpus_models_alone():
    rows = [dict(_row("A", 100, 200), corpus=True), dict(_row("B", 300, 200), corpus=True),
            dict(_row("C", 100, 200, ok=False), corpus=True), dict(_row("walk", 50, 200), corpus=False)]
    t = compare_glb.table(rows)
    assert "On the corpus models alone, fewer than gltfpack -cc's on 1 of 3" in t
    assert "corpus models alone" not in compare_glb.table([_row("A", 100, 200)])
