"""The position-coupled bound: each user's relaxed problem carries where the UAV is (docs/theory.md, 6.5).

The relaxation of weakly coupled dynamic programs with a shared state component (Adelman & Mersereau,
Operations Research 56(3), 2008), with the UAV's position (:mod:`.positions`) as the shared state. User
``j``'s problem sees the UAV's *class* ``c_j(z)``: hovering over ``j`` (``H``), or hovering elsewhere / in
flight with ``d`` slots at least before it can hover over ``j`` (``d = 1 .. window``), or *far* (``d >
window``). Its own information state is the standard one (eqs. 2-5): ``x`` while hovered, else
``(x, k)`` with ``k`` slots since ``x`` was seen, *stale* once ``k >= K`` (``memory``), or *unseen* (belief
``b_H``, eq. 5). The class moves along the images of the real position moves, so crossing the graph costs
real flight slots.

For multipliers ``lam_j(c)`` on "the UAV is in class ``c`` of user ``j``" (any sign) and every policy of the
POMDP, with ``Lam(z) = sum_j lam_j(c_j(z))``::

    V(pi) = sum_j E sum_t gamma^t (r_jt - lam_j(c_j(z_t))) + E sum_t gamma^t Lam(z_t)
          <= sum_j W_j(lam_j) + U(Lam)

``W_j``: the optimum of user ``j``'s problem paying ``lam_j`` per slot (the projection of any policy onto
user ``j`` is one of its policies, because the other users' chains are independent of ``j``'s and every
real position move maps to an allowed class move); ``U``: the best discounted ``Lam`` along any position
path from the start (a deterministic program on the position graph). The smallest such bound is the linear
program in which every user's discounted class occupation equals one position flow's; we solve it with
HiGHS and then **certify** its multipliers ourselves: for the returned ``lam`` and value functions ``V``,
``U``, one Bellman sweep ``T`` gives ``W_j <= (T V)(start) + gamma ||T V - V|| / (1 - gamma)`` (contraction),
so the reported number is valid whatever the solver's tolerance.

Slots since the last look are kept exactly up to ``K``; beyond, the relaxation reveals more than the UAV
knows. The chain is ``P = rho I + (1 - rho) 1 b_H^T`` (``rho = q - p``, eqs. 1-3): each slot it keeps its
state with probability ``rho`` or is redrawn from ``b_H``. *Stale(x)* is "``k >= K`` slots since ``x`` was
seen, no redraw since slot ``K``": its belief is ``T^K(x)``, and each slot it stays stale with probability
``rho`` or becomes *unseen* (belief ``b_H``). Telling the controller whether a redraw happened is extra
information, which can only raise the optimum, and the mixture reproduces the true belief ``T^(K+m)(x) =
rho^m T^K(x) + (1 - rho^m) b_H``: the relaxation stays valid for every ``K >= 1`` and tightens as ``K``
grows (``tests/test_bounds.py`` checks it against the exact oracle).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from cw_marl.bounds.positions import position_graph, time_to_reach
from cw_marl.model.config import WorldConfig
from cw_marl.model.validation import ConfigError, check_int, check_real

#: default window (slots) within which each user sees the UAV's distance exactly
DEFAULT_WINDOW = 8
#: default memory cap: at most this many slots since the last observation are kept exactly (per user, only as
#: many as its chain needs: :func:`memory_of`)
DEFAULT_MEMORY = 48
#: a user's memory is the fewest slots ``K`` with ``(q - p)^K <= MEMORY_TOLERANCE`` (at most the cap)
MEMORY_TOLERANCE = 1e-4
#: bytes of peak memory per nonzero of the program (building it and HiGHS' dual simplex together): 507 on the
#: study's draw 12, 0.42M nonzeros (``cw-marl bench bound --quick --json``, ``bytes_per_nonzero``), rounded up
BYTES_PER_NONZERO = 550
#: the program is refused beyond this many nonzeros: about 8 GiB at BYTES_PER_NONZERO
MAX_NONZEROS = 16_000_000
#: HiGHS dual simplex first: on the study's N = 128 ring and line 6-10x faster than its interior point method
#: here, and its duals come from a vertex (exact complementary slackness)
_METHOD = "highs-ds"
#: where the simplex has not finished in this many seconds, the interior point method solves the program from
#: scratch: on the study's draw 11 (a geometric graph of 64 users, gamma 0.99) the simplex ran past 18 minutes
#: and the interior point method took 97 s. Its duals need not be a vertex's: the certificate (module
#: docstring) makes any multipliers a valid bound, and inflates it by their residual
SIMPLEX_SECONDS = 240.0
_FALLBACK_METHOD = "highs-ipm"


@dataclass(frozen=True)
class CoupledBound:
    """The certified bound and what it is made of."""

    value: float
    """``sum_j W_j + U``: an upper bound on the optimum from the standard start."""
    lp_value: float
    """The linear program's optimum (the solver's number, not certified; ``value`` is)."""
    window: int
    memory: int
    residual: float
    """The largest Bellman residual of the certified value functions (before inflation)."""
    variables: int
    constraints: int
    nonzeros: int
    """Of the program's matrix (what :data:`MAX_NONZEROS` limits)."""
    seconds: float
    user_values: np.ndarray = field(repr=False)
    """``W_j`` per user; ``value - user_values.sum()`` is the position term ``U``."""
    method: str = _METHOD
    """The HiGHS method whose multipliers were certified (:data:`SIMPLEX_SECONDS`)."""


@dataclass(frozen=True)
class _UserProblem:
    """One user's relaxed problem, its reachable states and actions (arrays over actions)."""

    n_states: int
    init: np.ndarray  # [S] start distribution
    frm: np.ndarray  # [A] state
    cls: np.ndarray  # [A] the class of the UAV in the action's slot
    reward: np.ndarray  # [A]
    to: np.ndarray  # [A, 2] next states
    prob: np.ndarray  # [A, 2]


def classes_of(reach: np.ndarray, is_hover: np.ndarray, window: int) -> np.ndarray:
    """``[N, Z]`` class of each position for each user: 0 = hovering over the user, ``d`` = hovering
    ``d <= window`` slots away, ``window + d`` = in flight ``d <= window`` slots away, ``2 window + 1`` = far."""
    near = reach <= window
    cls = np.where(is_hover[None, :], reach, window + reach)
    return np.where(near, cls, 2 * window + 1)


def _info(memory: int, p: float, q: float):
    """Information states away from the user: 0 unseen (belief ``b_H``), ``1 + x (K - 1) + k - 1`` for
    ``(x, k)`` (``k < K`` slots since ``x`` was seen), ``2K - 1 + x`` for stale(x). Returns their count, the
    next states one slot later with their probabilities ``[U, 2]`` each, the belief of an arrival one slot
    later ``[U]``, and the state right after a departure from ``x``."""
    K = memory
    U = 2 * K + 1
    rho = q - p
    b_h = p / (1.0 - rho)
    nxt = np.zeros((U, 2), dtype=np.int64)
    prob = np.zeros((U, 2))
    prob[:, 0] = 1.0
    arrive = np.full(U, b_h)
    for x in (0, 1):
        for k in range(1, K):
            u = 1 + x * (K - 1) + k - 1
            nxt[u, 0] = u + 1 if k + 1 < K else 2 * K - 1 + x
            arrive[u] = b_h + rho ** (k + 1) * (x - b_h)  # T^(k+1)(x), eq. 3
        s = 2 * K - 1 + x  # stale: belief T^K(x) and no fictitious resample since (module docstring)
        nxt[s] = (s, 0)
        prob[s] = (rho, 1.0 - rho)
        arrive[s] = b_h + rho ** (K + 1) * (x - b_h)
    first = np.array([1 + x * (K - 1) if K > 1 else 2 * K - 1 + x for x in (0, 1)])  # (x, 1) after leaving
    return U, nxt, prob, arrive, first


def _user_problem(cls_j: np.ndarray, moves: np.ndarray, start: int, n_classes: int, memory: int,
                  p: float, q: float, R: float) -> _UserProblem:
    """User ``j``'s problem on classes (``moves [M, 2]``: the class moves) and information states."""
    U, nxt, nprob, arrive, first = _info(memory, p, q)
    S = 2 + (n_classes - 1) * U

    def state(c, u):
        return 2 + (c - 1) * U + u

    frm, cl, rew, to, pr = [], [], [], [], []

    def add(f, c, r, t, w):
        frm.append(np.atleast_1d(f))
        n = frm[-1].size
        cl.append(np.broadcast_to(c, (n,)))
        rew.append(np.broadcast_to(r, (n,)))
        to.append(np.broadcast_to(t, (n, 2)))
        pr.append(np.broadcast_to(w, (n, 2)))

    T = np.array([p, q])
    for x in (0, 1):  # stay over j: reward R x (eq. 6), x' ~ T(x) (eq. 2)
        add(x, 0, R * x, [0, 1], [1.0 - T[x], T[x]])
    us = np.arange(U)
    for c, c2 in moves:
        if c == 0 and c2 != 0:  # the departure slot: nothing collected, x was seen this slot
            for x in (0, 1):
                add(x, 0, 0.0, [state(c2, first[x])] * 2, [1.0, 0.0])
        elif c != 0 and c2 != 0:
            add(state(c, us), c, 0.0, state(c2, nxt), nprob)
        elif c != 0 and c2 == 0:  # an arrival: x ~ Bernoulli(belief one slot later)
            add(state(c, us), c, 0.0, np.array([0, 1]), np.stack([1.0 - arrive, arrive], -1))
    frm = np.concatenate(frm)
    cl = np.concatenate(cl)
    rew = np.concatenate(rew).astype(np.float64)
    to = np.concatenate(to).astype(np.int64)
    pr = np.concatenate(pr).astype(np.float64)
    init = np.zeros(S)
    if cls_j[start] == 0:
        b_h = p / (1.0 - (q - p))
        init[0], init[1] = 1.0 - b_h, b_h
    else:
        init[state(int(cls_j[start]), 0)] = 1.0
    # keep what the start can reach
    live = (pr > 0).reshape(-1)
    adj = sp.csr_matrix((np.ones(int(live.sum())), (np.repeat(frm, 2)[live], to.reshape(-1)[live])), shape=(S, S))
    seen = init > 0
    frontier = seen.copy()
    while frontier.any():
        new = (adj.T @ frontier.astype(np.float64)) > 0
        frontier = new & ~seen
        seen |= new
    keep = seen[frm]
    index = np.full(S, -1, dtype=np.int64)
    index[seen] = np.arange(int(seen.sum()))
    to_k = index[to[keep]]
    to_k = np.where(to_k < 0, 0, to_k)  # only where the probability is 0
    return _UserProblem(int(seen.sum()), init[seen], index[frm[keep]], cl[keep], rew[keep], to_k, pr[keep])


def memory_of(p: np.ndarray, q: np.ndarray, memory: int) -> np.ndarray:
    """Per user: the fewest ``K >= 1`` with ``(q - p)^K <= MEMORY_TOLERANCE``, at most ``memory``. Beyond
    ``K`` the chain has forgotten all but that fraction of what was seen (eq. 3), so the stale relaxation
    (module docstring) gives away almost nothing."""
    rho = np.asarray(q, dtype=np.float64) - np.asarray(p, dtype=np.float64)
    with np.errstate(divide="ignore"):
        need = np.ceil(np.log(MEMORY_TOLERANCE) / np.log(np.clip(rho, 1e-300, 1.0 - 1e-16)))
    return np.clip(need, 1, memory).astype(np.int64)


def _check(world: WorldConfig) -> None:
    if world.n_uavs != 1:
        raise ConfigError(f"n_uavs must be 1 for the position-coupled bound (got {world.n_uavs}): several UAVs "
                         f"share no single position")


class ProgramTooLargeError(ConfigError):
    """The position-coupled program would not fit in memory (the message has its estimated size)."""


def _build_guard(world: WorldConfig, window: int, memory: int) -> None:
    """Refuse before building when the users' state tables alone would be too large."""
    U = 2 * memory_of(world.activity.p, world.activity.q, memory) + 1
    cells = int((2 + (2 * window + 1) * U).sum())
    if 4 * cells > MAX_NONZEROS:  # every state has an action of at least 4 nonzeros
        raise ProgramTooLargeError(f"window={window}, memory={memory} on N={world.n_users}: the users' state tables "
                                   f"alone would hold {cells:.3g} states (at least {4 * cells:.3g} nonzeros, "
                                   f"~{4 * cells * BYTES_PER_NONZERO / 2**30:.1f} GiB), more than {MAX_NONZEROS:.3g} "
                                   f"nonzeros; use a smaller --window or --memory")


def _size_guard(nonzeros: int, window: int, memory: int, n_users: int) -> None:
    if nonzeros > MAX_NONZEROS:
        raise ProgramTooLargeError(f"window={window}, memory={memory} on N={n_users}: the position-coupled program "
                                   f"has {nonzeros:.3g} nonzeros (~{nonzeros * BYTES_PER_NONZERO / 2**30:.1f} GiB to "
                                   f"solve), more than {MAX_NONZEROS:.3g} (~"
                                   f"{MAX_NONZEROS * BYTES_PER_NONZERO / 2**30:.0f} GiB); use a smaller --window or "
                                   f"--memory")


def coupled_bound(world: WorldConfig, gamma: float, window: int = DEFAULT_WINDOW, memory: int = DEFAULT_MEMORY,
                  progress: bool = False, time_limit: float | None = None) -> CoupledBound:
    """Solve the position-coupled relaxation of a one-UAV world and certify it (module docstring).

    ``window``: slots within which each user sees the UAV's distance exactly; ``memory``: the cap on the
    slots since a user was seen kept exactly (:func:`memory_of`); ``time_limit``: seconds for HiGHS (the
    duals it has by then are certified all the same: still a valid bound, a looser one). The dual simplex runs
    first; where it has not finished in :data:`SIMPLEX_SECONDS` (and ``time_limit`` leaves time) the interior
    point method solves the program instead."""
    gamma = check_real("gamma", gamma, 0.0, 1.0, low_open=True, high_open=True)
    window = check_int("window", window, 1)
    memory = check_int("memory", memory, 1)
    if time_limit is not None:
        time_limit = check_real("time_limit", time_limit, 0.0, 1e7, low_open=True)
    _check(world)
    _build_guard(world, window, memory)
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=3, desc="coupled bound", unit="step", leave=False, disable=None)
    N = world.n_users
    users, cls, graph, start = _build(world, window, memory)
    nonzeros = sum(4 * u.frm.size for u in users) + graph.succ_from.size * (N + 2)
    _size_guard(nonzeros, window, memory, N)
    if bar is not None:
        bar.set_postfix_str(f"solving the program ({nonzeros:.3g} nonzeros)")
        bar.update()
    lp_value, lam, V, Upos, n_var, n_con, method = _solve(users, cls, graph, start, gamma, 2 * window + 2,
                                                          time_limit)
    if bar is not None:
        bar.set_postfix_str("certifying")
        bar.update()
    W, res_users = _certify_users(users, lam, V, gamma)
    Ub, res_pos = _certify_positions(graph, cls, lam, Upos, start, gamma)
    if bar is not None:
        bar.update()
        bar.close()
    return CoupledBound(float(W.sum() + Ub), lp_value, window, memory, max(res_users, res_pos), n_var, n_con,
                        nonzeros, time.perf_counter() - t0, W, method)


def _build(world: WorldConfig, window: int, memory: int):
    """Every user's problem (:func:`_user_problem`), the classes ``[N, Z]``, the position graph, the start."""
    act = world.activity
    R = float(world.reward)
    start = int(world.start_positions()[0])
    graph = position_graph(world.topology)
    cls = classes_of(time_to_reach(graph, world.topology), graph.is_hover, window)  # [N, Z]
    memories = memory_of(act.p, act.q, memory)
    users = []
    for j in range(world.n_users):
        moves = np.unique(np.stack([cls[j, graph.succ_from], cls[j, graph.succ_to]], -1), axis=0)
        users.append(_user_problem(cls[j], moves, start, 2 * window + 2, int(memories[j]), float(act.p[j]),
                                   float(act.q[j]), R))
    return users, cls, graph, start


def dual_bound(world: WorldConfig, gamma: float, lam: np.ndarray, window: int = DEFAULT_WINDOW,
               memory: int = DEFAULT_MEMORY, tolerance: float = 1e-9, max_sweeps: int = 200_000) -> float:
    """``B(lam) = sum_j W_j(lam_j) + U(Lam)`` for any multipliers ``lam [N, 2 window + 2]`` (module
    docstring), each term by value iteration from 0 and certified as in :func:`coupled_bound`: an upper
    bound on the optimum for *every* ``lam``, the program only picks the smallest."""
    _check(world)
    _build_guard(world, window, memory)
    lam = np.asarray(lam, dtype=np.float64)
    if lam.shape != (world.n_users, 2 * window + 2):
        raise ConfigError(f"lam must have shape (n_users, 2 window + 2) = {(world.n_users, 2 * window + 2)}, "
                          f"got {lam.shape}")
    users, cls, graph, start = _build(world, window, memory)
    V = [_iterate(_user_bellman(u, lam[j], gamma), np.zeros(u.n_states), gamma, tolerance, max_sweeps)
         for j, u in enumerate(users)]
    U = _iterate(_position_bellman(graph, _position_prices(lam, cls), gamma), np.zeros(graph.n_positions), gamma,
                 tolerance, max_sweeps)
    W, _ = _certify_users(users, lam, V, gamma)
    Ub, _ = _certify_positions(graph, cls, lam, U, start, gamma)
    return float(W.sum() + Ub)


def _iterate(apply, v: np.ndarray, gamma: float, tolerance: float, max_sweeps: int) -> np.ndarray:
    """Value iteration with ``apply`` from ``v`` until ``gamma / (1 - gamma) ||T v - v|| < tolerance``."""
    for _ in range(max_sweeps):
        tv = apply(v)
        done = np.max(np.abs(tv - v)) * gamma / (1.0 - gamma) < tolerance
        v = tv
        if done:
            break
    return v


def _user_bellman(u: _UserProblem, lam_j: np.ndarray, gamma: float):
    """User ``j``'s Bellman operator paying ``lam_j`` per slot in each class."""
    cost = u.reward - lam_j[u.cls]

    def apply(v: np.ndarray) -> np.ndarray:
        tv = np.full(u.n_states, -np.inf)
        np.maximum.at(tv, u.frm, cost + gamma * (u.prob * v[u.to]).sum(-1))
        return tv

    return apply


def _position_prices(lam: np.ndarray, cls: np.ndarray) -> np.ndarray:
    """``Lam(z) = sum_j lam_j(c_j(z))`` ``[Z]``."""
    return lam[np.arange(cls.shape[0])[:, None], cls].sum(axis=0)


def _position_bellman(graph, Lam: np.ndarray, gamma: float):
    """``T U(z) = Lam(z) + gamma max_z' U(z')`` over the position moves."""

    def apply(u: np.ndarray) -> np.ndarray:
        best = np.full(u.size, -np.inf)
        np.maximum.at(best, graph.succ_from, u[graph.succ_to])
        return Lam + gamma * best

    return apply


def _solve(users, cls, graph, start, gamma, n_classes, time_limit):
    """The linear program in occupation measures (maximise the collected reward); returns its value, the
    multipliers ``lam [N, C]``, the users' value functions and the positions' (from the duals), its size and
    the method that solved it (the dual simplex, or after :data:`SIMPLEX_SECONDS` the interior point method)."""
    from scipy.optimize import linprog

    N = len(users)
    Z = graph.n_positions
    offsets = np.cumsum([0] + [u.n_states for u in users])
    n_user_rows = int(offsets[-1])
    # linking rows: one per user and class that has a position
    has = np.zeros((N, n_classes), dtype=bool)
    has[np.repeat(np.arange(N), Z), cls.reshape(-1)] = True
    link_index = np.full((N, n_classes), -1, dtype=np.int64)
    link_index[has] = n_user_rows + Z + np.arange(int(has.sum()))
    n_rows = n_user_rows + Z + int(has.sum())
    rows, cols, vals, cost = [], [], [], []
    col = 0
    for j, u in enumerate(users):
        A = u.frm.size
        c = np.arange(col, col + A)
        rows += [offsets[j] + u.frm, offsets[j] + u.to[:, 0], offsets[j] + u.to[:, 1], link_index[j, u.cls]]
        cols += [c, c, c, c]
        vals += [np.ones(A), -gamma * u.prob[:, 0], -gamma * u.prob[:, 1], np.ones(A)]
        cost.append(-u.reward)
        col += A
    E = graph.succ_from.size
    c = np.arange(col, col + E)
    rows += [n_user_rows + graph.succ_from, n_user_rows + graph.succ_to]
    cols += [c, c]
    vals += [np.ones(E), np.full(E, -gamma)]
    rows.append(link_index[np.arange(N)[:, None], cls[:, graph.succ_from]].reshape(-1))
    cols.append(np.tile(c, N))
    vals.append(-np.ones(N * E))
    cost.append(np.zeros(E))
    n_cols = col + E
    A = sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))), shape=(n_rows, n_cols))
    b = np.zeros(n_rows)
    for j, u in enumerate(users):
        b[offsets[j]:offsets[j + 1]] = u.init
    b[n_user_rows + start] = 1.0
    cost = np.concatenate(cost)

    def solve(method: str, seconds: float | None):
        options = {"presolve": True} if seconds is None else {"presolve": True, "time_limit": float(seconds)}
        return linprog(cost, A_eq=A, b_eq=b, bounds=(0, None), method=method, options=options)

    t0 = time.perf_counter()
    method = _METHOD
    first = SIMPLEX_SECONDS if time_limit is None else min(time_limit, SIMPLEX_SECONDS)
    res = solve(method, first)
    if res.status == 1 and (time_limit is None or time_limit > first):  # the simplex ran out of its time
        method = _FALLBACK_METHOD
        res = solve(method, None if time_limit is None else max(time_limit - (time.perf_counter() - t0), 1.0))
    if res.status not in (0, 1) or res.eqlin is None or res.eqlin.marginals is None:  # no multipliers yet
        raise RuntimeError(f"the position-coupled program was not solved: {res.message}")
    y = -np.asarray(res.eqlin.marginals)  # duals of the maximisation
    lam = np.zeros((N, n_classes))
    lam[has] = y[link_index[has]]
    V = [y[offsets[j]:offsets[j + 1]] for j in range(N)]
    return float(-res.fun), lam, V, y[n_user_rows:n_user_rows + Z], n_cols, n_rows, method


def _supersolution(v: np.ndarray, apply, start_value, gamma: float) -> tuple[float, float]:
    """A certified upper bound on the optimal value at the start from any ``v`` and the operator ``apply``.

    With ``delta = max(0, max(T v - v))``, ``v + delta / (1 - gamma)`` is a supersolution (``T`` is monotone
    and adds ``gamma c`` to a constant shift ``c``), so ``V* <= v + delta / (1 - gamma)``. A dual-feasible
    ``v`` has ``delta = 0`` up to the solver's tolerance. The same is tried from ``T v``; the smaller wins.
    Returns the bound and the larger ``delta`` used."""
    best, used = np.inf, 0.0
    for _ in range(2):
        tv = apply(v)
        delta = max(0.0, float(np.max(tv - v)))
        b = start_value(v) + delta / (1.0 - gamma)
        if b < best:
            best, used = b, delta
        v = tv
    return best, used


def _certify_users(users, lam, V, gamma):
    """A certified ``W_j`` per user (:func:`_supersolution`) and the largest residual."""
    W = np.empty(len(users))
    worst = 0.0
    for j, u in enumerate(users):
        W[j], eps = _supersolution(np.asarray(V[j], dtype=np.float64), _user_bellman(u, lam[j], gamma),
                                   lambda v, u=u: float(u.init @ v), gamma)
        worst = max(worst, eps)
    return W, worst


def _certify_positions(graph, cls, lam, U, start, gamma):
    """A certified ``U(start)`` (:func:`_supersolution` with :func:`_position_bellman`)."""
    return _supersolution(np.asarray(U, dtype=np.float64), _position_bellman(graph, _position_prices(lam, cls), gamma),
                          lambda u: float(u[start]), gamma)
