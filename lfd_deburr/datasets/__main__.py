"""``python -m lfd_deburr.datasets [FOLDER]``: write the manifest JSON Schemas (data/schema/)."""

from lfd_deburr.datasets.manifest import _main

raise SystemExit(_main())
