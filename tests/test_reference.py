"""The reference containers in tests/reference/ are reproduced bit for bit.

Every case of ``tests/reference/make_reference.py`` is encoded again with the
command line; the container must equal the committed bytes and decode to the
committed frames exactly (same float64 bits).  Regenerate the references only
for an intended change of output:
``PYTHONPATH=src python tests/reference/make_reference.py``.
"""

import importlib.util
import pathlib

import numpy as np
import pytest

HERE = pathlib.Path(__file__).resolve().parent / "reference"
_spec = importlib.util.spec_from_file_location("make_reference", HERE / "make_reference.py")
ref = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(ref)


@pytest.mark.parametrize("name", sorted(ref.CASES))
def test_reference_container_and_frames(name, tmp_path):
    source = ref.CASES[name][0]
    if source.startswith("corpus:") and not ref.corpus_available():
        pytest.skip(f"corpus not found at {ref.CORPUS} (set GEOANIM_CORPUS to the shared corpus folder)")
    blob, arrays = ref.run_case(name, tmp_path)
    expected = (HERE / f"{name}.geoanim").read_bytes()
    assert blob == expected, f"{name}: container differs from the reference ({len(blob)} B vs {len(expected)} B)"
    with np.load(HERE / f"{name}.npz") as want:
        assert sorted(want.files) == sorted(arrays)
        for key in want.files:
            got = arrays[key]
            assert got.shape == want[key].shape, key
            assert got.tobytes() == want[key].tobytes(), f"{name}: decoded {key} differ"


def test_reference_decode_of_committed_containers():
    """Decoding the committed containers (no encoder run) gives the committed frames."""
    for name in sorted(ref.CASES):
        arrays = ref.decoded_frames((HERE / f"{name}.geoanim").read_bytes())
        with np.load(HERE / f"{name}.npz") as want:
            for key in want.files:
                assert arrays[key].tobytes() == want[key].tobytes(), f"{name}: {key}"
