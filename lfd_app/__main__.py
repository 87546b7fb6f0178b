"""``python -m lfd_app`` runs the ``lfd-deburr`` command."""

from lfd_app.cli import app

if __name__ == "__main__":  # not when a spawned worker process imports this module
    app()
