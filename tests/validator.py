"""Run the Khronos glTF-Validator (npm package, through node) on bytes.

``validate(data)`` returns the validator's report as a dict (``report["issues"]
["numErrors"]`` etc.).  ``validate_many([data, ...])`` validates several files
in one node process.  When node or the package is missing the calling test is
skipped with the reason, unless ``GEOANIM_REQUIRE_CLIENTS=1`` is set: then it
fails.  The package location can be changed with ``GLTF_VALIDATOR_JS``.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess

import pytest

PACKAGE = os.environ.get("GLTF_VALIDATOR_JS") or os.path.join(
    os.environ.get("GEOANIM_TOOLS", "/opt/geoanim-tools"), "node_modules", "gltf-validator")  # as .ci/run

_SCRIPT = r"""
const v = require(process.argv[1]);
let input = '';
process.stdin.setEncoding('utf8');
process.stdin.on('data', (c) => { input += c; });
process.stdin.on('end', async () => {
  const items = JSON.parse(input);
  const out = [];
  for (const it of items) {
    const bytes = new Uint8Array(Buffer.from(it.data, 'base64'));
    try {
      const r = await v.validateBytes(bytes, {uri: it.uri, maxIssues: 200,
        externalResourceFunction: (uri) => Promise.reject('external resources are not allowed: ' + uri)});
      out.push(r);
    } catch (e) {
      out.push({validatorFailure: String(e)});
    }
  }
  process.stdout.write(JSON.stringify(out));
});
"""


def _unavailable(reason: str):
    if os.environ.get("GEOANIM_REQUIRE_CLIENTS") == "1":
        pytest.fail(f"glTF-Validator required (GEOANIM_REQUIRE_CLIENTS=1) but {reason}")
    pytest.skip(f"glTF-Validator not available: {reason}; GEOANIM_REQUIRE_CLIENTS=1 makes this a"
                " failure")


def available() -> str | None:
    """None when the validator can run, else the reason it cannot."""
    if shutil.which("node") is None:
        return "node is not on PATH"
    if not os.path.isfile(os.path.join(PACKAGE, "package.json")):
        return (f"npm package gltf-validator not found at {PACKAGE} (install it with"
                " `npm install gltf-validator` in $GEOANIM_TOOLS, default /opt/geoanim-tools,"
                " or set GLTF_VALIDATOR_JS to the package folder)")
    return None


def validate_many(blobs, uris=None) -> list:
    """Validator reports (dicts) for a list of glTF/GLB byte strings."""
    reason = available()
    if reason:
        _unavailable(reason)
    uris = uris or [f"file{i}" for i in range(len(blobs))]
    payload = json.dumps([{"uri": u, "data": base64.b64encode(b).decode("ascii")}
                          for u, b in zip(uris, blobs)])
    p = subprocess.run(["node", "-e", _SCRIPT, PACKAGE], input=payload.encode(),
                       capture_output=True, timeout=300)
    if p.returncode != 0:
        raise AssertionError(f"glTF-Validator run failed ({p.returncode}): "
                             f"{p.stderr.decode(errors='replace')[:2000]}")
    reports = json.loads(p.stdout)
    for r in reports:
        if "validatorFailure" in r:
            raise AssertionError(f"glTF-Validator could not read the file: {r['validatorFailure']}")
    return reports


def validate(data: bytes, uri: str = "file") -> dict:
    """The validator's report for one glTF/GLB byte string."""
    return validate_many([data], [uri])[0]


def errors(report: dict) -> list:
    """The error messages (severity 0) of a report, as 'CODE pointer: message' strings."""
    return [f"{m['code']} {m.get('pointer', '')}: {m['message']}"
            for m in report["issues"]["messages"] if m["severity"] == 0]
