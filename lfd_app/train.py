"""``lfd-deburr train`` and ``lfd-deburr inspect``: model artifacts from deflection datasets.

    lfd-deburr train data/samples/ramp-450 data/samples/straight-450 --out model.json
    lfd-deburr inspect model.json --plot fit.png

Bad input ends with one line ``error: <field>: <message>`` on stderr and exit code 2, never a
traceback; the output file is written to a temporary name and renamed, so a failed run
leaves no partial file.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np
import typer

from lfd_deburr.errors import InputError

__all__ = ["train", "inspect", "write_atomic", "plot_artifact"]


def write_atomic(path: Path, data: bytes, field: str = "--out") -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and a rename."""
    path = Path(path)
    if not path.parent.is_dir():
        raise InputError(field, f"the folder {path.parent} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent or ".")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _fail(console, exc: InputError):
    console.print(
        f"error: {exc.field}: {exc.message}", markup=False, highlight=False, soft_wrap=True
    )
    raise typer.Exit(2)


#: `train`'s longer option declarations, named so the command's signature reads at once
_TRAIN_ESTIMATOR = typer.Option(
    "auto",
    help="auto (rbf and bayes compared by grouped CV), all (also mlp; slow), rbf, bayes or mlp.",
)
_TRAIN_ANGULAR = typer.Option(
    True, "--angular/--no-angular", help="Also learn the angular deviation (DMP-AL)."
)
_TRAIN_FORCE_LIMIT = typer.Option(
    None,
    help="Cell force limit L (N): no correction at or above it (default: the "
    "calibration profile's, else 40).",
)
_TRAIN_BEYOND_RANGE = typer.Option(
    None,
    help="Between the top of the training force range and L: hold (default) or extrapolate.",
)
_TRAIN_FORCE = typer.Option(
    False, "--force", help="Train even when the loop gain k_c·δ̂′/(1 + k_c·δ̂′) is above 0.9."
)
_TRAIN_CONFIG = typer.Option(
    None, help="JSON file with more TrainConfig fields (overridden by the options above)."
)
_TRAIN_CALIBRATION = typer.Option(
    None,
    help="The calibration profile (calibration.toml) the data were recorded with: its "
    "force limit is used and its content hash recorded in the artifact.",
)
_TRAIN_REFINE = typer.Option(
    None,
    help="Refine this model artifact (docs/design.md §10): DATASETS are its training "
    "datasets, --pass the new pass-derived ones; its training settings are reused.",
)
_TRAIN_PASSES = typer.Option(
    [],
    "--pass",
    help="With --refine: a pass-derived deflection dataset (repeat, oldest first).",
)
_TRAIN_FORGETTING = typer.Option(
    None,
    help="With --refine: forgetting factor λ in (0, 1]; a dataset k passes older than the "
    "newest weighs λ^k (default: pass j counts j + 1 times, calibration runs once).",
)


def train(
    datasets: list[Path] = typer.Argument(..., help="Deflection datasets: folders or .zip."),
    out: Path = typer.Option(..., "--out", "-o", help="Model artifact to write (JSON)."),
    estimator: str = _TRAIN_ESTIMATOR,
    angular: bool = _TRAIN_ANGULAR,
    force_limit: float | None = _TRAIN_FORCE_LIMIT,
    beyond_range: str | None = _TRAIN_BEYOND_RANGE,
    force: bool = _TRAIN_FORCE,
    bin_width: float = typer.Option(0.5, help="y bin width of δ(y), θ(y) (mm)."),
    trim: float = typer.Option(1.0, help="Trim inside each end of the contact span (mm)."),
    inputs: str = typer.Option("fn", help="Force inputs: fn (thesis 6.2) or fn_ft."),
    config: Path | None = _TRAIN_CONFIG,
    calibration: Path | None = _TRAIN_CALIBRATION,
    refine: Path | None = _TRAIN_REFINE,
    passes: list[Path] = _TRAIN_PASSES,
    forgetting: float | None = _TRAIN_FORGETTING,
) -> None:
    """Train DMP-L/DMP-AL compensation models from deflection datasets (docs/design.md §4.4–4.5)."""
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from lfd_deburr.training.fitting import TrainConfig, _config
    from lfd_deburr.training.fitting import train as train_model

    err = Console(stderr=True)
    console = Console()
    try:
        options = {}
        lineage = weights = None
        if refine is not None:
            datasets, options, weights, lineage = _refine_plan(refine, datasets, passes, forgetting)
        elif passes or forgetting is not None:
            raise InputError("--pass", "--pass and --forgetting go with --refine")
        if config is not None:
            options = _config_file(config)
        calibration_ref = None
        if calibration is not None:
            # App layer only: the library proper never imports the calibration package.
            from calibration.profile import load_profile

            profile = load_profile(calibration)
            calibration_ref = {"hash": profile.content_hash(), "cell_name": profile.cell_name}
            if force_limit is None:
                force_limit = profile.force_limit
        if refine is None:  # a refine keeps the parent's settings
            options.update(
                estimator=estimator,
                angular=angular,
                bin_width=bin_width,
                trim_mm=trim,
                inputs=inputs,
            )
        if force_limit is not None:
            options["force_limit"] = force_limit
        if beyond_range is not None:
            options["beyond_range"] = beyond_range
        if force:
            options["force"] = True
        cfg: TrainConfig = _config(options)
        if out.exists() and out.is_dir():
            raise InputError("--out", f"{out} is a folder; give a file name like model.json")
        timings: dict = {}
        with Progress(
            TextColumn("{task.description:<16}"),
            BarColumn(),
            TextColumn("{task.percentage:>3.0f}%"),
            TimeElapsedColumn(),
            console=err,
            transient=True,
        ) as bar:
            task = bar.add_task("read", total=1.0)

            def progress(stage: str, fraction: float) -> None:
                bar.update(task, description=stage, completed=fraction)

            artifact = train_model(
                [Path(d) for d in datasets],
                cfg,
                progress=progress,
                timings=timings,
                calibration=calibration_ref,
                weights=weights,
                lineage=lineage,
                # a refine is kept back when it would machine worse than its parent
                parent=None if refine is None else json.loads(Path(refine).read_bytes()),
            )
        write_atomic(out, (json.dumps(artifact, indent=1) + "\n").encode())
    except InputError as exc:
        _fail(err, exc)
    console.print(_summary_table(artifact, Table))
    for text in artifact.get("metrics", {}).get("warnings", []):
        err.print(f"warning: {text}", markup=False, highlight=False, soft_wrap=True)
    console.print(f"wrote {out} ({timings.get('total', 0.0):.1f} s)", markup=False)


def _config_file(config: Path) -> dict:
    """The TrainConfig fields of ``--config`` (a JSON object)."""
    try:
        options = json.loads(Path(config).read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError("--config", f"{config} is not readable JSON ({exc})") from None
    if not isinstance(options, dict):
        raise InputError("--config", "must hold a JSON object of TrainConfig fields")
    return options


def _refine_plan(parent_path: Path, datasets: list[Path], passes: list[Path], forgetting):
    """(datasets in order, the parent's training options, weights, lineage) of a refine.

    ``datasets`` must be the parent's training datasets (matched by sha256): those that were
    passes of the parent's own refine stay passes (in their order), the others are
    calibration runs; ``passes`` follow, oldest first."""
    import hashlib

    from lfd_deburr.datasets import read_dataset
    from lfd_deburr.learning import pass_weights

    if not passes:
        raise InputError("--pass", "a refine needs at least one pass-derived dataset")
    try:
        raw = Path(parent_path).read_bytes()
        parent = json.loads(raw)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError("--refine", f"{parent_path} is not a readable artifact ({exc})") from None
    if not isinstance(parent, dict) or parent.get("format") != "lfd-deburr/model@1":
        raise InputError("--refine", f"{parent_path} is not an lfd-deburr/model@1 artifact")
    training = parent.get("training", {})
    known = {d.get("sha256") for d in training.get("datasets", [])}
    earlier = list((training.get("refined_from") or {}).get("passes", []))
    calibration, old_passes = [], {}
    for path in datasets:
        with read_dataset(path) as ds:
            sha = ds.sha256
        if sha not in known:
            raise InputError(str(path), "is not one of the parent model's training datasets")
        if sha in earlier:
            old_passes[sha] = path
        else:
            calibration.append(path)
    missing = [sha[:12] for sha in earlier if sha not in old_passes]
    if missing:
        raise InputError("datasets", f"the parent's earlier passes {missing} are not given")
    new_shas = []
    for path in passes:
        with read_dataset(path) as ds:
            new_shas.append(ds.sha256)
    ordered = [*calibration, *(old_passes[s] for s in earlier), *passes]
    weights = pass_weights(len(calibration), len(earlier) + len(passes), forgetting)
    lineage = {
        "parent": hashlib.sha256(raw).hexdigest(),
        "parent_file": Path(parent_path).name,
        "passes": [*earlier, *new_shas],
        "forgetting": forgetting,
        "weights": weights,
    }
    options = dict(training.get("config") or {})
    return ordered, options, weights, lineage


def _fmt(x, digits=4) -> str:
    return "—" if x is None else f"{x:.{digits}g}"


def _summary_table(artifact: dict, Table):
    tr = artifact.get("training", {})
    m = artifact.get("metrics", {})
    table = Table(
        title=f"model artifact ({artifact['format']}, lfd-deburr "
        f"{artifact.get('library_version', '?')})",
        show_header=True,
    )
    table.add_column("")
    table.add_column("deflection f_grind,z (mm)")
    table.add_column("deviation f_grind,v (deg)")
    dz, dv = m.get("deflection", {}), m.get("deviation") or {}
    tau = m.get("tau_replay", {})
    dev = artifact.get("deviation")

    def cv(d, unit):
        scores = d.get(f"cv_rmse_{unit}", {})
        return ", ".join(f"{k} {_fmt(v)}" for k, v in scores.items()) or "—"

    table.add_row(
        "estimator",
        f"{dz.get('estimator', '?')} {dz.get('params', '')}",
        f"{dv.get('estimator')} {dv.get('params', '')}" if dv else "—",
    )
    table.add_row("CV RMSE", cv(dz, "mm"), cv(dv, "deg") if dv else "—")
    table.add_row("train RMSE", _fmt(dz.get("train_rmse_mm")), _fmt(dv.get("train_rmse_deg")))
    table.add_row("τ (s)", _fmt(artifact["deflection"]["tau"]), _fmt(dev["tau"]) if dev else "—")
    table.add_row(
        "replay RMSE at τ", _fmt(tau.get("rmse_z_at_tau_mm")), _fmt(tau.get("rmse_v_at_tau_deg"))
    )
    table.add_row("α", _fmt(artifact["deflection"]["alpha"]), _fmt(dev["alpha"]) if dev else "—")
    fn = tr.get("fn_range", [None, None])
    table.add_row("training Fn (N)", f"{_fmt(fn[0])} … {_fmt(fn[1])}", "")
    table.add_row("force limit (N)", _fmt(artifact.get("force_limit")), "")
    table.add_row(
        "beyond the range",
        artifact.get("beyond_range", "hold"),
        "up to the force limit; 0 at and above it",
    )
    gain = m.get("loop_gain") or {}
    if gain:
        table.add_row(
            "loop gain k_c·δ̂′/(1 + k_c·δ̂′)",
            f"{_fmt(gain.get('value'), 3)} ({gain.get('status', '?')})",
            f"k_c {_fmt(gain.get('k_c_n_per_mm'), 3)} N/mm (k_eff "
            f"{_fmt(gain.get('k_eff_n_per_mm'), 3)}), dδ̂/dFn ≤ "
            f"{_fmt(gain.get('max_slope_mm_per_n'), 3)} mm/N",
        )
    cvi = m.get("cv", {})
    table.add_row(
        "cross-validation",
        f"{cvi.get('method', '?')}, {cvi.get('n_splits', '?')} folds",
        cvi.get("note", ""),
    )
    for d in tr.get("datasets", []):
        table.add_row(
            "dataset",
            f"{d.get('name', '')} ({d.get('id', '')})",
            f"sha256 {d.get('sha256', '')[:16]}…",
        )
    table.add_row("pairs", str(tr.get("n_pairs", "?")), "")
    return table


def plot_artifact(artifact: dict, path: Path) -> None:
    """PNG of the curves over the training pairs (thesis Figs. 7.1 and 7.2), with the range rule.

    Left: δ (mm) against Fn (N); right: θ (deg) against Fn. Dots are the stored training
    pairs; the solid line is what the compensator uses (the run-time table: the model in
    the shaded training force range, the artifact's ``beyond_range`` rule up to the force
    limit L, 0 at and above L); the dashed line is the fitted curve itself beyond the range
    (what ``extrapolate`` follows); the cross is the anchor f(0) = 0.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from lfd_deburr.control.artifact import CompensationModel

    model = CompensationModel.load(artifact)
    pairs = artifact.get("training", {}).get("pairs") or {}
    limit = float(artifact["force_limit"])
    rule = model.beyond_range
    grid = np.linspace(0.0, limit, 801)[:-1]  # up to just below L; L itself drawn apart
    two = model.deflection_model.n_features_in_ == 2
    ratio = getattr(model.deflection_model, "ft_ratio_", 0.0)
    X = np.column_stack([grid, ratio * grid]) if two else grid[:, None]
    table_z, table_v = model.tables()
    panels = [("deflection δ (mm)", model.deflection_model, table_z, "delta")]
    if model.deviation_model is not None:
        panels.append(("angular deviation θ (deg)", model.deviation_model, table_v, "theta"))
    fig, axes = plt.subplots(1, len(panels), figsize=(6.5 * len(panels), 4.4), squeeze=False)
    lo, hi = model.deflection_model.fn_range_
    for ax, (label, m, table, key) in zip(axes[0], panels):
        if pairs.get(key):
            ax.scatter(pairs["fn"], pairs[key], s=8, c="tab:red", alpha=0.6, label="training data")
        ax.axvspan(lo, hi, color="0.9", zorder=0, label=f"training force range {lo:.3g}–{hi:.3g} N")
        beyond = grid >= hi
        ax.plot(
            grid[beyond],
            m.predict(X[beyond]),
            color="tab:blue",
            lw=1,
            ls="--",
            label="fitted curve beyond the range (extrapolate)",
        )
        used = table.curve(grid, ratio * grid if two else None)
        ax.plot(
            np.r_[grid, limit, limit, 1.08 * limit],
            np.r_[used, used[-1], 0.0, 0.0],
            color="tab:blue",
            lw=2,
            label=f"used by the compensator (beyond_range={rule})",
        )
        if rule == "hold":
            top = float(table.curve([hi], [ratio * hi] if two else None)[0])
            ax.annotate(
                "hold",
                (0.5 * (hi + limit), top),
                textcoords="offset points",
                xytext=(0, 6),
                ha="center",
                fontsize=8,
                color="tab:blue",
            )
        ax.axvline(
            limit, color="tab:orange", lw=1.5, label=f"force limit L = {limit:g} N: correction → 0"
        )
        ax.plot([0.0], [0.0], "kx", ms=9, mew=2, label="anchor f(0) = 0")
        ax.set_xlim(0.0, 1.08 * limit)
        ax.set_xlabel("normal force Fn (N)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    import io

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    write_atomic(Path(path), buf.getvalue(), field="--plot")


def inspect(
    model: Path = typer.Argument(..., help="Model artifact (JSON)."),
    plot: Path | None = typer.Option(
        None, help="Write the fitted curves over the training pairs to this PNG."
    ),
    as_json: bool = typer.Option(False, "--json", help="Print the summary as JSON."),
) -> None:
    """Print a model artifact's summary; optionally plot its curves (thesis Figs. 7.1/7.2)."""
    from rich.console import Console
    from rich.table import Table

    from lfd_deburr.control.artifact import read_artifact

    err = Console(stderr=True)
    console = Console()
    try:
        artifact = read_artifact(model).model_dump(mode="json")
        if plot is not None:
            plot_artifact(artifact, plot)
    except InputError as exc:
        _fail(err, exc)
    if as_json:
        summary = {
            k: artifact[k]
            for k in ("format", "library_version", "created", "force_limit", "beyond_range")
        }
        summary["deflection"] = {k: artifact["deflection"][k] for k in ("tau", "alpha")}
        if artifact.get("deviation"):
            summary["deviation"] = {k: artifact["deviation"][k] for k in ("tau", "alpha")}
        tr = dict(artifact.get("training", {}))
        tr.pop("pairs", None)
        summary["training"] = tr
        met = dict(artifact.get("metrics", {}))
        summary["metrics"] = met
        console.print_json(json.dumps(summary))
    else:
        console.print(_summary_table(artifact, Table))
    if plot is not None:
        console.print(f"wrote {plot}", markup=False)
