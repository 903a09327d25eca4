"""Packaging: one version (``dronecast.__version__``, which pyproject reads), ``dronecast --version``
without the heavy imports, the PEP 561 marker and the licence shipped, the extras; and conftest's
DRONECAST_NO_SKIPS=1, under which a skip fails the run."""

from __future__ import annotations

import re
import subprocess
import sys
import tomllib
from pathlib import Path

import dronecast

pytest_plugins = ["pytester"]

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())


def test_the_version_is_written_once():
    project = PYPROJECT["project"]
    assert "version" not in project and "version" in project["dynamic"]
    assert PYPROJECT["tool"]["setuptools"]["dynamic"]["version"] == {"attr": "dronecast.version.__version__"}
    assert re.fullmatch(r"\d+\.\d+\.\d+", dronecast.__version__)


def test_version_answers_without_torch_or_numba():
    code = (
        "import sys\n"
        "from dronecast.cli import main\n"
        "try:\n"
        "    main(['--version'])\n"
        "except SystemExit as exc:\n"
        "    print(exc.code)\n"
        "print(sorted(m for m in ('torch', 'numba', 'matplotlib') if m in sys.modules))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [f"dronecast {dronecast.__version__}", "0", "[]"]


def test_the_typing_marker_and_the_licence_are_shipped():
    assert (REPO / "src" / "dronecast" / "py.typed").is_file()
    assert "py.typed" in PYPROJECT["tool"]["setuptools"]["package-data"]["dronecast"]
    licence = (REPO / "LICENSE").read_text()
    assert "Apache License" in licence and "Version 2.0, January 2004" in licence
    assert "END OF TERMS AND CONDITIONS" in licence  # the full text, not a notice
    project = PYPROJECT["project"]
    assert project["license"] == "Apache-2.0" and project["license-files"] == ["LICENSE"]
    # a license expression with license-files needs setuptools 77 (PEP 639), which also rejects
    # "License ::" classifiers beside the expression
    assert "setuptools>=77" in PYPROJECT["build-system"]["requires"]
    assert not [c for c in project["classifiers"] if c.startswith("License ::")]


def test_the_extras():
    extras = PYPROJECT["project"]["optional-dependencies"]
    names = {key: {re.split(r"[<>=!~\[; ]", req)[0] for req in reqs} for key, reqs in extras.items()}
    assert {"onnx", "onnxscript", "onnxruntime"} <= names["export"]  # examples/run_onnx.py runs onnxruntime
    assert "ruff" in names["lint"] and "ruff" not in names["test"]
    assert "pytest" in names["test"] and "dronecast[export]" in extras["test"]  # test_export.py


SKIPPING = """
import pytest

def test_runs():
    pass

def test_needs_what_is_missing():
    pytest.skip("no such data here")
"""


def _conftest(pytester) -> None:
    pytester.makeconftest((REPO / "tests" / "conftest.py").read_text())


def test_a_skip_passes_a_plain_run(pytester, monkeypatch):
    monkeypatch.delenv("DRONECAST_NO_SKIPS", raising=False)
    _conftest(pytester)
    pytester.makepyfile(SKIPPING)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(passed=1, skipped=1)
    assert result.ret == 0


def test_a_skip_fails_a_no_skips_run(pytester, monkeypatch):
    monkeypatch.setenv("DRONECAST_NO_SKIPS", "1")
    _conftest(pytester)
    pytester.makepyfile(SKIPPING)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    result.assert_outcomes(passed=1, skipped=1)  # the tests ran to the end
    assert result.ret == 1
    result.stdout.fnmatch_lines(["*DRONECAST_NO_SKIPS=1: 1 skip(s), which fail this run*",
                                 "SKIPPED *test_needs_what_is_missing: Skipped: no such data here"])


def test_a_module_skipped_at_collection_fails_a_no_skips_run(pytester, monkeypatch):
    monkeypatch.setenv("DRONECAST_NO_SKIPS", "1")
    _conftest(pytester)
    pytester.makepyfile('import pytest\n\npytest.importorskip("no_such_module_here")\n\ndef test_x():\n    pass\n')
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider")
    assert result.ret == 1
    result.stdout.fnmatch_lines(["SKIPPED *: could not import 'no_such_module_here'*"])
