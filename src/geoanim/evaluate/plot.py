"""The PNG of ``geoanim eval --plot``."""

from __future__ import annotations

import numpy as np

from ..errors import GeoanimError
from ..fileio import write_bytes_atomic

__all__ = ["plot", "PLOT_HINT", "have_matplotlib", "bone_labels"]

PLOT_HINT = ("--plot needs matplotlib, which is not installed: pip install matplotlib"
             " (or pip install '.[plot]' in the geoanim checkout)")


def have_matplotlib() -> bool:
    """Whether :func:`plot` can run (matplotlib importable)."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def bone_labels(res) -> list:
    """The x labels of the per-bone panel of :func:`plot`: the joint names of the
    evaluated clip (``res.joint_names``), else the joint indices."""
    names = list(getattr(res, "joint_names", None) or [])
    if len(names) == res["joints"]:
        return [str(n) for n in names]
    return [str(j) for j in range(res["joints"])]


def plot(results, path) -> None:
    """One PNG: per key setting, the mean rotation error per frame of every
    method (left) and the mean error per bone of the best two methods by
    ``q_rot_deg`` (right).  ``results``: one result or a list (one block of
    rows per clip).  Needs matplotlib (Agg backend)."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise GeoanimError(PLOT_HINT) from None
    import io
    results = results if isinstance(results, list) else [results]
    blocks = []
    for res in results:
        keysets = []
        for r in res["results"]:
            if r["keyset"] not in keysets:
                keysets.append(r["keyset"])
        for ks in keysets:
            blocks.append((res, ks))
    blocks = blocks[:12]
    if not blocks:
        raise GeoanimError("nothing to plot")
    fig, axes = plt.subplots(len(blocks), 2, figsize=(13, 3.2 * len(blocks)), squeeze=False)
    for (res, ks), (a0, a1) in zip(blocks, axes):
        series = getattr(res, "series", {}) or {}
        rows = [r for r in res["results"] if r["keyset"] == ks]
        fps = res.get("fps") or 1.0
        for r in rows:
            s = series.get((r["method"], ks))
            if s is None:
                continue
            y = np.asarray(s["per_frame_rot_deg"])
            a0.plot(np.arange(len(y)) / fps, y, lw=0.8, label=r["method"])
        a0.set_title(f"{res['clip'] or '(unnamed)'} — {ks}: mean rotation error per frame", fontsize=9)
        a0.set_xlabel("time (s)")
        a0.set_ylabel("degrees")
        a0.legend(fontsize=7, ncol=3)
        ranked = sorted((r for r in rows if r.get("q_rot_deg") is not None),
                        key=lambda r: (r["q_rot_deg"], r["method"]))[:2]
        J = res["joints"]
        w = 0.4
        for i, r in enumerate(ranked):
            s = series.get((r["method"], ks))
            if s is None:
                continue
            a1.bar(np.arange(J) + (i - 0.5) * w, np.asarray(s["per_joint_rot_deg"]), width=w,
                   label=f"{r['method']} (q_rot {r['q_rot_deg']:.3f}°)")
        a1.set_title("mean rotation error per bone (in-between frames), best two", fontsize=9)
        a1.set_xticks(np.arange(J))
        a1.set_xticklabels(bone_labels(res), rotation=90, fontsize=max(4, min(7, 400 // max(J, 1))))
        a1.set_xlabel("bone")
        a1.set_ylabel("degrees")
        if ranked:
            a1.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, metadata={"Software": None})
    plt.close(fig)
    write_bytes_atomic(str(path), buf.getvalue())
