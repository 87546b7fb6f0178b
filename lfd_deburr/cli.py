"""The ``lfd-deburr`` command.

Each sub-command lives beside the code it drives (``lfd_deburr/<part>/cli.py`` or here when
it is small) and is registered on :data:`app` below.
"""

from __future__ import annotations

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


def main() -> None:  # pragma: no cover - console entry point
    app()
