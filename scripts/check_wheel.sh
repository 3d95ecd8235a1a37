#!/usr/bin/env bash
# The built wheel works away from the checkout: build it, install it (with only the core dependencies) into a
# fresh venv in a temporary folder, then load the scene and step it there. Used by .ci/run.
set -euo pipefail
top=$(cd "$(dirname "$0")/.." && pwd)
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
python3 -m pip wheel -q --no-deps -w "$tmp/dist" "$top"
python3 -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q -c "$top/constraints.txt" "$tmp"/dist/findjax-*.whl
echo "core install: $("$tmp/venv/bin/python" -m pip list --format=freeze | wc -l) packages, $(du -sh "$tmp/venv" | cut -f1) venv"
cd "$tmp"
"$tmp/venv/bin/python" - <<'PY'
import importlib.metadata as md
import pathlib

import findjax
from findjax.sim.workspace import SCENE_XML, Workspace
from findjax.sim.layouts import sample_layout
import jax
import numpy as np

here = pathlib.Path(findjax.__file__).resolve()
assert "site-packages" in str(here), f"findjax imported from {here}, not from the installed wheel"
assert SCENE_XML.is_file(), f"the wheel has no scene at {SCENE_XML}"
for extra in ("brax", "flax", "optax"):
    try:
        md.version(extra)
    except md.PackageNotFoundError:
        pass
    else:
        raise SystemExit(f"the core install pulled {extra}: it belongs to an optional extra")
ws = Workspace()
s = ws.init(sample_layout(jax.random.PRNGKey(0)))
z0 = np.asarray(ws.scene_state(s))
for _ in range(3):
    s = ws.step(s, s.last_action)
z1 = np.asarray(ws.scene_state(s))
assert np.all(np.isfinite(z1)) and z1.shape == z0.shape
print(f"wheel ok: findjax {md.version('findjax')} from {here.parent}, scene {SCENE_XML.name}, 3 steps, z {z1.shape}")
PY
