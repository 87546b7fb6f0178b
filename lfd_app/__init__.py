"""The ``lfd-deburr`` command-line application (docs/design.md §6).

The application layer: it may import the library (:mod:`lfd_deburr`), the service and the
calibration package; none of them imports it. :mod:`lfd_app.cli` is the root command, each
other module one or two sub-commands (imported only when they run).
"""
