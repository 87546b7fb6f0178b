"""The cell bridge: real-time controller and sensor protocols over UDP.

- :mod:`lfd_deburr.cell.rsi` — KUKA RSI XML packets and the RSI Ethernet configuration;
- :mod:`lfd_deburr.cell.egm` — ABB EGM protobuf messages (``egm.proto``);
- :mod:`lfd_deburr.cell.netft` — ATI Net F/T RDT requests and records;
- :mod:`lfd_deburr.cell.frames` — process-frame corrections in the controller's frame;
- :mod:`lfd_deburr.cell.bridge` — the per-cycle loop, watchdog and pass log;
- :mod:`lfd_deburr.cell.cycle` — the pass's state and one cycle's answer, and the compiled
  twin of the common RSI cycle;
- :mod:`lfd_deburr.cell.wire` — the compiled wire work (reads, recogniser, renderer);
- :mod:`lfd_deburr.cell.sim` — the simulated plant as a fake controller and sensor.

Submodules are imported on use (EGM needs the ``protobuf`` runtime).
"""
