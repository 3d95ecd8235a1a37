"""Fail CI on a skipped test that is not opt-in: ``python scripts/check_skips.py JUNIT.xml``.

Reads the JUnit XML of a pytest run (``--junitxml``) and exits 1, naming them, if any skipped test is not in
OPT_IN (the README lists the same tests, the command that runs each and why it is off by default), or if the
file holds no test at all. A test that skips for a missing system dependency (OpenGL for the renderer, an extra
that CI installs) therefore fails CI instead of passing it quietly.
"""
from __future__ import annotations

import sys
import xml.etree.ElementTree as ET

# test id (file::name, parametrisations included) -> what turns it on
OPT_IN = {
    "tests/test_brax_env.py::test_brax_sac_runs": "FINDJAX_SAC_SMOKE=1",
    "tests/test_brax_env.py::test_sac_baseline_script_runs_on_the_multi_task_env": "FINDJAX_SAC_SMOKE=1",
    "tests/test_sharding.py::test_four_devices_equal_one_device_before_learning": "FINDJAX_SHARDING_FULL=1",
    "tests/test_async_loop.py::test_sim_env_side_single_robot_run": "FINDJAX_SLOW_TESTS=1",
    "tests/test_language.py::test_recompute_matches_shipped_file": 'pip install -e ".[language]"',
    "tests/test_expert_eval.py::test_scripted_expert_clears_the_per_task_bar": "FINDJAX_EXPERT_BAR=1",
    "tests/test_workspace_warp.py::test_budgets_are_sized_from_the_scene": 'pip install -e ".[warp]"',
    "tests/test_workspace_warp.py::test_warp_tracks_the_jax_path_and_reports_no_overflow": 'pip install -e ".[warp]"',
    "tests/test_workspace_warp.py::test_contact_overflow_is_counted_and_undone": 'pip install -e ".[warp]"',
    "tests/test_workspace_warp.py::test_restart_on_warp_touches_only_selected_workspaces": 'pip install -e ".[warp]"',
    "tests/test_lerobot.py::test_cross_check_with_the_real_lerobot": "pip install lerobot",
}


def skipped_tests(path: str) -> tuple[int, list[tuple[str, str]]]:
    """(number of test cases, [(test id, skip message)]) of a JUnit XML file written by pytest."""
    root = ET.parse(path).getroot()
    cases = list(root.iter("testcase"))
    out = []
    for c in cases:
        sk = c.find("skipped")
        if sk is None:
            continue
        mod = c.get("classname", "").split(".")
        file = "/".join(mod) + ".py" if mod and mod[0] else c.get("file", "?")
        out.append((f"{file}::{c.get('name', '?').split('[')[0]}", sk.get("message", "")))
    return len(cases), out


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print("usage: python scripts/check_skips.py JUNIT.xml", file=sys.stderr)
        return 2
    n, skipped = skipped_tests(argv[0])
    if n == 0:
        print(f"check_skips: {argv[0]} holds no test case", file=sys.stderr)
        return 1
    bad = [(t, m) for t, m in skipped if t not in OPT_IN]
    for t, m in skipped:
        if t in OPT_IN:
            print(f"opt-in, skipped: {t} ({OPT_IN[t]})")
    if bad:
        for t, m in bad:
            print(f"check_skips: {t} skipped and not opt-in: {m}", file=sys.stderr)
        return 1
    print(f"check_skips: {n} tests, {len(skipped)} skipped, all opt-in")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
