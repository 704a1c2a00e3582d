"""The one JSON sanitiser (geoanim.jsonio) and the level-batched forward kinematics."""

import json

import numpy as np

from geoanim.core import quaternion as qm
from geoanim.core.kinematics import forward, linear_forward, update_linear_forward
from geoanim.jsonio import DROP, dumps_line, json_ready


def test_json_ready_converts_numpy_and_drops_what_json_cannot_hold():
    x = {"a": np.arange(3), 1: np.float32(0.5), "b": [1.0, float("nan"), np.int64(2), object()],
         "c": np.bool_(True), "d": float("inf"), "e": None}
    assert json_ready(x) == {"a": [0, 1, 2], "1": 0.5, "b": [1.0, 2], "c": True, "e": None}
    assert json_ready(float("nan")) is DROP
    json.dumps(json_ready(x), allow_nan=False)


def test_dumps_line_is_strict_json_with_null_for_nonfinite():
    s = dumps_line({"x": np.array([1.0, np.nan]), "y": (1, 2), "z": b"\x01\xff", "w": {3},
                    "v": float("-inf"), "u": np.float32(2.5)})
    assert "\n" not in s
    assert json.loads(s) == {"x": [1.0, None], "y": [1, 2], "z": "01ff", "w": [3], "v": None, "u": 2.5}


def test_linear_forward_matches_forward_and_updates_a_subtree():
    rng = np.random.default_rng(4)
    parents = np.array([-1, 0, 1, 1, 0, 4])
    M, J = 5, len(parents)
    q = qm.normalize(rng.normal(size=(M, J, 4)))
    t = rng.normal(size=(M, J, 3))
    s = rng.uniform(0.5, 2.0, size=(M, J, 3))
    pos, _, lin = forward(parents, q, t, s)
    lin2, pos2 = linear_forward(parents, q, t, s)
    np.testing.assert_allclose(lin2, lin, atol=1e-12)
    np.testing.assert_allclose(pos2, pos, atol=1e-12)
    q2 = q.copy()
    q2[:, 1] = qm.normalize(rng.normal(size=(M, 4)))
    update_linear_forward(parents, [1, 2, 3], lin2, pos2, q2, t, s)
    want_lin, want_pos = linear_forward(parents, q2, t, s)
    np.testing.assert_array_equal(lin2, want_lin)
    np.testing.assert_array_equal(pos2, want_pos)
    _, pos3 = linear_forward(parents, q, t, None)
    np.testing.assert_allclose(pos3, forward(parents, q, t)[0], atol=1e-12)
