"""mypy's allow-list in pyproject.toml only shrinks: every module on it still fails.

The list (the ``[[tool.mypy.overrides]]`` with ``ignore_errors = true``) exempts modules
that mypy still finds errors in; ``scripts/test.sh`` runs mypy over every package with it.
Here mypy runs once with the list's exemption lifted: a listed module it no longer finds
an error in must leave the list, so a fix cannot be undone unnoticed.
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

mypy_api = pytest.importorskip("mypy.api", reason="mypy is a test extra")

ROOT = Path(__file__).resolve().parent.parent


def _allow_list(config: dict) -> list[str]:
    for override in config["tool"]["mypy"].get("overrides", []):
        if override.get("ignore_errors"):
            return list(override["module"])
    return []


def _module(path: str) -> str:
    name = path.removesuffix(".py").replace("/", ".")
    return name.removesuffix(".__init__")


def test_every_module_on_the_allow_list_still_fails(tmp_path, monkeypatch):
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    listed = _allow_list(pyproject)
    assert listed, "no allow-list found in pyproject.toml [[tool.mypy.overrides]]"
    assert listed == sorted(listed), "keep the allow-list sorted"
    assert not any(m.endswith("*") for m in listed), "list modules one by one"

    # the same settings as INI, the allow-list's override left out
    mypy = pyproject["tool"]["mypy"]

    def ini(options: dict) -> str:
        out = []
        for key, value in options.items():
            if key in ("overrides", "module"):
                continue
            if isinstance(value, bool):
                value = str(value).lower()
            elif isinstance(value, list):
                value = ", ".join(value)
            out.append(f"{key} = {value}")
        return "\n".join(out)

    sections = ["[mypy]", ini(mypy)]
    for override in mypy["overrides"]:
        if override.get("ignore_errors"):
            continue
        sections += [f"[mypy-{','.join(override['module'])}]", ini(override)]
    config = tmp_path / "mypy.ini"
    config.write_text("\n".join(sections) + "\n")

    monkeypatch.chdir(ROOT)  # mypy finds the packages from the working directory
    # a cache of its own (the options differ from the main run's), kept between runs
    cache = ROOT / ".mypy_cache" / "allow-list"
    stdout, stderr, _ = mypy_api.run(
        ["--config-file", str(config), "--cache-dir", str(cache), "--no-error-summary"]
    )
    assert "error: " not in stderr, stderr
    failing = {_module(line.split(":", 1)[0]) for line in stdout.splitlines() if ": error:" in line}
    assert failing, stdout  # mypy ran and found the listed modules' errors
    passing = [m for m in listed if m not in failing]
    assert not passing, (
        f"mypy finds no error in {passing}: delete them from the allow-list in pyproject.toml"
    )
    unlisted = sorted(failing - set(listed))
    assert not unlisted, f"errors outside the allow-list (run mypy): {unlisted}"
