"""`cw-marl serve`: equivalence with load_policy, fuzzing, limits, security, micro-batching."""

import asyncio
import json
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import schemathesis
import uvicorn
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import cw_marl
from cw_marl.cli import main
from cw_marl.client import PolicyClient, PolicyServiceError
from cw_marl.serve.app import ServeSettings, create_app
from cw_marl.serve.loadgen import free_port

ROOT = Path(__file__).resolve().parent.parent
MODELS = ROOT / "models"
SHIPPED = sorted(p.stem for p in MODELS.glob("*.pt"))
TOKEN = "s3cret-token-for-tests-0123456789"


def _client(app) -> httpx.AsyncClient:
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test")


def call(app, method: str, path: str, **kw) -> httpx.Response:
    async def go():
        async with _client(app) as c:
            return await c.request(method, path, **kw)

    return asyncio.run(go())


@pytest.fixture(scope="module")
def server():
    """A real uvicorn server on loopback in a thread (the client speaks HTTP to it)."""
    app = create_app(ServeSettings(models_dir=MODELS))
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    for _ in range(200):
        if srv.started:
            break
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}", app
    srv.should_exit = True
    th.join(timeout=10)


def _first_obs(model: str):
    pol = cw_marl.load_policy(MODELS / f"{model}.pt")
    env = cw_marl.ChaseOrWaitEnv(**pol.env_config)
    obs, _ = env.reset(seed=0)
    return obs["uav_0"]["observation"].tolist(), obs["uav_0"]["action_mask"].astype(int).tolist()


# ------------------------------------------------------------------------------------- equivalence
@pytest.mark.parametrize("model", SHIPPED)
def test_service_acts_exactly_like_load_policy(server, model):
    url, _ = server
    local = cw_marl.load_policy(MODELS / f"{model}.pt")
    env = cw_marl.ChaseOrWaitEnv(**local.env_config)
    with PolicyClient(url) as client:
        remote = client.session(model)
        for seed in range(3):
            obs, _ = env.reset(seed=seed)
            local.reset()
            remote.reset()
            steps = 0
            while env.agents:
                a_local = local.act(obs)
                a_remote = remote.act(obs)
                assert a_remote == a_local, f"seed {seed}, slot {steps}"
                legal = np.asarray(obs["uav_0"]["action_mask"], dtype=bool)
                q = np.array([np.nan if v is None else v for v in remote.last_q_values])
                assert np.array_equal(np.isnan(q), ~legal)
                assert np.allclose(q[legal], local.last_q_values[legal], rtol=0, atol=1e-6)
                obs, *_ = env.step(a_local)
                steps += 1
            assert steps == local.world.max_slots
        remote.close()


def test_batch_endpoint_equals_single_sessions(server):
    url, _ = server
    o, m = _first_obs("ring4_hetero")
    with PolicyClient(url) as c:
        a, b = c.create_session("ring4_hetero"), c.create_session("ring4_hetero")
        single = c.act(a, o, m)
        both = c.act_many([(b, o, m), (a, o, m)])
        assert both[0] == single and both[0]["slot"] == 0 and both[1]["slot"] == 1
        with pytest.raises(PolicyServiceError) as e:
            c.act_many([(a, o, m), (a, o, m)])
        assert e.value.status == 422 and "session_id" in e.value.detail
        with pytest.raises(PolicyServiceError) as e:  # all or nothing: a bad item moves no memory
            c.act_many([(a, o, m), (b, o, [0, 0, 0, 0])])
        assert e.value.status == 422 and e.value.detail.startswith("requests.1.action_mask")
        assert c.act(a, o, m)["slot"] == 2


def test_concurrent_requests_share_forward_passes():
    app = create_app(ServeSettings(models_dir=MODELS, batch_wait_ms=5))
    o, m = _first_obs("ring4_hetero")

    async def go():
        async with _client(app) as c:
            ids = [(await c.post("/v1/sessions", json={"model": "ring4_hetero"})).json()["session_id"]
                   for _ in range(32)]
            rs = await asyncio.gather(*(c.post(f"/v1/sessions/{i}/act", json={"observation": o, "action_mask": m})
                                        for i in ids))
            return [r.json() for r in rs]

    out = asyncio.run(go())
    assert all(r["slot"] == 0 and r["action"] == out[0]["action"] for r in out)
    batcher = app.state.store.batchers["ring4_hetero"]
    assert batcher.requests == 32 and batcher.batches < 8


# ------------------------------------------------------------------------------------- bad input
@pytest.fixture(scope="module")
def app():
    return create_app(ServeSettings(models_dir=MODELS, max_sessions=50))


def test_lifecycle_and_errors_name_the_field(app):
    assert call(app, "GET", "/v1/health").json()["status"] == "ok"
    models = call(app, "GET", "/v1/models").json()
    assert {m["name"] for m in models} == set(SHIPPED) and all(m["format_version"] == 1 for m in models)
    r = call(app, "POST", "/v1/sessions", json={"model": "ring4_hetero"})
    assert r.status_code == 201
    sid = r.json()["session_id"]
    o, m = _first_obs("ring4_hetero")
    cases = [
        ({"observation": o[:-1], "action_mask": m}, "observation must have length 7"),
        ({"observation": o, "action_mask": [0, 0, 0, 0]}, "action_mask must allow at least one action"),
        ({"observation": o, "action_mask": [1, 1, 1, 1]}, "action_mask allows a target"),
        ({"observation": o, "action_mask": [1, 2, 0, 1]}, "action_mask.1"),
        ({"observation": ["a"] + o[1:], "action_mask": m}, "observation.0"),
        ({"observation": [0.5] + o[1:], "action_mask": m}, "one-hot"),
        ({"observation": o}, "action_mask: Field required"),
        ({"observation": o, "action_mask": m, "extra": 1}, "extra"),
    ]
    for body, needle in cases:
        r = call(app, "POST", f"/v1/sessions/{sid}/act", json=body)
        assert r.status_code == 422 and needle in r.json()["detail"], (body, r.json())
    r = call(app, "POST", f"/v1/sessions/{sid}/act", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422
    r = call(app, "POST", "/v1/sessions/nope/act", json={"observation": o, "action_mask": m})
    assert r.status_code == 404 and r.json()["detail"] == "session_id: session expired or unknown"
    assert call(app, "POST", "/v1/sessions", json={"model": "nope"}).status_code == 404
    for bad in ("../models/ring4_hetero", "/etc/passwd", "ring4_hetero.pt/..", "a" * 65, ""):
        r = call(app, "POST", "/v1/sessions", json={"model": bad})
        assert r.status_code in (404, 422) and "model" in r.json()["detail"]
    assert call(app, "DELETE", f"/v1/sessions/{sid}").json() == {"deleted": sid}
    assert call(app, "DELETE", f"/v1/sessions/{sid}").status_code == 404


def test_limits_sessions_idle_expiry_and_body_size():
    app = create_app(ServeSettings(models_dir=MODELS, max_sessions=3, idle_seconds=0.3, max_body_bytes=2048))
    ids = [call(app, "POST", "/v1/sessions", json={"model": "ring4_far"}).json()["session_id"] for _ in range(3)]
    r = call(app, "POST", "/v1/sessions", json={"model": "ring4_far"})
    assert r.status_code == 429 and "session limit of 3" in r.json()["detail"]
    time.sleep(0.4)
    o, m = _first_obs("ring4_far")
    r = call(app, "POST", f"/v1/sessions/{ids[0]}/act", json={"observation": o, "action_mask": m})
    assert r.status_code == 404 and "expired" in r.json()["detail"]
    assert call(app, "POST", "/v1/sessions", json={"model": "ring4_far"}).status_code == 201  # room again
    r = call(app, "POST", "/v1/sessions", content=b'{"model": "' + b"x" * 5000 + b'"}',
             headers={"content-type": "application/json"})
    assert r.status_code == 413 and "body" in r.json()["detail"]


@pytest.mark.parametrize("path", ["/v1/sessions/abc/act", "/v1/sessions"])
def test_a_streamed_body_without_content_length_is_cut_at_the_limit(path):
    """The act fast path and every other route count the bytes they receive, header or not."""
    from cw_marl.serve.app import GuardMiddleware

    reached = []

    async def downstream(scope, receive, send):  # reads the whole body, like a route would
        while (await receive()).get("more_body"):
            pass
        reached.append(scope["path"])

    async def fast_act(session_id, body):
        reached.append(session_id)
        return 200, b"{}"

    guard = GuardMiddleware(downstream, token=None, max_body_bytes=100, fast_act=fast_act)
    chunks = [{"type": "http.request", "body": b"x" * 60, "more_body": True} for _ in range(3)]
    sent = []

    async def receive():
        return chunks.pop(0)

    async def send(message):
        sent.append(message)

    scope = {"type": "http", "method": "POST", "path": path, "headers": [], "query_string": b""}
    asyncio.run(guard(scope, receive, send))
    assert sent[0]["status"] == 413 and b"limit of 100 bytes" in sent[1]["body"]
    assert reached == []


def test_token_is_required_when_configured():
    app = create_app(ServeSettings(models_dir=MODELS, token=TOKEN))
    assert call(app, "GET", "/v1/health").status_code == 401
    assert call(app, "GET", "/v1/health", headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert call(app, "GET", "/openapi.json").status_code == 401
    assert call(app, "GET", "/v1/health", headers={"Authorization": f"Bearer {TOKEN}"}).status_code == 200


def test_cli_refuses_a_public_bind_without_a_token(capsys, tmp_path):
    rc = main(["serve", "--host", "0.0.0.0", "--models", str(MODELS)])
    err = capsys.readouterr().err
    assert rc == 2 and "--token-file" in err and len(err.strip().splitlines()) == 1
    short = tmp_path / "t"
    short.write_text("abc")
    rc = main(["serve", "--host", "0.0.0.0", "--token-file", str(short)])
    assert rc == 2 and "at least 16" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    rc = main(["serve", "--models", str(empty)])
    assert rc == 2 and "no loadable checkpoint" in capsys.readouterr().err


def test_a_broken_checkpoint_in_the_folder_is_skipped(tmp_path):
    (tmp_path / "good.pt").write_bytes((MODELS / "ring4_hetero.pt").read_bytes())
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    app = create_app(ServeSettings(models_dir=tmp_path))
    assert [m["name"] for m in call(app, "GET", "/v1/models").json()] == ["good"]


# ------------------------------------------------------------------------------------- fuzzing
FUZZ_APP = create_app(ServeSettings(models_dir=MODELS, max_sessions=100_000))
schema = schemathesis.openapi.from_asgi("/openapi.json", FUZZ_APP)
FUZZED = {"requests": 0, "5xx": 0}


@schema.parametrize()
@settings(max_examples=200, deadline=None, suppress_health_check=list(HealthCheck))
def test_fuzz_openapi_no_server_errors(case):
    response = case.call()
    FUZZED["requests"] += 1
    FUZZED["5xx"] += response.status_code >= 500
    assert response.status_code < 500, (case.method, case.path, case.body, response.text)


_json = st.recursive(st.none() | st.booleans() | st.integers() | st.floats(allow_nan=True) | st.text(max_size=5),
                     lambda c: st.lists(c, max_size=8) | st.dictionaries(st.text(max_size=12), c, max_size=4),
                     max_leaves=20)
_obs = st.lists(st.one_of(st.integers(-3, 3), st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=2),
                          st.none(), st.booleans()), max_size=10)


@settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck))
@given(body=st.one_of(_json, st.fixed_dictionaries({"observation": _obs, "action_mask": _obs}),
                      st.fixed_dictionaries({"observation": _obs, "action_mask": _obs}, optional={"x": _json})))
def test_fuzz_act_with_a_live_session(body):
    sid = FUZZ_SESSION()
    r = call(FUZZ_APP, "POST", f"/v1/sessions/{sid}/act", content=json.dumps(body).encode(),
             headers={"content-type": "application/json"})
    FUZZED["requests"] += 1
    FUZZED["5xx"] += r.status_code >= 500
    assert r.status_code < 500, (body, r.text)
    assert r.status_code == 200 or "detail" in r.json()


def FUZZ_SESSION(_cache={}):  # noqa: N802, B006 - one live session for the whole fuzz run
    if "sid" not in _cache:
        _cache["sid"] = call(FUZZ_APP, "POST", "/v1/sessions", json={"model": "ring4_hetero"}).json()["session_id"]
    return _cache["sid"]


def test_fuzz_totals_and_still_healthy():
    """Runs after the fuzz tests (file order): at least 1,000 generated requests, no 5xx, still healthy."""
    print(f"fuzzed requests: {FUZZED}")
    assert FUZZED["requests"] >= 1000 and FUZZED["5xx"] == 0, FUZZED
    assert call(FUZZ_APP, "GET", "/v1/health").json()["status"] == "ok"
    o, m = _first_obs("ring4_hetero")
    assert call(FUZZ_APP, "POST", f"/v1/sessions/{FUZZ_SESSION()}/act",
                json={"observation": o, "action_mask": m}).status_code == 200
