"""``python -m lfd_deburr`` runs the ``lfd-deburr`` command."""

from lfd_deburr.cli import app

app()
