"""With CI or REFTRI_REQUIRE_TOOLS set, the suite cannot pass by skipping (issue #14 item 6)."""
import os
import subprocess
import sys
import textwrap
from pathlib import Path

HERE = Path(__file__).resolve().parent


def run_pytest(tmp_path, env_extra, body):
    test = tmp_path / "test_probe.py"
    test.write_text(textwrap.dedent(body))
    (tmp_path / "conftest.py").write_text((HERE / "conftest.py").read_text())
    env = {k: v for k, v in os.environ.items() if k not in ("CI", "REFTRI_REQUIRE_TOOLS")}
    env.update(env_extra)
    return subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(test)],
                          capture_output=True, text=True, cwd=tmp_path, env=env, timeout=120)


SKIPPING = """
    import pytest
    def test_needs_a_tool():
        pytest.skip("some tool is not installed")
    def test_fine():
        assert True
"""


def test_a_skip_passes_without_the_flag(tmp_path):
    r = run_pytest(tmp_path, {}, SKIPPING)
    assert r.returncode == 0 and "1 skipped" in r.stdout, r.stdout


def test_a_skip_fails_with_the_flag(tmp_path):
    r = run_pytest(tmp_path, {"REFTRI_REQUIRE_TOOLS": "1"}, SKIPPING)
    assert r.returncode == 1 and "1 failed" in r.stdout and "does not allow" in r.stdout, r.stdout


def test_a_module_level_skip_fails_with_ci_set(tmp_path):
    r = run_pytest(tmp_path, {"CI": "true"}, """
        import pytest
        pytest.skip("LIGGGHTS is not installed", allow_module_level=True)
        def test_x():
            pass
    """)
    assert r.returncode != 0, r.stdout
