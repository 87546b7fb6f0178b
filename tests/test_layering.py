"""The import contracts of docs/design.md §6 hold (``[tool.importlinter]`` in pyproject.toml).

``lint-imports`` runs in a subprocess with this checkout first on the path, so it checks
these files (not an installed copy). Function-level (lazy) imports count: a second test
builds a tiny tree that breaks each contract only inside a function and expects every
contract to fail on it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CONTRACTS = {
    "library-below-app",
    "core-below-tools",
    "light-client",
    "calibration-below-service",
    "app-on-top",
}


def _lint(tree: Path, config: Path) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return subprocess.run(
        [
            sys.executable,
            "-c",
            "from importlinter.cli import lint_imports_command as c; c()",
            str(config),
            "--no-cache",
            "--no-logo",
        ],
        cwd=tree,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def _contracts() -> list[dict]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]


def test_the_contracts_are_the_promised_ones():
    contracts = {c["id"]: c for c in _contracts()}
    assert set(contracts) == CONTRACTS
    assert contracts["library-below-app"]["forbidden_modules"] == [
        "service",
        "calibration",
        "lfd_app",
    ]
    assert set(contracts["core-below-tools"]["source_modules"]) == {
        "lfd_deburr.dmp",
        "lfd_deburr.force_models",
        "lfd_deburr.control",
    }
    for c in contracts.values():  # no contract is weakened by exceptions
        assert not c.get("ignore_imports") and not c.get("allow_indirect_imports")


def test_the_tree_keeps_every_import_contract():
    out = _lint(ROOT, ROOT / "pyproject.toml")
    assert out.returncode == 0, out.stdout + out.stderr
    assert f"Contracts: {len(CONTRACTS)} kept, 0 broken." in out.stdout, out.stdout


def _write(path: Path, text: str = "") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)


LAZY = "def f():\n    import {0}  # noqa\n"


@pytest.mark.parametrize("violation", sorted(CONTRACTS))
def test_a_lazy_import_breaks_its_contract(tmp_path, violation):
    # the same contracts over a toy tree with one import inside a function
    for pkg in (
        "lfd_deburr",
        "lfd_deburr.dmp",
        "lfd_deburr.force_models",
        "lfd_deburr.control",
        "lfd_deburr.training",
        "lfd_deburr.sim",
        "lfd_deburr.reports",
        "service",
        "calibration",
        "lfd_app",
    ):
        _write(tmp_path / pkg.replace(".", "/") / "__init__.py")
    for mod in ("service/client.py", "service/app.py", "calibration/frame.py"):
        _write(tmp_path / mod)
    offender, target = {
        "library-below-app": ("lfd_deburr/cli.py", "service.app"),
        "core-below-tools": ("lfd_deburr/control/factory.py", "lfd_deburr.training"),
        "light-client": ("service/client.py", "service.app"),
        "calibration-below-service": ("calibration/frame.py", "service.app"),
        "app-on-top": ("service/app.py", "lfd_app"),
    }[violation]
    _write(tmp_path / offender, LAZY.format(target))
    config = tmp_path / "pyproject.toml"
    config.write_text((ROOT / "pyproject.toml").read_text())
    out = _lint(tmp_path, config)
    assert out.returncode == 1, out.stdout + out.stderr
    broken = {c["name"] for c in _contracts() if f"{c['name']} BROKEN" in out.stdout}
    expected = {c["name"] for c in _contracts() if c["id"] == violation}
    assert broken == expected, out.stdout
