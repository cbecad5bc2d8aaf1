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

    # -------------------------------------------------------------------------------- transport
    def _connection(self) -> http.client.HTTPConnection:
        if self._conn is None:
            cls = http.client.HTTPSConnection if self._https else http.client.HTTPConnection
            self._conn = cls(self._host, self._port, timeout=self._timeout)
        return self._conn

    def request(self, method: str, path: str, body: dict | None = None):
        data = None if body is None else json.dumps(body).encode()
        for attempt in (0, 1):  # one reconnect if the kept-alive connection was closed by the server
            conn = self._connection()
            try:
                conn.request(method, path, body=data, headers=self._headers)
                resp = conn.getresponse()
                raw = resp.read()
                break
            except (http.client.RemoteDisconnected, ConnectionResetError, BrokenPipeError):
                self.close()
                if attempt:
                    raise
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

    def create_session(self, model: str) -> str:
        return self.request("POST", "/v1/sessions", {"model": model})["session_id"]

    def act(self, session_id: str, observation, action_mask) -> dict:
        """``{"action", "q_values", "slot"}`` for one UAV observation (PettingZoo's two entries)."""
        return self.request("POST", f"/v1/sessions/{session_id}/act",
                            {"observation": _listify(observation), "action_mask": _listify(action_mask)})

    def act_many(self, items: list[tuple[str, object, object]]) -> list[dict]:
        """One request for many sessions: ``[(session_id, observation, action_mask), ...]``."""
        body = {"requests": [{"session_id": sid, "observation": _listify(o), "action_mask": _listify(m)}
                             for sid, o, m in items]}
        return self.request("POST", "/v1/act", body)["results"]

    def delete_session(self, session_id: str) -> None:
        self.request("DELETE", f"/v1/sessions/{session_id}")

    def session(self, model: str, agent: str = "uav_0") -> RemotePolicy:
        return RemotePolicy(self, model, agent)


class RemotePolicy:
    """A served policy with the interface of ``cw_marl.load_policy``: ``reset()`` and
    ``act(observations) -> {agent: action}`` on PettingZoo observations."""

    def __init__(self, client: PolicyClient, model: str, agent: str = "uav_0"):
        self.client, self.model, self.agent = client, model, agent
        self.session_id: str | None = client.create_session(model)
        self.last_q_values: list | None = None

    def reset(self, seed: int | None = None) -> None:
        """A new episode: a fresh session (fresh memory)."""
        self.close()
        self.session_id = self.client.create_session(self.model)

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
