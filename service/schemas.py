"""Request and response bodies of the v1 API (docs/design.md §7), with the unit of every field.

Every model forbids unknown fields and non-finite numbers, so malformed input is a 422
problem naming the field rather than something the library has to survive.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    WithJsonSchema,
    field_validator,
    model_validator,
)

from lfd_deburr.control.compensator import MAX_TOOL_OFFSET
from lfd_deburr.control.limits import LIMIT_CEILINGS
from lfd_deburr.reports.analysis import TOLERANCES

__all__ = [
    "ProblemDetail",
    "PROBLEM_RESPONSES",
    "Health",
    "DatasetOut",
    "DatasetList",
    "TrainConfigIn",
    "SkillConfigIn",
    "ModelIn",
    "ModelOut",
    "ModelList",
    "LimitsIn",
    "ToolOffsetIn",
    "SessionIn",
    "SessionOut",
    "SkillTargetsOut",
    "StepIn",
    "StepOut",
    "SkillStepOut",
    "StreamAuthIn",
    "StreamAuthOut",
    "StreamErrorOut",
    "SessionSummary",
    "BeyondRangeOut",
    "ScanIn",
    "PlaneReferenceIn",
    "FitReferenceIn",
    "ReportIn",
    "AnalysisIn",
    "ReportOut",
    "ReportList",
    "CalibrationOut",
    "CalibrationList",
    "SessionListItem",
    "SessionList",
    "KeyOut",
    "KeyList",
    "JOB_STATUSES",
    "SESSION_STATUSES",
]

#: states of a training or report job
JOB_STATUSES = ("queued", "running", "ready", "failed", "cancelled")
JobStatus = Literal["queued", "running", "ready", "failed", "cancelled"]
#: states of a correction session: open, closed by a client, closed idle, lost when the
#: server stopped, or closed because its key was revoked
SESSION_STATUSES = ("open", "closed", "expired", "lost", "revoked")
_NEXT = Field(None, description="cursor of the next page (pass as 'cursor'); null on the last")

MAX_SEQ = 2**63 - 1
ID = Field(pattern=r"^[A-Za-z0-9_-]{1,40}$", description="resource id")


class _In(BaseModel):
    # strict: "0.004" is not a number and "true" is not a boolean; a controller that sends
    # strings has a bug worth hearing about before it drives a robot
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)


class _Out(BaseModel):
    model_config = ConfigDict(allow_inf_nan=False)


class ProblemDetail(BaseModel):
    """An RFC 9457 problem document (``application/problem+json``)."""

    type: str = Field("about:blank", description="problem type URI")
    title: str = Field(description="HTTP status phrase")
    status: int = Field(description="HTTP status code")
    detail: str = Field(description="what went wrong")
    field: str | None = Field(None, description="the offending request field (dotted path)")
    instance: str | None = Field(None, description="request path")
    errors: list[dict[str, Any]] | None = Field(None, description="every validation problem")
    seq: int | None = Field(
        None, description="a refused step: the seq of the message, when it was readable"
    )


#: ``responses=`` for route decorators: error statuses documented as problem+json
PROBLEM_RESPONSES: dict[int | str, dict[str, Any]] = {
    code: {
        "model": ProblemDetail,
        "description": desc,
        "content": {
            "application/problem+json": {"schema": {"$ref": "#/components/schemas/ProblemDetail"}}
        },
    }
    for code, desc in (
        (400, "the body is not what the content type says (e.g. not JSON)"),
        (401, "no or unknown API key"),
        (403, "the key's role may not do this"),
        (404, "no such resource"),
        (408, "the body or the headers came too slowly"),
        (409, "conflict with the resource's state"),
        (413, "body or upload too large"),
        (415, "the body's content type is not the one the route takes"),
        (422, "invalid request (see `field`)"),
        (429, "the key's quota of sessions or its share of the API is used (`Retry-After`)"),
        (503, "the database is unavailable (`Retry-After`)"),
        (507, "the server's or the database's disk is full"),
    )
}


class MqttHealth(_Out):
    """The plant-floor events' broker (``--mqtt``) as the publisher sees it."""

    connected: bool = Field(description="whether the publisher is connected to the broker")
    published: int = Field(description="messages the broker acknowledged since start (count)")
    reason: str | None = Field(
        default=None,
        description="why the broker is not reached (unreachable, its TLS certificate not "
        "trusted, the login refused, ...): the events wait in the outbox meanwhile",
    )


class Health(_Out):
    """Service status: ``ok`` (HTTP 200), or ``degraded`` (HTTP 503) with the reason."""

    status: Literal["ok", "degraded"] = Field(
        description="'ok', or 'degraded' when a dependency (the database) does not answer"
    )
    version: str = Field(description="lfd-deburr version")
    database: str = Field(description="database dialect (sqlite or postgresql)")
    sessions: int = Field(description="open correction sessions (count)")
    reason: str | None = Field(default=None, description="why the service is degraded")
    mqtt: MqttHealth | None = Field(
        default=None,
        description="with --mqtt: the events' broker (a broker away leaves status 'ok': the "
        "events wait in the outbox and are sent once it is back)",
    )
    warming: list[str] | None = Field(
        default=None,
        description="GET /v1/ready: what still warms up while ready ('job workers': they "
        "import their libraries, a job submitted meanwhile waits for one; 'model code': the "
        "server imports what a session on a model needs, such a session opens once it is "
        "in, a session without a model at once)",
    )


# -- datasets -----------------------------------------------------------------------------
class DatasetOut(_Out):
    """A stored dataset."""

    id: str = Field(description="dataset id (derived from the content hash: same content, same id)")
    kind: str = Field(description="'deflection', 'demonstration', 'scan' or 'pass-log'")
    name: str = Field(description="name from the manifest")
    sha256: str = Field(description="content hash of the dataset (hex)")
    summary: dict[str, Any] = Field(
        description="kind-specific summary; lengths in mm, forces in N, times in s, angles in deg"
    )
    size: int = Field(description="stored bundle size (bytes)")
    created: str = Field(description="upload time (ISO 8601, UTC)")


class DatasetList(_Out):
    """A page of datasets, newest first."""

    datasets: list[DatasetOut]
    next_cursor: str | None = _NEXT


# -- models -------------------------------------------------------------------------------
MODEL_KINDS = ("compensation", "skill")


class _ConfigIn(_In):
    # Only the settings the caller gave are handed on: the trainer fills in its defaults
    # and the rest (a calibration's force limit) — the 202 answer echoes them all.
    def model_dump(self, **kwargs):
        kwargs.setdefault("exclude_unset", True)
        return super().model_dump(**kwargs)


def _copy_config(library_model, name: str, doc: str, units: dict[str, str]):
    """An API body model with every field of ``library_model`` (a pydantic settings class of
    the library): same types, bounds and defaults, so the documented settings are the ones
    the trainer takes; ``units`` completes descriptions that do not state a unit."""
    from pydantic import create_model
    from pydantic.fields import FieldInfo

    fields = {}
    for key, info in library_model.model_fields.items():
        copy = FieldInfo.merge_field_infos(info)
        description = info.description or ""
        if key in units:
            description = f"{description} ({units[key]})" if description else units[key]
        copy.description = description
        fields[key] = (info.annotation, copy)
    return create_model(name, __base__=_ConfigIn, __doc__=doc, **fields)


def _train_config_in():
    from lfd_deburr.training.fitting import TrainConfig

    return _copy_config(
        TrainConfig,
        "TrainConfigIn",
        "Training settings of a ``compensation`` model (every field optional; the 202 "
        "answer's ``config`` echoes them all, defaults filled in). Units: mm, N, s.",
        {
            "estimator": "name",
            "angular": "true/false",
            "inputs": "name",
            "beyond_range": "name",
            "check_passes": "true/false",
            "force": "true/false",
            "min_force_samples": "count",
            "cv_folds": "count",
            "tau_count": "count",
            "alpha_z": "dimensionless",
            "alpha_v": "dimensionless",
            "max_pairs": "count",
            "random_state": "seed of the estimators' randomness (integer)",
        },
    )


def _skill_config_in():
    from lfd_deburr.skills.config import SkillConfig

    return _copy_config(
        SkillConfig,
        "SkillConfigIn",
        "Training settings of a ``skill`` model (every field optional; only the fields "
        "given are stored, the trainer's defaults apply to the rest). Units: mm, N, s.",
        {
            "n_basis": "count",
            "alpha_z": "1/s per unit phase, dimensionless",
            "overlap": "fraction, 0–1",
            "n_samples": "count",
            "n_hidden": "count",
            "mlp_alpha": "dimensionless",
            "cv_hidden": "counts",
            "cv_alpha": "dimensionless",
            "cv_folds": "count",
            "force_fade": "fraction, 0–1",
            "select_coupling": "true/false",
            "random_state": "integer",
            "evaluate": "true/false",
        },
    )


TrainConfigIn = _train_config_in()
SkillConfigIn = _skill_config_in()


def _config_by_kind(schema: dict) -> None:
    # ``config`` is TrainConfigIn or SkillConfigIn as ``kind`` says (the validator below):
    # said in the schema too, so a body pairing a compensation kind with a skill config is
    # documented as invalid, as it is refused
    train, skill = schema["properties"]["config"]["anyOf"]
    schema["anyOf"] = [
        {"properties": {"kind": {"const": "compensation"}, "config": dict(train)}},
        {"properties": {"kind": {"const": "skill"}, "config": dict(skill)}, "required": ["kind"]},
    ]


class ModelIn(_In):
    """Train a model: a compensation model from deflection datasets, or a human-skill DMP
    from demonstration datasets."""

    model_config = ConfigDict(json_schema_extra=_config_by_kind)

    name: str = Field(min_length=1, max_length=200, description="a name for people")
    kind: Literal["compensation", "skill"] = Field(
        "compensation",
        description="'compensation': a deflection model for the 'dmp-l' / "
        "'dmp-al' policies, trained on 'deflection' datasets; "
        "'skill': a human-skill DMP for the 'skill' policy, "
        "trained on 'demonstration' datasets",
    )
    dataset_ids: list[Annotated[str, Field(min_length=1, max_length=40)]] = Field(
        min_length=1,
        max_length=64,
        description="ids of the datasets to train on: 'deflection' "
        "datasets for kind 'compensation', "
        "'demonstration' datasets for kind 'skill'",
    )
    config: TrainConfigIn | SkillConfigIn = Field(
        default_factory=TrainConfigIn,
        description="training settings of the model's kind: TrainConfigIn for "
        "'compensation', SkillConfigIn for 'skill' (chosen by `kind`)",
    )
    calibration_id: str | None = Field(
        None,
        max_length=40,
        description="calibration profile of the cell the data were "
        "recorded on: its force limit (N) is used unless "
        "config.force_limit is given; recorded in the artifact",
    )

    @field_validator("config", mode="wrap")
    @classmethod
    def _config_of_kind(cls, value, handler, info):
        # the union is documented; the model's kind (validated before, it comes first)
        # picks the member, so an error names config.<field>, not the union's branch
        model = SkillConfigIn if info.data.get("kind") == "skill" else TrainConfigIn
        if isinstance(value, model):
            return value
        return model.model_validate(value, strict=True)

    @field_validator("dataset_ids")
    @classmethod
    def _ids(cls, ids):
        for i, value in enumerate(ids):
            if not (0 < len(value) <= 40):
                raise ValueError(f"dataset_ids[{i}] is not an id")
        return ids


class ModelOut(_Out):
    """A model and its training job."""

    id: str = Field(description="model id")
    kind: Literal["compensation", "skill"] = Field(
        "compensation",
        description="'compensation' (policies 'dmp-l', 'dmp-al') or 'skill' (policy 'skill')",
    )
    name: str = Field(description="model name")
    status: JobStatus = Field(description="job status")
    stage: str = Field("", description="current training stage")
    progress: float = Field(description="job progress, 0–1 (fraction)")
    error: str | None = Field(None, description="why the job failed")
    metrics: dict[str, Any] = Field(
        description="cross-validation and replay scores; "
        "compensation: RMSE in mm (deflection) and deg "
        "(deviation); skill: network selection and "
        "hold-out MSE of p and D_c (mm²)"
    )
    dataset_ids: list[str] = Field(description="training datasets")
    config: dict[str, Any] = Field(description="training settings")
    calibration: dict[str, Any] | None = Field(
        None, description="calibration profile used: id, content hash, cell name"
    )
    created: str = Field(description="time the job was queued (ISO 8601, UTC)")
    lineage: dict[str, Any] | None = Field(
        None,
        description="a refined model's provenance: parent (model id), sessions, passes (the "
        "pass-derived datasets, oldest first), forgetting, weights (repeats per dataset)",
    )
    feedforward_version: int | None = Field(
        None, description="version of the model's feedforward u(y) (iterate), null: none yet"
    )


class RefineIn(_In):
    """Retrain a model on its datasets plus the passes of finished sessions (docs/design.md
    §10)."""

    session_ids: list[str] = Field(
        min_length=1,
        max_length=100,
        # each at most once (the route refuses a repeat, naming session_ids)
        json_schema_extra={"uniqueItems": True},
        description="sessions with a scan attached, oldest first, each once",
    )
    forgetting: float | None = Field(
        None,
        gt=0,
        le=1,
        description="forgetting factor λ (0 < λ <= 1): a dataset k passes older than the newest "
        "weighs λ^k; default: pass j of n counts j + 1 times, calibration runs once",
    )
    name: str | None = Field(None, min_length=1, max_length=200, description="new model's name")


class BeyondRangeOut(_Out):
    """How much of a pass ran above the model's training force range."""

    rule: str | None = Field(description="the rule used there: 'hold', 'extrapolate', 'slope'")
    cycles: int = Field(description="cycles flagged 'extrapolating' (count)")
    share: float = Field(description="their share of the session's cycles (0 .. 1)")
    warning: str | None = Field(
        description="above 10 %: what it means and what to do; null otherwise"
    )


class FeedforwardOut(_Out):
    """The feedforward u(y) of a model after a scan updated it."""

    model_id: str = Field(description="the model it belongs to")
    cell: str = Field(description="the cell it belongs to")
    version: int = Field(description="updates applied (count)")
    gain: float = Field(description="learning gain L of the update")
    smooth_mm: float = Field(description="length of the update's moving average (mm)")
    error_rms_mm: float = Field(description="RMS of the pass's error profile e(y) (mm)")
    u_max_mm: float = Field(description="largest |u| (mm)")
    v_max_deg: float | None = Field(
        None,
        description="largest |u_v| (deg), the tilt feedforward added to dv (dmp-al); null: "
        "not learnt",
    )


class ScanOut(_Out):
    """What a post-pass scan produced."""

    session_id: str = Field(description="the pass")
    dataset: DatasetOut = Field(description="the derived 'deflection' dataset")
    feedforward: FeedforwardOut | None = Field(
        None, description="the model's updated u(y), for a session that used 'iterate'"
    )
    beyond_range_share: BeyondRangeOut | None = Field(
        None, description="the pass's cycles above the model's training force range"
    )


class ModelList(_Out):
    """A page of models, newest first."""

    models: list[ModelOut]
    next_cursor: str | None = _NEXT


# -- calibrations -------------------------------------------------------------------------
class CalibrationOut(_Out):
    """A stored cell calibration profile."""

    id: str = Field(description="calibration id (derived from the content hash)")
    content_hash: str = Field(description="'sha256:<hex>' of the profile's canonical JSON")
    cell_name: str = Field(description="cell the profile belongs to")
    profile: dict[str, Any] = Field(
        description="the profile (see calibration/profiles/default.toml; mm, deg, N, N·m, kg)"
    )
    created: str = Field(description="upload time (ISO 8601, UTC)")


class CalibrationList(_Out):
    """A page of calibration profiles, newest first."""

    calibrations: list[CalibrationOut]
    next_cursor: str | None = _NEXT


# -- sessions -----------------------------------------------------------------------------
class LimitsIn(_In):
    """Bounds of every correction the session sends, for every correction policy (omit a
    field for the default: 1 mm, 2 mm/s, 2 deg, 5 deg/s, 10 cycles). Applied to the values
    on the wire — dz and dx after the tool-tip kinematics — per answer: the change from one
    answer to the next is at most rate × dt, dt the session's nominal period."""

    max_dz: float | None = Field(
        None, gt=0, le=LIMIT_CEILINGS["max_dz"], description="largest |dz| and |dx| sent (mm)"
    )
    max_rate: float | None = Field(
        None,
        gt=0,
        le=LIMIT_CEILINGS["max_rate"],
        description="largest change of dz and dx per second of nominal period (mm/s)",
    )
    max_dv: float | None = Field(
        None, gt=0, le=LIMIT_CEILINGS["max_dv"], description="largest |dv| sent (deg)"
    )
    max_dv_rate: float | None = Field(
        None,
        gt=0,
        le=LIMIT_CEILINGS["max_dv_rate"],
        description="largest change of dv per second of nominal period (deg/s)",
    )
    max_gap_cycles: int | None = Field(
        None,
        ge=1,
        le=LIMIT_CEILINGS["max_gap_cycles"],
        description="a gap between steps is integrated over at most this many periods (flag 'gap')",
    )


class ToolOffsetIn(_In):
    """Tool-tip offset from the robot's rotation origin (mm, process frame)."""

    dx: float = Field(
        0.0,
        ge=-MAX_TOOL_OFFSET,
        le=MAX_TOOL_OFFSET,
        description="offset across the cut, process x (mm)",
    )
    dz: float = Field(
        0.0,
        ge=-MAX_TOOL_OFFSET,
        le=MAX_TOOL_OFFSET,
        description="offset along the outward normal, process z (mm)",
    )


_COORD = 1e4  # mm: bound of positions along the feed
_DEPTH = 50.0  # mm: bound of depths of cut


class SessionIn(_In):
    """Open a session: a correction policy ('dmp-l', 'dmp-al', a baseline), or the
    human-skill policy 'skill', which answers the next reference (p, D_c) instead."""

    model_id: str | None = Field(
        None,
        max_length=40,
        description="a ready model: a 'compensation' model for "
        "'dmp-l' and 'dmp-al', a 'skill' model for 'skill'",
    )
    policy: str = Field(
        "dmp-al",
        max_length=32,
        description="'dmp-l', 'dmp-al', 'skill' or a baseline ('none', 'pid', ...); "
        "source [5]'s joint-torque laws ('tde-ivf', 'nac', 'ifbic', 'svf', "
        "'torque-impedance') are refused with 422: they command a joint torque, not a "
        "pose correction (docs/design.md §5)",
    )
    dt: float = Field(0.004, gt=0, le=1.0, description="control period (s)")
    limits: LimitsIn | None = Field(None, description="clamping limits (mm, mm/s, deg, deg/s)")
    tool_offset: ToolOffsetIn | None = Field(
        None, description="tool-tip offset (mm); default: the calibration profile's, else zero"
    )
    calibration_id: str | None = Field(
        None, max_length=40, description="calibration profile (tool offset, F/T sensor)"
    )
    cell: str | None = Field(
        None,
        pattern=r"^[A-Za-z0-9_.:-]{1,120}$",
        description="with 'iterate': the cell whose feedforward u(y) the session reads and "
        "its scan updates (one history per model and cell); default: the calibration "
        "profile's cell_name ('default' without a calibration)",
    )
    params: dict[str, float] = Field(
        default_factory=dict, description="gains of a baseline policy (units per baseline)"
    )
    beyond_range: Literal["hold", "extrapolate", "slope"] | None = Field(
        None,
        description="'dmp-l'/'dmp-al': between the top of the model's training force "
        "range and the force limit, hold the correction at its value at the "
        "top ('hold') or follow the fitted curve ('extrapolate'), flagged "
        "'extrapolating'; default: the model's setting. At or above the "
        "force limit the correction returns to 0 at the rate limit",
    )
    goal: float | None = Field(
        None,
        ge=-_COORD,
        le=_COORD,
        description="policy 'skill' (required): goal g of the feed position p (mm)",
    )
    set_depth: float | None = Field(
        None,
        gt=0,
        le=_DEPTH,
        description="policy 'skill' (required): set depth of cut "
        "D_c^set (mm), > 0 into the material",
    )
    duration: float | None = Field(
        None,
        ge=0.01,
        le=86400.0,
        description="policy 'skill' (required): duration τ of the movement (s)",
    )
    start: float | None = Field(
        None,
        ge=-_COORD,
        le=_COORD,
        description="policy 'skill': start p0 of the feed position (mm); "
        "default the demonstrations' mean",
    )
    depth_start: float | None = Field(
        None,
        ge=-_DEPTH,
        le=_DEPTH,
        description="policy 'skill': depth of cut D_c(0) at the "
        "start (mm); default the demonstrations' mean",
    )
    coupled: bool = Field(
        True, description="policy 'skill': feel the measured forces (false: the phase-only DMP)"
    )
    learning: Literal["iterate"] | None = Field(
        None,
        description="'iterate' (policies 'dmp-l', 'dmp-al'): add the model's feedforward u(y) "
        "(mm), read at each step's y, to dz inside the same limits; every step must then "
        "send y (docs/design.md §10)",
    )


class SkillTargetsOut(_Out):
    """The execution a 'skill' session runs (defaults filled in)."""

    start: float = Field(description="start p0 of the feed position (mm)")
    goal: float = Field(description="goal g of the feed position (mm)")
    depth_start: float = Field(description="depth of cut D_c(0) at the start (mm)")
    set_depth: float = Field(description="set depth of cut D_c^set (mm)")
    duration: float = Field(description="duration τ of the movement (s)")
    coupled: bool = Field(description="whether the measured forces couple in")


class SessionOut(_Out):
    """An open session."""

    id: str = Field(description="session id")
    policy: str = Field(description="policy name")
    model_id: str | None = Field(None, description="model driving the policy")
    dt: float = Field(description="control period (s)")
    tool_offset: ToolOffsetIn = Field(description="tool-tip offset in use (mm)")
    calibration_hash: str = Field(description="content hash of the calibration profile in use")
    idle_timeout_s: float = Field(
        description="the session closes after this long without a step (s)"
    )
    limits: dict[str, float] = Field(
        description="the bounds every answer passes: max_dz (mm), max_rate (mm/s), max_dv "
        "(deg), max_dv_rate (deg/s), max_gap_cycles; for 'skill' skill_max_depth "
        "(mm), skill_max_depth_rate, skill_max_feed_rate (mm/s), skill_max_gap_cycles"
    )
    skill: SkillTargetsOut | None = Field(
        None, description="policy 'skill': the execution's start, goal and duration in use"
    )
    cell: str | None = Field(
        None,
        description="the cell it runs on: the one the request named, else its calibration "
        "profile's cell_name ('default' without one); with 'iterate' the cell whose "
        "feedforward u(y) is in use; the MQTT topics' cell (docs/deploy.md)",
    )
    step_url: str | None = Field(
        None,
        description="where to POST this session's steps: the instance it lives on (another "
        "instance answers 421 with this URL)",
    )
    stream_url: str | None = Field(
        None, description="this session's WebSocket stream on the instance it lives on"
    )
    learning: str | None = Field(
        None, description="'iterate': the model's feedforward u(y) is added to dz"
    )
    feedforward_version: int | None = Field(
        None, description="with 'iterate': the version of u(y) in use (0: none learnt yet)"
    )
    beyond_range: str | None = Field(
        None,
        description="'dmp-l'/'dmp-al': the rule in use above the model's training force "
        "range ('hold', 'extrapolate', 'slope'); with 'iterate' 'slope' unless the request "
        "names one",
    )


def _step_schema(schema: dict) -> None:
    for prop in schema.get("properties", {}).values():
        if "default" in prop and prop["default"] is None:
            del prop["default"]
    schema["oneOf"] = [
        {
            "required": ["fn"],
            "not": {"anyOf": [{"required": ["wrench"]}, {"required": ["orientation"]}]},
        },
        {
            "required": ["wrench", "orientation"],
            "not": {"anyOf": [{"required": ["fn"]}, {"required": ["ft"]}]},
        },
    ]


class StepIn(_In):
    """One control cycle's measurement: ``fn`` (and ``ft``), or a raw ``wrench`` +
    ``orientation``, never both.

    This is the one definition of the step message: the session's parser
    (:func:`service.sessions.parse_step`) accepts exactly these fields, and a test checks
    that the two agree message by message. The optional fields have no default value on
    the wire (absent, never null).
    """

    seq: int = Field(ge=0, le=MAX_SEQ, description="cycle number (count); must increase")
    t: float = Field(description="controller time of the sample (s)")
    fn: float = Field(None, description="normal force (N), positive pressing on the material")
    ft: float = Field(
        None, description="tangential force (N), along the feed; 0 if omitted; only with fn"
    )
    wrench: list[float] = Field(
        None,
        min_length=6,
        max_length=6,
        description="raw F/T reading fx, fy, fz (N), tx, ty, tz (N·m), sensor frame; with "
        "orientation, instead of fn/ft",
    )
    orientation: list[Annotated[list[float], Field(min_length=3, max_length=3)]] | list[float] = (
        Field(
            None,
            min_length=3,
            max_length=3,
            description="sensor-to-world rotation (3×3, dimensionless) or gravity direction in "
            "the sensor frame (3, dimensionless); only with wrench",
        )
    )
    type: Literal["step"] = Field(None, description="optional message tag: 'step'")
    y: float = Field(
        None,
        description="path coordinate of the measurement (mm, finite): logged, and where a "
        "session with learning 'iterate' reads its feedforward u(y); required there",
    )

    # for JSON Schema readers (the AsyncAPI and OpenAPI documents): the rule of
    # _one_source below, and no `"default": null` on the optional fields, which the parser
    # refuses as null (absent, never null)
    model_config = ConfigDict(json_schema_extra=lambda schema, _: _step_schema(schema))

    @model_validator(mode="after")
    def _one_source(self):
        if self.fn is not None:
            if self.wrench is not None or self.orientation is not None:
                raise ValueError("give fn/ft or wrench + orientation, not both")
        elif self.wrench is None or self.orientation is None:
            raise ValueError("give fn (and ft), or wrench + orientation")
        elif self.ft is not None:
            raise ValueError("give fn/ft or wrench + orientation, not both")
        return self


class StepOut(_Out):
    """The pose correction for this cycle, added to the nominal pose."""

    seq: int = Field(description="the request's cycle number")
    dz: float = Field(
        description="offset along the surface normal (mm); negative moves into the material"
    )
    dv: float = Field(description="tilt in the x–z plane (deg), positive from +x toward +z")
    dx: float = Field(description="offset across the cut (mm) keeping the tool tip in place")
    flags: list[str] = Field(
        description="why the correction is not the plain control law: "
        "force_limit, extrapolating, clamped, stale, invalid_input, "
        "uncertain, model_error, gap"
    )


class SkillStepOut(_Out):
    """A 'skill' session's answer: the reference for the next control cycle."""

    seq: int = Field(description="the request's cycle number")
    p: float = Field(description="tool position along the feed (mm)")
    dc: float = Field(description="depth of cut D_c (mm), positive into the material")
    p_rate: float = Field(description="feed rate dp/dt (mm/s)")
    dc_rate: float = Field(description="rate of the depth of cut dD_c/dt (mm/s)")
    flags: list[str] = Field(
        description="why the reference is not the plain skill: "
        "force_limit, extrapolating (forces outside the "
        "training range), clamped, gap, stale, invalid_input, "
        "model_error"
    )


class StreamAuthIn(_In):
    """The first message of a stream opened without an ``Authorization`` header."""

    type: Literal["auth"] = Field(description="'auth'")
    key: str = Field(min_length=1, description="the API key")


class StreamAuthOut(_Out):
    """The answer to :class:`StreamAuthIn` when the key may drive the session."""

    type: Literal["auth"] = Field(description="'auth'")
    ok: Literal[True] = Field(description="true")


class StreamErrorOut(_Out):
    """A stream's error message: the fields of the same error's problem+json over HTTP,
    plus ``type``. A refused step changes nothing and the stream goes on; an error about
    the key or the session is followed by the close (1008, 4404, 4409)."""

    type: Literal["error"] = Field(description="'error'")
    seq: int | None = Field(
        description="seq of the message refused, null when it could not be read"
    )
    status: int = Field(description="the HTTP status of the same error (401, 404, 409, 422)")
    title: str = Field(description="HTTP status phrase, as in the problem+json answer")
    field: str | None = Field(description="the offending message field (dotted path)")
    detail: str = Field(description="what went wrong")


class SessionSummary(_Out):
    """What a session did."""

    id: str = Field(description="session id")
    status: str = Field(description="'open', 'closed' or 'expired'")
    cycles: int = Field(description="integrated control cycles (count)")
    repeats: int = Field(description="repeated seq answered from cache (count)")
    flags: dict[str, int] = Field(description="cycles carrying each flag (count)")
    latency_us: dict[str, float] = Field(
        description="policy step time measured on the server: p50, p99, max (µs)"
    )
    duration_s: float = Field(description="time from open to close (s)")
    log: dict[str, int] | None = Field(
        None,
        description="the per-cycle log: rows kept, dropped (counts; beyond session_log_rows)",
    )
    beyond_range_share: BeyondRangeOut | None = Field(
        None, description="'dmp-l'/'dmp-al': the cycles above the model's training force range"
    )


# -- reports ------------------------------------------------------------------------------
class ScanIn(_In):
    """One scan of a report: a dataset holding a scan, and its process label."""

    dataset_id: str = Field(max_length=40, description="a 'scan' or 'deflection' dataset")
    label: str = Field(
        min_length=1, max_length=64, description="process label, e.g. 'SGP', 'DMP-L'"
    )


class PlaneReferenceIn(_In):
    """A fixed plane: ``z`` (height, mm) or z = a·x + b·y + c."""

    type: Literal["plane"] = Field(description="'plane'")
    z: float | None = Field(
        None,
        ge=-_COORD,
        le=_COORD,
        description="height of a horizontal plane (mm); not with a, b, c",
    )
    a: float | None = Field(None, ge=-1e3, le=1e3, description="slope along x (mm/mm)")
    b: float | None = Field(None, ge=-1e3, le=1e3, description="slope along y (mm/mm)")
    c: float | None = Field(None, ge=-_COORD, le=_COORD, description="height at x = y = 0 (mm)")


class FitReferenceIn(_In):
    """A plane fitted to each scan (least squares or RANSAC), optionally to a region only."""

    type: Literal["fit"] = Field(description="'fit'")
    method: Literal["lsq", "ransac"] = Field(
        "lsq", description="'lsq' (least squares) or 'ransac' (robust to burrs)"
    )
    region: list[float] | None = Field(
        None,
        min_length=4,
        max_length=4,
        description="[x_min, x_max, y_min, y_max] the plane is "
        "fitted to (mm); default the whole scan",
    )
    threshold: float = Field(0.02, gt=0, le=_DEPTH, description="RANSAC inlier distance (mm)")


class _ReferenceType(BaseModel):
    model_config = ConfigDict(extra="allow")
    type: Literal["plane", "fit"]


class CropIn(_In):
    """The region of interest: the oriented box on four corners (thesis 6.1.1)."""

    corners: list[Annotated[list[float], Field(min_length=3, max_length=3)]] = Field(
        min_length=4,
        max_length=4,
        description="corners r1..r4 as [x, y, z] (mm); r4 → r2 is the scanning direction",
    )
    scan_direction: list[float] | None = Field(
        None, min_length=3, max_length=3, description="scanning direction (default r4 → r2)"
    )
    z_margin: float | None = Field(
        None, gt=0, le=_COORD, description="half-height of the box about the corners' plane (mm)"
    )


class OutliersIn(_In):
    """Statistical outlier removal (Open3D): a point whose mean distance to its
    ``neighbours`` nearest exceeds the cloud's mean by ``std_ratio`` standard deviations."""

    neighbours: int = Field(ge=2, le=1000, description="nearest neighbours (count)")
    std_ratio: float = Field(2.0, gt=0, le=100, description="threshold (standard deviations)")


class FlatnessIn(_In):
    """Which flatness a ``flatness`` tolerance (and the batch statistics) reads."""

    method: Literal["filtered", "minimum_zone", "least_squares"] = Field(
        "filtered",
        description="'filtered' (default: minimum zone of the surface averaged over cells "
        "of side `cutoff`, so roughness does not fail a good part), 'minimum_zone' or "
        "'least_squares' (peak-to-valley) of the raw points",
    )
    cutoff: float = Field(1.0, gt=0, le=1000, description="cell side of the filtered flatness (mm)")


class AnalysisIn(_In):
    """How each scan is cleaned and measured (docs/design.md §4.7, pipeline order: crop →
    non-finite points → outliers → voxel → reference → metrics)."""

    crop: CropIn | None = Field(None, description="region of interest; the whole scan if absent")
    outliers: OutliersIn | None = Field(None, description="outlier removal; off if absent")
    voxel: float | None = Field(
        None, gt=0, le=100, description="voxel down-sampling edge (mm); off if absent"
    )
    flatness: FlatnessIn = Field(default_factory=FlatnessIn, description="flatness method")

    def config_fields(self) -> dict:
        """The :class:`~lfd_deburr.reports.analysis.AnalysisConfig` fields these set."""
        out: dict[str, Any] = {
            "flatness_method": self.flatness.method,
            "flatness_cutoff": self.flatness.cutoff,
        }
        if self.crop is not None:
            out.update(
                corners=self.crop.corners,
                scan_direction=self.crop.scan_direction,
                z_margin=self.crop.z_margin,
            )
        if self.outliers is not None:
            out.update(
                outlier_neighbours=self.outliers.neighbours,
                outlier_std_ratio=self.outliers.std_ratio,
            )
        if self.voxel is not None:
            out["voxel_size"] = self.voxel
        return out


#: AnalysisConfig field -> the ``analysis`` field of ``POST /v1/reports`` that sets it.
ANALYSIS_FIELDS = {
    "corners": "analysis.crop.corners",
    "scan_direction": "analysis.crop.scan_direction",
    "z_margin": "analysis.crop.z_margin",
    "outlier_neighbours": "analysis.outliers.neighbours",
    "outlier_std_ratio": "analysis.outliers.std_ratio",
    "voxel_size": "analysis.voxel",
    "flatness_method": "analysis.flatness.method",
    "flatness_cutoff": "analysis.flatness.cutoff",
}


#: what ``validate_tolerances`` (the route) accepts: its names, each limit > 0
_TOLERANCES_SCHEMA = {
    "anyOf": [
        {
            "type": "object",
            "propertyNames": {"enum": list(TOLERANCES)},
            "additionalProperties": {"type": "number", "exclusiveMinimum": 0},
        },
        {"type": "null"},
    ]
}


class ReportIn(_In):
    """A batch form-error report over scans in production order (the order of its
    control charts); reductions only against a named ``baseline``."""

    scans: list[ScanIn] = Field(min_length=1, max_length=32, description="scans to compare")
    baseline: str | None = Field(
        None,
        min_length=1,
        max_length=64,
        description="label of the scan the % reductions are against; no reductions if absent",
    )
    analysis: AnalysisIn = Field(
        default_factory=AnalysisIn,
        description="crop, outlier removal, voxel down-sampling and the flatness method",
    )
    reference: PlaneReferenceIn | FitReferenceIn = Field(
        default_factory=lambda: {"type": "plane", "z": 0.0},
        description="reference surface the form error e is measured from (mm): a plane, "
        "or a plane fitted to each scan",
    )
    title: str = Field("", max_length=200, description="profile name shown in the table")
    tolerances: Annotated[dict[str, float] | None, WithJsonSchema(_TOLERANCES_SCHEMA)] = Field(
        None,
        description="limits > 0 checked per scan (PASS/FAIL per limit and overall): "
        "'mean' (|MEAN| of e, mm), 'max_abs' (largest |e|, mm), 'flatness' "
        "(mm), 'angle_across' and 'angle_along' (|MEAN| angle, deg)",
    )
    strict: bool = Field(
        False,
        description="refuse a scan holding NaN/inf points instead of dropping and counting them",
    )

    @field_validator("reference", mode="wrap")
    @classmethod
    def _reference(cls, value, handler):
        # picked by `type` (an error names reference.<field>, not the union's branch) and
        # handed on as the dict the report pipeline reads
        if isinstance(value, dict) and value.get("type") == "mesh":
            raise ValueError("a mesh reference is not available over the API; use 'plane' or 'fit'")
        kind = (
            _ReferenceType.model_validate(value, strict=True).type
            if isinstance(value, dict)
            else _ReferenceType.model_validate({"type": None})
        )
        model = PlaneReferenceIn if kind == "plane" else FitReferenceIn
        return model.model_validate(value, strict=True).model_dump(exclude_unset=True) | {
            "type": kind
        }


class ReportOut(_Out):
    """A report job; ``result`` (the report.json document: mm, deg) once ready."""

    id: str = Field(description="report id")
    status: JobStatus = Field(description="job status")
    stage: str = Field("", description="current stage")
    progress: float = Field(description="job progress, 0–1 (fraction)")
    error: str | None = Field(None, description="why the job failed")
    result: dict[str, Any] | None = Field(None, description="report.json (lengths mm, angles deg)")
    created: str = Field(description="time the job was queued (ISO 8601, UTC)")


class ReportList(_Out):
    """A page of reports, newest first (without their ``result``: fetch one for it)."""

    reports: list[ReportOut]
    next_cursor: str | None = _NEXT


class SessionListItem(_Out):
    """A session, open or closed: its set-up and what it did."""

    id: str = Field(description="session id")
    status: str = Field(
        description="'open', 'closed', 'expired' (idle), 'lost' (the "
        "server stopped while it was open) or 'revoked' (its "
        "key was revoked)"
    )
    policy: str = Field(description="policy name")
    model_id: str | None = Field(None, description="model driving the policy")
    key_id: str = Field(description="id of the key that opened it")
    dt: float = Field(description="control period (s)")
    created: str = Field(description="open time (ISO 8601, UTC)")
    closed: str | None = Field(None, description="close time (ISO 8601, UTC); null while open")
    cycles: int = Field(description="integrated control cycles (count)")
    summary: dict[str, Any] | None = Field(
        None,
        description="what it did (as SessionSummary: cycles, repeats, flags, "
        "latency_us (µs), duration_s (s)); live for an open session, null "
        "for a lost one",
    )


class SessionList(_Out):
    """A page of sessions, newest first."""

    sessions: list[SessionListItem]
    next_cursor: str | None = _NEXT


class KeyOut(_Out):
    """An API key (never the key itself)."""

    id: str = Field(description="key id")
    role: str = Field(description="'admin', 'engineer' or 'controller'")
    name: str = Field(description="label for people")
    revoked: bool = Field(description="whether the key is revoked")
    created: str = Field(description="creation time (ISO 8601, UTC)")
    last_used: str | None = Field(
        None, description="last use (ISO 8601, UTC), to the minute: written at most once a minute"
    )


class KeyList(_Out):
    """A page of API keys, newest first."""

    keys: list[KeyOut]
    next_cursor: str | None = _NEXT
