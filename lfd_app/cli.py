"""The ``lfd-deburr`` command.

Each sub-command lives in a module of this package (``lfd_app/<command>.py``), in the
service's or calibration's own ``cli`` module, or here when it is small, and is registered on
:data:`app` below by module name: a sub-command's module (and whatever it pulls in:
scikit-learn, SciPy, Open3D, the service) is imported only when that sub-command runs or
prints its own help, so ``lfd-deburr --help`` starts at once.
"""

from __future__ import annotations

import importlib
from pathlib import Path

import click
import typer
from typer.core import TyperGroup

#: Lazily loaded sub-commands: name -> (module, attribute, "command" | "group", short help).
#: The short help is what ``lfd-deburr --help`` lists without importing the module; a test
#: keeps it equal to the command's own.
LAZY_COMMANDS = {
    "simulate": (
        "lfd_app.simulate",
        "simulate",
        "command",
        "Machine a profile in the simulated cell and write a deflection dataset folder.",
    ),
    "report": (
        "lfd_app.report",
        "report",
        "command",
        "Form-error report of labelled scans: report.html, report.json, report.csv, report-long.csv (mm, deg).",
    ),
    "train": (
        "lfd_app.train",
        "train",
        "command",
        "Train DMP-L/DMP-AL compensation models from deflection datasets (docs/design.md §4.4–4.5).",
    ),
    "inspect": (
        "lfd_app.train",
        "inspect",
        "command",
        "Print a model artifact's summary; optionally plot its curves (thesis Figs. 7.1/7.2).",
    ),
    "bridge": (
        "lfd_app.cell",
        "bridge_app",
        "group",
        "Bridge a robot controller (KUKA RSI, ABB EGM) and an F/T sensor to a policy.",
    ),
    "cell-sim": (
        "lfd_app.cell",
        "cell_sim",
        "command",
        "Run the simulated plant: a fake controller + F/T sensor over UDP, or passes via --service.",
    ),
    # `serve`, `keys` and `calibrate` live in the service and calibration packages
    # (docs/design.md §6): named here, imported only when run.
    "serve": (
        "service.cli",
        "serve",
        "command",
        "Run the HTTP/WebSocket service (uvicorn; uvloop and httptools where available).",
    ),
    "worker": (
        "service.cli",
        "worker",
        "command",
        "Run training and report jobs from the task engine's queues (PostgreSQL).",
    ),
    "calibrate": (
        "calibration.cli",
        "app",
        "group",
        "Cell calibration: F/T bias and tool gravity, tool-tip offset, workpiece frame. "
        "Writes a calibration profile (TOML). Units: mm, deg, N, N·m, kg.",
    ),
    "keys": (
        "service.cli",
        "keys_app",
        "group",
        "Create, list and revoke API keys (stored hashed).",
    ),
}


def load_command(name: str) -> click.Command:
    """The real click command of lazy sub-command ``name`` (imports its module)."""
    module, attr, kind, _ = LAZY_COMMANDS[name]
    target = getattr(importlib.import_module(module), attr)
    if kind == "group":
        cmd = typer.main.get_command(target)
    else:
        holder = typer.Typer(
            add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None
        )
        holder.command(name)(target)
        cmd = typer.main.get_command(holder)
    cmd.name = name
    return cmd


class _LazyCommand(click.Command):
    """A placeholder listed by the root help; it becomes the real command when invoked."""

    def __init__(self, name: str, short_help: str):
        super().__init__(
            name,
            short_help=short_help,
            help=short_help,
            add_help_option=False,
            context_settings={"ignore_unknown_options": True},
        )

    def make_context(self, info_name, args, parent=None, **extra):
        # click's Group.invoke runs ``sub_ctx.command``: hand it the real command's context.
        return load_command(self.name).make_context(info_name, args, parent=parent, **extra)


class _LazyGroup(TyperGroup):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        for name, (_, _, _, short_help) in LAZY_COMMANDS.items():
            self.add_command(_LazyCommand(name, short_help), name)


app = typer.Typer(
    cls=_LazyGroup,
    name="lfd-deburr",
    help="Learning-from-demonstration trajectory compensation for robotic deburring.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    # help text is printed as written: rich markup would eat "[bridge]" or "[default: …]"
    rich_markup_mode=None,
)


@app.callback()
def _main() -> None:
    """Units everywhere: mm, deg, N, N·m, s (docs/design.md §3)."""


@app.command("demo")
def demo(
    out: Path = typer.Option(
        Path("demo-out"),
        help="output folder: index.html, reports/, demo.json (replaced on every run)",
    ),
    workpiece: list[str] = typer.Option(
        None, "--workpiece", help="workpiece(s) to machine (default: all five of thesis ch. 7)"
    ),
    process: list[str] = typer.Option(
        None,
        "--process",
        help="process(es), by policy name (default: none, dmp-l, dmp-al and the baselines)",
    ),
    length: float = typer.Option(
        None, min=2.0, max=200.0, help="shorten every workpiece to this length (mm)"
    ),
    seed: int = typer.Option(0, help="simulator seed"),
    port: int = typer.Option(
        None, min=1, max=65535, help="port of the demo's service on 127.0.0.1 (default: a free one)"
    ),
    data_dir: Path = typer.Option(
        None,
        "--data-dir",
        help="the service's data directory, kept after the run (default: a fresh one in OUT/work)",
    ),
    passes: int = typer.Option(
        None,
        min=1,
        max=50,
        help="learning across passes instead: machine one part N times on the learning cell "
        "with refine and iterate through the service; the page plots error vs pass",
    ),
    start_timeout: float = typer.Option(
        300.0,
        min=0.01,
        envvar="LFD_DEMO_START_TIMEOUT",
        help="how long to wait for the demo's service to start (s); a loaded machine needs more",
    ),
    job_timeout: float = typer.Option(
        1800.0,
        min=0.01,
        envvar="LFD_DEMO_JOB_TIMEOUT",
        help="how long to wait for each training or report job (s)",
    ),
) -> None:
    """The end-to-end demo: service, uploads, training, WebSocket sessions, batch reports."""
    from service.demo import DemoError

    try:
        _demo(
            out,
            workpiece,
            process,
            length,
            seed,
            port,
            data_dir,
            passes,
            start_timeout,
            job_timeout,
        )
    except DemoError as e:  # one line, not a traceback
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from None


def _demo(
    out, workpiece, process, length, seed, port, data_dir, passes, start_timeout, job_timeout
):
    timeouts = {"start_timeout": start_timeout, "job_timeout": job_timeout}
    # The demo drives the service: imported here, when it runs, to keep --help light.
    if passes is not None:
        if workpiece or process:
            typer.echo(
                "error: --passes machines one straight part: no --workpiece/--process", err=True
            )
            raise typer.Exit(2)
        from service.demo_passes import run_passes_demo

        run_passes_demo(
            out=out,
            passes=passes,
            length=length,
            seed=seed,
            port=port,
            data_dir=data_dir,
            **timeouts,
        )
        return
    from lfd_deburr.sim.experiment import PROCESSES, WORKPIECES
    from service.demo import run_demo

    workpieces = workpiece or list(WORKPIECES)
    processes = process or list(PROCESSES)
    for field, names, known in (
        ("--workpiece", workpieces, WORKPIECES),
        ("--process", processes, PROCESSES),
    ):
        unknown = [n for n in names if n not in known]
        if unknown:
            typer.echo(
                f"error: {field}: unknown {', '.join(unknown)}; choose from {', '.join(known)}",
                err=True,
            )
            raise typer.Exit(2)
    processes = ["none", *[p for p in processes if p != "none"]]  # SGP is the base column
    run_demo(
        out=out,
        workpieces=workpieces,
        processes=processes,
        length=length,
        seed=seed,
        port=port,
        data_dir=data_dir,
        **timeouts,
    )


def main() -> None:  # pragma: no cover - console entry point
    app()
