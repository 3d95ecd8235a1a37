"""Where a test run's JAX time went, from the files ``FINDJAX_COMPILE_LOG=DIR python -m pytest`` writes
(tests/conftest.py: one ``DIR/<worker>.tsv`` per test process, a row per jax tracing / lowering / compilation
message with the test it happened in).

    python scripts/compile_log_summary.py DIR [--top N] [--min-s S]

Prints the seconds of tracing, lowering to MLIR and XLA compilation per test file and in total, then the N
longest single steps (default 25) and how many XLA compilations took at least S seconds (default 5). Time spent
in subprocesses a test starts (test_sharding's worker, the SIGKILL test's training process) is not in the log.
"""
from __future__ import annotations

import argparse
import collections
import pathlib
import re
import sys

_PAT = re.compile(r"Finished (tracing|jaxpr to MLIR module conversion|XLA compilation of) (.*?) in ([0-9.e+-]+) sec")
_KIND = {"tracing": "trace", "jaxpr to MLIR module conversion": "lower", "XLA compilation of": "compile"}


def read(log_dir: pathlib.Path):
    """(worker, test node id, kind, program, seconds) for every timing row of every ``*.tsv`` in ``log_dir``."""
    files = sorted(log_dir.glob("*.tsv"))
    if not files:
        raise SystemExit(f"compile_log_summary: no .tsv files in {log_dir} (run pytest with FINDJAX_COMPILE_LOG={log_dir})")
    for f in files:
        for line in f.read_text().splitlines():
            parts = line.split("\t")
            if len(parts) < 3:
                continue
            m = _PAT.match(parts[2])
            if m:
                yield f.stem, parts[1], _KIND[m.group(1)], m.group(2), float(m.group(3))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log_dir", type=pathlib.Path)
    p.add_argument("--top", type=int, default=25, help="longest single steps to list")
    p.add_argument("--min-s", type=float, default=5.0, help="count the XLA compilations of at least this many s")
    a = p.parse_args(argv)
    rows = list(read(a.log_dir))
    per_file: dict[str, collections.Counter] = collections.defaultdict(collections.Counter)
    for _, test, kind, _, s in rows:
        per_file[test.split("::")[0]][kind] += s
    total = collections.Counter()
    print(f"{'test file':45s} {'trace':>8s} {'lower':>8s} {'compile':>8s} {'sum':>8s}")
    for name, c in sorted(per_file.items(), key=lambda kv: -sum(kv[1].values())):
        total.update(c)
        print(f"{name:45s} {c['trace']:8.1f} {c['lower']:8.1f} {c['compile']:8.1f} {sum(c.values()):8.1f}")
    print(f"{'total':45s} {total['trace']:8.1f} {total['lower']:8.1f} {total['compile']:8.1f} "
          f"{sum(total.values()):8.1f}")
    long = [r for r in rows if r[2] == "compile" and r[4] >= a.min_s]
    print(f"\n{len(long)} XLA compilations of >= {a.min_s:g} s ({sum(r[4] for r in long):.1f} s); "
          f"the {a.top} longest steps:")
    for worker, test, kind, prog, s in sorted(rows, key=lambda r: -r[4])[:a.top]:
        print(f"{s:7.1f} {kind:7s} {worker:5s} {prog[:40]:40s} {test}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
