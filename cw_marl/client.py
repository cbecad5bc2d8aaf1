"""``cw_marl.client.PolicyClient``: a small client of the policy service (``cw-marl serve``).

Standard library only (``http.client`` with a kept-alive connection), so a UAV controller needs nothing
but this file::

    from cw_marl.client import PolicyClient

    with PolicyClient("http://127.0.0.1:8000") as client:
        uav = client.session("ring4_hetero")          # one session per UAV: it holds the recurrent memory
        obs, _ = env.reset(seed=0)
        while env.agents:
            obs, *_ = env.step(uav.act(obs))         # {agent: action}, like cw_marl.load_policy(...).act
        uav.close()

Retries are safe: every act carries the slot it is for (the client counts them per session), so when a
kept-alive connection drops the client resends the same request once, and the service answers a repeat of
a slot it already acted on from the session's last answer, without moving the recurrent memory. A slot out
of turn (e.g. a session shared by two controllers) is a :class:`PolicyServiceError` with status 409.
"""

from __future__ import annotations

import http.client
import json
from urllib.parse import urlsplit


class PolicyServiceError(Exception):
    """The service answered with an error status; ``status`` and ``detail`` say which and why."""

    def __init__(self, status: int, detail: str):
        super().__init__(f"HTTP {status}: {detail}")
        self.status = status
        self.detail = detail


def _listify(x):
    return x.tolist() if hasattr(x, "tolist") else list(x)


class PolicyClient:
    """One kept-alive connection to the service. Requests that are safe to repeat (GET, DELETE, creating a
    session, an act with its slot) are resent once if the connection drops; others raise
    :class:`ConnectionError` saying the service may have acted."""

    def __init__(self, base_url: str = "http://127.0.0.1:8000", token: str | None = None, timeout: float = 10.0):
        u = urlsplit(base_url)
        if u.scheme not in ("http", "https") or not u.hostname:
            raise ValueError(f"base_url must look like http://HOST:PORT, got {base_url!r}")
        self._https = u.scheme == "https"
        self._host, self._port = u.hostname, u.port or (443 if self._https else 80)
        self._timeout = timeout
        self._headers = {"Content-Type": "application/json", "Connection": "keep-alive"}
        if token:
            self._headers["Authorization"] = f"Bearer {token}"
        self._conn: http.client.HTTPConnection | None = None
        self._next_slot: dict[str, int] = {}  # per session: the slot of its next act

    # -------------------------------------------------------------------------------- transport
    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is None:
            cls = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
            self._conn = cls(self._host, self._port, timeout=self._timeout)
        return self._conn

    def request(self, method: str, path: str, body: dict | None = None, retry: bool | None = None):
        """Send one request and return its JSON answer (``PolicyServiceError`` for a 4xx/5xx).

        If the connection drops (the server closed a kept-alive connection, or it went away mid-request)
        the request is resent once on a new connection when ``retry`` is true; by default only GET and
        DELETE are. A POST that is not safe to repeat raises ``ConnectionError`` instead of acting twice.
        """
        data = None if body is None else json.dumps(body).encode()
        if retry is None:
            retry = method in ("GET", "HEAD", "DELETE")
        for attempt in (0, 1):
            conn = self._connection()
            try:
                conn.request(method, path, body=data, headers=self._headers)
                resp = conn.getresponse()
                raw = resp.read()
                break
            except (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError) as exc:
                self.close()
                if attempt:
                    raise
                if not retry:
                    raise ConnectionError(f"{method} {path}: the connection dropped ({type(exc).__name__}) and the "
                                          "service may have acted; this request is not safe to resend") from exc
        payload = json.loads(raw) if raw else None
        if resp.status >= 400:
            detail = payload.get("detail") if isinstance(payload, dict) else raw.decode(errors="replace")
            raise PolicyServiceError(resp.status, str(detail))
        return payload

    def close(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -------------------------------------------------------------------------------- endpoints
    def health(self) -> dict:
        return self.request("GET", "/v1/health")

    def models(self) -> list[dict]:
        return self.request("GET", "/v1/models")

    def create_session(self, model: str, uav: int | None = None, world: dict | None = None) -> str:
        """A new session of ``model``; ``uav``: which UAV of a fleet model it flies (one session per UAV);
        ``world``: the world of a universal model's session (make_world's keywords and ``gamma``)."""
        # safe to resend: a lost answer leaves at most an unused session, which expires when idle
        body: dict = {"model": model}
        if uav is not None:
            body["uav"] = uav
        if world is not None:
            body["world"] = world
        sid = self.request("POST", "/v1/sessions", body, retry=True)["session_id"]
        self._next_slot[sid] = 0
        return sid

    def next_slot(self, session_id: str) -> int | None:
        """The slot this client will send with the session's next act (None: a session it has not seen)."""
        return self._next_slot.get(session_id)

    def act(self, session_id: str, observation, action_mask, slot: int | None = None, others=None) -> dict:
        """``{"action", "q_values", "slot"}`` for one UAV observation (PettingZoo's two entries).

        ``slot`` defaults to the client's own count for the session (0 for a session it created, then one
        past the last answer's slot); with a slot the request is resent once if the connection drops, and
        the service answers a repeat without acting twice. For a session this client has neither created
        nor acted for, pass ``slot`` (else the act is sent unprotected and not resent). ``others``: for a
        fleet model that reads the other UAVs (``reads_others``), the user each other UAV hovers over or
        flies to this slot.
        """
        if slot is None:
            slot = self._next_slot.get(session_id)
        body = {"observation": _listify(observation), "action_mask": _listify(action_mask)}
        if slot is not None:
            body["slot"] = slot
        if others is not None:
            body["others"] = [int(u) for u in _listify(others)]
        out = self.request("POST", f"/v1/sessions/{session_id}/act", body, retry=slot is not None)
        self._next_slot[session_id] = out["slot"] + 1
        return out

    def act_many(self, items: list[tuple]) -> list[dict]:
        """One request for many sessions: ``[(session_id, observation, action_mask), ...]`` (or with a fourth
        entry, ``others``, as in :meth:`act`), each item with the session's next slot as in :meth:`act`
        (resent once on a dropped connection when every item has one)."""
        reqs = []
        for sid, o, m, *rest in items:
            item = {"session_id": sid, "observation": _listify(o), "action_mask": _listify(m)}
            if sid in self._next_slot:
                item["slot"] = self._next_slot[sid]
            if rest and rest[0] is not None:
                item["others"] = [int(u) for u in _listify(rest[0])]
            reqs.append(item)
        results = self.request("POST", "/v1/act", {"requests": reqs},
                               retry=all("slot" in r for r in reqs))["results"]
        for item, out in zip(items, results, strict=True):
            self._next_slot[item[0]] = out["slot"] + 1
        return results

    def delete_session(self, session_id: str) -> None:
        self._next_slot.pop(session_id, None)
        self.request("DELETE", f"/v1/sessions/{session_id}")

    def session(self, model: str, agent: str = "uav_0", world: dict | None = None) -> RemotePolicy:
        """A served one-UAV model as a policy; ``world`` names a universal model's world (and ``gamma``)."""
        return RemotePolicy(self, model, agent, world)

    def fleet(self, model: str, n_uavs: int) -> RemoteFleet:
        """A served fleet model as one policy for all its UAVs (a session per UAV, one request per slot)."""
        return RemoteFleet(self, model, n_uavs)


class RemotePolicy:
    """A served policy with the interface of ``cw_marl.load_policy``: ``reset()`` and
    ``act(observations) -> {agent: action}`` on PettingZoo observations."""

    def __init__(self, client: PolicyClient, model: str, agent: str = "uav_0", world: dict | None = None):
        self.client, self.model, self.agent, self.world = client, model, agent, world
        self.session_id: str | None = client.create_session(model, world=world)
        self.last_q_values: list | None = None

    def reset(self, seed: int | None = None) -> None:
        """A new episode: a fresh session (fresh memory)."""
        self.close()
        self.session_id = self.client.create_session(self.model, world=self.world)

    def act(self, observations: dict) -> dict:
        o = observations[self.agent]
        out = self.client.act(self.session_id, o["observation"], o["action_mask"])
        self.last_q_values = out["q_values"]
        return {self.agent: out["action"]}

    def close(self) -> None:
        if self.session_id is not None:
            try:
                self.client.delete_session(self.session_id)
            except PolicyServiceError:
                pass  # already expired
            self.session_id = None


class RemoteFleet:
    """A served fleet with the interface of ``LoadedFleetPolicy``: ``reset()`` and
    ``act(observations) -> {uav_m: action}`` on the PettingZoo observations of every UAV. It holds one
    session per UAV (``uav`` = m) and sends every UAV's act of a slot in one ``POST /v1/act``; each UAV
    still acts on its own observation only (decentralised execution)."""

    def __init__(self, client: PolicyClient, model: str, n_uavs: int):
        self.client, self.model = client, model
        self.agents = [f"uav_{m}" for m in range(n_uavs)]
        self.session_ids: list[str] = []
        self.last_q_values: list[list] | None = None
        info = next((m for m in client.models() if m["name"] == model), {})
        # a see_others network also reads where the other UAVs are: each UAV's act carries the users the
        # others hover over or fly to (the first N entries of an observation are its position, one-hot)
        self.reads_others = bool(info.get("reads_others"))
        self.n_users = int(info.get("n_actions", 0))
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        """A new episode: fresh sessions (fresh GRU states)."""
        self.close()
        self.session_ids = [self.client.create_session(self.model, uav=m) for m in range(len(self.agents))]

    def act(self, observations: dict) -> dict:
        where = {}
        if self.reads_others:
            for a in self.agents:
                block = list(_listify(observations[a]["observation"]))[:self.n_users]
                where[a] = max(range(self.n_users), key=block.__getitem__)
        items = [(sid, observations[a]["observation"], observations[a]["action_mask"],
                  [where[b] for b in self.agents if b != a] if self.reads_others else None)
                 for sid, a in zip(self.session_ids, self.agents, strict=True)]
        results = self.client.act_many(items)
        self.last_q_values = [r["q_values"] for r in results]
        return {a: r["action"] for a, r in zip(self.agents, results, strict=True)}

    def close(self) -> None:
        for sid in self.session_ids:
            try:
                self.client.delete_session(sid)
            except PolicyServiceError:
                pass  # already expired
        self.session_ids = []

