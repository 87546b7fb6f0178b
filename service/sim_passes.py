"""Passes of the simulated cell through a service's documented API (docs/design.md §10):
the one pass runner of ``lfd-deburr cell-sim --service`` and ``lfd-deburr demo --passes``.

A pass is what a cell does with a learning session: open a session with learning
``iterate`` on a model, machine the part in the simulator with every cycle's correction
from the session's WebSocket (each step with its path coordinate y,
:class:`~service.client.RemotePathPolicy`), close it (its summary), then
``POST /v1/sessions/{id}/scan`` the simulated scan (a derived deflection dataset and the
next version of the feedforward u(y), u_v(y)). The noise floor of the pass is the ideal
compensator (it knows K_z(y)) on the same cell, seed and wear, run in-process.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from lfd_deburr.learning.series import SHORT_CALIBRATION
from lfd_deburr.metrology import write_scan
from lfd_deburr.sim import IdealCompensator, run_pass
from lfd_deburr.sim.config import SimConfig
from lfd_deburr.sim.dataset import write_deflection_dataset
from lfd_deburr.sim.profiles import Profile, make_profile
from lfd_deburr.sim.scanner import plane_form_error
from service.client import Client, RemotePathPolicy

__all__ = ["machine_pass", "pass_seed", "train_on_cell"]


def pass_seed(k: int, seed: int = 0) -> int:
    """The noise seed of pass ``k`` (0-based) of a series started with ``seed``."""
    return 100 + seed + k


def train_on_cell(
    client: Client,
    cell: SimConfig,
    length: float,
    work: Path,
    seed: int = 0,
    timeout: float | None = None,
    name: str = "simulated cell",
) -> tuple[dict, list[str]]:
    """Machine the short calibration runs (:data:`SHORT_CALIBRATION`: they stop below the
    production force) uncompensated on ``cell`` (``length`` mm each), upload them and
    train a model on them through the API.

    Parameters
    ----------
    client : Client
        An engineer's (uploads and training).
    cell : SimConfig
        The fresh cell (pass 0's).
    length : float
        Length of each run (mm).
    work : Path
        Where the runs' dataset folders are written.
    seed : int
        Added to each run's own seed.
    timeout : float, optional
        How long to wait for the training job (s); default: the client's
        (:meth:`Client.wait`).
    name : str
        The model's name.

    Returns
    -------
    (dict, list of str)
        The model (``GET /v1/models/{id}`` once ready) and the uploaded dataset ids.
    """
    ids = []
    for run, (kind, params, run_seed) in SHORT_CALIBRATION.items():
        result = run_pass(
            make_profile(kind, length=length, **params), None, cell, seed=run_seed + seed
        )
        folder = write_deflection_dataset(result, Path(work) / "calibration" / run, run)
        ids.append(client.upload_dataset(folder)["id"])
    job = client.train(name, ids, {"estimator": "rbf"})
    path = f"/v1/models/{job['id']}"
    model = client.wait(path) if timeout is None else client.wait(path, timeout=timeout)
    return model, ids


def machine_pass(
    client: Client,
    model_id: str,
    part: Profile,
    cfg: SimConfig,
    seed: int,
    scan_path: Path,
    cell_name: str | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """One pass of the simulated cell as an ``iterate`` session (see the module doc).

    Parameters
    ----------
    client : Client
        A controller's or an engineer's (sessions and scans).
    model_id : str
        The model the session runs (DMP-AL).
    part : Profile
        The workpiece.
    cfg : SimConfig
        The cell as it is in this pass (:meth:`SimConfig.for_pass`: worn).
    seed : int
        Noise seed of the pass and of its floor (:func:`pass_seed`).
    scan_path : Path
        Where the pass's scan is written (CSV) before it is posted.
    cell_name : str, optional
        The session's ``cell`` (whose feedforward it reads and its scan updates); default:
        the service's (``default``).
    progress : callable, optional
        ``progress(done, total)`` in cycles of the pass (:func:`run_pass`'s).

    Returns
    -------
    dict
        :func:`plane_form_error`'s metrics (mm, deg), ``floor_rms`` (mm), ``rms_over_floor``,
        ``mean_fn`` (N, on the part), ``beyond_range_share`` (the scan's answer: ``rule``,
        ``cycles``, ``share`` 0..1, ``warning``), ``model_id``, ``session_id``, ``cell``,
        ``dataset_id`` (the derived dataset), ``feedforward_version`` (the one the pass ran
        with) and ``feedforward_next`` (the one its scan made).
    """
    body: dict = {"model_id": model_id, "policy": "dmp-al", "dt": cfg.dt, "learning": "iterate"}
    if cell_name is not None:
        body["cell"] = cell_name
    session = client.open_session(**body)
    policy = RemotePathPolicy(client, session)
    try:
        # a Policy by duck type (step/step_at/reset): the client stays free of the library
        result = run_pass(part, policy, cfg, seed=seed, progress=progress)  # type: ignore[arg-type]
    finally:
        policy.close()
        summary = client.close_session(session["id"])
    assert result.scan is not None  # run_pass scans by default
    scan = write_scan(Path(scan_path), result.scan.points)
    attached = client.attach_scan(session["id"], scan)
    metrics = plane_form_error(result.scan)
    ideal = run_pass(part, IdealCompensator(cfg), cfg, seed=seed)
    assert ideal.scan is not None
    floor = plane_form_error(ideal.scan)["linear_rms"]
    on = result.on_material()
    return {
        **metrics,
        "floor_rms": floor,
        "rms_over_floor": metrics["linear_rms"] / floor,
        "mean_fn": float(result.log.fn[on].mean()),
        "beyond_range_share": attached.get("beyond_range_share")
        or summary.get("beyond_range_share"),
        "model_id": model_id,
        "session_id": session["id"],
        "cell": session.get("cell"),
        "dataset_id": attached["dataset"]["id"],
        "feedforward_version": session["feedforward_version"],
        "feedforward_next": (attached.get("feedforward") or {}).get("version"),
    }
