"""`cw-marl serve`: equivalence with load_policy, acts done once (slots, retries), fuzzing, limits, security,
micro-batching (no spinning, the forward pass off the loop)."""

import asyncio
import contextlib
import json
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import schemathesis
import torch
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
# the shipped checkpoints the service serves: every one-UAV DQN (compared with load_policy) and the fleets
# (fleet_ring32_m4 reads the other UAVs' positions: test_the_shipped_see_others_fleet_is_served_with_others)
SHIPPED = sorted(p.stem for p in MODELS.glob("*.pt") if not p.stem.startswith(("fleet_", "universal")))
SHIPPED_FLEETS = sorted(p.stem for p in MODELS.glob("fleet_*.pt"))
TOKEN = "s3cret-token-for-tests-0123456789"


def _client(app) -> httpx.AsyncClient:
    return httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test")


def call(app, method: str, path: str, **kw) -> httpx.Response:
    async def go():
        async with _client(app) as c:
            return await c.request(method, path, **kw)

    return asyncio.run(go())


@contextlib.contextmanager
def running(app):
    """``app`` served by a real uvicorn server on loopback in a thread (the client speaks HTTP to it); yields
    its base URL and stops it on exit."""
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=srv.run, daemon=True)
    th.start()
    try:
        for _ in range(200):
            if srv.started:
                break
            time.sleep(0.05)
        yield f"http://127.0.0.1:{port}"
    finally:
        srv.should_exit = True
        th.join(timeout=10)


@pytest.fixture(scope="module")
def server():
    """The shipped checkpoints served on loopback (:func:`running`)."""
    app = create_app(ServeSettings(models_dir=MODELS))
    with running(app) as url:
        yield url, app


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
    assert {m["name"] for m in models} == set(SHIPPED) | set(SHIPPED_FLEETS)
    assert all(m["format_version"] == 1 for m in models if m["kind"] == "dqn")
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


# ------------------------------------------------------------------------------------- an act is done once
class DroppingProxy:
    """A loopback HTTP/1.1 proxy in front of the service that forwards each request, reads the service's
    whole answer, and for the act requests numbered in ``drop`` (0-based, counted over all connections)
    closes the client's connection instead of passing the answer on: the service acted, the client never
    heard."""

    def __init__(self, upstream_port: int, drop: set[int]):
        import socket

        self.upstream_port, self.drop = upstream_port, drop
        self.acts = 0
        self.dropped: list[bytes] = []  # the answers the client never saw
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.threads: list[threading.Thread] = []
        threading.Thread(target=self._accept, daemon=True).start()

    @staticmethod
    def _read_message(f) -> bytes | None:
        head = b""
        while True:
            line = f.readline()
            if not line:
                return None
            head += line
            if line in (b"\r\n", b"\n"):
                break
        length = 0
        for line in head.split(b"\r\n"):
            if line.lower().startswith(b"content-length:"):
                length = int(line.split(b":")[1])
        return head + f.read(length)

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.sock.accept()
            except OSError:
                return
            th = threading.Thread(target=self._relay, args=(client,), daemon=True)
            th.start()
            self.threads.append(th)

    def _relay(self, client) -> None:
        import socket

        up = socket.create_connection(("127.0.0.1", self.upstream_port))
        cf, uf = client.makefile("rb"), up.makefile("rb")
        try:
            while (req := self._read_message(cf)) is not None:
                up.sendall(req)
                resp = self._read_message(uf)
                if b"/act HTTP/1.1" in req.split(b"\r\n", 1)[0]:
                    n, self.acts = self.acts, self.acts + 1
                    if n in self.drop:
                        self.dropped.append(resp)
                        return  # the service answered; the client's connection dies without it
                client.sendall(resp)
        finally:
            client.close()
            up.close()

    def close(self) -> None:
        self.sock.close()


def test_a_retried_act_after_a_dropped_connection_is_answered_once(server):
    """The proxy drops the answers of acts 0, 3 and 7 after the service acted: the client resends them
    with their slot, gets the same actions, and the session's memory moved once per slot (actions,
    Q-values and the final GRU state equal load_policy's over a whole episode)."""
    url, app = server
    model = "ring4_hetero"
    local = cw_marl.load_policy(MODELS / f"{model}.pt")
    env = cw_marl.ChaseOrWaitEnv(**local.env_config)
    batcher = app.state.store.batchers[model]
    proxy = DroppingProxy(int(url.rsplit(":", 1)[1]), drop={0, 3, 7})
    try:
        with PolicyClient(f"http://127.0.0.1:{proxy.port}") as client:
            remote = client.session(model)
            acted_before = batcher.requests
            obs, _ = env.reset(seed=5)
            local.reset()
            steps = 0
            while env.agents:
                a_local = local.act(obs)
                assert remote.act(obs) == a_local, f"slot {steps}"
                legal = np.asarray(obs["uav_0"]["action_mask"], dtype=bool)
                q = np.array([np.nan if v is None else v for v in remote.last_q_values])
                assert np.allclose(q[legal], local.last_q_values[legal], rtol=0, atol=1e-6), f"slot {steps}"
                obs, *_ = env.step(a_local)
                steps += 1
            session = app.state.store.sessions[remote.session_id]
            assert len(proxy.dropped) == 3 and all(r.startswith(b"HTTP/1.1 200") for r in proxy.dropped)
            assert proxy.acts == steps + 3  # each dropped act was sent twice
            assert batcher.requests - acted_before == steps  # ... and run once
            assert session.slot == steps
            assert torch.equal(session.memory.state, local.batched.memory.state)
            assert torch.equal(session.memory.elapsed, local.batched.memory.elapsed)
            # the dropped answers are the ones the retries got
            first = json.loads(proxy.dropped[0].split(b"\r\n\r\n", 1)[1])
            assert first["slot"] == 0
            remote.close()
    finally:
        proxy.close()


def test_an_act_without_a_slot_is_not_resent(server):
    """A session the client has not seen (no slot to send): a dropped answer is a ConnectionError, not a
    silent second act."""
    url, app = server
    o, m = _first_obs("ring4_hetero")
    with PolicyClient(url) as direct:
        sid = direct.create_session("ring4_hetero")
    proxy = DroppingProxy(int(url.rsplit(":", 1)[1]), drop={0})
    try:
        with PolicyClient(f"http://127.0.0.1:{proxy.port}") as other:
            with pytest.raises(ConnectionError, match="may have acted"):
                other.act(sid, o, m)
            assert app.state.store.sessions[sid].slot == 1 and proxy.acts == 1
            assert other.act(sid, o, m, slot=0)["slot"] == 0  # with the slot: the kept answer, no new act
            assert app.state.store.sessions[sid].slot == 1
    finally:
        proxy.close()


def _act(c, sid, o, m, **extra):
    return c.post(f"/v1/sessions/{sid}/act", json={"observation": o, "action_mask": m, **extra})


def test_repeat_stale_and_skipped_slots():
    """A repeat of the last slot is answered again and moves no memory (the next answer equals
    load_policy's second act, not its third); a stale slot, a skipped one and a repeat with another
    observation are 409 naming the slot and the session's next one."""
    app = create_app(ServeSettings(models_dir=MODELS))
    store = app.state.store
    o, m = _first_obs("ring4_hetero")
    local = cw_marl.load_policy(MODELS / "ring4_hetero.pt")
    qs = []
    for _ in range(3):
        local.act({"uav_0": {"observation": np.array(o, dtype=np.float32), "action_mask": np.array(m)}})
        qs.append(local.last_q_values.copy())
    assert not np.allclose(qs[1], qs[2])  # so a memory that moved twice would show

    async def go():
        async with _client(app) as c:
            sid = (await c.post("/v1/sessions", json={"model": "ring4_hetero"})).json()["session_id"]
            first = (await _act(c, sid, o, m, slot=0)).json()
            memory = store.sessions[sid].memory
            again = await _act(c, sid, o, m, slot=0)
            assert again.status_code == 200 and again.json() == first
            assert store.sessions[sid].memory is memory and store.sessions[sid].slot == 1
            other_mask = list(m)
            other_mask[other_mask.index(1)] = 0  # fewer legal targets: valid, but not what slot 0 answered
            assert sum(other_mask) >= 1
            rs = {"skipped": await _act(c, sid, o, m, slot=2),
                  "changed": await _act(c, sid, o, other_mask, slot=0)}
            second = (await _act(c, sid, o, m, slot=1)).json()
            rs["stale"] = await _act(c, sid, o, m, slot=0)
            rs["negative"] = await _act(c, sid, o, m, slot=-1)
            unchecked = (await _act(c, sid, o, m)).json()
            return first, second, unchecked, rs

    first, second, unchecked, rs = asyncio.run(go())
    legal = np.array(m, dtype=bool)
    assert np.allclose(np.array(second["q_values"], dtype=float)[legal], qs[1][legal], rtol=0, atol=1e-6)
    assert first["slot"] == 0 and second["slot"] == 1 and unchecked["slot"] == 2
    details = {k: (r.status_code, r.json()["detail"]) for k, r in rs.items()}
    assert details["skipped"] == (409, "slot: 2 skips ahead; this session has answered 1 acts, so its next slot is 1")
    assert details["changed"][0] == 409 and "another observation" in details["changed"][1]
    assert details["stale"][0] == 409 and details["stale"][1].startswith("slot: 0 is stale")
    assert details["stale"][1].endswith("next slot is 2")
    assert details["negative"][0] == 422 and details["negative"][1].startswith("slot:")


def test_a_repeat_while_the_act_waits_joins_it():
    """Two copies of one request (same slot) in flight at once: one forward pass, one answer for both."""
    app = create_app(ServeSettings(models_dir=MODELS, batch_wait_ms=50))
    o, m = _first_obs("ring4_hetero")

    async def go():
        async with _client(app) as c:
            sid = (await c.post("/v1/sessions", json={"model": "ring4_hetero"})).json()["session_id"]
            a, b = await asyncio.gather(_act(c, sid, o, m, slot=0), _act(c, sid, o, m, slot=0))
            return sid, a.json(), b.json()

    sid, a, b = asyncio.run(go())
    assert a == b and a["slot"] == 0
    assert app.state.store.batchers["ring4_hetero"].requests == 1 and app.state.store.sessions[sid].slot == 1


def test_batch_endpoint_checks_every_slot_before_acting():
    app = create_app(ServeSettings(models_dir=MODELS))
    o, m = _first_obs("ring4_hetero")
    ids = [call(app, "POST", "/v1/sessions", json={"model": "ring4_hetero"}).json()["session_id"] for _ in range(2)]
    item = lambda sid, slot: {"session_id": sid, "observation": o, "action_mask": m, "slot": slot}  # noqa: E731
    r = call(app, "POST", "/v1/act", json={"requests": [item(ids[0], 0), item(ids[1], 1)]})
    assert r.status_code == 409 and r.json()["detail"].startswith("requests.1.slot: 1 skips ahead")
    assert [app.state.store.sessions[i].slot for i in ids] == [0, 0]  # all or nothing
    ok = call(app, "POST", "/v1/act", json={"requests": [item(ids[0], 0), item(ids[1], 0)]}).json()["results"]
    again = call(app, "POST", "/v1/act", json={"requests": [item(ids[0], 0), item(ids[1], 0)]}).json()["results"]
    assert ok == again and [app.state.store.sessions[i].slot for i in ids] == [1, 1]


# ------------------------------------------------------------------------------------- the batcher
def test_the_batcher_waits_on_a_timer_without_spinning():
    """One request alone waits batch_wait_ms for companions: the wall clock shows the wait, and the event
    loop went round only a few times meanwhile (a ``sleep(0)`` poll goes round thousands of times)."""
    app = create_app(ServeSettings(models_dir=MODELS, batch_wait_ms=1000))
    o, m = _first_obs("ring4_hetero")
    sid = call(app, "POST", "/v1/sessions", json={"model": "ring4_hetero"}).json()["session_id"]
    call(app, "POST", f"/v1/sessions/{sid}/act", json={"observation": o, "action_mask": m})  # warm up
    loop = asyncio.new_event_loop()
    rounds = [0]
    run_once = loop._run_once

    def counted():
        rounds[0] += 1
        run_once()

    loop._run_once = counted  # one call per turn of the event loop

    async def go():
        async with _client(app) as c:
            return await c.post(f"/v1/sessions/{sid}/act", json={"observation": o, "action_mask": m})

    try:
        wall = time.perf_counter()
        r = loop.run_until_complete(go())
        wall = time.perf_counter() - wall
    finally:
        loop.close()
    assert r.status_code == 200 and wall >= 1.0
    assert rounds[0] < 100, f"{rounds[0]} turns of the event loop during a {wall:.3f} s wait"


def test_a_full_batch_runs_at_once_and_the_forward_pass_is_off_the_loop(monkeypatch):
    """max_batch requests run without waiting out batch_wait_ms (the event), in one pass on the worker
    thread with the thread count torch was set to; the loop answers /v1/health while the pass runs."""

    threads = 2 if torch.get_num_threads() == 1 else 1  # not the default, so an ignored setting shows
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        app = create_app(ServeSettings(models_dir=MODELS, max_batch=8, batch_wait_ms=60_000))
    finally:
        torch.set_num_threads(before)
    seen, order = [], []
    from cw_marl.learners import dqn_policy

    real = dqn_policy.greedy_step  # the forward pass of a served DQN (LoadedDQNPolicy.forward_rows)

    def slow_step(*a, **kw):
        seen.append((threading.current_thread().name, torch.get_num_threads()))
        time.sleep(0.5)  # a long forward pass: the loop must go on meanwhile
        order.append("forward")
        return real(*a, **kw)

    monkeypatch.setattr(dqn_policy, "greedy_step", slow_step)
    o, m = _first_obs("ring4_hetero")

    async def go():
        async with _client(app) as c:
            ids = [(await c.post("/v1/sessions", json={"model": "ring4_hetero"})).json()["session_id"]
                   for _ in range(8)]

            async def health():
                await asyncio.sleep(0.1)
                r = await c.get("/v1/health")
                order.append("health")
                return r

            t0 = time.perf_counter()
            *acts, h = await asyncio.gather(*(_act(c, i, o, m, slot=0) for i in ids), health())
            return time.perf_counter() - t0, acts, h

    wall, acts, h = asyncio.run(go())
    assert all(r.status_code == 200 for r in acts) and h.status_code == 200
    assert wall < 30  # far less than the 60 s batch_wait_ms: the full batch woke the batcher
    assert app.state.store.batchers["ring4_hetero"].batches == 1
    assert seen == [(seen[0][0], threads)] and seen[0][0].startswith("cw-marl-forward")
    assert order == ["health", "forward"]


def test_a_checkpoint_that_fails_in_any_way_is_skipped_with_its_name_and_reason(tmp_path, capsys):
    good = (MODELS / "ring4_hetero.pt").read_bytes()
    (tmp_path / "good.pt").write_bytes(good)
    (tmp_path / "truncated.pt").write_bytes(good[: len(good) // 2])
    blob = torch.load(MODELS / "ring4_hetero.pt", weights_only=True)
    blob["world"] = list(blob["world"].items())  # not a keyword dict: make_world(**world) is a TypeError
    torch.save(blob, tmp_path / "listworld.pt")
    app = create_app(ServeSettings(models_dir=tmp_path))
    assert [m["name"] for m in call(app, "GET", "/v1/models").json()] == ["good"]
    err = capsys.readouterr().err.splitlines()
    assert any(line.startswith("cw-marl serve: skipping listworld.pt: TypeError") for line in err), err
    assert any(line.startswith("cw-marl serve: skipping truncated.pt:") and "not a readable" in line
               for line in err), err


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
    """At least 1,000 generated requests, no 5xx, and the service still healthy. Whatever order the tests
    run in: where the fuzz tests above have not run (yet), this test runs the act fuzz itself until 1,000
    requests were made."""
    while FUZZED["requests"] < 1000:
        test_fuzz_act_with_a_live_session()  # hypothesis: max_examples generated bodies per call
    print(f"fuzzed requests: {FUZZED}")
    assert FUZZED["requests"] >= 1000 and FUZZED["5xx"] == 0, FUZZED
    assert call(FUZZ_APP, "GET", "/v1/health").json()["status"] == "ok"
    o, m = _first_obs("ring4_hetero")
    assert call(FUZZ_APP, "POST", f"/v1/sessions/{FUZZ_SESSION()}/act",
                json={"observation": o, "action_mask": m}).status_code == 200


# ---------------------------------------------------------------------------------------------- fleets
@pytest.mark.parametrize("previous_position,see_others", [(False, False), (True, False), (True, True)])
def test_a_fleet_is_served_one_session_per_uav_and_acts_like_the_evaluators(tmp_path, previous_position,
                                                                            see_others):
    """A fleet checkpoint (M = 2, random weights: arbitrary but fixed actions) served by a real uvicorn
    server: RemoteFleet (a session per UAV, one POST /v1/act per slot; with see_others each act carries the
    other UAV's user) drives the PettingZoo fleet env exactly as LoadedFleetPolicy.act does (actions and
    Q-values), whose actions equal FleetBatchedPolicy's (the evaluators' form) slot by slot on the batched
    core; bad uav fields are refused naming the field."""
    from cw_marl.client import RemoteFleet
    from cw_marl.core import BatchedCore
    from cw_marl.learners.fleet_dqn import FleetDQNConfig, FleetLearner
    from cw_marl.learners.fleet_train import FleetBatchedPolicy, LoadedFleetPolicy, save_fleet_checkpoint
    from cw_marl.model import make_world

    world = make_world("ring", 4, 2, [0.1, 0.3, 0.2, 0.5], [0.9, 0.7, 0.8, 0.6], n_uavs=2, share_observations=True,
                       max_slots=40)
    cfg = FleetDQNConfig(encoder=16, hidden=16, head=16, previous_position=previous_position,
                         see_others=see_others, q_head="per_target" if see_others else "flat",
                         others_distance=see_others)
    torch.manual_seed(3)
    learner = FleetLearner(4, 2, cfg, travel=world.topology.travel)
    save_fleet_checkpoint(tmp_path / "fleet2.pt", world, cfg, learner)
    local = LoadedFleetPolicy(tmp_path / "fleet2.pt")
    env = cw_marl.ChaseOrWaitEnv(**local.env_config)
    app = create_app(ServeSettings(models_dir=tmp_path))
    info = call(app, "GET", "/v1/models").json()
    assert [(m["name"], m["kind"], m["n_uavs"], m["reads_others"]) for m in info] == [("fleet2", "fleet_dqn", 2,
                                                                                         see_others)]
    for body, field in (({"model": "fleet2"}, "uav"), ({"model": "fleet2", "uav": 2}, "uav"),
                        ({"model": "fleet2", "uav": -1}, "uav")):
        r = call(app, "POST", "/v1/sessions", json=body)
        assert r.status_code == 422 and field in json.dumps(r.json()), r.text
    with running(app) as url, PolicyClient(url) as client:
        remote = client.fleet("fleet2", 2)
        assert isinstance(remote, RemoteFleet)
        moves = 0
        for seed in range(3):
            obs, _ = env.reset(seed=seed)
            local.reset()
            remote.reset()
            slot = 0
            while env.agents:
                a_local = local.act(obs)
                assert remote.act(obs) == a_local, f"seed {seed} slot {slot}"
                for m, agent in enumerate(local.agents):
                    legal = np.asarray(obs[agent]["action_mask"], dtype=bool)
                    q = np.array([np.nan if v is None else v for v in remote.last_q_values[m]])
                    assert np.allclose(q[legal], local.last_q_values[m][legal], rtol=0, atol=1e-5)
                moves += sum(a != int(np.argmax(obs[a_]["observation"][:4])) for a_, a in a_local.items())
                obs, *_ = env.step(a_local)
                slot += 1
        remote.close()
    assert moves > 0  # the random network flies: the comparison covers flights, not only stays
    # the evaluators' form, slot by slot on the batched core, fed the same observations
    core_world = make_world(**{k: v for k, v in local.env_config.items() if k != "action_space"})
    core = BatchedCore(core_world, 1, np.random.default_rng(11))
    batched = FleetBatchedPolicy(core_world, local.net)
    batched.reset(core)
    local.reset()
    for _ in range(40):
        o = core.observations("memory")[0]
        k = core.action_mask()[0]
        obs = {f"uav_{m}": {"observation": o[m], "action_mask": k[m]} for m in range(2)}
        want = batched.act(core)[0]
        assert [local.act(obs)[f"uav_{m}"] for m in range(2)] == want.tolist()
        core.step(want[None])


def test_the_shipped_see_others_fleet_is_served_with_others():
    """models/fleet_ring32_m4.pt reads the other UAVs' positions (see_others): its sessions act on their own
    observation plus ``others`` (the users the other three UAVs hover over or fly to), exactly as the local
    fleet policy acts on all four observations; a missing, short, out-of-range or foreign ``others`` is a
    422 naming the field, and acting moves nothing then."""
    from cw_marl.learners.fleet_train import LoadedFleetPolicy

    app = create_app(ServeSettings(models_dir=MODELS))
    info = {m["name"]: m for m in call(app, "GET", "/v1/models").json()}
    assert info["fleet_ring32_m4"]["reads_others"] and not info["ring4_hetero"]["reads_others"]
    local = LoadedFleetPolicy(MODELS / "fleet_ring32_m4.pt")
    env = cw_marl.ChaseOrWaitEnv(**local.env_config)
    obs, _ = env.reset(seed=4)
    sids = [call(app, "POST", "/v1/sessions", json={"model": "fleet_ring32_m4", "uav": m}).json()["session_id"]
            for m in range(4)]
    item = {"observation": obs["uav_0"]["observation"].tolist(),
            "action_mask": obs["uav_0"]["action_mask"].astype(int).tolist()}
    for others, why in ((None, "give others"), ([1, 2], "3 users in [0, 31]"), ([1, 2, 32], "3 users in [0, 31]"),
                        ([1, 2, True], "others.2: Input should be a valid integer")):
        body = item if others is None else {**item, "others": others}
        r = call(app, "POST", f"/v1/sessions/{sids[0]}/act", json=body)
        assert r.status_code == 422 and "others" in r.text and why in r.text, r.text
    dqn = call(app, "POST", "/v1/sessions", json={"model": "ring4_hetero"}).json()["session_id"]
    o, m = _first_obs("ring4_hetero")
    r = call(app, "POST", f"/v1/sessions/{dqn}/act", json={"observation": o, "action_mask": m, "others": [0]})
    assert r.status_code == 422 and "others: this model does not read" in r.text
    moves = 0
    for slot in range(60):
        want = local.act(obs)
        where = [int(np.argmax(obs[f"uav_{m}"]["observation"][:32])) for m in range(4)]
        reqs = [{"session_id": sids[m], "observation": obs[f"uav_{m}"]["observation"].tolist(),
                 "action_mask": obs[f"uav_{m}"]["action_mask"].astype(int).tolist(), "slot": slot,
                 "others": [where[k] for k in range(4) if k != m]} for m in range(4)]
        got = call(app, "POST", "/v1/act", json={"requests": reqs}).json()["results"]
        assert [g["action"] for g in got] == [want[f"uav_{m}"] for m in range(4)], f"slot {slot}"
        moves += sum(want[f"uav_{m}"] != where[m] for m in range(4))
        obs, *_ = env.step(want)
    assert moves > 0


def test_a_battery_checkpoint_is_served_with_its_battery_state_and_acts_like_load_policy(tmp_path):
    """A battery DQN (random weights: arbitrary but fixed actions) served by a real uvicorn server: the client
    sends the PettingZoo observation with its mission block (battery left, recharge left), and the served
    session answers exactly as load_policy does, landing included, and continues a recharge with landing's
    action; a recharge observation with a mask that allows a move is refused."""
    from cw_marl.learners.dqn import DQNConfig, QNetwork, mission_of
    from cw_marl.learners.dqn_policy import save_checkpoint
    from cw_marl.model import make_world

    world = make_world("ring", 3, 2, [0.1, 0.3, 0.2], [0.6, 0.7, 0.65], battery_slots=8, recharge_slots=3,
                       max_slots=60)
    cfg = DQNConfig(network="gru", encoder=16, hidden=16, head=16).for_world(world)
    torch.manual_seed(5)
    net = QNetwork(3, cfg, "local", travel=world.topology.travel, activity=(world.activity.p, world.activity.q),
                   mission=mission_of(world))
    save_checkpoint(tmp_path / "battery3.pt", world, cfg, net)
    local = cw_marl.load_policy(tmp_path / "battery3.pt")
    env = cw_marl.ChaseOrWaitEnv(**local.env_config)
    app = create_app(ServeSettings(models_dir=tmp_path))
    with running(app) as url, PolicyClient(url) as client:
        remote = client.session("battery3")
        charging_slots = 0
        for seed in range(3):
            obs, _ = env.reset(seed=seed)
            local.reset()
            remote.reset()
            while env.agents:
                a_local = local.act(obs)
                assert remote.act(obs) == a_local
                if env.core.charging[0, 0]:
                    assert a_local["uav_0"] == 3
                    charging_slots += 1
                obs, *_ = env.step(a_local)
        assert charging_slots > 0
        sid = client.create_session("battery3")
        o = obs["uav_0"]["observation"].copy()
        o[-1] = 2.0  # recharging ...
        with pytest.raises(PolicyServiceError, match="while charging"):
            client.act(sid, o.tolist(), [1, 1, 0, 0])  # ... but the mask allows a stay and a move
