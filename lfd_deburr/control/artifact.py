"""The model artifact: everything a compensator needs, as versioned JSON (never pickle).

    {"format": "lfd-deburr/model@1", "library_version": "...", "created": "...",
     "force_limit": 40.0, "beyond_range": "hold",
     "deflection": {"model": {force-model JSON}, "tau": 0.05, "alpha": 1.0},   # mm
     "deviation":  {"model": {...}, "tau": 0.05, "alpha": 1.0} | null,         # deg
     "training": {"datasets": [{"id", "sha256", "name"}], "fn_range": [lo, hi], ...},
     "metrics": {...}}

:class:`CompensationModel` turns an artifact into the per-cycle objects (force tables) once
and makes any number of policies from it, so sessions on one model share the tables.

``beyond_range`` (``"hold"`` by default, also for artifacts written before the field
existed) says what the correction does between the top of the training force range and the
force limit (:mod:`lfd_deburr.force_models.table`); a policy may override it.
"""

from __future__ import annotations

import datetime as _dt
import json
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from lfd_deburr import __version__
from lfd_deburr.control.compensator import DeflectionCompensator
from lfd_deburr.control.limits import Limits
from lfd_deburr.errors import InputError, input_error_from
from lfd_deburr.force_models.table import ForceTable, check_beyond_range

if TYPE_CHECKING:
    from lfd_deburr.force_models.base import ForceModel

__all__ = [
    "ARTIFACT_FORMAT",
    "CompensatorSpec",
    "DatasetRef",
    "ModelArtifact",
    "CompensationModel",
    "build_artifact",
    "calibration_ref",
    "read_artifact",
]

ARTIFACT_FORMAT: Final = "lfd-deburr/model@1"
#: a model's (deflection, deviation) tables; deviation None without the angular term
TablePair = tuple[ForceTable, ForceTable | None]


class CompensatorSpec(BaseModel):
    """One first-order system of docs/design.md §4.4 with its learned forcing term."""

    model_config = ConfigDict(extra="forbid")

    model: dict[str, Any] = Field(description="force model JSON (lfd-deburr/force-model@1)")
    tau: float = Field(gt=0, description="time constant τ (s)")
    alpha: float = Field(1.0, gt=0, description="gain α (1); steady state = f/α")


class DatasetRef(BaseModel):
    """Provenance of one training dataset."""

    id: str
    sha256: str
    name: str = ""


class ModelArtifact(BaseModel):
    """Schema of a model artifact (JSON); validated on every load."""

    model_config = ConfigDict(extra="allow")

    format: Literal["lfd-deburr/model@1"] = ARTIFACT_FORMAT
    library_version: str = __version__
    created: str = Field(default_factory=lambda: _dt.datetime.now(_dt.UTC).isoformat())
    force_limit: float = Field(40.0, gt=0, description="cell force limit (N)")
    beyond_range: Literal["hold", "extrapolate", "slope"] = Field(
        "hold",
        description="between the top of the training force range and the force "
        "limit: hold the value at the top ('hold') or follow the fitted curve "
        "('extrapolate'); no correction at or above the limit",
    )
    deflection: CompensatorSpec = Field(description="f_grind,z: deflection δ (mm) from force")
    deviation: CompensatorSpec | None = Field(None, description="f_grind,v: deviation θ (deg)")
    training: dict[str, Any] = Field(
        default_factory=dict, description="datasets, force ranges, hyper-parameters"
    )
    metrics: dict[str, Any] = Field(default_factory=dict, description="CV and replay scores")

    @field_validator("deflection", "deviation")
    @classmethod
    def _decodable(cls, spec: CompensatorSpec | None) -> CompensatorSpec | None:
        if spec is not None:
            from lfd_deburr.force_models.codec import model_from_dict

            model_from_dict(spec.model)  # raises InputError naming the bad field
        return spec


def calibration_ref(calibration: dict[str, Any] | None) -> dict[str, str] | None:
    """Provenance record of the cell calibration profile a model was trained for.

    ``calibration`` is ``{"hash": profile.content_hash(), "cell_name": ...}`` (the library
    does not read profiles; the ``calibration`` package and the service do), or None.
    """
    if calibration is None:
        return None
    if not isinstance(calibration, dict) or not isinstance(calibration.get("hash"), str):
        raise InputError("calibration", 'must be {"hash": <profile content hash>, ...}')
    return {"hash": calibration["hash"], "cell_name": str(calibration.get("cell_name", ""))}


def build_artifact(
    deflection: ForceModel,
    tau_z: float,
    deviation: ForceModel | None = None,
    tau_v: float | None = None,
    alpha_z: float = 1.0,
    alpha_v: float = 1.0,
    datasets: Iterable[dict[str, Any]] = (),
    training: dict[str, Any] | None = None,
    metrics: dict[str, Any] | None = None,
    beyond_range: str = "hold",
) -> dict[str, Any]:
    """Assemble an artifact dict from fitted force models and compensator constants.

    Parameters
    ----------
    deflection : ForceModel
        Fitted model of δ (mm) from force (N).
    tau_z : float
        Time constant of the deflection system (s).
    deviation : ForceModel, optional
        Fitted model of θ (deg) from force (N), for DMP-AL.
    tau_v : float, optional
        Time constant of the deviation system (s); ``tau_z`` by default.
    alpha_z, alpha_v : float
        Gains of the two systems.
    datasets : iterable of dict
        ``{"id", "sha256", "name"}`` of each training dataset.
    training, metrics : dict, optional
        Extra provenance and scores.
    beyond_range : {"hold", "extrapolate", "slope"}
        The model's default rule between the training range and the force limit.
    """
    from lfd_deburr.force_models.codec import model_to_dict  # the models are here already

    spec_v = None
    if deviation is not None:
        spec_v = CompensatorSpec(
            model=model_to_dict(deviation), tau=tau_z if tau_v is None else tau_v, alpha=alpha_v
        )
    info = {
        "datasets": [DatasetRef(**d).model_dump() for d in datasets],
        "fn_range": list(deflection.fn_range_),
        **(training or {}),
    }
    art = ModelArtifact(
        force_limit=float(deflection.force_limit),
        beyond_range=check_beyond_range(beyond_range),
        deflection=CompensatorSpec(model=model_to_dict(deflection), tau=tau_z, alpha=alpha_z),
        deviation=spec_v,
        training=info,
        metrics=metrics or {},
    )
    return art.model_dump(mode="json")


def read_artifact(source: str | Path | dict[str, Any]) -> ModelArtifact:
    """Validate an artifact given as a path (str/Path) to a JSON file, or as a dict."""
    if isinstance(source, (str, Path)):
        path = Path(source)
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise InputError("artifact", f"no such file: {path}") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise InputError("artifact", f"{path} is not readable JSON ({exc})") from None
    elif isinstance(source, dict):
        data = source
    else:
        raise InputError("artifact", f"must be a path or a dict, got {type(source).__name__}")
    try:
        return ModelArtifact.model_validate(data)
    except ValidationError as exc:
        raise input_error_from(exc, empty="artifact") from None


class CompensationModel:
    """A loaded artifact: decoded force models and their real-time tables.

    Build it once per model; :meth:`policy` makes independent policies that share the
    tables (one per robot session).
    """

    def __init__(self, artifact: ModelArtifact) -> None:
        from lfd_deburr.force_models.codec import model_from_dict

        self.artifact = artifact
        self.beyond_range = artifact.beyond_range
        self.deflection_model = model_from_dict(artifact.deflection.model)
        self.deviation_model: ForceModel | None = None
        if artifact.deviation is not None:
            self.deviation_model = model_from_dict(artifact.deviation.model)
        self._tables: dict[str, TablePair] = {}
        self.deflection_table, self.deviation_table = self.tables()

    def tables(self, beyond_range: str | None = None) -> TablePair:
        """``(deflection, deviation)`` :class:`ForceTable` for a ``beyond_range`` rule (the
        artifact's by default), built once per rule and shared; deviation None without."""
        rule = self.beyond_range if beyond_range is None else check_beyond_range(beyond_range)
        pair = self._tables.get(rule)
        if pair is None:
            pair = (
                ForceTable(self.deflection_model, beyond_range=rule),
                None
                if self.deviation_model is None
                else ForceTable(self.deviation_model, beyond_range=rule),
            )
            self._tables[rule] = pair  # one dict store: safe if two threads race here
        return pair

    @classmethod
    def load(cls, source: str | Path | dict[str, Any]) -> CompensationModel:
        """From a path to an artifact JSON file, or an artifact dict."""
        return cls(read_artifact(source))

    def policy(
        self,
        name: str = "dmp-al",
        dt: float = 0.004,
        tool_offset: tuple[float, float] = (0.0, 0.0),
        limits: Limits | None = None,
        beyond_range: str | None = None,
    ) -> DeflectionCompensator:
        """A fresh DMP-L (``"dmp-l"``) or DMP-AL (``"dmp-al"``) policy on this model.

        ``beyond_range`` overrides the artifact's rule (``"hold"`` or ``"extrapolate"``)
        between the top of the training force range and the force limit.
        """
        if name not in ("dmp-l", "dmp-al"):
            raise InputError("policy", f"a model drives 'dmp-l' or 'dmp-al', got {name!r}")
        angular = name == "dmp-al"
        if angular and self.deviation_table is None:
            raise InputError(
                "policy",
                "'dmp-al' needs a model trained with a deviation "
                "(angular) term; this one has none: use 'dmp-l'",
            )
        table_z, table_v = self.tables(beyond_range)
        art = self.artifact
        dev = art.deviation if angular else None  # not None: checked above
        return DeflectionCompensator(
            table_z,
            dt,
            tau_z=art.deflection.tau,
            alpha_z=art.deflection.alpha,
            deviation=table_v if angular else None,
            tau_v=None if dev is None else dev.tau,
            alpha_v=1.0 if dev is None else dev.alpha,
            tool_offset=tool_offset,
            limits=limits,
            angular=angular,
        )
