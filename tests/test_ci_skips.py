"""scripts/check_skips.py, CI's guard against quietly skipped tests: a skip outside the opt-in list fails, every
opt-in test exists and the README names it with the switch that runs it."""
import importlib.util
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parent.parent


def load():
    spec = importlib.util.spec_from_file_location("check_skips", ROOT / "scripts" / "check_skips.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def junit(path, cases):
    body = "".join(f'<testcase classname="{c}" name="{n}" time="0.1">'
                   + (f'<skipped type="pytest.skip" message="{m}"/>' if m else "") + "</testcase>"
                   for c, n, m in cases)
    path.write_text(f'<?xml version="1.0"?><testsuites><testsuite name="pytest">{body}</testsuite></testsuites>')
    return str(path)


def test_unlisted_skips_fail_and_opt_in_skips_pass(tmp_path, capsys):
    cs = load()
    ok = junit(tmp_path / "ok.xml", [("tests.test_brax_env", "test_brax_sac_runs", "set FINDJAX_SAC_SMOKE=1"),
                                     ("tests.test_train", "test_tiny_training_end_to_end", None)])
    assert cs.main([ok]) == 0
    bad = junit(tmp_path / "bad.xml", [("tests.test_render", "test_frames[egl]", "no OpenGL backend"),
                                       ("tests.test_train", "test_tiny_training_end_to_end", None)])
    assert cs.main([bad]) == 1
    assert "tests/test_render.py::test_frames skipped and not opt-in: no OpenGL backend" in capsys.readouterr().err
    assert cs.main([junit(tmp_path / "empty.xml", [])]) == 1
    assert cs.main([]) == 2


def test_every_opt_in_test_exists_and_the_readme_names_it():
    cs = load()
    readme = (ROOT / "README.md").read_text()
    for test_id, switch in cs.OPT_IN.items():
        file, name = test_id.split("::")
        assert re.search(rf"^def {name}\(", (ROOT / file).read_text(), re.M), test_id
        assert f"`{test_id}`" in readme and switch in readme, test_id
