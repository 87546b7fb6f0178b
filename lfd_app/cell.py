"""``lfd-deburr bridge``, ``bridge init`` and ``lfd-deburr cell-sim``: a real-time cell over UDP.

    lfd-deburr bridge init --robot kuka-rsi --out cell/ --absolute
    lfd-deburr cell-sim --protocol rsi --ft netft --profile ramped --length 10
    lfd-deburr bridge --robot rsi://127.0.0.1:49152 --ft netft://127.0.0.2 \\
        --rsi-config cell/RSI_EthernetConfig.xml --cell cell/cell.toml \\
        --model model.json --policy dmp-al --calibration calibration.toml

Two files describe a cell, and they are different files:

- the calibration profile (``--calibration calibration.toml``, written by ``lfd-deburr
  calibrate``): frames, tool offset, F/T bias — what was measured;
- the cell file (``--cell cell.toml``, written by ``lfd-deburr bridge init``): how the bridge
  talks to this cell's controller and sensor — what differs per cell, every key optional.

The cell file's keys, with units and defaults (:data:`lfd_app.bridge_init.CELL_FILE_KEYS`
holds them; docs/cell.md lists them)::

    [bridge]
    relative = false            # absolute corrections (RKorr HOLDON="1", RSI_ON(#ABSOLUTE))
    frame = "base"              # or "tool"
    tcp = "origin"              # or "tip": where the controller's TCP is
    tool_rotation_to_process = [[1,0,0],[0,1,0],[0,0,1]]   # frame = "tool" only
    counts_per_force = 1000000  # Net F/T counts per N
    counts_per_torque = 1000000 # counts per N·m
    gravity_in_sensor = [0, 0, -1]
    ft_hold_s = 0.012           # F/T older than this: hold, flag stale
    ft_ramp_s = 0.1             # older than this: ramp to zero at the rate limit
    controller_timeout_s = 0.5  # no controller packet this long: the pass ends
    start_timeout_s = 60        # how long to wait for the first packet
    flush_every = 25            # cycles between flushes of the pass log
    egm_answer = "pose"         # EGM: "pose" (EgmSensor) or "path" (EgmSensorPathCorr)
    ipoc_step = 4               # RSI: IPOC per cycle (ms); default round(dt · 1000)
    [rsi.values]
    DiO = 0                     # values of the other RECEIVE elements
    [rsi.force]                 # RSI with --ft robot: the force from SEND elements
    fn = "AnIn.a1"              # SEND tag of the normal force
    ft = "AnIn.a2"              # of the tangential force (optional: 0)
    fn_counts_per_n = 409.6     # the element's counts per N (default 1)
    ft_counts_per_n = 409.6
    fn_offset = 0.0             # counts at zero force
    ft_offset = 0.0
    counts_min = -10.0          # the analog range (counts): outside it, a sensor error
    counts_max = 10.0
"""

from __future__ import annotations

import json
import re
import sys
import tomllib
from pathlib import Path

import typer

from lfd_deburr.errors import InputError

__all__ = ["bridge", "bridge_app", "bridge_init", "cell_sim"]

_BRIDGE_KEYS = {
    "relative",
    "frame",
    "tcp",
    "tool_rotation_to_process",
    "counts_per_force",
    "counts_per_torque",
    "gravity_in_sensor",
    "ft_hold_s",
    "ft_ramp_s",
    "controller_timeout_s",
    "start_timeout_s",
    "flush_every",
    "egm_answer",
    "ipoc_step",
}
#: [rsi.force] keys read here when :class:`RsiForceMap` does not (yet) take them: the analog
#: range of ``--ft robot`` (counts), passed through where the map has the fields.
_FORCE_RANGE_KEYS = ("counts_min", "counts_max")


def _fail(error: InputError) -> None:
    typer.echo(f"error: {error}", err=True)
    raise typer.Exit(2)


def _cell_file(path: Path | None) -> dict:
    if path is None:
        return {"bridge": {}, "rsi": {}}
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(str(path), f"cannot read: {exc.strerror or exc}") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(str(path), f"not valid TOML: {exc}") from None
    unknown = set(data) - {"bridge", "rsi"}
    if unknown:
        raise InputError(f"{path.name}:{sorted(unknown)[0]}", "unknown table; use [bridge], [rsi]")
    bridge = data.get("bridge", {})
    bad = set(bridge) - _BRIDGE_KEYS
    if bad:
        raise InputError(f"{path.name}:bridge.{sorted(bad)[0]}", "unknown key")
    step = bridge.get("ipoc_step")
    if step is not None and (isinstance(step, bool) or not isinstance(step, int) or step < 1):
        raise InputError(
            f"{path.name}:bridge.ipoc_step", f"must be a whole number of ms >= 1, got {step!r}"
        )
    rsi = data.get("rsi", {})
    if set(rsi) - {"values", "force"}:
        raise InputError(f"{path.name}:rsi", "only [rsi.values] and [rsi.force] are read")
    if "force" in rsi:
        import dataclasses
        import math

        from lfd_deburr.cell.rsi import RsiForceMap

        if not isinstance(rsi["force"], dict):
            raise InputError(f"{path.name}:rsi.force", "must be a table")
        force = dict(rsi["force"])
        taken = {f.name for f in dataclasses.fields(RsiForceMap)}
        analog = {k: force.pop(k) for k in _FORCE_RANGE_KEYS if k in force and k not in taken}
        for key, value in analog.items():
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise InputError(f"{path.name}:rsi.force.{key}", f"must be a number, got {value!r}")
            if not math.isfinite(value):
                raise InputError(f"{path.name}:rsi.force.{key}", "must be finite")
        if len(analog) == 2 and not analog["counts_min"] < analog["counts_max"]:
            raise InputError(f"{path.name}:rsi.force.counts_max", "must be > counts_min")
        rsi = {
            **rsi,
            "force": RsiForceMap.from_mapping(force, f"{path.name}:rsi.force"),
            "force_range": analog,  # documented; checked once the map takes it
        }
    return {"bridge": bridge, "rsi": rsi}


def _config_fields(cls) -> set:
    """The field names of dataclass ``cls`` (a cell-file key the bridge's configuration
    does not take yet, e.g. ``ipoc_step``, is accepted and documented, not passed)."""
    import dataclasses

    return {f.name for f in dataclasses.fields(cls)}


def _profile(calibration: Path | None):
    # App layer only: the library proper never imports the calibration package.
    from calibration.profile import default_profile, load_profile

    return load_profile(calibration) if calibration is not None else default_profile()


def _frame(cell: dict, profile):
    from lfd_deburr.cell.frames import CorrectionFrame

    b = cell["bridge"]
    offset = (profile.d_x, profile.d_z)
    tcp = b.get("tcp", "origin")
    frame = b.get("frame", "base")
    if frame == "base":
        return CorrectionFrame.base_from_workpiece(profile.scanner.to_workpiece, tcp, offset)
    if frame == "tool":
        import numpy as np

        r = np.asarray(b.get("tool_rotation_to_process", np.eye(3)), dtype=float)
        return CorrectionFrame(r.T, tcp, offset)
    raise InputError("bridge.frame", f"must be 'base' or 'tool', got {frame!r}")


def _forces(cell: dict, profile):
    from lfd_deburr.cell.frames import WrenchToForces

    s = profile.ft_sensor
    return WrenchToForces(
        s.rotation_to_process,
        s.bias,
        s.tool_mass,
        s.tool_com,
        cell["bridge"].get("gravity_in_sensor", (0.0, 0.0, -1.0)),
    )


def _host_port(text: str, field_name: str, default_host: str = "") -> tuple[str, int]:
    """``"HOST:PORT"`` → ``(HOST, PORT)`` (an empty HOST is ``default_host``);
    :class:`InputError` naming ``field_name`` unless PORT is 1..65535 in ASCII digits
    (``str.isdigit()`` and ``int()`` also take '²' or '٤')."""
    host, sep, port = text.rpartition(":")
    if not (sep and port.isascii() and port.isdigit() and len(port) <= 5):
        raise InputError(field_name, f"must be HOST:PORT, got {text!r}")
    if not 0 < int(port) < 65536:
        raise InputError(field_name, f"port must be 1..65535, got {port!r}")
    return host or default_host, int(port)


def _parse_limits(text: str | None):
    if not text:
        return None
    from lfd_deburr.control.limits import Limits

    values = {}
    for item in text.split(","):
        key, sep, value = item.partition("=")
        if not sep:
            raise InputError("--limits", f"expected KEY=VALUE[,KEY=VALUE], got {item!r}")
        if not value.isascii():  # int() and float() also take '²' or '٤'
            raise InputError(f"--limits:{key.strip()}", f"not a number: {value!r}")
        try:
            values[key.strip()] = int(value) if key.strip() == "max_gap_cycles" else float(value)
        except ValueError:
            raise InputError(f"--limits:{key.strip()}", f"not a number: {value!r}") from None
    try:
        return Limits(**values)
    except TypeError as exc:
        raise InputError("--limits", str(exc)) from None


def _status_line(counters: dict) -> None:
    from lfd_deburr.control.base import flag_names

    names = ",".join(flag_names(counters["flags"])) or "-"
    sys.stderr.write(
        f"\rcycles {counters['cycles']}  late {counters['late_answers']}  "
        f"stale {counters['stale']}  dropped {counters['malformed']}+"
        f"{counters['foreign']}  flags {names}  fn {counters['last_fn']:.2f} N   "
    )
    sys.stderr.flush()


#: `bridge`'s longer option declarations, named so the command's signature reads at once
_BRIDGE_ROBOT = typer.Option(
    None,
    help="rsi://HOST:PORT or egm://HOST:PORT: where the bridge listens for the controller "
    "(required; RSI: the same port as <PORT> of --rsi-config).",
)
_BRIDGE_FT = typer.Option(
    None,
    help="netft://HOST[:PORT] (default port 49152), or 'robot' (EGM: forces in the "
    "controller's measuredForce; RSI: the SEND elements [rsi.force] of --cell names) "
    "(required).",
)
_BRIDGE_CALIBRATION = typer.Option(
    None,
    help="The calibration profile (calibration.toml, from `lfd-deburr calibrate`): "
    "frames, tool offset, F/T bias. Not the cell file (--cell).",
)
_BRIDGE_ACCEPT_CALIBRATION_MISMATCH = typer.Option(
    False,
    "--accept-calibration-mismatch",
    help="Run a model trained with another calibration profile.",
)
_BRIDGE_RSI_CONFIG = typer.Option(
    None, help="The cell's RSI_EthernetConfig.xml (RSI: the contract of the answer)."
)
_BRIDGE_CELL = typer.Option(
    None,
    help="The cell file (cell.toml, from `lfd-deburr bridge init`): tables [bridge], "
    "[rsi.values] and [rsi.force], every key optional (docs/cell.md). Not the "
    "calibration profile (--calibration).",
)
_BRIDGE_RELATIVE = typer.Option(
    None,
    "--relative/--absolute",
    help='Corrections as per-cycle increments (KRL RSI_ON(#RELATIVE), HOLDON="0") or '
    'full values (RSI_ON(#ABSOLUTE), HOLDON="1"); default: relative in the cell '
    "file's [bridge], else absolute.",
)
_BRIDGE_LIMITS = typer.Option(
    None, help="max_dz=…,max_rate=…,max_dv=…,max_dv_rate=… (mm, mm/s, deg, deg/s)."
)
_BRIDGE_ONCE = typer.Option(
    True,
    "--once/--serve",
    help="End after one pass (default) or serve pass after pass (log folders numbered).",
)
_BRIDGE_SERVICE = typer.Option(
    None,
    help="Service URL: the model by --model-id "
    "(fetched once, sha256 checked, cached) and the "
    "pass log uploaded when the pass ends. Needs a key of role 'cell' "
    "(`lfd-deburr keys create --role cell`).",
)
_BRIDGE_KEY = typer.Option(
    None,
    envvar="LFD_KEY",
    help="API key for --service (or LFD_KEY): a 'cell' key may fetch models and "
    "feedforwards and upload pass logs, nothing else.",
)
_BRIDGE_CACHE_DIR = typer.Option(
    Path.home() / ".cache" / "lfd-deburr" / "models", help="Where fetched artifacts are kept."
)
_BRIDGE_METRICS = typer.Option(
    None, help="HOST:PORT to serve /metrics (Prometheus text); off by default."
)
_BRIDGE_PATH_FEED = typer.Option(
    None,
    help="Feed along the path (mm/s): the pass log gets y = --path-start + feed·t (mm), "
    "for learning across passes.",
)
_BRIDGE_FEEDFORWARD = typer.Option(
    None,
    help="A model's feedforward u(y) (JSON, GET /v1/models/{id}/feedforward): added to "
    "dz at y inside the same limits (learning 'iterate'; needs --path-feed).",
)
_BRIDGE_REALTIME = typer.Option(
    False,
    "--realtime",
    help="SCHED_FIFO where permitted (else a note and ordinary scheduling).",
)


def bridge(
    ctx: typer.Context,
    robot: str | None = _BRIDGE_ROBOT,
    ft: str | None = _BRIDGE_FT,
    model: Path | None = typer.Option(None, help="Model artifact (JSON), for dmp-l/dmp-al."),
    policy: str = typer.Option("dmp-al", help="dmp-l, dmp-al or a baseline (none, pid, ...)."),
    calibration: Path | None = _BRIDGE_CALIBRATION,
    accept_calibration_mismatch: bool = _BRIDGE_ACCEPT_CALIBRATION_MISMATCH,
    rsi_config: Path | None = _BRIDGE_RSI_CONFIG,
    cell: Path | None = _BRIDGE_CELL,
    relative: bool | None = _BRIDGE_RELATIVE,
    dt: float = typer.Option(0.004, help="Controller cycle (s)."),
    limits: str | None = _BRIDGE_LIMITS,
    log_dir: Path = typer.Option(Path("pass-log"), help="Folder of the pass log."),
    once: bool = _BRIDGE_ONCE,
    quiet: bool = typer.Option(False, help="No live status line."),
    service: str | None = _BRIDGE_SERVICE,
    model_id: str | None = typer.Option(None, help="Model id on --service."),
    key: str | None = _BRIDGE_KEY,
    cache_dir: Path = _BRIDGE_CACHE_DIR,
    metrics: str | None = _BRIDGE_METRICS,
    path_feed: float | None = _BRIDGE_PATH_FEED,
    path_start: float = typer.Option(0.0, help="y (mm) at the controller's first packet."),
    feedforward: Path | None = _BRIDGE_FEEDFORWARD,
    realtime: bool = _BRIDGE_REALTIME,
    cpu: int | None = typer.Option(None, help="With --realtime: the CPU to run on."),
) -> None:
    """Bridge a robot controller (KUKA RSI, ABB EGM) and an F/T sensor to a policy.

    `lfd-deburr bridge init --robot kuka-rsi|abb-egm --out DIR` writes a cell's starting
    files (the controller's side and the cell file) that the bridge accepts as they are.
    """
    if ctx.invoked_subcommand is not None:
        _refuse_bridge_options(ctx)
        return
    if robot is None or ft is None:
        _fail(
            InputError(
                "--robot" if robot is None else "--ft",
                "missing: `bridge` needs --robot and --ft (or `bridge init` to start a cell)",
            )
        )
    from lfd_deburr.cell.bridge import Bridge, parse_address

    try:
        scheme = robot.partition("://")[0]
        if scheme not in ("rsi", "egm"):
            raise InputError("--robot", f"must start with rsi:// or egm://, got {robot!r}")
        robot_addr = parse_address(robot, scheme, None, "--robot")
        ft_addr = None if ft == "robot" else parse_address(ft, "netft", 49152, "--ft")
        cell_cfg = _cell_file(cell)
        profile = _profile(calibration)
        frame = _frame(cell_cfg, profile)
        lim = _parse_limits(limits)
        if service is not None:
            model = _fetch_model(service, model_id, key, model, cache_dir)
        pol, beyond_range = _bridge_policy(
            policy, model, profile, dt, lim, accept_calibration_mismatch, feedforward, path_feed
        )
        config = _bridge_config(
            scheme,
            robot_addr,
            ft_addr,
            cell_cfg,
            profile,
            frame,
            policy=policy,
            model=model,
            rsi_config=rsi_config,
            relative=relative,
            dt=dt,
            realtime=realtime,
            cpu=cpu,
            log_dir=log_dir,
            path_feed=path_feed,
            path_start=path_start,
            beyond_range=beyond_range,
        )
        bridge_ = Bridge(config, pol, status=None if quiet else _status_line)
        metrics_server = None if metrics is None else _serve_bridge_metrics(bridge_, metrics)
    except InputError as error:
        _fail(error)
    except OSError as exc:
        typer.echo(f"error: --robot: cannot listen on {robot}: {exc.strerror or exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(
        f"bridge: listening on {scheme}://{bridge_.address[0]}:{bridge_.address[1]}, "
        f"policy {policy}, {'relative' if config.relative else 'absolute'} corrections",
        err=True,
    )
    _bridge_passes(bridge_, config, metrics_server, once, quiet, log_dir, service, key)


def _refuse_bridge_options(ctx: typer.Context) -> None:
    """Exit 2 when an option of the bridge itself is given before a sub-command's name."""
    given = [
        name
        for name in ctx.params
        # by name: typer carries its own copy of click's enum
        if getattr(ctx.get_parameter_source(name), "name", "DEFAULT") != "DEFAULT"
    ]
    if given:
        _fail(
            InputError(
                f"--{given[0].replace('_', '-')}",
                f"is the bridge's option; `bridge {ctx.invoked_subcommand}` takes its "
                "own after its name",
            )
        )


def _fetch_model(
    service: str, model_id: str | None, key: str | None, model: Path | None, cache_dir: Path
) -> Path:
    """The path of model ``model_id`` fetched from ``service`` (or cached in ``cache_dir``)."""
    if model_id is None or key is None:
        raise InputError("--service", "needs --model-id and --key (or LFD_KEY)")
    if model is not None:
        raise InputError("--model", "give --model or --service/--model-id, not both")
    from lfd_deburr.cell.remote import fetch_artifact

    path, sha, fetched = fetch_artifact(service, model_id, key, cache_dir)
    typer.echo(
        f"model {model_id}: {'fetched' if fetched else 'cached'} (sha256 {sha[:12]}…)",
        err=True,
    )
    return path


def _bridge_policy(
    policy: str,
    model: Path | None,
    profile,
    dt: float,
    lim,
    accept_calibration_mismatch: bool,
    feedforward: Path | None,
    path_feed: float | None,
):
    """(the policy the bridge runs, the model's rule above its force range or None); the
    calibration note on stderr when the model was trained with another profile."""
    from lfd_deburr.cell.bridge import check_calibration
    from lfd_deburr.control import load_policy
    from lfd_deburr.control.factory import refused_reason

    source = None
    model_hash = None
    beyond_range = None  # the model's rule above its force range (no model: none)
    refused = refused_reason(policy)
    if refused is not None:
        raise InputError("--policy", refused)
    if policy in ("dmp-l", "dmp-al"):
        if model is None:
            raise InputError("--model", f"policy {policy!r} needs a model artifact")
        from lfd_deburr.control.artifact import read_artifact

        art = read_artifact(model)
        model_hash = (art.training.get("calibration") or {}).get("hash")
        beyond_range = art.beyond_range
        source = art.model_dump(mode="json")
    note = (
        check_calibration(model_hash, profile.content_hash(), accept_calibration_mismatch)
        if source is not None
        else ""
    )
    if note:
        typer.echo(note, err=True)
    pol = load_policy(
        source, policy=policy, dt=dt, tool_offset=(profile.d_x, profile.d_z), limits=lim
    )
    if feedforward is not None:
        from lfd_deburr.learning import Feedforward, IteratePolicy

        if source is None:
            raise InputError("--feedforward", "goes with a dmp-l/dmp-al model")
        if path_feed is None:
            raise InputError("--path-feed", "--feedforward needs the path coordinate")
        try:
            ff = Feedforward.from_dict(json.loads(Path(feedforward).read_text()))
        except (OSError, UnicodeDecodeError, ValueError) as exc:
            raise InputError("--feedforward", f"cannot read {feedforward}: {exc}") from None
        pol = IteratePolicy(pol, ff)
    return pol, beyond_range


#: the cell file's [bridge] keys passed to BridgeConfig when it takes them
_BRIDGE_CONFIG_KEYS = (
    "counts_per_force",
    "counts_per_torque",
    "ft_hold_s",
    "ft_ramp_s",
    "controller_timeout_s",
    "start_timeout_s",
    "flush_every",
    "egm_answer",
    "ipoc_step",
)


def _bridge_config(
    scheme: str,
    robot_addr,
    ft_addr,
    cell_cfg: dict,
    profile,
    frame,
    *,
    policy: str,
    model: Path | None,
    rsi_config: Path | None,
    relative: bool | None,
    dt: float,
    realtime: bool,
    cpu: int | None,
    log_dir: Path,
    path_feed: float | None,
    path_start: float,
    beyond_range,
):
    """The :class:`BridgeConfig` of the command's options and the cell file (dt in s, the
    path feed in mm/s, its start in mm)."""
    from lfd_deburr.cell.bridge import BridgeConfig

    rsi = None
    if scheme == "rsi":
        if rsi_config is None:
            raise InputError("--rsi-config", "RSI needs the cell's RSI_EthernetConfig.xml")
        from lfd_deburr.cell.rsi import read_rsi_config

        rsi = read_rsi_config(rsi_config)
    b = cell_cfg["bridge"]
    rel = b.get("relative", False) if relative is None else relative
    options = {k: b[k] for k in _BRIDGE_CONFIG_KEYS if k in b and k in _config_fields(BridgeConfig)}
    if options.get("egm_answer") == "path" and policy == "dmp-al":
        raise InputError(
            "--policy",
            "dmp-al tilts the tool, and an EGM path correction carries no orientation: "
            'use dmp-l, or egm_answer = "pose"',
        )
    meta = {
        "policy": policy,
        "model": str(model) if model else None,
        "calibration_hash": profile.content_hash(),
        "cell_name": profile.cell_name,
    }
    return BridgeConfig(
        scheme,
        robot_addr,
        ft_addr,
        dt=dt,
        relative=rel,
        frame=frame,
        forces=_forces(cell_cfg, profile),
        rsi=rsi,
        rsi_values=cell_cfg["rsi"].get("values", {}),
        rsi_force=cell_cfg["rsi"].get("force"),
        realtime=realtime,
        cpu=cpu,
        log_dir=log_dir,
        meta=meta,
        path_feed=path_feed,
        path_start=path_start,
        beyond_range=beyond_range,
        **options,
    )


def _serve_bridge_metrics(bridge_, metrics: str):
    """The /metrics server of ``bridge_``'s counters on ``metrics`` (HOST:PORT); the bridge
    is closed when it cannot start."""
    from lfd_deburr.cell.remote import serve_metrics

    try:
        mhost, mport = _host_port(metrics, "--metrics", "127.0.0.1")
    except InputError:
        bridge_.close()
        raise
    try:
        return serve_metrics(bridge_.counters, mhost, mport)
    except OSError as exc:
        bridge_.close()
        raise InputError(
            "--metrics", f"cannot listen on {metrics}: {exc.strerror or exc}"
        ) from None


def _bridge_passes(
    bridge_,
    config,
    metrics_server,
    once: bool,
    quiet: bool,
    log_dir: Path,
    service: str | None,
    key: str | None,
) -> None:
    """Run the bridge's pass (or, not ``once``, pass after pass until Ctrl-C): each pass's
    summary as a JSON line on stdout, its log uploaded to ``service`` when given."""
    n = 0
    try:
        while True:
            if not once:
                config.log_dir = log_dir / f"pass-{n:04d}"
            summary = bridge_.run()
            if bridge_.realtime_note and n == 0:
                typer.echo(bridge_.realtime_note, err=True)
            if not quiet:
                sys.stderr.write("\n")
            uploaded = None
            if service is not None and summary.get("cycles"):
                from lfd_deburr.cell.remote import upload_pass_log

                try:
                    uploaded = upload_pass_log(service, key, config.log_dir).get("id")
                except InputError as error:  # the log stays on disk: say so, do not crash
                    typer.echo(f"warning: {error}; the log is in {config.log_dir}", err=True)
            typer.echo(json.dumps({"log": str(config.log_dir), "uploaded": uploaded, **summary}))
            beyond = summary.get("beyond_range_share") or {}
            if beyond.get("warning"):  # the session summary's warning, for the bridge's pass
                typer.echo(f"warning: {beyond['warning']}", err=True)
            if summary.get("mode_mismatch"):  # the pass was ended for it: say so plainly, once
                typer.echo(f"error: {summary['end']}", err=True)
            n += 1 if summary.get("cycles") else 0  # an empty wait reuses its folder
            if once:
                break
    except KeyboardInterrupt:
        pass
    finally:
        bridge_.close()
        if metrics_server is not None:
            metrics_server.shutdown()


#: `cell_sim`'s longer option declarations, named so the command's signature reads at once
_CELL_SIM_BRIDGE_AT = typer.Option(
    "127.0.0.1:49152", "--bridge", help="HOST:PORT the bridge listens on."
)
_CELL_SIM_PROFILE = typer.Option(
    None,
    help="Workpiece profile (as `simulate`); default ramped, with --service straight "
    "(450 µm deep).",
)
_CELL_SIM_LENGTH = typer.Option(None, help="Workpiece length (mm); default 10, with --service 40.")
_CELL_SIM_SEED = typer.Option(
    0, help="Seed of the force noise and the scanner (with --service pass k: 100 + seed + k)."
)
_CELL_SIM_PARAM = typer.Option(
    [],
    "--param",
    help="Simulator parameters KEY=VALUE (with --service on the learning cell: "
    "lfd_deburr.sim.learning_cell).",
)
_CELL_SIM_CALIBRATION = typer.Option(
    None, help="The calibration profile (calibration.toml): the same as the bridge's."
)
_CELL_SIM_CELL = typer.Option(
    None,
    help="The cell file (cell.toml: [bridge], [rsi.values], [rsi.force]): the same as "
    "the bridge's.",
)
_CELL_SIM_RELATIVE = typer.Option(
    None,
    "--relative/--absolute",
    help="The fake controller adds each answer to its correction (RSI_ON(#RELATIVE)) "
    "or takes it as the correction (RSI_ON(#ABSOLUTE)); default: relative in the "
    "cell file's [bridge], else absolute. The same as the bridge's.",
)
_CELL_SIM_ANSWER_TIMEOUT = typer.Option(
    None, help="How long an answer may take (s); default: until the next cycle."
)
_CELL_SIM_OUT = typer.Option(
    None,
    help="Write the pass as a deflection dataset; with --service: a folder for the "
    "calibration runs, each pass's scan (scan-K.csv) and passes.json (every pass's figures).",
)
_CELL_SIM_SERVICE = typer.Option(
    None,
    help="Service URL: instead of the UDP cell, machine the part --passes times on the "
    "simulated learning cell, each pass an 'iterate' session of the documented API (steps "
    "with y, then POST /v1/sessions/{id}/scan of the simulated scan); prints each pass's "
    "RMS against the noise floor and the share of cycles beyond the model's force range.",
)
_CELL_SIM_KEY = typer.Option(
    None,
    envvar="LFD_KEY",
    help="With --service: an API key (or LFD_KEY) of role 'engineer' (to train a model, "
    "without --model-id) or 'controller' (sessions and scans).",
)
_CELL_SIM_MODEL_ID = typer.Option(
    None,
    help="With --service: the model the sessions run (DMP-AL); default: train one through "
    "the API on two simulated calibration runs that stop below the production force.",
)
_CELL_SIM_WEAR = typer.Option(
    3.0,
    min=0.0,
    max=100.0,
    help="With --service: tool wear, the cutting stiffness k_c's growth per pass (%).",
)
_CELL_SIM_STIFFNESS_VARIATION = typer.Option(
    15.0,
    min=0.0,
    max=49.0,
    help="With --service: the robot's stiffness varying with its pose, ± this % along the "
    "path (one period over 40 mm; 0: off).",
)
_CELL_SIM_CELL_NAME = typer.Option(
    None,
    help="With --service: the sessions' cell, whose feedforward u(y) they read and their "
    "scans update (default: the service's, 'default').",
)
_CELL_SIM_JOB_TIMEOUT = typer.Option(
    1800.0, min=0.01, help="With --service: how long to wait for the training job (s)."
)


def cell_sim(
    ctx: typer.Context,
    protocol: str = typer.Option("rsi", help="rsi or egm: what the fake controller speaks."),
    ft_kind: str = typer.Option("netft", "--ft", help="netft: a fake Net F/T sensor."),
    bridge_at: str = _CELL_SIM_BRIDGE_AT,
    ft_listen: str = typer.Option("127.0.0.2:49152", help="HOST:PORT of the fake sensor."),
    profile: str | None = _CELL_SIM_PROFILE,
    length: float | None = _CELL_SIM_LENGTH,
    depth: float | None = typer.Option(None, help="Profile depth (mm)."),
    seed: int = _CELL_SIM_SEED,
    param: list[str] = _CELL_SIM_PARAM,
    calibration: Path | None = _CELL_SIM_CALIBRATION,
    cell: Path | None = _CELL_SIM_CELL,
    relative: bool | None = _CELL_SIM_RELATIVE,
    answer_timeout: float | None = _CELL_SIM_ANSWER_TIMEOUT,
    out: Path | None = _CELL_SIM_OUT,
    service: str | None = _CELL_SIM_SERVICE,
    key: str | None = _CELL_SIM_KEY,
    model_id: str | None = _CELL_SIM_MODEL_ID,
    passes: int = typer.Option(5, min=1, max=50, help="With --service: how many passes."),
    wear: float = _CELL_SIM_WEAR,
    stiffness_variation: float = _CELL_SIM_STIFFNESS_VARIATION,
    cell_name: str | None = _CELL_SIM_CELL_NAME,
    job_timeout: float = _CELL_SIM_JOB_TIMEOUT,
) -> None:
    """Run the simulated plant: a fake controller + F/T sensor over UDP, or passes via --service.

    Without --service: a fake controller and Net F/T sensor on loopback for `lfd-deburr
    bridge`. With --service URL: learning across passes on the simulated learning cell through
    the service (docs/design.md §10; `lfd-deburr cell-sim --service URL --passes 5`).
    """
    if service is not None or _given(ctx, _SERVICE_ONLY):
        given = _given(ctx, _UDP_ONLY if service is not None else _SERVICE_ONLY)
        if service is None:
            _fail(InputError(given[0], "goes with --service URL"))
        if given:
            _fail(
                InputError(
                    given[0],
                    "is the UDP cell's option; with --service the passes run through the "
                    "service's sessions",
                )
            )
        _cell_sim_service(
            service,
            key,
            model_id,
            passes,
            wear,
            stiffness_variation,
            cell_name,
            profile,
            length,
            depth,
            seed,
            param,
            out,
            job_timeout,
        )
        return
    profile = "ramped" if profile is None else profile
    length = 10.0 if length is None else length
    fake, part, config = _fake_cell(
        protocol,
        ft_kind,
        bridge_at,
        ft_listen,
        profile,
        length,
        depth,
        param,
        calibration,
        cell,
        relative,
        answer_timeout,
    )
    _run_fake_cell(fake, part, config, seed, ft_listen, out)


def _fake_cell(
    protocol: str,
    ft_kind: str,
    bridge_at: str,
    ft_listen: str,
    profile: str,
    length: float,
    depth: float | None,
    param: list[str],
    calibration: Path | None,
    cell: Path | None,
    relative: bool | None,
    answer_timeout: float | None,
):
    """(the fake cell listening on ``ft_listen``, the part, the simulator's config) of
    `cell-sim`'s options (length and depth in mm, the answer timeout in s); exit 2 on bad
    input."""
    from lfd_app.simulate import parse_assignments
    from lfd_deburr.cell.sim import FakeCell
    from lfd_deburr.sim.config import SimConfig
    from lfd_deburr.sim.profiles import make_profile

    try:
        if protocol not in ("rsi", "egm"):
            raise InputError("--protocol", f"must be rsi or egm, got {protocol!r}")
        if ft_kind != "netft":
            raise InputError("--ft", "the simulated cell has a Net F/T sensor: netft")
        cell_cfg = _cell_file(cell)
        prof = _profile(calibration)
        frame = _frame(cell_cfg, prof)
        overrides = parse_assignments(param, "param")
        config = SimConfig().replace(tool_offset_x=prof.d_x, tool_offset_z=prof.d_z, **overrides)
        params = {"length": length} | ({"depth": depth} if depth is not None else {})
        part = make_profile(profile, **params)
        b = cell_cfg["bridge"]
        rel = b.get("relative", False) if relative is None else relative
        bridge_addr = _host_port(bridge_at, "--bridge", "127.0.0.1")
        ft_addr = _host_port(ft_listen, "--ft-listen", "127.0.0.1")
        fake = FakeCell(
            protocol,
            bridge_addr,
            ft_addr,
            relative=rel,
            frame=frame,
            counts_per_force=b.get("counts_per_force", 1e6),
            counts_per_torque=b.get("counts_per_torque", 1e6),
            answer_timeout=answer_timeout,
        )
    except InputError as error:
        _fail(error)
    except OSError as exc:
        typer.echo(
            f"error: --ft-listen: cannot listen on {ft_listen}: {exc.strerror or exc}", err=True
        )
        raise typer.Exit(2) from None
    return fake, part, config


def _run_fake_cell(fake, part, config, seed: int, ft_listen: str, out: Path | None) -> None:
    """Machine ``part`` on the fake cell once the bridge is there; its figures as a JSON line
    on stdout (form errors in mm, deg), the pass as a deflection dataset in ``out``."""
    from lfd_deburr.sim.scanner import plane_form_error

    typer.echo(f"cell-sim: F/T sensor on netft://{ft_listen}, waiting for the bridge ...", err=True)
    try:
        fake.wait_for_bridge(timeout=120.0)
        run = fake.run(part, config, seed=seed)
    except TimeoutError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from None
    finally:
        fake.close()
    if out is not None:
        from lfd_deburr.sim.dataset import write_deflection_dataset

        write_deflection_dataset(run.result, out, out.name, {}, 1)
    metrics = plane_form_error(run.result.scan)
    typer.echo(
        json.dumps(
            {
                "cycles": len(run.result.log),
                "answers": run.answers,
                "missing": run.missing,
                "late": run.late,
                "garbage": run.garbage,
                **metrics,
            }
        )
    )


#: cell-sim's options for the UDP cell only, and for --service only
_UDP_ONLY = (
    "protocol",
    "ft_kind",
    "bridge_at",
    "ft_listen",
    "calibration",
    "cell",
    "relative",
    "answer_timeout",
)
_SERVICE_ONLY = (
    "key",
    "model_id",
    "passes",
    "wear",
    "stiffness_variation",
    "cell_name",
    "job_timeout",
)


def _given(ctx: typer.Context, names: tuple[str, ...]) -> list[str]:
    """The options (``--name``) of parameters ``names`` given on the command line (not by
    an environment variable or their default)."""
    opts = {p.name: p.opts[0] for p in ctx.command.params}
    return [
        opts[name]
        for name in names
        # by name: typer carries its own copy of click's enum
        if getattr(ctx.get_parameter_source(name), "name", "DEFAULT") == "COMMANDLINE"
    ]


def _cell_sim_service(
    url: str,
    key: str | None,
    model_id: str | None,
    passes: int,
    wear: float,
    stiffness_variation: float,
    cell_name: str | None,
    profile: str | None,
    length: float | None,
    depth: float | None,
    seed: int,
    param: list[str],
    out: Path | None,
    job_timeout: float,
) -> None:
    """``cell-sim --service``: the passes of :mod:`service.sim_passes` on the learning cell
    (wear in % per pass, the stiffness variation in ±%, lengths in mm)."""
    import tempfile

    import httpx
    from rich.console import Console

    from service.client import ApiError, Client
    from service.sim_passes import train_on_cell

    try:
        cell, part, length = _learning_cell_pass(
            url, key, param, wear, stiffness_variation, profile, length, depth, cell_name, out
        )
    except InputError as error:
        _fail(error)
    console = Console(stderr=True)
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp) if out is None else out
        try:
            with Client(url, key) as client:
                client.health()  # an unreachable service: said before anything is machined
                if model_id is None:
                    console.print("training a model on two simulated calibration runs ...")
                    try:
                        model, ids = train_on_cell(
                            client, cell, length, work, seed, job_timeout, "cell-sim"
                        )
                    except TimeoutError as exc:
                        typer.echo(f"error: {exc} (raise --job-timeout)", err=True)
                        raise typer.Exit(1) from None
                    model_id = model["id"]
                    console.print(f"model {model_id} trained on {', '.join(ids)}")
                rows = _machine_passes(
                    client, console, cell, model_id, part, passes, seed, work, cell_name
                )
        except ApiError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
        except (httpx.HTTPError, ConnectionError) as exc:
            typer.echo(f"error: --service: cannot reach {url}: {exc}", err=True)
            raise typer.Exit(1) from None
        except OSError as exc:  # e.g. the WebSocket's answer did not come in time
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(1) from None
        if out is not None:
            document = {"model_id": model_id, "cell": cell.to_dict(), "passes": rows}
            (out / "passes.json").write_text(json.dumps(document, indent=2), encoding="utf-8")


def _learning_cell_pass(
    url: str,
    key: str | None,
    param: list[str],
    wear: float,
    stiffness_variation: float,
    profile: str | None,
    length: float | None,
    depth: float | None,
    cell_name: str | None,
    out: Path | None,
):
    """(the learning cell, the part, its length in mm) of ``cell-sim --service``'s options
    (wear in % per pass, the stiffness variation in ±%); ``out`` is made. InputError on bad
    input."""
    from lfd_app.simulate import parse_assignments
    from lfd_deburr.sim import learning_cell
    from lfd_deburr.sim.profiles import make_profile

    if key is None:
        raise InputError("--key", "missing: --service needs an API key (--key or LFD_KEY)")
    if not url.startswith(("http://", "https://")):
        raise InputError("--service", f"must be an http:// or https:// URL, got {url!r}")
    overrides = parse_assignments(param, "param")
    for name, switch in (
        ("wear_per_pass", "--wear"),
        ("stiffness_variation", "--stiffness-variation"),
    ):
        if name in overrides:
            raise InputError(f"--param:{name}", f"set it with {switch}")
    cell = learning_cell(
        wear_per_pass=wear / 100.0, stiffness_variation=stiffness_variation / 100.0, **overrides
    )
    kind = "straight" if profile is None else profile
    length = 40.0 if length is None else length
    params = {"length": length}
    if depth is not None or kind == "straight":
        params["depth"] = 0.45 if depth is None else depth
    part = make_profile(kind, **params)
    cell.check_pass(length)
    if cell_name is not None and not re.fullmatch(r"[A-Za-z0-9_.:-]{1,120}", cell_name):
        raise InputError("--cell-name", f"must be 1-120 of A-Z a-z 0-9 _ . : -, got {cell_name!r}")
    if out is not None:
        try:
            out.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError("--out", f"cannot make the folder: {exc.strerror or exc}") from None
    return cell, part, length


def _machine_passes(
    client, console, cell, model_id: str, part, passes: int, seed: int, work: Path, cell_name
) -> list[dict]:
    """Machine ``part`` ``passes`` times through the service's sessions under a progress bar
    on stderr; each pass's line (:func:`_pass_line`) as it ends, its row in the result (the
    wear so far as ``k_c_growth``, %)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from service.sim_passes import machine_pass, pass_seed

    rows: list[dict] = []
    # the pass lines go to stdout; when stdout and the bar share a terminal
    # they are printed above the bar (a redirected stdout keeps them)
    live_above = console.is_terminal and sys.stdout.isatty()
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f} %"),
        TimeRemainingColumn(),
        console=console,
        redirect_stdout=False,
        redirect_stderr=False,
    ) as bar:
        task = bar.add_task(f"pass 1/{passes}", total=passes)
        for k in range(passes):

            def progress(done: int, total: int, k: int = k) -> None:
                bar.update(task, completed=k + done / total)

            bar.update(task, description=f"pass {k + 1}/{passes}")
            cfg = cell.for_pass(k)
            row = machine_pass(
                client,
                model_id,
                part,
                cfg,
                pass_seed(k, seed),
                work / f"scan-{k + 1}.csv",
                cell_name,
                progress,
            )
            # k_c grown by (1 + wear)^k: the wear so far (%)
            grown = 100.0 * (cfg.k_c / cell.k_c - 1.0)
            rows.append({"pass": k + 1, "k_c_growth": grown, **row})
            bar.update(task, completed=k + 1)
            line, warning = _pass_line(rows[-1], passes)
            if live_above:  # a terminal: above the bar, not through it
                bar.console.print(line, markup=False, highlight=False)
                if warning:
                    bar.console.print(warning, markup=False, highlight=False)
            else:
                typer.echo(line)
                if warning:
                    typer.echo(warning, err=True)
    return rows


def _pass_line(row: dict, passes: int) -> tuple[str, str | None]:
    """One pass of ``cell-sim --service`` as printed (RMS, floor in mm, the angle in deg, the
    share beyond the force range), and its warning (None below 10 %)."""
    beyond = row["beyond_range_share"] or {}
    line = (
        f"pass {row['pass']}/{passes} (k_c +{row['k_c_growth']:.1f} %): "
        f"RMS {row['linear_rms']:.4f} mm, floor {row['floor_rms']:.4f} mm, "
        f"RMS/floor {row['rms_over_floor']:.2f}, "
        f"angle {row['angle_mean']:+.4f} deg, beyond range {beyond.get('share', 0.0):.0%} "
        f"[{row['session_id']}, u(y) v{row['feedforward_version']} -> v{row['feedforward_next']}]"
    )
    warning = beyond.get("warning")
    return line, (f"warning: pass {row['pass']}: {warning}" if warning else None)


def bridge_init(
    robot: str = typer.Option(..., help="kuka-rsi or abb-egm: the cell's controller."),
    out: Path = typer.Option(..., help="Folder to write the files into (created)."),
    relative: bool = typer.Option(
        False,
        "--relative/--absolute",
        help='KUKA RSI: per-cycle increments (RSI_ON(#RELATIVE), HOLDON="0", relative = '
        'true) or full corrections (RSI_ON(#ABSOLUTE), HOLDON="1", the default). ABB EGM '
        "takes full poses: --absolute only.",
    ),
    host: str = typer.Option(
        "127.0.0.1",
        help="The bridge PC's address on the controller's network (RSI <IP_NUMBER>, EGM "
        "remote address); 127.0.0.1 for cell-sim.",
    ),
    port: str | None = typer.Option(
        None,
        help="The port the bridge listens on (RSI <PORT>, EGM remote port; default 49152 "
        "for RSI, 6510 for EGM): the port of `bridge --robot`.",
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite files that exist."),
) -> None:
    """Write a cell's starting files, annotated: the controller's side and the cell file.

    kuka-rsi: RSI_EthernetConfig.xml, cell.toml and lfd_correction.src (KRL); abb-egm:
    cell.toml, egm_settings.txt and lfd_correction.mod (RAPID). The bridge accepts them as
    they are (docs/cell.md).
    """
    from lfd_app.bridge_init import ROBOTS, write_init

    try:
        if robot not in ROBOTS:
            raise InputError("--robot", f"must be one of {', '.join(ROBOTS)}, got {robot!r}")
        if not re.fullmatch(r"[A-Za-z0-9.:_-]{1,253}", host):
            raise InputError("--host", f"must be an IP address or host name, got {host!r}")
        number = 49152 if robot == "kuka-rsi" else 6510
        if port is not None:
            number = _host_port(f":{port}", "--port")[1]
        written = write_init(out, robot, relative, host, number, force)
    except InputError as error:
        _fail(error)
    for path in written:
        typer.echo(str(path))


#: ``lfd-deburr bridge``: the bridge itself when no sub-command is given (its options as
#: they always were), ``bridge init`` to start a cell.
bridge_app = typer.Typer(
    name="bridge", add_completion=False, pretty_exceptions_enable=False, rich_markup_mode=None
)
bridge_app.callback(invoke_without_command=True)(bridge)
bridge_app.command("init")(bridge_init)
