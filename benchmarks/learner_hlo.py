"""Kernels per critic update: the optimized HLO of bench_learner's findjax and flax update calls, each while-loop
body's top-level instructions counted by opcode (on a GPU each fusion, custom call, sort, ... is one launch).

    python benchmarks/learner_hlo.py --out $OUT      # writes $OUT/hlo_{findjax,flax}.txt and prints the counts
"""
from __future__ import annotations

import collections
import os
import re
import sys

OUT = sys.argv[sys.argv.index("--out") + 1] if "--out" in sys.argv else "/tmp"
sys.argv = [sys.argv[0], "--unrolls", "1"]
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import jax  # noqa: E402

import bench_learner as bl  # noqa: E402

FREE = {"parameter", "get-tuple-element", "tuple", "constant", "bitcast"}


def computations(txt):
    comps, cur = {}, None
    for line in txt.splitlines():
        m = re.match(r"^(ENTRY )?%?([\w.\-]+) .*\{$", line)
        if m:
            cur = m.group(2)
            comps[cur] = []
        elif line.startswith("}"):
            cur = None
        elif cur:
            comps[cur].append(line)
    return comps


def report(name, txt):
    comps = computations(txt)
    bodies = set()
    for lines in comps.values():
        for ln in lines:
            m = re.search(r" while\(.*body=%?([\w.\-]+)", ln)
            if m:
                bodies.add(m.group(1))
    print(f"== {name}: {len(bodies)} while bodies")
    for b in sorted(bodies, key=lambda c: -len(comps.get(c, [])))[:4]:  # the largest: the UTD scan's body
        ops = collections.Counter()
        for ln in comps.get(b, []):
            m = re.match(r"\s+(?:ROOT )?\S+ = .*? ([a-z][\w\-]*)\(", ln)
            if m:
                ops[m.group(1)] += 1
        launches = sum(v for k, v in ops.items() if k not in FREE)
        print(f"  {b}: {launches} non-trivial top-level ops", dict(ops.most_common(12)))


def main():
    learner, upd = bl.ours_update_fn(1)
    st = jax.jit(learner.init)(jax.random.PRNGKey(0), bl.HP)
    ours = jax.jit(lambda s, k: upd(s, k, bl.HP))
    f_init, f_update = bl.build_flax(1)
    fst = jax.jit(f_init)(jax.random.PRNGKey(0))
    os.makedirs(OUT, exist_ok=True)
    for name, fn, s in (("findjax", ours, st), ("flax", jax.jit(f_update), fst)):
        txt = fn.lower(s, jax.random.PRNGKey(1)).compile().as_text()
        with open(os.path.join(OUT, f"hlo_{name}.txt"), "w") as f:
            f.write(txt)
        report(name, txt)


if __name__ == "__main__":
    main()
