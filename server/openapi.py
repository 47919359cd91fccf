"""The REST door's OpenAPI document, made to say what the server does: both request bodies, every
status each route answers (and no 422: FastAPI never validates these bodies itself), the server's
own limits on the arrays, and a bearer token only on the routes that require one.

tests/test_server_openapi.py runs schemathesis, all checks, against a real server with this document.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI
from pydantic import BaseModel

from pepnet.server.engine import Engine
from pepnet.server.schemas import ErrorJSON, InferRequest, PoseRequestJSON, WindowJSON
from pepnet.server.validation import Limits

PROTOBUF = "application/x-protobuf"
INT64_MAX = 2**63 - 1

# what each error status means (core.KINDS has the reasons behind them)
STATUSES = {
    400: "a field breaks a rule, or the body is not JSON / protobuf (`error` names the field and the rule)",
    401: "no valid bearer token",
    404: "no such model here",
    408: "the request's headers or body did not arrive in time",
    413: "the body is over `max_body_bytes`",
    415: "a Content-Type other than JSON or protobuf",
    429: "the queue is full, or the memory budget is spent: retry after `Retry-After` seconds",
    503: "loading, draining, or all connections taken: retry after `Retry-After` seconds",
    504: "the deadline (`X-Timeout-Ms`, or `request_timeout_s`) passed before the poses were ready",
}
RETRY_AFTER = {"Retry-After": {"description": "seconds to wait", "schema": {"type": "integer", "minimum": 0}}}
ROUTE_ERRORS: dict[tuple[str, str], tuple[int, ...]] = {
    ("post", "/v1/poses"): (400, 408, 413, 415, 429, 503, 504),
    ("post", "/v2/models/{model}/infer"): (400, 404, 408, 413, 429, 503, 504),
    ("get", "/v2/models/{model}"): (404,),
    ("get", "/v2/models/{model}/ready"): (404, 503),
    ("get", "/v2/health/ready"): (503,),
}


def document(app: FastAPI, engine: Engine, is_open: Callable[[str], bool]) -> None:
    """Replace the app's OpenAPI document by this server's (built once, on the first request)."""
    base = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = _build(base(), engine, is_open)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _build(doc: dict[str, Any], engine: Engine, is_open: Callable[[str], bool]) -> dict[str, Any]:
    schemas = doc.setdefault("components", {}).setdefault("schemas", {})
    for model in (WindowJSON, PoseRequestJSON, ErrorJSON, InferRequest):
        _add(schemas, model)
    _bound(schemas, engine.limits)
    token = engine.settings.auth_token is not None
    if token:
        doc["components"]["securitySchemes"] = {"bearer": {"type": "http", "scheme": "bearer"}}
    error = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorJSON"}}}
    for path, operations in doc["paths"].items():
        for method, op in operations.items():
            statuses = ROUTE_ERRORS.get(("get" if method == "head" else method, path), ())
            if token and not is_open(path):
                op["security"] = [{"bearer": []}]
                statuses += (401,)
            for param in op.get("parameters", []):
                if param["in"] == "path" and param["name"] == "model":  # one model is served
                    param["schema"]["enum"] = [engine.settings.model_name]
            responses = op["responses"]
            responses.pop("422", None)
            for status in sorted(statuses):
                responses[str(status)] = {"description": STATUSES[status], "content": error}
                if status in (429, 503):
                    responses[str(status)]["headers"] = RETRY_AFTER
    _poses(doc["paths"]["/v1/poses"]["post"], engine.limits)
    doc["paths"]["/v2/models/{model}/infer"]["post"]["requestBody"] = {
        "required": True,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/InferRequest"}}},
    }
    return doc


def _add(schemas: dict[str, Any], model: type[BaseModel]) -> None:
    s = model.model_json_schema(ref_template="#/components/schemas/{model}")
    schemas.update(s.pop("$defs", {}))
    schemas[model.__name__] = s


def _bound(schemas: dict[str, Any], limits: Limits) -> None:
    """The server's limits on the JSON arrays (the rules a schema cannot state, such as time order
    and equal lengths, are the server's 400s)."""
    counts = {"minItems": limits.min_events, "maxItems": limits.max_events}
    items = {
        "t": {"type": "integer", "minimum": 0, "maximum": INT64_MAX},
        "x": {"type": "integer", "minimum": 0, "maximum": limits.width - 1},
        "y": {"type": "integer", "minimum": 0, "maximum": limits.height - 1},
        "p": {"type": "integer", "enum": [0, 1]},
    }
    window = schemas["WindowJSON"]["properties"]
    for name, item in items.items():
        array = {"type": "array", "items": item, **counts}
        if "anyOf" in window[name]:  # optional: the array or null
            window[name]["anyOf"][0] = array
        else:
            window[name].update(array)
    schemas["PoseRequestJSON"]["properties"]["windows"].update(minItems=1, maxItems=limits.max_windows)


def _poses(op: dict[str, Any], limits: Limits) -> None:
    windows = {"$ref": "#/components/schemas/WindowJSON"}
    op["requestBody"] = {
        "required": True,
        "content": {
            "application/json": {
                "schema": {
                    "oneOf": [
                        windows,
                        {"$ref": "#/components/schemas/PoseRequestJSON"},
                        {"type": "array", "items": windows, "minItems": 1, "maxItems": limits.max_windows},
                    ]
                }
            },
            PROTOBUF: {"schema": {"type": "string", "format": "binary"}},
        },
    }
    op.setdefault("parameters", []).append(
        {
            "name": "X-Timeout-Ms",
            "in": "header",
            "required": False,
            "description": "your deadline in milliseconds (at most `request_timeout_s`)",
            "schema": {"type": "number", "exclusiveMinimum": 0},
        }
    )
    op["responses"]["200"]["content"][PROTOBUF] = {
        "schema": {"type": "string", "format": "binary", "description": "a serialized PredictResponse"}
    }
