"""``lfd-deburr demo``: the whole product, end to end, on the simulated cell.

1. start the service on a free loopback port with a fresh data directory;
2. upload calibration runs (``data/samples`` when present, else simulated) over HTTP;
3. train a DMP-L/DMP-AL model through the API;
4. machine the thesis's workpieces with every process: the product's policies (DMP-L,
   DMP-AL, :data:`SERVICE_PROCESSES`) over the service, the simulated controller asking for
   each cycle's correction over a WebSocket (:class:`service.client.RemotePolicy`); the
   comparison processes (SGP and the force-control baselines) in-process, through the
   policy objects the service's sessions are built from
   (:func:`lfd_deburr.control.factory.make_policy`, same settings): they leave the same
   part as over the WebSocket, to the last bit (``tests/test_demo.py`` checks it);
5. upload every machined part and run one batch report per workpiece through the API;
6. write ``index.html`` (our figures beside the thesis's Tables 7.2–7.8, with reductions
   against SGP and against the best baseline, the δ(y)/θ(y) overlays of SGP, DMP-L and
   DMP-AL and a chart of the reductions), the service's reports, and ``demo.json``.

Why the split: a pass over the WebSocket costs many times the CPU and wall time of the same
pass in-process (figures in benchmarks/README.md). All 35 passes over the socket made a
newcomer's first run minutes long, and the 25 baseline sessions showed nothing about the
service that the 10 DMP sessions do not.

The service runs in its own process; the passes run :data:`PARALLEL_PASSES` at a time, each
in a worker process of its own, so the cells' simulation and client code overlap with the
service and with each other instead of taking turns on one interpreter lock (measured
side by side on this 2-core machine: 4–15 % less machining time than threads).
"""

from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from contextlib import contextmanager
from multiprocessing import get_context
from pathlib import Path

import httpx
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from lfd_deburr.control.base import Flag
from lfd_deburr.control.factory import MODEL_POLICIES, make_policy
from lfd_deburr.reports.experiment import (
    experiment_rows,
    quoted_baselines_note,
    render_experiment_html,
)
from lfd_deburr.reports.thesis import THESIS_BASELINES
from lfd_deburr.sim import SimConfig, run_pass
from lfd_deburr.sim.dataset import STANDARD_SET, write_deflection_dataset
from lfd_deburr.sim.experiment import (
    PROCESSES,
    WORKPIECES,
    baseline_params,
    baseline_setpoints,
    setpoint_note,
    workpiece,
)
from lfd_deburr.sim.profiles import make_profile
from lfd_deburr.sim.scanner import plane_form_error
from service.client import Client, RemotePolicy

__all__ = [
    "CALIBRATION_RUNS",
    "SERVICE_PROCESSES",
    "START_TIMEOUT_S",
    "DemoError",
    "run_demo",
    "service_process",
]

SAMPLES = Path(__file__).resolve().parent.parent / "data" / "samples"
#: calibration runs the model is trained on (names of :data:`STANDARD_SET`)
CALIBRATION_RUNS = ("ramp-450", "straight-450")
#: passes machined at once (each over the service is one WebSocket session)
PARALLEL_PASSES = 3
#: processes whose every cycle is asked of the service; the others run in-process
SERVICE_PROCESSES = MODEL_POLICIES
#: what the page and ``demo.json`` call the two ways a pass runs
WHERE = {True: "service", False: "in-process"}
#: processes whose δ(y), θ(y) the page overlays per workpiece
OVERLAID = ("SGP", "DMP-L", "DMP-AL")


def model_k_c(model: dict) -> float:
    """The cutting stiffness (N/mm) the model's calibration runs measured
    (``metrics.loop_gain.k_c_n_per_mm``), the force-holding baselines' setpoint rule's
    k_c (:func:`~lfd_deburr.sim.experiment.baseline_setpoints`).

    Raises
    ------
    DemoError
        When the training measured none (no calibration run had a set depth).
    """
    k_c = ((model.get("metrics") or {}).get("loop_gain") or {}).get("k_c_n_per_mm")
    if k_c is None:
        raise DemoError(
            "the model's calibration runs measured no cutting stiffness k_c (no set depth in "
            "their manifests): the baselines' force setpoint cannot be chosen"
        )
    return float(k_c)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


#: How long the demo waits for its service to answer ``/v1/health`` (s) unless told
#: (``lfd-deburr demo --start-timeout``, ``LFD_DEMO_START_TIMEOUT``): a few seconds on a
#: quiet machine, minutes on a loaded one.
START_TIMEOUT_S = 300.0


class DemoError(RuntimeError):
    """The demo cannot go on (its service did not start, a job did not finish in time): the
    command prints the message as one line."""


@contextmanager
def service_process(
    data_dir: Path, admin_key: str, timeout: float = START_TIMEOUT_S, port: int | None = None
):
    """Run ``lfd-deburr serve`` in a child process on ``port`` (default: a free one) of
    127.0.0.1; yield its base URL once it answers ``/v1/health`` (:class:`DemoError` if it
    exits first or does not answer within ``timeout`` s); stop it after."""
    port = port or _free_port()
    env = {**os.environ, "LFD_ADMIN_KEY": admin_key}
    env.pop("LFD_DATABASE_URL", None)  # the demo's data stay in its own directory
    log = open(data_dir.parent / "service.log", "wb")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "lfd_app",
            "serve",
            "--host",
            "127.0.0.1",
            "--port",
            str(port),
            "--data-dir",
            str(data_dir),
            "--log-level",
            "warning",
        ],
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + timeout
        while True:
            if proc.poll() is not None:
                raise DemoError(
                    f"the service exited (code {proc.returncode}); see "
                    f"{data_dir.parent / 'service.log'}"
                )
            try:
                if httpx.get(f"{url}/v1/ready", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise DemoError(
                    f"the demo's service did not answer within {timeout:g} s (a loaded "
                    "machine? raise --start-timeout or LFD_DEMO_START_TIMEOUT); see "
                    f"{data_dir.parent / 'service.log'}"
                )
            time.sleep(0.2)
        yield url
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


def _calibration_folders(work: Path, seed: int) -> list[Path]:
    """The committed samples when this is a checkout; otherwise simulate them."""
    folders = []
    for name in CALIBRATION_RUNS:
        sample = SAMPLES / name
        if (sample / "manifest.json").is_file():
            folders.append(sample)
            continue
        kind, params, run_seed = STANDARD_SET[name]
        result = run_pass(make_profile(kind, **params), None, SimConfig(), seed=run_seed + seed)
        folders.append(
            write_deflection_dataset(result, work / "calibration" / name, name, log_every=10)
        )
    return folders


def _warm() -> None:
    """A pool worker's first task: importing this module is the warm-up."""


def _flag_counts(flags) -> dict[str, int]:
    """Cycles per flag (wire names), as a session's summary counts them."""
    counts = {f.name.lower(): int(((flags & f) != 0).sum()) for f in Flag if f}
    return {name: n for name, n in counts.items() if n}


def _machine(
    url: str,
    key: str,
    model_id: str,
    name: str,
    process: str,
    seed: int,
    length: float | None,
    config: SimConfig,
    parts_dir: Path,
    over_service: bool = True,
    params: dict[str, float] | None = None,
) -> dict:
    """One pass, the part uploaded as a dataset (in a worker process of its own, see the
    module's note).

    ``over_service``: through a WebSocket session, every cycle's correction from the
    service; otherwise the policy in this process, built by the factory the service's
    sessions use with the same settings (default limits; baselines take no tool offset).
    ``params``: the policy's gains (a session's ``params``), the same either way.
    """
    params = dict(params or {})
    with Client(url, key) as client:
        started, cpu = time.monotonic(), time.process_time()
        if over_service:
            body = {"policy": process, "dt": config.dt, "params": params}
            if process in MODEL_POLICIES:
                body["model_id"] = model_id
            session = client.open_session(**body)
            policy = RemotePolicy(client, session)
            try:
                result = run_pass(workpiece(name, length), policy, config, seed=seed)
            finally:
                policy.close()
                summary = client.close_session(session["id"])
            cycles, flags, step_us = summary["cycles"], summary["flags"], summary["latency_us"]
        else:
            result = run_pass(
                workpiece(name, length),
                make_policy(process, dt=config.dt, **params),
                config,
                seed=seed,
            )
            cycles, flags, step_us = len(result.log.t), _flag_counts(result.log.flags), None
        machine_s, cpu_s = time.monotonic() - started, time.process_time() - cpu
        label = PROCESSES[process]
        folder = write_deflection_dataset(
            result, parts_dir / f"{name}-{process}", f"{name} {label}", log_every=10
        )
        uploaded = client.upload_dataset(folder)
        upload_s = time.monotonic() - started - machine_s
        on = result.on_material()
        return {
            "workpiece": name,
            "process": process,
            "label": label,
            "where": WHERE[over_service],
            "params": params,
            "dataset_id": uploaded["id"],
            "cycles": cycles,
            "log_cycles": len(result.log.t),
            "flags": flags,
            "server_step_us": step_us,
            "machine_s": round(machine_s, 3),
            "machine_cpu_s": round(cpu_s, 3),
            "upload_s": round(upload_s, 3),
            "mean_fn": float(result.log.fn[on].mean()),
            "local_metrics": plane_form_error(result.scan),
        }


def _machine_keys(data_dir: Path, machines: list[tuple[str, str]]) -> dict:
    """An engineer key (opens sessions, uploads its part) per ``(workpiece, process)``,
    written to the service's database as ``lfd-deburr keys create`` does."""
    from service.auth import create_key
    from service.settings import Settings
    from service.storage import make_engine, make_sessionmaker

    engine = make_engine(Settings(data_dir=data_dir, database_url=None).url)
    try:
        with make_sessionmaker(engine)() as db:
            return {
                m: create_key(db, "engineer", f"demo machine {m[0]} {m[1]}")[0] for m in machines
            }
    finally:
        engine.dispose()


class _Waiting(Client):
    """The demo's client: each job waited for up to ``job_timeout`` s, then
    :class:`DemoError`."""

    def __init__(self, url: str, admin_key: str, job_timeout: float) -> None:
        super().__init__(url, admin_key)
        self.job_timeout = job_timeout

    def wait(self, path: str, timeout: float | None = None, **kw) -> dict:
        try:
            return super().wait(path, self.job_timeout if timeout is None else timeout, **kw)
        except TimeoutError as e:
            raise DemoError(
                f"{e} (a loaded machine? raise --job-timeout or LFD_DEMO_JOB_TIMEOUT)"
            ) from None


class _Laps:
    """Wall time per stage (s), in the order the stages ran (``demo.json``'s timings)."""

    def __init__(self) -> None:
        self.timings: dict[str, float] = {}

    def lap(self, stage: str, since: float) -> float:
        now = time.monotonic()
        self.timings[stage] = round(now - since, 2)
        return now


def run_demo(
    out: Path = Path("demo-out"),
    workpieces=tuple(WORKPIECES),
    processes=tuple(PROCESSES),
    length: float | None = None,
    seed: int = 0,
    console: Console | None = None,
    port: int | None = None,
    data_dir: Path | None = None,
    start_timeout: float = START_TIMEOUT_S,
    job_timeout: float = 1800.0,
) -> dict:
    """Run the end-to-end demo; return ``demo.json``'s content.

    Parameters
    ----------
    out : Path
        Output folder (created; an earlier demo's files in it are replaced).
    workpieces, processes : sequence of str
        Keys of :data:`~lfd_deburr.sim.experiment.WORKPIECES` / ``PROCESSES``; SGP
        (``"none"``) first so reductions are against it.
    length : float, optional
        Shorten the workpieces (mm) for a quick run; the thesis's 40 mm by default.
    seed : int
        Simulator seed.
    port : int, optional
        Port of the demo's service on 127.0.0.1 (default: a free one), e.g. to open its
        ``/docs`` while the demo runs.
    data_dir : Path, optional
        The service's data directory, kept after the run (default: a fresh one under
        ``out/work``, replaced on every run).
    start_timeout, job_timeout : float
        How long to wait for the service to start, and for each training or report job
        (s); :class:`DemoError` after.
    """
    console = console or Console()
    started = time.monotonic()
    out = Path(out)
    work = _fresh_work(out)
    data_dir = Path(data_dir) if data_dir is not None else work / "service-data"
    admin_key = secrets.token_urlsafe(24)
    config = SimConfig()
    laps = _Laps()
    pool = _warm_pool()
    with service_process(data_dir, admin_key, start_timeout, port) as url:
        console.print(f"service on {url} (data in {data_dir})")
        client = _Waiting(url, admin_key, job_timeout)
        t = time.monotonic()
        model, t = _train_model(client, work, seed, console, laps, t)
        # each machine with a key of its own, as a plant gives each cell one: a key's share
        # of the API (service/share.py) is its own, not the other machines'
        machine_keys = _machine_keys(data_dir, [(n, p) for n in workpieces for p in processes])
        k_c = model_k_c(model)
        setpoints = baseline_setpoints(k_c, workpieces)
        run = _Machining(
            url, machine_keys, model["id"], workpieces, processes, seed, length, config
        )
        run.setpoints = setpoints
        passes, report_ids, t = run.all(client, pool, work / "parts", console, laps, t)
        results, profiles = _collect_reports(client, report_ids, passes, workpieces, out)
        laps.lap("reports (the rest)", t)
        client.close()
    rows = experiment_rows(results)
    held = {p for p in processes if baseline_params(p, 1.0)}
    limit = make_policy("switching").force_ref
    note = setpoint_note(k_c, setpoints, limit) if held else ""
    document = _write_outputs(
        out, rows, passes, profiles, workpieces, model, config, laps, note, setpoints
    )
    document["total_s"] = round(time.monotonic() - started, 1)
    (out / "demo.json").write_text(json.dumps(document, indent=2, default=str))
    shutil.rmtree(work / "parts", ignore_errors=True)
    local = {p["label"] for p in passes if p["where"] == WHERE[False]}
    _print_summary(console, rows, local, note)
    stages = ", ".join(f"{k}: {v} s" for k, v in laps.timings.items())
    console.print(
        f"\nreport: {(out / 'index.html').resolve()}  (total {document['total_s']} s; {stages})"
    )
    return document


def _fresh_work(out: Path) -> Path:
    """``out`` created; its ``work`` folder (the service's data directory and scratch)
    emptied: fresh every run."""
    out.mkdir(parents=True, exist_ok=True)
    work = out / "work"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir()
    return work


def _warm_pool() -> ProcessPoolExecutor:
    """The pass workers, started now: they import the simulator (≈ 2 CPU-s each,
    scikit-learn included) while the service starts and the model trains, instead of
    after; entered (and shut down) with the machining, or at exit if the demo fails
    before it."""
    pool = ProcessPoolExecutor(PARALLEL_PASSES, mp_context=get_context("spawn"))
    for _ in range(PARALLEL_PASSES):
        pool.submit(_warm)
    return pool


def _train_model(client, work: Path, seed: int, console, laps: _Laps, t: float):
    """Upload the calibration runs and train the demo's model through the API, with a
    progress bar; ``(model, time of the lap's end)``."""
    calib = [client.upload_dataset(f) for f in _calibration_folders(work, seed)]
    console.print(f"uploaded calibration runs {[c['id'] for c in calib]} over HTTP")
    t = laps.lap("upload calibration", t)
    job = client.train("demo", [c["id"] for c in calib], {"estimator": "auto"})
    with Progress(
        TextColumn("training {task.fields[stage]}"),
        BarColumn(),
        TimeElapsedColumn(),
        console=console,
        transient=True,
    ) as bar:
        task = bar.add_task("train", total=1.0, stage="queued")
        model = client.wait(
            f"/v1/models/{job['id']}",
            on_status=lambda b: bar.update(
                task, completed=b.get("progress", 0.0), stage=b.get("stage", "")
            ),
        )
    console.print(f"model {model['id']} ready")
    return model, laps.lap("train", t)


class _Machining:
    """Every pass of the demo, in two stages, one after the other, so each has its own
    time in demo.json: the comparison processes in-process (seconds), then the product's
    policies over the service, one workpiece after the other. A workpiece's batch report
    starts as soon as its last part is uploaded; the service's job worker runs it at idle
    priority, in the CPU time the WebSocket round trips leave."""

    def __init__(self, url, keys, model_id, workpieces, processes, seed, length, config):
        self.url, self.keys, self.model_id = url, keys, model_id
        self.workpieces, self.processes = workpieces, processes
        self.seed, self.length, self.config = seed, length, config
        self.passes: list[dict] = []
        self.report_ids: dict[str, str] = {}
        #: the force-holding baselines' setpoint per workpiece (N), :func:`baseline_setpoints`
        self.setpoints: dict[str, float] = {}

    def all(self, client, pool, parts: Path, console, laps: _Laps, t: float):
        """Machine and upload every part; ``(passes in workpiece × process order, report
        job id per workpiece, time of the last lap's end)``."""
        pairs = [(n, p) for n in self.workpieces for p in self.processes]
        stages = [
            (False, [(n, p) for n, p in pairs if p not in SERVICE_PROCESSES]),
            (True, [(n, p) for n, p in pairs if p in SERVICE_PROCESSES]),
        ]
        left = {name: len(self.processes) for name in self.workpieces}
        columns = (TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn())
        with Progress(*columns, TimeElapsedColumn(), console=console) as bar, pool:
            tasks = {
                over: bar.add_task(
                    f"machining {'over WebSocket' if over else 'in-process'}", total=len(jobs)
                )
                for over, jobs in stages
                if jobs
            }
            for over, jobs in stages:
                if not jobs:
                    continue
                for done in as_completed([self._submit(pool, parts, over, *j) for j in jobs]):
                    done_pass = done.result()
                    self.passes.append(done_pass)
                    bar.advance(tasks[over])
                    left[done_pass["workpiece"]] -= 1
                    if left[done_pass["workpiece"]] == 0:
                        self._start_report(client, done_pass["workpiece"])
                where = "over the service" if over else "in-process"
                t = laps.lap(f"machine {where} and upload parts", t)
        order = {pair: i for i, pair in enumerate(pairs)}
        self.passes.sort(key=lambda p: order[p["workpiece"], p["process"]])
        return self.passes, self.report_ids, t

    def _submit(self, pool, parts: Path, over: bool, name: str, process: str):
        key = self.keys[name, process]
        args = (self.url, key, self.model_id, name, process, self.seed, self.length)
        params = baseline_params(process, self.setpoints.get(name))
        return pool.submit(_machine, *args, self.config, parts, over, params)

    def _start_report(self, client, name: str) -> None:
        mine = sorted(
            (p for p in self.passes if p["workpiece"] == name),
            key=lambda p: self.processes.index(p["process"]),
        )
        job = client.report(
            [{"dataset_id": p["dataset_id"], "label": p["label"]} for p in mine],
            title=name,
            # the reports' reductions against SGP, as the page's
            baseline=mine[0]["label"] if mine[0]["process"] == "none" else None,
        )
        self.report_ids[name] = job["id"]


def _collect_reports(client, report_ids, passes, workpieces, out: Path):
    """Wait for each workpiece's batch report, save its HTML/CSV/JSON under
    ``out/reports``; ``(metrics per workpiece and label, δ/θ profiles to overlay)``."""
    reports_dir = out / "reports"
    reports_dir.mkdir(exist_ok=True)
    results: dict[str, dict] = {}
    profiles: dict[str, list] = {}
    for name in workpieces:
        done = client.wait(f"/v1/reports/{report_ids[name]}")
        for ext in ("html", "csv"):
            (reports_dir / f"{name}.{ext}").write_text(
                client.get_text(f"/v1/reports/{report_ids[name]}.{ext}")
            )
        (reports_dir / f"{name}.json").write_text(json.dumps(done["result"], indent=2))
        fn = {p["label"]: p["mean_fn"] for p in passes if p["workpiece"] == name}
        scans = done["result"]["scans"]
        results[name] = {
            s["label"]: {
                "linear": s["metrics"]["linear"],
                "angular": s["metrics"]["angular"],
                "mean_fn": fn[s["label"]],
            }
            for s in scans
        }
        # The service's own δ(y)/θ(y) bins, for the page's overlays.
        profiles[name] = [
            (s["label"], s["metrics"]["profile"]) for s in scans if s["label"] in OVERLAID
        ]
    return results, profiles


def _notes(passes, config, setpoint: str) -> list[str]:
    """The page's notes: where each process ran, and how the baselines were tuned."""
    remote = [p for p in passes if p["where"] == WHERE[True]]
    local = [p for p in passes if p["where"] == WHERE[False]]
    notes = [f"Model trained through the API on {', '.join(CALIBRATION_RUNS)}."]
    if remote:
        labels = sorted({p["label"] for p in remote}, key=list(PROCESSES.values()).index)
        notes.append(
            f"{' and '.join(labels)} ran over the service: every control cycle's "
            f"correction came from it over a WebSocket, one message per "
            f"{config.dt * 1000:.0f} ms cycle ({sum(p['cycles'] for p in remote)} "
            "cycles in all)."
        )
    if local:
        labels = sorted({p["label"] for p in local}, key=list(PROCESSES.values()).index)
        notes.append(
            f"{', '.join(labels)} ran in-process (marked so in the tables), through "
            "the same policy objects and settings the service builds for a session "
            "of that name: over the WebSocket they leave the same part, to the last "
            "bit, and only take longer. Every part, wherever it was machined, was "
            "uploaded and measured by the service's batch report."
        )
    if setpoint:
        notes.append(setpoint)
    return notes


def _write_outputs(
    out: Path, rows, passes, profiles, workpieces, model, config, laps, setpoint, setpoints
) -> dict:
    """Write ``index.html``; return ``demo.json``'s content (``total_s`` still to add)."""
    page = render_experiment_html(
        rows,
        {n: f"reports/{n}.html" for n in workpieces},
        notes=_notes(passes, config, setpoint),
        profiles=profiles,
        where={p["label"]: p["where"] for p in passes},
    )
    (out / "index.html").write_text(page)
    groups = {over: [p for p in passes if p["where"] == WHERE[over]] for over in (True, False)}
    return {
        "timings_s": laps.timings,
        "total_s": None,
        # per way a pass ran: summed over its passes (s), the machining's wall time,
        # the worker's CPU time for it (not the service's) and the part's upload
        "machine_s": {
            WHERE[over]: {
                k: round(sum(p[k] for p in group), 2)
                for k in ("machine_s", "machine_cpu_s", "upload_s")
            }
            for over, group in groups.items()
            if group
        },
        "model": {"id": model["id"], "metrics": model.get("metrics", {})},
        # the force-holding baselines' setpoint per workpiece (N) and the rule that chose it
        "baseline_setpoints_n": setpoints,
        "baseline_setpoint_rule": setpoint,
        "passes": passes,
        "rows": [r.to_dict() for r in rows],
    }


def _print_summary(console: Console, rows, in_process=frozenset(), setpoint: str = "") -> None:
    by_piece: dict[str, list] = {}
    for r in rows:
        by_piece.setdefault(r.workpiece, []).append(r)
    for name, piece_rows in by_piece.items():
        table = Table(title=f"{name} (thesis in brackets; * in-process)")
        for col in ("process", "lin. MEAN mm", "lin. RMS mm", "ang. MEAN °", "vs SGP", "Fn N"):
            table.add_column(col, justify="right")
        for r in piece_rows:

            def both(group, stat, r=r):
                theirs = (r.thesis or {}).get(group, {}).get(stat)
                ours = r.ours[group][stat]
                return f"{ours:.4f}" + (f" [{theirs:.4f}]" if theirs is not None else "")

            cut = r.vs_sgp.get("linear_mean_pct")
            table.add_row(
                r.label + (" *" if r.label in in_process else ""),
                both("linear", "mean"),
                both("linear", "rms"),
                both("angular", "mean"),
                "" if cut is None else f"{cut:+.0f} %",
                f"{r.mean_fn:.1f}",
            )
        console.print(table)
    # what the columns mean, once: nothing printed here needs a source file to be read
    console.print(
        "Brackets: the thesis's figures for the same workpiece and process. vs SGP: "
        "100·(|SGP's linear MEAN| − |this one's|)/|SGP's|, the standard grinding process on "
        "the same workpiece as the base (positive: less error; a large negative value: far "
        "more error than SGP, whose figure may be near zero). Fn: the pass's mean normal "
        "force (N). * ran in this process, the rest through the service's sessions."
    )
    if setpoint:
        console.print(setpoint)
    if any(r.label in THESIS_BASELINES for r in rows):
        console.print(quoted_baselines_note())
