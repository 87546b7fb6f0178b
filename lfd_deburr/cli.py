"""The ``lfd-deburr`` command.

Each sub-command lives beside the code it drives (``lfd_deburr/<part>/cli.py`` or here when
it is small) and is registered on :data:`app` below.
"""

from __future__ import annotations

from pathlib import Path

import typer

app = typer.Typer(
    name="lfd-deburr",
    help="Learning-from-demonstration trajectory compensation for robotic deburring.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _main() -> None:
    """Units everywhere: mm, deg, N, N·m, s (DESIGN §3)."""


@app.command("demo")
def demo(
    out: Path = typer.Option(None, help="folder for demo.json (the figures per process)"),
    seed: int = typer.Option(0, help="simulator seed"),
) -> None:
    """Run the demo: DMP, force model and DMP-L/DMP-AL closing the loop in the simulator."""
    from lfd_deburr.demo import run_demo

    run_demo(out=out, seed=seed)


def _register_calibrate() -> None:
    # `calibrate` lives in the calibration package, which depends on lfd_deburr (DESIGN §6).
    # Only this app-layer module imports it, inside a function, never the library proper.
    from calibration.cli import app as calibrate_app

    app.add_typer(calibrate_app, name="calibrate")


_register_calibrate()

from lfd_deburr.sim.cli import simulate  # noqa: E402  (sub-commands register after the app)

app.command("simulate")(simulate)

from lfd_deburr.reports.cli import report  # noqa: E402

app.command("report")(report)

from lfd_deburr.training.cli import inspect, train  # noqa: E402

app.command("train")(train)
app.command("inspect")(inspect)


def _register_service() -> None:
    # `serve` and `keys` live in the service package, which sits above the library
    # (DESIGN §6): imported here, inside a function, never by the library proper.
    from service.cli import keys_app, serve

    app.command("serve")(serve)
    app.add_typer(keys_app, name="keys")


_register_service()


def main() -> None:  # pragma: no cover - console entry point
    app()
