"""Validate an uploaded dataset in a throw-away subprocess, never in the server.

A dataset is untrusted input for third-party readers (Open3D's, numpy's). A reader that
aborts (SIGABRT), crashes (SIGSEGV), runs out of memory or loops must take down only a
process made for this one upload, never the server and its live correction sessions. So
:func:`validate_upload` starts ``python -m service.validation`` with a JSON request on
stdin (paths and limits: no untrusted data crosses the pipe, and nothing is pickled). The
child limits itself (address space, CPU time, file size, no core dump) before it opens
anything, unpacks the bundle with :func:`~lfd_deburr.datasets.safe_extract_zip`,
validates it with :func:`~lfd_deburr.datasets.read_dataset`, and writes the
summary as JSON to a result file. The parent waits with a wall-time limit and turns every
way the child can fail into a 422 problem naming the file it was reading.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

__all__ = ["validate_upload", "main"]

_ROOT = Path(__file__).resolve().parents[1]  # the folder holding the service package
_SLOTS: dict[int, threading.BoundedSemaphore] = {}
_SLOTS_LOCK = threading.Lock()
_STDERR_TAIL = 4096
_MARK = "lfd-validate: reading "


def _slots(n: int) -> threading.BoundedSemaphore:
    with _SLOTS_LOCK:
        if n not in _SLOTS:
            _SLOTS[n] = threading.BoundedSemaphore(n)
        return _SLOTS[n]


def _signal_name(number: int) -> str:
    try:
        return signal.Signals(number).name
    except ValueError:
        return f"signal {number}"


def _tail(path: Path) -> str:
    try:
        with open(path, "rb") as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(0, fh.tell() - _STDERR_TAIL))
            return fh.read().decode("utf-8", "replace")
    except OSError:
        return ""


def _last_file(stderr: str, default: str) -> str:
    names = [ln[len(_MARK) :].strip() for ln in stderr.splitlines() if ln.startswith(_MARK)]
    return names[-1] if names else default


def _reason(stderr: str) -> str:
    """The reader's own last words, if it left any (e.g. glibc's "buffer overflow
    detected", RPly's "Line too long"), shortened."""
    import re

    stderr = re.sub(r"\x1b\[[0-9;]*m", "", stderr)  # Open3D colours its warnings
    # a traceback's indented frame lines name server code: not for the client
    lines = [
        ln.strip()
        for ln in stderr.splitlines()
        if ln.strip() and not ln[0].isspace() and not ln.startswith((_MARK, "Traceback"))
    ]
    text = "; ".join(lines[-2:])
    return text[:200]


def _child_request(folder: Path, scratch: Path, settings, zip_path, error_profile: bool) -> dict:
    """The child's JSON request: what to read, where its result goes, its limits."""
    return {
        "folder": str(folder),
        "zip": None if zip_path is None else str(zip_path),
        "result": str(scratch / "validation.json"),
        "error_profile": bool(error_profile),
        "memory_bytes": int(settings.validate_memory_bytes),
        "cpu_s": float(settings.validate_timeout_s),
        "limits": {
            "max_member_bytes": int(settings.max_unpacked_bytes),
            "max_total_bytes": int(settings.max_unpacked_bytes),
            "max_members": int(settings.max_zip_members),
            "max_ratio": float(settings.max_zip_ratio),
        },
    }


def _child_env() -> dict[str, str]:
    """The child's environment: this service package importable, one thread per library
    (thread pools reserve address space the memory limit would count)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(_ROOT), *filter(None, [env.get("PYTHONPATH")])])
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env[name] = "1"
    return env


def _run_child(request: dict, scratch: Path, settings, default_name: str) -> int:
    """Run the child on ``request`` (one of ``validate_workers`` at once), its output in
    ``scratch/validation.log``; its exit status. 422 naming the file it was reading when
    it ran past ``validate_timeout_s`` (s; it is killed)."""
    from service.problems import Problem

    log_path = scratch / "validation.log"
    timeout = float(settings.validate_timeout_s)
    with _slots(max(1, int(settings.validate_workers))):
        with open(log_path, "wb") as log:
            # -P: the scratch folder (the working directory) must not be on the child's path
            proc = subprocess.Popen(
                [sys.executable, "-P", "-m", "service.validation"],
                stdin=subprocess.PIPE,
                stdout=log,
                stderr=log,
                env=_child_env(),
                cwd=str(scratch),
                close_fds=True,
                start_new_session=True,
            )
            try:
                proc.stdin.write(json.dumps(request).encode())
                proc.stdin.close()
            except BrokenPipeError:
                pass
            try:
                return proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                name = _last_file(_tail(log_path), default_name)
                raise Problem(
                    422,
                    f"could not read {name}: reading took longer than "
                    f"{timeout:g} s and was stopped; nothing was stored",
                    name,
                ) from None


def _child_result(request: dict, rc: int, stderr: str, name: str) -> dict:
    """The child's result when it gave one that says the dataset is valid; 422 naming
    ``name`` (the file it was reading) when it crashed, gave none or refused the data,
    ``OSError`` ENOSPC when the disk filled up."""
    from service.problems import Problem

    result = None
    try:
        result = json.loads(Path(request["result"]).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        pass
    if rc != 0 or not isinstance(result, dict):
        if rc < 0:
            why = f"the reader crashed ({_signal_name(-rc)}, signal {-rc})"
        elif rc == 0:
            why = "the reader gave no result"
        else:
            why = f"the reader exited with status {rc}"
        detail = _reason(stderr)
        raise Problem(
            422,
            f"could not read {name}: {why}{': ' + detail if detail else ''}; nothing was stored",
            name,
        )
    if result.get("disk_full"):  # the server's condition, not the client's: 507
        raise OSError(errno.ENOSPC, f"No space left on device (unpacking {name})")
    if not result.get("ok"):
        raise Problem(
            422, str(result.get("message", "invalid dataset")), str(result.get("field", name))
        )
    return result


def validate_upload(
    folder: Path,
    scratch: Path,
    settings,
    zip_path: Path | None = None,
    zip_label: str = "bundle.zip",
    error_profile: bool = False,
) -> dict:
    """Unpack (a bundle) and validate a dataset in a subprocess; its facts as a dict.

    Parameters
    ----------
    folder : Path
        The dataset folder (for a bundle: where it is unpacked; must not exist yet).
    scratch : Path
        The upload's scratch folder (request, result and log files go here).
    settings : service.settings.Settings
        Limits: ``validate_memory_bytes``, ``validate_timeout_s``, ``validate_workers``,
        ``max_unpacked_bytes``, ``max_zip_members``, ``max_zip_ratio``.
    zip_path : Path, optional
        A zip bundle to unpack into ``folder`` first.
    zip_label : str
        The bundle's name in errors (``"ramp.zip:member"``).
    error_profile : bool
        Also measure the scan's error profile e(y) there
        (:func:`lfd_deburr.learning.error_profile`: the metrology pipeline on the
        untrusted scan, so in the child too).

    Returns
    -------
    dict
        ``id``, ``sha256``, ``kind``, ``name``, ``summary``, ``root`` (the folder holding
        manifest.json) and ``files`` (manifest name → path), paths inside ``folder``; with
        ``error_profile``, ``profile``: ``(y, e, theta)`` as float arrays (mm, mm, deg;
        NaN for an empty bin).

    Raises
    ------
    Problem
        422 naming the file and field for invalid data, and for a reader that crashed,
        ran out of memory or time (the child is killed; the caller removes ``scratch``).
    """
    from service.problems import Problem  # here: the child need not import FastAPI

    request = _child_request(folder, scratch, settings, zip_path, error_profile)
    default_name = zip_label if zip_path is not None else "the dataset"
    rc = _run_child(request, scratch, settings, default_name)
    stderr = _tail(scratch / "validation.log")
    name = _last_file(stderr, default_name)
    result = _child_result(request, rc, stderr, name)
    base = Path(folder).resolve()
    root = Path(result["root"]).resolve()
    files = {n: Path(p).resolve() for n, p in result["files"].items()}
    for p in (root, *files.values()):
        if p != base and base not in p.parents:  # the child names only its own files
            raise Problem(422, "the dataset names a file outside its folder", name)
    result["root"], result["files"] = root, files
    if error_profile:
        import numpy as np

        prof = result.get("profile") or {}
        y, e, theta = (np.array(prof.get(k, []), dtype=np.float64) for k in ("y", "e", "theta"))
        result["profile"] = (y, e, theta)
    return result


# -- in the child ------------------------------------------------------------------------------
def _limit(memory_bytes: int, cpu_s: float, file_bytes: int) -> None:
    import resource

    def cap(which, value):
        _, hard = resource.getrlimit(which)
        if hard != resource.RLIM_INFINITY:
            value = min(value, hard)
        resource.setrlimit(which, (value, hard))

    cap(resource.RLIMIT_CORE, 0)
    if memory_bytes > 0:
        cap(resource.RLIMIT_AS, int(memory_bytes))
    if cpu_s > 0:
        cap(resource.RLIMIT_CPU, int(cpu_s) + 1)
    cap(resource.RLIMIT_FSIZE, int(file_bytes))


def _run(request: dict) -> dict:
    from lfd_deburr.datasets import read_dataset, safe_extract_zip
    from lfd_deburr.errors import InputError

    current = ["dataset"]

    def reading(name: str) -> None:
        current[0] = name
        sys.stderr.write(f"{_MARK}{name}\n")
        sys.stderr.flush()

    folder = Path(request["folder"])
    try:
        if request.get("zip"):
            reading(Path(request["zip"]).name)
            safe_extract_zip(request["zip"], folder, **request["limits"])
        ds = read_dataset(folder, on_read=reading)
        try:
            reference = getattr(ds.manifest, "reference", None)  # kinds with a scan
            if reference is not None and reference.type == "mesh":
                # the mesh is read (by Open3D) here, where a crash costs only this process
                from lfd_deburr.metrology.reference import MeshReference

                reading(reference.path)
                try:
                    MeshReference(ds.root / reference.path)
                except InputError as exc:
                    raise InputError(reference.path, exc.message) from None
            out = {
                "ok": True,
                "id": ds.id,
                "sha256": ds.sha256,
                "kind": ds.kind,
                "name": ds.name,
                "summary": ds.summary(),
                "root": str(ds.root),
                "files": {n: str(p) for n, p in ds.files.items()},
            }
            if request.get("error_profile"):
                out["profile"] = _error_profile(ds, reading)
            return out
        finally:
            ds.close()
    except (InputError, OSError) as exc:
        # a full disk (also behind a library's "cannot extract" InputError) is reported as
        # such; EFBIG is left out: here it is this process's own file-size limit
        cause = exc
        while cause is not None:
            if isinstance(cause, OSError) and cause.errno in (errno.ENOSPC, errno.EDQUOT):
                return {"ok": False, "disk_full": True, "field": current[0], "message": str(cause)}
            cause = cause.__cause__ or cause.__context__
        if isinstance(exc, InputError):
            return {"ok": False, "field": exc.field, "message": exc.message}
        return {
            "ok": False,
            "field": current[0],
            "message": f"could not read {current[0]}: {exc.strerror or exc}",
        }
    except MemoryError:
        limit = request.get("memory_bytes", 0) / 2**20
        return {
            "ok": False,
            "field": current[0],
            "message": f"could not read {current[0]}: "
            f"reading needs more memory than the limit of {limit:.0f} MiB; nothing was stored",
        }


def _error_profile(ds, reading) -> dict:
    """e(y) of a dataset's scan as JSON lists (NaN: None), measured in the child."""
    import math

    from lfd_deburr.learning import error_profile

    m = ds.manifest
    reading(m.scan)
    y, e, theta = error_profile(ds.scan_points, ds.reference(), m.scan_direction, m.normal)

    def plain(values) -> list:
        return [float(v) if math.isfinite(v) else None for v in values]

    return {"y": plain(y), "e": plain(e), "theta": plain(theta)}


def main() -> int:
    """Child entry point: a JSON request on stdin, the result in its ``result`` file."""
    request = json.loads(sys.stdin.read())
    limits = request["limits"]
    _limit(request["memory_bytes"], request["cpu_s"], limits["max_member_bytes"] + 2**20)
    result = _run(request)
    out = Path(request["result"])
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps(result, allow_nan=False), encoding="utf-8")
    os.replace(tmp, out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
