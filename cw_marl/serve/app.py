"""``cw-marl serve``: the trained recurrent DQN policies as an HTTP JSON service (FastAPI + uvicorn).

Endpoints (all under ``/v1``; OpenAPI schema at ``/openapi.json``):

- ``GET /v1/health``; ``GET /v1/models`` (name, env config, format version);
- ``POST /v1/sessions`` ``{"model": NAME}`` -> ``{"session_id": ...}``: one session per UAV, holding the
  policy's recurrent memory; ``DELETE /v1/sessions/{id}``;
- ``POST /v1/sessions/{id}/act`` with the UAV's PettingZoo observation (``"observation"``,
  ``"action_mask"``, and the ``"slot"`` it acts for) -> ``{"action", "q_values", "slot"}``; ``POST /v1/act``
  for many sessions at once. A repeat of the last slot is answered again without moving the memory; another
  slot out of turn is a 409 (see :mod:`cw_marl.serve.sessions`).

Client errors are 4xx with ``{"detail": "<field>: <what is wrong>"}``; unknown or expired sessions are 404
"session expired or unknown". Limits: ``max_sessions`` (429 past it), idle expiry, a request body limit
(413). With a token every request needs ``Authorization: Bearer <token>`` (401 otherwise).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from cw_marl.model.validation import ConfigError, check_int, check_real
from cw_marl.models import FOLDER as SHIPPED_MODELS
from cw_marl.serve.sessions import ServiceError, SessionStore, discover_models

API_VERSION = "v1"

Observation = Annotated[list[Annotated[float, Field(allow_inf_nan=False)]], Field(min_length=1, max_length=4096)]
Mask = Annotated[list[Annotated[int, Field(ge=0, le=1)]], Field(min_length=1, max_length=1024)]
SessionId = Annotated[str, Field(min_length=1, max_length=64)]
Slot = Annotated[int | None, Field(ge=0, le=2**53, description=(
    "the slot this act is for: the number of acts the session answered before it (the 'slot' of the previous "
    "answer + 1; 0 first). A repeat of the last slot gets the same answer and moves no memory; any other slot "
    "out of turn is a 409. Without it the act is not protected against a retry"))]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True)


class CreateSession(_Body):
    model: Annotated[str, Field(min_length=1, max_length=64, description="a served model's name")]
    uav: Annotated[int | None, Field(ge=0, le=1023, description=(
        "which UAV of a fleet model this session flies (required for a fleet: one session per UAV); a "
        "single-UAV model takes none or 0"))] = None
    world: Annotated[dict[str, Any] | None, Field(description=(
        "a universal model's session (universal in GET /v1/models): the world it flies, make_world's keywords "
        "(topology or edges, n_users, travel_slots, p, q, reward, graph_seed, grid) and gamma; required there, "
        "refused elsewhere"))] = None


class ActRequest(_Body):
    observation: Observation = Field(description="the UAV's PettingZoo observation (\"observation\" entry)")
    action_mask: Mask = Field(description="the UAV's action mask: 1 = legal target user")
    slot: Slot = None
    others: Annotated[list[int] | None, Field(max_length=1023, description=(
        "fleet models that read the other UAVs (reads_others in GET /v1/models, see_others): the user each "
        "other UAV of the fleet hovers over or flies to this slot (the position block of its observation), "
        "M - 1 of them; required there, refused elsewhere"))] = None


class BatchItem(ActRequest):
    session_id: SessionId


class BatchActRequest(_Body):
    requests: Annotated[list[BatchItem], Field(min_length=1, max_length=1024)]


class ActResponse(BaseModel):
    action: int = Field(description="target user: the covered one to stay, a neighbour to fly there")
    q_values: list[float | None] = Field(description="Q-value per target user; null where masked")
    slot: int = Field(description="the slot this answer is for: acts this session answered before it")


class BatchActResponse(BaseModel):
    results: list[ActResponse]


class SessionCreated(BaseModel):
    session_id: str
    model: str
    uav: int
    env_config: dict
    warnings: list[str] = Field(default_factory=list, description=(
        "a universal model's session: each field of its world outside the range the model was trained on"))


class ModelInfo(BaseModel):
    name: str
    kind: str = Field(description="'dqn' (one UAV) or 'fleet_dqn' (a fleet: one session per UAV)")
    n_uavs: int
    env_config: dict
    format_version: int
    observation_size: int
    n_actions: int
    gamma: float
    reads_others: bool = Field(description="a fleet network with see_others: each act gives 'others'")
    universal: bool = Field(default=False, description=(
        "a universal network: a session names its world (POST /v1/sessions 'world'), and env_config, "
        "observation_size, n_actions and gamma here are those of its own example world"))


class Health(BaseModel):
    status: str
    models: int
    sessions: int


class Deleted(BaseModel):
    deleted: str


#: the longest micro-batch wait a service may be given, in milliseconds (the command line allows 1,000)
MAX_BATCH_WAIT_MS = 60_000.0


def is_loopback(host: str) -> bool:
    """Whether ``host`` is this machine only (``localhost`` or a loopback address)."""
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def read_token_file(path: str | Path | None) -> str | None:
    """The bearer token in ``path`` (None without a file): one word of at least 16 characters."""
    if path is None:
        return None
    try:
        token = Path(path).read_text().strip()
    except OSError as exc:
        raise ConfigError(f"token_file {path}: {exc.strerror}") from None
    if len(token) < 16 or any(c.isspace() for c in token):
        raise ConfigError(f"token_file {path}: the token must be one word of at least 16 characters")
    return token


@dataclass(frozen=True)
class ServeSettings:
    """Everything the service is started with, checked on construction (a one-line
    :class:`~cw_marl.model.validation.ConfigError` naming the field), so ``create_app`` called from Python
    gets the same rules as ``cw-marl serve``: a folder of models, a token of one word of 16 characters or
    more, and a token wherever ``host`` is not loopback (every request must then carry it)."""

    models_dir: Path = SHIPPED_MODELS  # the shipped checkpoints (package data cw_marl.models)
    token: str | None = None
    host: str = "127.0.0.1"     # where uvicorn binds (the rule above; create_app itself binds nothing)
    port: int = 8000
    max_sessions: int = 1024
    idle_seconds: float = 900.0
    max_body_bytes: int = 1 << 20
    max_batch: int = 256
    batch_wait_ms: float = 1.0
    forward_thread: bool = True  # the forward pass in a worker thread, off the event loop

    def __post_init__(self) -> None:
        object.__setattr__(self, "models_dir", Path(self.models_dir))
        if not self.models_dir.is_dir():
            raise ConfigError(f"models_dir {self.models_dir}: not a directory")
        if self.token is not None and (not isinstance(self.token, str) or len(self.token) < 16
                                       or any(c.isspace() for c in self.token)):
            raise ConfigError("token: one word of at least 16 characters")
        if not isinstance(self.host, str) or not self.host:
            raise ConfigError(f"host must be a host name or address, got {self.host!r}")
        if not is_loopback(self.host) and self.token is None:
            raise ConfigError(f"host {self.host}: binding a non-loopback address needs a token (cw-marl serve "
                              "--token-file F; every request must then carry the bearer token)")
        check_int("port", self.port, 1, 65535)
        check_int("max_sessions", self.max_sessions, 1)
        check_real("idle_seconds", self.idle_seconds, 0.0, 1e9, low_open=True)
        check_int("max_body_bytes", self.max_body_bytes, 256)
        check_int("max_batch", self.max_batch, 1)
        check_real("batch_wait_ms", self.batch_wait_ms, 0.0, MAX_BATCH_WAIT_MS)
        if not isinstance(self.forward_thread, bool):
            raise ConfigError(f"forward_thread must be true or false, got {self.forward_thread!r}")


def _error(status: int, message: str) -> JSONResponse:
    return JSONResponse({"detail": message}, status_code=status)


class ServiceApp(FastAPI):
    """The service's FastAPI app with :class:`GuardMiddleware` in front of FastAPI's own stack (its error,
    telemetry and body-limit middleware, the router): the token and size checks see every request first,
    and ``POST /v1/sessions/{id}/act`` goes straight to its handler. FastAPI's per-request work before the
    first middleware (an OpenTelemetry look-up in the environment, five ASGI layers) was a tenth of the act
    path's CPU in the service's profile (docs/serve.md)."""

    guard: GuardMiddleware | None = None

    async def __call__(self, scope, receive, send) -> None:
        if self.guard is None:
            return await super().__call__(scope, receive, send)
        return await self.guard(scope, receive, send)

    async def fastapi_call(self, scope, receive, send) -> None:
        """FastAPI's own ``__call__``: what the guard passes every other request to."""
        return await FastAPI.__call__(self, scope, receive, send)


class GuardMiddleware:
    """Pure-ASGI guard before routing: bearer token (401) and request body size (413)."""

    def __init__(self, app, token: str | None, max_body_bytes: int, fast_act=None):
        self.app = app
        self.token = token.encode() if token else None
        self.max_body = max_body_bytes
        self.fast_act = fast_act  # async (session_id, body) -> (status, json bytes): the act hot path

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        headers = dict(scope.get("headers") or [])
        if self.token is not None:
            auth = headers.get(b"authorization", b"")
            if not (auth.startswith(b"Bearer ") and hmac.compare_digest(auth[7:].strip(), self.token)):
                return await _error(401, "authorization: a valid 'Bearer <token>' header is required")(
                    scope, receive, send)
        length = headers.get(b"content-length")
        if length is not None:
            try:
                too_big = int(length) > self.max_body
            except ValueError:
                return await _error(400, "content-length: not an integer")(scope, receive, send)
            if too_big:
                return await self._too_large(scope, receive, send)
        limited = self._limited(receive)
        fast = ACT_PATH.match(scope["path"]) if self.fast_act is not None and scope["method"] == "POST" else None
        try:
            if fast is not None:
                return await self._fast(fast.group(1), limited, send)
            return await self.app(scope, limited, send)
        except _BodyTooLargeError:
            return await self._too_large(scope, receive, send)

    def _limited(self, receive):
        """``receive`` that raises :class:`_BodyTooLargeError` once the body passes the limit (a client
        may send no content-length, or a false one)."""
        received = 0

        async def limited_receive():
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body:
                    raise _BodyTooLargeError
            return message

        return limited_receive

    async def _too_large(self, scope, receive, send) -> None:
        await _error(413, f"body: larger than the limit of {self.max_body} bytes")(scope, receive, send)

    async def _fast(self, session_id: str, receive, send) -> None:
        """``POST /v1/sessions/{id}/act`` straight to its handler, skipping the router and FastAPI's
        dependency machinery (~0.5 ms a request here); the FastAPI route runs the same handler."""
        chunks = []
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return
            chunks.append(message.get("body", b""))
            if not message.get("more_body", False):
                break
        status, payload = await self.fast_act(session_id, b"".join(chunks))
        await send({"type": "http.response.start", "status": status,
                    "headers": [(b"content-type", b"application/json"),
                                (b"content-length", str(len(payload)).encode())]})
        await send({"type": "http.response.body", "body": payload})


class _BodyTooLargeError(Exception):
    pass


ACT_PATH = re.compile(r"^/v1/sessions/([^/]+)/act$")


def validation_payload(errs: list) -> dict:
    first = errs[0] if errs else {"loc": ("body",), "msg": "invalid request"}
    more = f" (and {len(errs) - 1} more)" if len(errs) > 1 else ""
    return {"detail": f"{_loc(first)}: {first.get('msg', 'invalid')}{more}",
            "errors": [{"field": _loc(e), "message": e.get("msg", "")} for e in errs[:20]]}


def _loc(err: dict) -> str:
    parts = [str(p) for p in err.get("loc", ()) if p not in ("body",)]
    return ".".join(parts) or "body"


def create_app(settings: ServeSettings | None = None) -> FastAPI:
    s = settings or ServeSettings()
    models = discover_models(s.models_dir)
    store = SessionStore(models, s.max_sessions, s.idle_seconds, s.max_batch, s.batch_wait_ms / 1000.0,
                         s.forward_thread)

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        async def expire_loop():
            while True:
                await asyncio.sleep(max(1.0, s.idle_seconds / 4))
                store.expire()

        task = asyncio.create_task(expire_loop())
        yield
        task.cancel()
        store.close()

    app = ServiceApp(title="cw-marl policy service", version=API_VERSION, lifespan=lifespan,
                  description="Trained recurrent DQN policies for chase-or-wait UAVs; one session per UAV.")
    app.state.store = store

    @app.exception_handler(ServiceError)
    async def service_error(request: Request, exc: ServiceError):
        return _error(exc.status, exc.message)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError):
        return JSONResponse(validation_payload(exc.errors()), status_code=422)

    @app.get(f"/{API_VERSION}/health", response_model=Health)
    async def health():
        return {"status": "ok", "models": len(store.models), "sessions": len(store.sessions)}

    @app.get(f"/{API_VERSION}/models", response_model=list[ModelInfo])
    async def list_models():
        return store.describe_models()

    @app.post(f"/{API_VERSION}/sessions", response_model=SessionCreated, status_code=201,
              responses={404: {"description": "unknown model"}, 429: {"description": "session limit reached"}})
    async def create_session(body: CreateSession):
        sess = store.create(body.model, body.uav, body.world)
        return {"session_id": sess.id, "model": body.model, "uav": sess.uav,
                "env_config": store.models[sess.model].env_config, "warnings": store.last_warnings}

    @app.delete(f"/{API_VERSION}/sessions/{{session_id}}", response_model=Deleted,
                responses={404: {"description": "session expired or unknown"}})
    async def delete_session(session_id: str):
        store.delete(session_id)
        return {"deleted": session_id}

    act_schema = ActRequest.model_json_schema()

    @app.post(f"/{API_VERSION}/sessions/{{session_id}}/act", response_model=ActResponse,
              responses={404: {"description": "session expired or unknown"}, 422: {"description": "bad input"},
                         409: {"description": "slot out of turn (stale, skipped, or a repeat with another body)"}},
              openapi_extra={"requestBody": {"required": True,
                                             "content": {"application/json": {"schema": act_schema}}}})
    async def act(session_id: str, request: Request):
        # normally answered by GuardMiddleware's fast path; the same handler either way
        status, payload = await act_handler(session_id, await request.body())
        return Response(payload, status_code=status, media_type="application/json")

    async def act_handler(session_id: str, raw: bytes) -> tuple[int, bytes]:
        """The act hot path: pydantic's JSON parser validates the body, the answer is built by hand."""
        try:
            body = ActRequest.model_validate_json(raw)
            out = await store.act(session_id, body.observation, body.action_mask, body.slot, others=body.others)
        except ValidationError as exc:
            return 422, json.dumps(validation_payload(exc.errors())).encode()
        except ServiceError as exc:
            return exc.status, json.dumps({"detail": exc.message}).encode()
        return 200, json.dumps(out).encode()

    @app.post(f"/{API_VERSION}/act", response_model=BatchActResponse,
              responses={404: {"description": "session expired or unknown"}, 422: {"description": "bad input"},
                         409: {"description": "an item's slot out of turn"}})
    async def act_many(body: BatchActRequest):
        ids = [r.session_id for r in body.requests]
        if len(set(ids)) != len(ids):
            raise ServiceError(422, "requests: each session_id at most once per request (a session acts one "
                                    "slot at a time)")
        # validate every item (input and slot) before any session's memory moves: all or nothing; then
        # start them all in the same step, so nothing can come in between
        prepared = [store.prepare(r.session_id, r.observation, r.action_mask, r.slot, where=f"requests.{i}.",
                                  others=r.others) for i, r in enumerate(body.requests)]
        results = await asyncio.gather(*[store.submit(p) for p in prepared])
        return Response(json.dumps({"results": results}), media_type="application/json")

    app.guard = GuardMiddleware(app.fastapi_call, token=s.token, max_body_bytes=s.max_body_bytes, fast_act=act_handler)
    return app
