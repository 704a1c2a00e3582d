"""README's summary block is what benchmarks/readme_summary.py generates from the benchmark
outputs in docs/ (no figure typed by hand)."""

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_readme_summary_is_generated(tmp_path):
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "readme_summary.py"), "--check"],
                       capture_output=True, text=True)
    assert p.returncode == 0, "README summary block is stale: run python benchmarks/readme_summary.py"
    # and the check can fail: a README whose block was edited by hand
    text = (ROOT / "README.md").read_text(encoding="utf-8").replace("×0.", "×9.", 1)
    edited = tmp_path / "README.md"
    edited.write_text(text, encoding="utf-8")
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "readme_summary.py"), "--check",
                        "--readme", str(edited)], capture_output=True, text=True)
    assert p.returncode == 1


def test_speed_line_comes_from_the_rate_smooth_block():
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import readme_summary
    smooth_md = (ROOT / "docs" / "smooth.md").read_text(encoding="utf-8")
    t = readme_summary.encode_times(smooth_md)
    assert t is not None, "docs/smooth.md has no generated rate-smooth block"
    n, tg, ts, cores = t
    assert n > 0 and tg > 0 and ts > 0
    assert f"took {ts:.0f} s in the smooth mode" in (ROOT / "README.md").read_text(encoding="utf-8")
    assert readme_summary.encode_times("no block here") is None
