"""``lfd-deburr demo --passes N``: learning across passes end to end (docs/design.md §10).

On the simulated learning cell (:func:`lfd_deburr.sim.learning_cell`: the robot's stiffness
varies ±15 % along y, a fixture gives, the tool wears 3 % per pass):

1. start the service; upload two calibration runs that stop short of the production force
   (ramp to 0.30 mm, straight 0.30 mm) and train a model through the API;
2. machine the same straight 450 µm workpiece N times, every cycle's correction from a
   WebSocket session with learning ``iterate`` that sends y (:class:`RemotePathPolicy`);
3. after each pass: close the session and ``POST /v1/sessions/{id}/scan`` the part's scan
   (a derived deflection dataset, and the model's feedforward u(y) updated); after the
   first pass also ``POST /v1/models/{id}/refine`` on it, and the passes after run the
   refined model, iterating its own u(y) from zero.

Why refine once: pass 1 ran without a feedforward, so its pairs (Fn, δ) are what a
force model can learn from — unless the cell's stiffness varies along the path so much that
force and deflection are anticorrelated along it: then the refine is refused (safe refine,
docs/design.md §10), the demo says so and the parent model iterates on; the passes after it run with u(y), which pushes the tool
deeper where the robot is softer, so the force rises exactly where δ does — a refit on
them reads the pose-dependent deflection as a steep force dependence (the training's loop
gain check then refuses the model, as it should). Iterate is the learner for what varies
along the path.
4. write ``index.html`` (error vs pass: mean, RMS, angle, with the noise floor) and
   ``demo.json``.

The training and each pass (steps 1–3 but the refine) are :mod:`service.sim_passes`'
(``train_on_cell``, ``machine_pass``): the pass runner ``lfd-deburr cell-sim --service``
uses too.
"""

from __future__ import annotations

import json
import secrets
import shutil
import time
from pathlib import Path

from rich.console import Console

from lfd_deburr.reports.passes import render_passes_html
from lfd_deburr.sim import learning_cell
from lfd_deburr.sim.profiles import make_profile
from service.client import ApiError
from service.sim_passes import machine_pass, pass_seed, train_on_cell

__all__ = ["run_passes_demo"]


def _refused(error: str | None) -> bool:
    """A refine job's error that is the safe refine's answer (docs/design.md §10), not a
    failure: the pass cannot teach a force law, or the refit was kept back."""
    return bool(error) and ("refine cannot learn from it" in error or "kept back" in error)


def run_passes_demo(
    out: Path = Path("demo-out"),
    passes: int = 5,
    length: float | None = None,
    seed: int = 0,
    console: Console | None = None,
    port: int | None = None,
    data_dir: Path | None = None,
    start_timeout: float | None = None,
    job_timeout: float = 1800.0,
) -> dict:
    """Run the learning-across-passes demo; return ``demo.json``'s content (see the module
    doc). ``length`` shortens the part (mm, default 40); pass k runs on noise seed
    ``100 + seed + k``. ``start_timeout``, ``job_timeout``: as :func:`service.demo.run_demo`'s."""
    from service.demo import START_TIMEOUT_S, _Waiting, service_process

    start_timeout = START_TIMEOUT_S if start_timeout is None else start_timeout

    console = console or Console()
    started = time.monotonic()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    work = out / "work"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    data_dir = Path(data_dir) if data_dir is not None else work / "service-data"
    admin_key = secrets.token_urlsafe(24)
    cell = learning_cell()
    length = 40.0 if length is None else float(length)
    part = make_profile("straight", depth=0.45, length=length)
    rows: list[dict] = []
    floor: list[float] = []
    refine_note = None
    with (
        service_process(data_dir, admin_key, start_timeout, port) as url,
        _Waiting(url, admin_key, job_timeout) as client,
    ):
        console.print(f"service on {url} (data in {data_dir})")
        model, calib = train_on_cell(client, cell, length, work, seed, name="learning demo")
        console.print(f"model {model['id']} trained on {calib} (calibration short of production)")
        for k in range(passes):
            cfg = cell.for_pass(k)
            row = machine_pass(
                client, model["id"], part, cfg, pass_seed(k, seed), work / f"scan-{k + 1}.csv"
            )
            floor.append(row["floor_rms"])
            rows.append({"pass": k + 1, **row})
            console.print(
                f"pass {k + 1}: mean {row['linear_mean']:+.4f} mm, RMS "
                f"{row['linear_rms']:.4f} mm (floor {floor[-1]:.4f}), angle "
                f"{row['angle_mean']:+.4f}°  [model {model['id']}, u(y) v"
                f"{row['feedforward_version']}]"
            )
            if k == 0 and passes > 1:
                job = client.refine(model["id"], [row["session_id"]])
                try:
                    model = client.wait(f"/v1/models/{job['id']}")
                except ApiError as exc:
                    if not _refused(exc.detail):
                        raise
                    # refused (the pass cannot teach a force law) or kept back (it would
                    # machine worse): the parent runs on, iterating its own u(y)
                    refine_note = f"refine after pass 1 not used: {exc.detail}"
                    console.print(refine_note)
    notes = [
        "The simulated learning cell: the robot's stiffness varies ±15 % along the path, the "
        "part sits on a fixture that gives, the tool wears 3 % in cutting stiffness per pass. "
        "The first model was trained through the API on calibration runs that stop short of "
        "the production force.",
        "Every pass ran over the service (a WebSocket session with learning 'iterate', y sent "
        "each cycle); after it the scan was attached to the session (a derived deflection "
        "dataset and an update of the feedforward u(y)). After pass 1 the model was refined on "
        "it (refine); from pass 2 on the refined model ran and its u(y) was learnt pass "
        "to pass (iterate).",
        "The dashed line is the noise floor: the ideal compensator that knows the stiffness "
        "at every y, on the same cell, seed and wear.",
    ]
    if refine_note is not None:
        notes.append(refine_note)
    page = render_passes_html({"refine after pass 1, then iterate": rows}, notes=notes, floor=floor)
    (out / "index.html").write_text(page)
    document = {
        "total_s": round(time.monotonic() - started, 1),
        "passes": rows,
        "floor_rms": floor,
        "cell": cell.to_dict(),
        "refine": refine_note or "accepted",
    }
    (out / "demo.json").write_text(json.dumps(document, indent=2))
    console.print(f"\nreport: {(out / 'index.html').resolve()}  (total {document['total_s']} s)")
    return document
