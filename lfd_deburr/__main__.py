"""``python -m lfd_deburr`` runs the ``lfd-deburr`` command."""

from lfd_deburr.cli import app

if __name__ == "__main__":  # not when a spawned worker process imports this module
    app()
