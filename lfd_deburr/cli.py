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
    out: Path = typer.Option(Path("demo-out"), help="output folder: index.html, reports/, "
                             "demo.json (replaced on every run)"),
    workpiece: list[str] = typer.Option(None, "--workpiece", help="workpiece(s) to machine "
                                        "(default: all five of thesis ch. 7)"),
    process: list[str] = typer.Option(None, "--process", help="process(es), by policy name "
                                      "(default: none, dmp-l, dmp-al and the baselines)"),
    length: float = typer.Option(None, min=2.0, max=200.0,
                                 help="shorten every workpiece to this length (mm)"),
    seed: int = typer.Option(0, help="simulator seed"),
) -> None:
    """The end-to-end demo: service, uploads, training, WebSocket sessions, batch reports."""
    # App layer: the demo drives the service, which the library proper never imports.
    from service.demo import run_demo
    from lfd_deburr.sim.experiment import PROCESSES, WORKPIECES

    workpieces = workpiece or list(WORKPIECES)
    processes = process or list(PROCESSES)
    for field, names, known in (("--workpiece", workpieces, WORKPIECES),
                                ("--process", processes, PROCESSES)):
        unknown = [n for n in names if n not in known]
        if unknown:
            typer.echo(f"error: {field}: unknown {', '.join(unknown)}; choose from "
                       f"{', '.join(known)}", err=True)
            raise typer.Exit(2)
    processes = ["none", *[p for p in processes if p != "none"]]  # SGP is the base column
    run_demo(out=out, workpieces=workpieces, processes=processes, length=length, seed=seed)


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
