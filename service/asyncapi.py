"""The WebSocket stream's contract and the plant-floor MQTT events as an AsyncAPI 3.0
document (``GET /v1/asyncapi.json``).

The payload schemas are the pydantic models of :mod:`service.schemas` — the very ones the
HTTP step route documents and the stream's parser is tied to — and of
:mod:`service.events`, which build every MQTT payload, so the document cannot describe
another protocol than the one served.
"""

from __future__ import annotations

import functools

from service.schemas import (
    SkillStepOut,
    StepIn,
    StepOut,
    StreamAuthIn,
    StreamAuthOut,
    StreamErrorOut,
)

__all__ = ["asyncapi_document", "CLOSE_CODES"]

#: close codes of the stream and when they are sent
CLOSE_CODES = {
    1000: "normal close (the client's, or the server stopping)",
    1008: "no key, an unknown or revoked key, or no auth message within 10 s (policy "
    "violation); an error message with status 401 comes first",
    4404: "no open session of this id for this key, or the session was closed or expired "
    "while streaming; an error message with status 404 comes first",
    4409: "another stream drives this session already (one driver at a time); an error "
    "message with status 409 comes first",
    4421: "the session lives on another instance; an error message with status 421 and "
    "the stream URL to use comes first (docs/deploy.md)",
}

_MESSAGES = {
    "auth": (StreamAuthIn, "Authenticate (first message, when no Authorization header)"),
    "step": (StepIn, "One control cycle's measurement"),
    "authOk": (StreamAuthOut, "The key is accepted"),
    "correction": (StepOut, "A correction policy's answer (dmp-l, dmp-al, baselines)"),
    "skillReference": (SkillStepOut, "The 'skill' policy's answer: the next reference"),
    "error": (StreamErrorOut, "A refused message or a refused stream"),
}


#: the MQTT events: message name → (topic kind, summary)
_EVENTS = {
    "cellState": ("state", "The cell's state (retained)"),
    "sessionOpened": ("session/opened", "A session opened on the cell"),
    "sessionClosed": ("session/closed", "A session closed"),
    "passResult": ("pass/result", "A pass's result (its post-pass scan)"),
    "passReport": ("pass/report", "A report over a pass's dataset is ready"),
    "alarm": ("alarm", "An alarm raised or cleared"),
    "modelReady": ("model/ready", "A model finished training"),
}


def _event_parts(schemas: dict, messages: dict) -> tuple[dict, dict]:
    """The MQTT channels and operations (schemas and messages added to the given dicts)."""
    from service.events import EVENT_MODELS

    channels: dict = {}
    operations: dict = {}
    for name, (kind, summary) in _EVENTS.items():
        messages[name] = _message(name, EVENT_MODELS[kind], summary, schemas)
        retained = kind == "state"
        channel = kind.replace("/", "_")
        channels[channel] = {
            "address": f"lfd/{{site}}/{{cell}}/{kind}",
            "title": summary,
            "servers": [{"$ref": "#/servers/broker"}],
            "parameters": {
                "site": {"description": "the site (--mqtt-site, LFD_MQTT_SITE)"},
                "cell": {
                    "description": "the session's cell: the one it named, else its "
                    "calibration profile's cell_name, 'default' without one (letters, "
                    "digits, . _ -; others become _)"
                },
            },
            "messages": {name: {"$ref": f"#/components/messages/{name}"}},
        }
        operations[f"publish_{channel}"] = {
            "action": "send",
            "channel": {"$ref": f"#/channels/{channel}"},
            "summary": summary + (", retained" if retained else "") + ", QoS 1",
            "messages": [{"$ref": f"#/channels/{channel}/messages/{name}"}],
            "bindings": {"mqtt": {"bindingVersion": "0.2.0", "qos": 1, "retain": retained}},
        }
    return channels, operations


def _message(name: str, model, summary: str, schemas: dict) -> dict:
    """A JSON message of ``model`` (a pydantic class): its schema into ``schemas``, the
    message object out (the WebSocket's and the broker's alike)."""
    schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas.update(schema.pop("$defs", {}))
    schemas[model.__name__] = schema
    return {
        "name": name,
        "title": model.__name__,
        "summary": summary,
        "description": (model.__doc__ or "").strip(),
        "contentType": "application/json",
        "payload": {"$ref": f"#/components/schemas/{model.__name__}"},
    }


@functools.lru_cache(maxsize=4)
def _info(version: str) -> dict:
    """The document's ``info``: what the stream and the plant-floor events are."""
    close_codes = "\n".join(f"- `{code}`: {text}" for code, text in CLOSE_CODES.items())
    return {
        "title": "lfd-deburr correction stream",
        "version": version,
        "description": (
            "One WebSocket per session (`POST /v1/sessions` first), one text message per "
            "control cycle, answered in order. Authenticate with the `Authorization: "
            "Bearer <key>` header of the upgrade request, or send an `auth` message "
            "first. A step whose `seq` repeats the last one is answered again from a "
            "cache; an older `seq` gets the last answer flagged `stale`. A refused step "
            "is answered with an `error` message and the stream goes on. Units: mm, deg, "
            "N, N·m, s.\n\nClose codes:\n" + close_codes + "\n\nThe plant-floor events "
            "(`lfd-deburr serve --mqtt`): one JSON message per event on "
            "`lfd/<site>/<cell>/<kind>`, QoS 1, the cell's state retained, sent in "
            "the order their causes were recorded, at least once (a repeat has the "
            "`event_id` seen already); docs/deploy.md."
        ),
    }


def _stream_channel(messages: dict) -> dict:
    """The ``stream`` channel: a session's WebSocket, carrying ``messages``."""
    return {
        "address": "/v1/sessions/{session_id}/stream",
        "title": "A session's correction stream",
        "servers": [{"$ref": "#/servers/service"}],
        "parameters": {
            "session_id": {"description": "the id of an open session (from POST /v1/sessions)"}
        },
        "messages": {name: {"$ref": f"#/components/messages/{name}"} for name in messages},
        "bindings": {
            "ws": {
                "bindingVersion": "0.1.0",
                "headers": {
                    "type": "object",
                    "properties": {
                        "Authorization": {
                            "type": "string",
                            "description": "Bearer <API key> (or send an auth message first)",
                        }
                    },
                },
            }
        },
        "x-close-codes": {str(k): v for k, v in CLOSE_CODES.items()},
    }


def _stream_operations() -> dict:
    """The stream's operations, from the service's side: it receives steps and sends
    answers."""

    def ref(*names):
        return [{"$ref": f"#/channels/stream/messages/{n}"} for n in names]

    return {
        "authenticate": {
            "action": "receive",
            "channel": {"$ref": "#/channels/stream"},
            "summary": "The key, when the upgrade request had no Authorization header",
            "messages": ref("auth"),
            "reply": {
                "channel": {"$ref": "#/channels/stream"},
                "messages": ref("authOk", "error"),
            },
        },
        "step": {
            "action": "receive",
            "channel": {"$ref": "#/channels/stream"},
            "summary": "One control cycle: a measurement in, its answer out",
            "messages": ref("step"),
            "reply": {
                "channel": {"$ref": "#/channels/stream"},
                "messages": ref("correction", "skillReference", "error"),
            },
        },
        "refuse": {
            "action": "send",
            "channel": {"$ref": "#/channels/stream"},
            "summary": "An error before the close (1008, 4404, 4409, 4421)",
            "messages": ref("error"),
        },
    }


def _document(version: str) -> dict:
    schemas: dict = {}
    messages = {}
    for name, (model, summary) in _MESSAGES.items():
        messages[name] = _message(name, model, summary, schemas)
    stream = _stream_channel(messages)  # before the events' messages join ``messages``
    event_channels, event_operations = _event_parts(schemas, messages)
    return {
        "asyncapi": "3.0.0",
        "info": _info(version),
        "defaultContentType": "application/json",
        "servers": {
            "service": {
                "host": "{host}",
                "protocol": "ws",
                "description": "this service (wss behind TLS)",
                "variables": {"host": {"default": "127.0.0.1:8000"}},
            },
            "broker": {
                "host": "{broker}",
                "protocol": "mqtt",
                "description": "the plant's MQTT broker given to `serve --mqtt` (mqtts for TLS)",
                "variables": {"broker": {"default": "127.0.0.1:1883"}},
            },
        },
        "channels": {**event_channels, "stream": stream},
        "operations": {**_stream_operations(), **event_operations},
        "components": {"messages": messages, "schemas": schemas},
    }


def asyncapi_document(version: str) -> dict:
    """The AsyncAPI 3.0 document of the stream (a fresh copy: callers may change it)."""
    import copy

    return copy.deepcopy(_document(version))
