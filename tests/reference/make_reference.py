"""Write the reference containers and the frames they decode to (tests/reference/).

Each case encodes one input with the command line (``python -m geoanim encode``)
and decodes the container with the library at the source rate; the container
bytes go to ``<name>.geoanim``, the decoded frames (rotations, translations,
scales) to ``<name>.npz``.  ``tests/test_reference.py`` redoes every case and
compares bit for bit.  Inputs: ``samples/`` and short windows of corpus BVH
files (the first frames of the file, cut from its text), plus one corpus glTF
model; the corpus is found through ``GEOANIM_CORPUS``.

    PYTHONPATH=src python tests/reference/make_reference.py
"""

from __future__ import annotations

import io
import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent.parent
CORPUS = pathlib.Path(os.environ.get("GEOANIM_CORPUS", ROOT.parent / "shared" / "corpus")).resolve()

# name -> (source, frames of the window or None for the whole file, encode flags)
CASES = {
    "walk_smooth": ("samples/walk.bvh", None, ["--step", "4"]),
    "walk_geodesic": ("samples/walk.bvh", None, ["--interp", "geodesic", "--step", "6"]),
    "walk_max_error": ("samples/walk.bvh", None, ["--max-error", "2%"]),
    "walk_max_error_v1": ("samples/walk.bvh", None, ["--max-error", "2%", "--container", "1"]),
    "walk_glb_smooth": ("samples/walk.glb", None, ["--bits", "12", "--step", "4"]),
    "walk_glb_geodesic": ("samples/walk.glb", None, ["--interp", "geodesic", "--objective", "rot"]),
    "games105_walk_smooth": ("corpus:bvh/games-105/walk60.bvh", 90, ["--rate", "0.2"]),
    "cmu_01_01_geodesic": ("corpus:bvh/cmu-cgspeed/01_01.bvh", 120, ["--interp", "geodesic"]),
    "cmu_01_01_max_error": ("corpus:bvh/cmu-cgspeed/01_01.bvh", 120, ["--max-error", "3%", "--error-metric", "pos"]),
    "cesiumman_smooth": ("corpus:gltf/khronos/CesiumMan/glTF-Binary/CesiumMan.glb", None, ["--step", "4"]),
    "riggedsimple_max_error": ("corpus:gltf/khronos/RiggedSimple/glTF-Binary/RiggedSimple.glb", None,
                               ["--max-error", "1", "--error-metric", "rot"]),
}


def corpus_available() -> bool:
    return CORPUS.is_dir()


def bvh_window(data: bytes, frames: int) -> bytes:
    """The BVH text cut to its first ``frames`` motion lines."""
    text = data.decode("utf-8")
    head, motion = text.split("MOTION", 1)
    lines = motion.strip("\r\n").splitlines()
    i = next(k for k, ln in enumerate(lines) if ln.strip().lower().startswith("frame time"))
    out = [ln if not ln.strip().lower().startswith("frames:") else f"Frames: {frames}" for ln in lines[:i + 1]]
    out += lines[i + 1:i + 1 + frames]
    return (head + "MOTION\n" + "\n".join(out) + "\n").encode("utf-8")


def source_file(source: str, frames, folder: pathlib.Path) -> pathlib.Path:
    """The input file of a case (a windowed copy in ``folder`` for a corpus window)."""
    if source.startswith("corpus:"):
        path = CORPUS / source[len("corpus:"):]
    else:
        path = ROOT / source
    if frames is None:
        return path
    out = folder / f"window_{path.stem}_{frames}{path.suffix}"
    out.write_bytes(bvh_window(path.read_bytes(), frames))
    return out


def decoded_frames(blob: bytes) -> dict:
    """The arrays a container decodes to at its source rate."""
    from geoanim.decode import decode_bytes
    clip = decode_bytes(blob)
    out = {"rotations": clip.rotations, "translations": clip.translations}
    if clip.scales is not None:
        out["scales"] = clip.scales
    return {k: np.ascontiguousarray(v, dtype=np.float64) for k, v in out.items()}


def run_case(name: str, folder: pathlib.Path) -> tuple[bytes, dict]:
    """Encode case ``name`` with the command line; returns (container bytes, decoded arrays)."""
    source, frames, flags = CASES[name]
    inp = source_file(source, frames, folder)
    out = folder / f"{name}.geoanim"
    env = dict(os.environ, PYTHONPATH=str(ROOT / "src"))
    p = subprocess.run([sys.executable, "-m", "geoanim", "-q", "encode", str(inp), "-o", str(out), *flags],
                       capture_output=True, env=env, timeout=600)
    if p.returncode != 0:
        raise RuntimeError(f"{name}: geoanim encode exited {p.returncode}: {p.stderr.decode(errors='replace')}")
    blob = out.read_bytes()
    return blob, decoded_frames(blob)


def npz_bytes(arrays: dict) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return buf.getvalue()


def main() -> None:
    if not corpus_available():
        sys.exit(f"corpus not found at {CORPUS} (set GEOANIM_CORPUS)")
    with tempfile.TemporaryDirectory() as tmp:
        for name in CASES:
            blob, arrays = run_case(name, pathlib.Path(tmp))
            (HERE / f"{name}.geoanim").write_bytes(blob)
            np.savez_compressed(HERE / f"{name}.npz", **arrays)
            print(f"{name}: {len(blob)} B, {arrays['rotations'].shape[0]} frames")


if __name__ == "__main__":
    main()
