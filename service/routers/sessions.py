"""``/v1/sessions``: open a session, step it (HTTP or WebSocket), close it.

A correction policy (``dmp-l``, ``dmp-al`` with a ``compensation`` model, or a baseline)
answers ``{seq, dz, dv, dx, flags}``; the human-skill policy ``skill`` (with a ``skill``
model) answers the next reference ``{seq, p, dc, p_rate, dc_rate, flags}``.

The step routes are the per-cycle path: no database, no disk, no thread hop. The caller's
key is checked by comparing its sha256 with the one that opened the session. Over HTTP,
:class:`service.fastlane.StepFastLane` answers the plain successful steps before FastAPI's
routing and dependency machinery (most of an HTTP step's server time); the route answers the
rest, and the stream loop reads its messages through :func:`service.fastlane.asgi_channel`.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import threading
from typing import Literal

from fastapi import APIRouter, Depends, Query, Request, Response, WebSocket, WebSocketDisconnect
from sqlalchemy import select
from starlette.concurrency import run_in_threadpool

from calibration.profile import default_profile, profile_from_dict
from lfd_deburr.control import Limits, make_policy, policy_names
from lfd_deburr.control.factory import MODEL_POLICIES, refused_reason
from lfd_deburr.errors import InputError
from service.auth import Principal, authenticate, bearer_key, hash_key, require
from service.bodies import BoundedJSONRoute
from service.fastlane import asgi_channel
from service.problems import Problem, problem_response
from service.routers._common import get_or_404, iso
from service.routers.models import open_on_model
from service.routers.paging import CURSOR, LIMIT, page
from service.schemas import (
    PROBLEM_RESPONSES,
    SessionIn,
    SessionList,
    SessionListItem,
    SessionOut,
    SessionSummary,
    SkillStepOut,
    StepIn,
    StepOut,
)
from service.sessions import (
    CorrectionAnswers,
    LiveSession,
    SkillAnswers,
    StepError,
    error_message,
    may_close,
    readable_seq,
)
from service.storage.models import CalibrationRow, FeedforwardRow, ModelRow, SessionRow

router = APIRouter(tags=["sessions"], responses=PROBLEM_RESPONSES, route_class=BoundedJSONRoute)

_MODEL_LOCK = threading.Lock()
_STEP_BODY = {
    "required": True,
    "content": {"application/json": {"schema": StepIn.model_json_schema()}},
}
_JSON = "application/json"
AUTH_TIMEOUT_S = 10.0
#: close code for a second stream on a session that one drives already
STREAM_BUSY_CODE = 4409
#: session id -> the WebSocket driving it (so a key's revocation can close its streams)
_STREAMS: dict[str, WebSocket] = {}
SKILL_POLICY = "skill"
#: body fields that only the skill policy takes
SKILL_FIELDS = ("goal", "set_depth", "duration", "start", "depth_start")
#: ... and of those, the ones it needs
SKILL_REQUIRED = ("goal", "set_depth", "duration")
#: body fields that only correction policies take
CORRECTION_FIELDS = ("limits", "tool_offset", "params")


def _loaded_model(state, row: ModelRow):
    """The loaded model for ``row`` (one per model id, shared by its sessions): a
    ``CompensationModel`` or, for kind ``skill``, a fitted ``SkillDMP``."""
    with _MODEL_LOCK:
        model = state.models.get(row.id)
        if model is None:
            try:
                artifact = json.loads(state.blobs.read(row.artifact_sha256))
            except FileNotFoundError:  # its delete won the race (models.open_on_model)
                raise Problem(
                    409, f"model {row.id} was deleted while the session opened", "model_id"
                ) from None
            if row.kind == "skill":
                from lfd_deburr.skills import SkillDMP

                model = SkillDMP.from_dict(artifact)
            else:
                from lfd_deburr.control.artifact import CompensationModel

                model = CompensationModel.load(artifact)
            state.models[row.id] = model
        return model


def cell_key(body: SessionIn, profile_cell: str) -> str:
    """A session's cell: the one it names, else its calibration profile's ``cell_name``
    (``default`` without a calibration). It keys the feedforward u(y) (docs/design.md §10)
    and names the plant-floor events' topics (docs/deploy.md)."""
    return body.cell if body.cell is not None else profile_cell


def feedforward_id(model_id: str, cell: str) -> str:
    """The ``feedforwards`` row id of a model's u(y) on a cell."""
    return f"{model_id}/{cell}"


def _feedforward(state, sha256: str | None):
    """The feedforward u(y) of blob ``sha256`` (a model's), or u = 0 when it has none yet."""
    from lfd_deburr.learning import Feedforward

    if sha256 is None:
        return Feedforward.zeros(0.0, 1.0)
    return Feedforward.from_dict(json.loads(state.blobs.read(sha256)))


def _ready_model(db, body: SessionIn, kind: str) -> ModelRow:
    """The ready model row of ``body.model_id``, of ``kind`` (422 naming ``policy`` if not)."""
    if not body.model_id:
        raise Problem(422, f"policy {body.policy!r} needs a model_id", "model_id")
    row = get_or_404(db, ModelRow, body.model_id, "model")
    row_kind = row.kind or "compensation"
    if row_kind != kind:
        fits = "'skill'" if row_kind == "skill" else "'dmp-l' or 'dmp-al'"
        raise Problem(
            422,
            f"model {body.model_id} is a {row_kind!r} model: it drives policy "
            f"{fits}, not {body.policy!r}",
            "policy",
        )
    if row.status != "ready":
        raise Problem(409, f"model {body.model_id} is {row.status}, not ready", "model_id")
    return row


def _check_fields(body: SessionIn) -> None:
    """422 for a field the policy does not take, or a skill field it needs and lacks."""
    given = body.model_fields_set
    if body.policy == SKILL_POLICY:
        for name in CORRECTION_FIELDS:
            if name in given:
                raise Problem(422, f"{name} applies to correction policies, not 'skill'", name)
        for name in SKILL_REQUIRED:
            if getattr(body, name) is None:
                raise Problem(422, f"policy 'skill' needs {name}", name)
    else:
        for name in (*SKILL_FIELDS, "coupled"):
            if name in given:
                raise Problem(422, f"{name} applies to policy 'skill' only", name)


def _skill_policy(state, db, body: SessionIn):
    """The :class:`SkillPolicy` of a ready skill model for this session's execution."""
    from lfd_deburr.skills import SkillPolicy

    skill = _loaded_model(state, _ready_model(db, body, "skill"))
    try:
        with _MODEL_LOCK:  # builds (and caches) the skill's tables once
            policy = SkillPolicy(
                skill,
                body.dt,
                start=body.start,
                goal=body.goal,
                depth_start=body.depth_start,
                set_depth=body.set_depth,
                duration=body.duration,
                coupled=body.coupled,
            )
    except InputError as exc:
        raise Problem(422, exc.message, exc.field) from None
    targets = {
        "start": policy.position,
        "goal": body.goal,
        "depth_start": policy.depth,
        "set_depth": body.set_depth,
        "duration": policy.duration,
        "coupled": body.coupled,
    }
    return policy, targets


def _check_policy_fields(body: SessionIn) -> None:
    """422 for a policy refused or unknown, or a field that does not go with it."""
    refused = refused_reason(body.policy)
    if refused is not None:
        raise Problem(422, refused, "policy")
    if body.policy != SKILL_POLICY and body.policy not in policy_names():
        raise Problem(
            422,
            f"unknown policy {body.policy!r}; choose one of {[*policy_names(), SKILL_POLICY]}",
            "policy",
        )
    _check_fields(body)
    if body.learning is not None and body.policy not in MODEL_POLICIES:
        raise Problem(
            422,
            f"learning {body.learning!r} applies to {list(MODEL_POLICIES)}, not {body.policy!r}",
            "learning",
        )
    if body.beyond_range is not None and body.policy not in MODEL_POLICIES:
        raise Problem(
            422,
            f"beyond_range applies to {list(MODEL_POLICIES)}, not {body.policy!r}",
            "beyond_range",
        )
    if body.cell is not None and body.learning != "iterate":
        raise Problem(422, "cell goes with learning 'iterate' (whose u(y) it keys)", "cell")


def _correction_policy(body: SessionIn, model, offset: tuple[float, float], feedforward):
    """The correction policy of this session (with its feedforward u(y) when it iterates)
    and the beyond-range rule it runs with (None: the model's own); ``offset`` is the
    tool offset (dx, dz) in mm. 422 naming the field for limits or params it refuses."""
    limits = None
    if body.limits is not None:
        given = {k: v for k, v in body.limits.model_dump().items() if v is not None}
        try:
            limits = Limits(**given)
        except InputError as exc:
            raise Problem(422, exc.message, f"limits.{exc.field}") from None
    rule = body.beyond_range
    if rule is None and body.learning == "iterate":
        from lfd_deburr.learning import ITERATE_BEYOND_RANGE

        # an iterate session follows the force above the model's range at a bounded
        # slope unless it names a rule (docs/design.md §10, measured)
        rule = ITERATE_BEYOND_RANGE
    try:
        policy = make_policy(
            body.policy,
            dt=body.dt,
            model=model,
            tool_offset=offset,
            limits=limits,
            beyond_range=rule,
            **body.params,
        )
    except InputError as exc:
        field = (
            exc.field
            if exc.field in ("policy", "model", "dt", "beyond_range")
            else f"params.{exc.field}"
        )
        raise Problem(422, exc.message, field) from None
    if feedforward is not None:
        from lfd_deburr.learning import IteratePolicy

        policy = IteratePolicy(policy, feedforward)
    return policy, rule


def _record_session(
    state, db, session_id: str, body: SessionIn, who: Principal, info: dict, feedforward_sha
) -> None:
    """Add the open session's row (and its opened events with ``--mqtt``: committed with
    the row, or neither), held against a delete of its model."""
    from service import events

    db.add(
        SessionRow(
            id=session_id,
            key_id=who.key_id,
            model_id=info["model_id"],
            policy=body.policy,
            dt=body.dt,
            calibration_hash=info["calibration_hash"],
            settings={
                "tool_offset": info["tool_offset"],
                "limits": body.limits.model_dump() if body.limits else None,
                "calibration_id": body.calibration_id,
                "params": body.params,
                "skill": info["skill"],
                "beyond_range": body.beyond_range,
                "learning": body.learning,
                "feedforward_sha256": feedforward_sha,
                "cell": info["cell"],
            },
            status="open",
            cycles=0,
            instance_id=state.settings.instance_id,
        )
    )
    if events.enabled(state.settings):  # committed with the session's row, or neither
        for event in events.opened_events(session_id, info, who.key_id):
            events.record(db, state.settings, event)
    open_on_model(state, db)  # held against a delete of its model: one of them is refused


def _prepare(state, body: SessionIn, who: Principal, session_id: str) -> LiveSession:
    """The live session for ``body`` (in a thread): its policy built, its row recorded."""
    _check_policy_fields(body)
    model = None
    skill_targets = None
    rule = body.beyond_range
    feedforward = feedforward_sha = None
    with state.db() as db:
        if body.calibration_id:
            cal = get_or_404(db, CalibrationRow, body.calibration_id, "calibration")
            profile = profile_from_dict(cal.profile, "calibration")
        else:
            profile = default_profile()
        cell = cell_key(body, profile.cell_name)
        if body.policy == SKILL_POLICY:
            policy, skill_targets = _skill_policy(state, db, body)
        elif body.policy in MODEL_POLICIES:
            model_row = _ready_model(db, body, "compensation")
            model = _loaded_model(state, model_row)
            if body.learning == "iterate":
                ff_row = db.get(FeedforwardRow, feedforward_id(model_row.id, cell))
                feedforward_sha = None if ff_row is None else ff_row.sha256
                feedforward = _feedforward(state, feedforward_sha)
        if body.tool_offset is not None:
            offset = (body.tool_offset.dx, body.tool_offset.dz)
        else:
            offset = (profile.d_x, profile.d_z)
        if skill_targets is None:
            policy, rule = _correction_policy(body, model, offset, feedforward)
            answers = CorrectionAnswers(policy)
        else:
            answers = SkillAnswers(policy)
        uses_model = model is not None or skill_targets is not None
        limits_used = (
            dataclasses.asdict(policy.limits)
            if skill_targets is None
            else {f"skill_{k}": v for k, v in dataclasses.asdict(policy.limits).items()}
        )
        info = {
            "policy": body.policy,
            "model_id": body.model_id if uses_model else None,
            "limits": limits_used,
            "dt": body.dt,
            "tool_offset": {"dx": offset[0], "dz": offset[1]},
            "calibration_hash": profile.content_hash(),
            "idle_timeout_s": state.settings.session_idle_s,
            "skill": skill_targets,
            "learning": body.learning,
            "feedforward_version": None if feedforward is None else feedforward.version,
            # its feedforward's cell and its plant-floor events' (cell_key)
            "cell": cell,
            "beyond_range": (
                None if model is None else (rule if rule is not None else model.beyond_range)
            ),
        }
        _record_session(state, db, session_id, body, who, info, feedforward_sha)
    session = LiveSession(
        session_id,
        policy,
        who.key_hash,
        who.key_id,
        profile,
        info,
        answers,
        log_rows=state.settings.session_log_rows,
        needs_y=feedforward is not None,
    )
    session.max_time_jump = state.settings.step_time_window_s
    return session


@router.post(
    "/v1/sessions",
    status_code=201,
    response_model=SessionOut,
    summary="Open a session (correction or skill policy)",
)
async def create_session(
    request: Request, body: SessionIn, who: Principal = Depends(require("controller", "engineer"))
) -> SessionOut:
    """Load a ready model into a policy for one robot: a ``compensation`` model into
    ``dmp-l``/``dmp-al`` (or a baseline by name, no model), or a ``skill`` model into
    ``skill`` with the execution's ``goal`` (mm), ``set_depth`` (mm), ``duration`` (s) and
    optionally ``start``, ``depth_start`` (mm), ``coupled``. A model of the other kind is a
    422 naming ``policy``."""
    state = request.app.state.lfd
    registry = state.sessions
    registry.check_room(who.key_hash)
    session = await run_in_threadpool(_prepare, state, body, who, registry.new_id())
    registry.add(session)
    return SessionOut(id=session.id, **session.info, **session_urls(state, session.id))


def session_urls(state, session_id: str) -> dict:
    """``step_url`` and ``stream_url`` of a session on this instance (its advertised URL)."""
    base = state.settings.advertised_url
    if not base:
        return {}
    ws = "wss" + base[5:] if base.startswith("https") else "ws" + base[4:]
    return {
        "step_url": f"{base}/v1/sessions/{session_id}/step",
        "stream_url": f"{ws}/v1/sessions/{session_id}/stream",
    }


def _misdirected(state, session_id: str, key_id: str) -> str | None:
    """The owner instance's base URL when open session ``session_id`` lives elsewhere."""
    from service.cluster import session_home

    return session_home(state, session_id, key_id)


async def owned_session(session_id: str, request: Request) -> LiveSession:
    """The open session ``session_id`` if the caller's key opened it (no database I/O).

    401 without a key or with an unknown key; 404 when the session does not exist or
    belongs to another key (a key cannot learn about other keys' sessions).
    """
    key = bearer_key(request.headers.get("authorization"))
    if key is None:
        raise Problem(
            401,
            "missing 'Authorization: Bearer <key>' header",
            "Authorization",
            headers={"WWW-Authenticate": "Bearer"},
        )
    digest = hash_key(key)
    session = request.app.state.lfd.sessions.owned(session_id, digest)
    if session is None or digest in request.app.state.keys.revoked:
        who = await run_in_threadpool(authenticate, request)  # 401 for an unknown key
        state = request.app.state.lfd
        home = await run_in_threadpool(_misdirected, state, session_id, who.key_id)
        if home is not None:  # it lives on another instance: never a new state here
            url = f"{home}{request.url.path}"
            raise Problem(
                421,
                f"session {session_id} lives on another instance: use {url}",
                "session_id",
                headers={"Location": url},
                location=url,
            )
        raise Problem(404, f"no open session {session_id!r} for this key", "session_id")
    return session


@router.post(
    "/v1/sessions/{session_id}/step",
    response_model=StepOut | SkillStepOut,
    openapi_extra={"requestBody": _STEP_BODY},
    summary="One control cycle",
)
async def step(request: Request, session: LiveSession = Depends(owned_session)) -> Response:
    """``{seq, t, fn, ft}`` (t in s, forces in N; or ``wrench`` + ``orientation``) in;
    out ``{seq, dz, dv, dx, flags}`` (mm, deg, mm) for a correction policy, or the next
    reference ``{seq, p, dc, p_rate, dc_rate, flags}`` (mm, mm/s) for ``skill``. A repeated
    ``seq`` is answered from cache; an older one is flagged ``stale``."""
    if session.streaming:
        raise Problem(
            409,
            f"session {session.id} is driven by its WebSocket stream; one driver at a time",
            "session_id",
        )
    body = await request.body()
    try:
        text = session.handle(body)
    except StepError as exc:  # the same error as a stream's, seq included when readable
        extra = {} if exc.seq is None else {"seq": exc.seq}
        return problem_response(422, exc.detail, exc.field, request.url.path, **extra)
    return Response(text, media_type=_JSON)


@router.get("/v1/sessions", response_model=SessionList, summary="List sessions")
def list_sessions(
    request: Request,
    status: Literal["open", "closed", "expired", "lost", "revoked"] | None = Query(
        None, description="only sessions in this state"
    ),
    limit: int = LIMIT,
    cursor: str | None = CURSOR,
    who: Principal = Depends(require("controller", "engineer")),
) -> SessionList:
    """Sessions, open and closed, newest first, a page at a time (``next_cursor`` for the
    next): the caller's own (an admin key: everyone's). An open session's summary is live,
    a closed one's as stored when it closed."""
    state = request.app.state.lfd
    live = dict(state.sessions.sessions)  # a snapshot: the event loop may change it
    with state.db() as db:
        stmt = select(SessionRow)
        if who.role != "admin":
            stmt = stmt.where(SessionRow.key_id == who.key_id)
        if status is not None:
            stmt = stmt.where(SessionRow.status == status)
        rows, after = page(db, stmt, SessionRow, limit, cursor)
    items = []
    for row in rows:
        session = live.get(row.id)
        summary = session.summary() if session is not None and row.status == "open" else row.summary
        items.append(
            SessionListItem(
                id=row.id,
                status=row.status,
                policy=row.policy,
                model_id=row.model_id,
                key_id=row.key_id,
                dt=row.dt,
                created=iso(row.created),
                closed=iso(row.closed) or None,
                cycles=summary["cycles"] if summary else row.cycles,
                summary=summary,
            )
        )
    return SessionList(sessions=items, next_cursor=after)


@router.get(
    "/v1/sessions/{session_id}",
    response_model=SessionSummary,
    summary="Live statistics of an open session",
)
async def get_session(session: LiveSession = Depends(owned_session)) -> dict:
    """Cycles, flag counts and latency so far."""
    return session.summary()


async def closable_session(session_id: str, request: Request) -> LiveSession:
    """The open session ``session_id`` if the caller's key opened it, or any open session
    for an admin key (an admin can free a cell's sessions); 401/404 as
    :func:`owned_session`."""
    try:
        return await owned_session(session_id, request)
    except Problem as exc:
        if exc.status != 404:
            raise
        who = await run_in_threadpool(authenticate, request)
        session = request.app.state.lfd.sessions.sessions.get(session_id)
        if session is not None and may_close(who, session):
            return session
        raise


@router.delete(
    "/v1/sessions/{session_id}",
    response_model=SessionSummary,
    summary="Close a session; its summary",
)
async def delete_session(
    request: Request, session: LiveSession = Depends(closable_session)
) -> dict:
    """Close the session (its own key, or an admin key for any session): cycles, flag
    counts, policy-step latency p50/p99/max (µs). A stream driving it is closed with 4404."""
    return await request.app.state.lfd.sessions.close(request.app.state.lfd, session, "closed")


async def close_revoked(state, digest: str) -> list[str]:
    """Close the open sessions of the revoked key with hash ``digest`` (status
    ``revoked``), and their streams with 1008 at once; the ids closed."""
    closed = []
    for session in [s for s in state.sessions.sessions.values() if s.key_hash == digest]:
        websocket = _STREAMS.pop(session.id, None)
        await state.sessions.close(state, session, "revoked")
        closed.append(session.id)
        if websocket is not None:
            with contextlib.suppress(Exception):  # the client may be gone already
                await websocket.send_text(_ws_error(401, "unknown or revoked API key", "key"))
                await websocket.close(code=1008)
    return closed


_ws_error = error_message


def _seq_of(raw) -> int | None:
    """The seq of a message that will not be stepped (the session closed meanwhile)."""
    try:
        return readable_seq(json.loads(raw))
    except (ValueError, TypeError, RecursionError):
        return None


@router.websocket("/v1/sessions/{session_id}/stream")
async def stream(websocket: WebSocket, session_id: str) -> None:
    """The step messages over one WebSocket, one per cycle, answered in order.

    Authenticate with the ``Authorization: Bearer`` header, or send
    ``{"type": "auth", "key": "..."}`` first (answered ``{"type": "auth", "ok": true}``).
    A bad message is answered ``{"type": "error", "seq", "status": 422, "title", "field",
    "detail"}`` (the fields of the same error over HTTP) and the stream goes on. Closes with
    1008 for a bad key, 4404 for no such (or a closed) session, 4409 while another stream
    drives it. The contract: ``GET /v1/asyncapi.json``.
    """
    state = websocket.app.state.lfd
    key = bearer_key(websocket.headers.get("authorization"))
    await websocket.accept()
    by_message = key is None
    try:
        if by_message:
            try:
                first = await asyncio.wait_for(websocket.receive_text(), AUTH_TIMEOUT_S)
                msg = json.loads(first)
                key = (
                    msg.get("key") if isinstance(msg, dict) and msg.get("type") == "auth" else None
                )
            except (TimeoutError, ValueError, KeyError, TypeError, RecursionError):
                key = None
            if not isinstance(key, str) or not key:
                await websocket.send_text(
                    _ws_error(
                        401,
                        'send {"type": "auth", "key": ...} first or use the Authorization header',
                        "key",
                    )
                )
                await websocket.close(code=1008)
                return
        session = state.sessions.owned(session_id, hash_key(key))
        if session is None:
            known = await run_in_threadpool(state.keys.lookup, key)
            if known is None:
                await websocket.send_text(_ws_error(401, "unknown or revoked API key", "key"))
                await websocket.close(code=1008)
            else:
                home = await run_in_threadpool(_misdirected, state, session_id, known.key_id)
                if home is not None:
                    ws = "wss" + home[5:] if home.startswith("https") else "ws" + home[4:]
                    url = f"{ws}/v1/sessions/{session_id}/stream"
                    await websocket.send_text(
                        _ws_error(
                            421,
                            f"session {session_id} lives on another instance: use {url}",
                            "session_id",
                        )
                    )
                    await websocket.close(code=4421)
                    return
                await websocket.send_text(
                    _ws_error(404, f"no open session {session_id!r} for this key", "session_id")
                )
                await websocket.close(code=4404)
            return
        if session.streaming:
            await websocket.send_text(
                _ws_error(
                    409,
                    f"session {session_id} is driven by another stream; one at a time",
                    "session_id",
                )
            )
            await websocket.close(code=STREAM_BUSY_CODE)
            return
        session.streaming = True
        _STREAMS[session.id] = websocket
        try:
            await _drive(websocket, session, session_id, by_message)
        finally:
            session.streaming = False
            _STREAMS.pop(session.id, None)
    except WebSocketDisconnect:
        return


async def _drive(
    websocket: WebSocket, session: LiveSession, session_id: str, by_message: bool
) -> None:
    """The per-cycle loop of one stream (it alone drives ``session`` meanwhile)."""
    if by_message:
        await websocket.send_text('{"type":"auth","ok":true}')
    # The raw ASGI callables: Starlette's wrappers re-check the connection state on every
    # message, which the per-cycle path pays 1 kHz × sessions times; this loop keeps the
    # state itself (it returns on disconnect and after any close).
    receive, send = asgi_channel(websocket)
    handle = session.handle
    # the revoked keys' hashes, kept in memory by the key ring: a set lookup per message,
    # no database query (a revocation by another process arrives within key_refresh_s)
    revoked = websocket.app.state.keys.revoked
    key_hash = session.key_hash
    # the server's protocol refuses larger messages before reading them (service.edge.
    # server_config); this holds the same cap under any server
    max_bytes = websocket.app.state.lfd.settings.max_ws_message_bytes
    while True:
        message = await receive()
        if message["type"] == "websocket.disconnect":
            return
        raw = message.get("text")
        if raw is None:
            raw = message.get("bytes") or b""
        if len(raw) > max_bytes:
            with contextlib.suppress(RuntimeError):
                await websocket.close(code=1009)  # message too big
            return
        if key_hash in revoked:  # e.g. revoked by another process (the CLI)
            state = websocket.app.state.lfd
            if session.open:
                await state.sessions.close(state, session, "revoked")
            with contextlib.suppress(RuntimeError):  # closed already by close_revoked
                await websocket.send_text(_ws_error(401, "unknown or revoked API key", "key"))
                await websocket.close(code=1008)
            return
        if not session.open:
            await websocket.send_text(
                _ws_error(
                    404, f"session {session_id} is {session.status}", "session_id", _seq_of(raw)
                )
            )
            await websocket.close(code=4404)
            return
        try:
            answer = handle(raw)
        except StepError as exc:
            answer = exc.as_json()
        await send({"type": "websocket.send", "text": answer})
