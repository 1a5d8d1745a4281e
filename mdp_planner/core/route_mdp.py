"""Route choice on a roadmap as a Markov decision process (a stochastic shortest path).

In node ``u`` the action ``u -> v`` reaches ``v`` after ``length / nominal_speed`` s with
the edge's success probability, else the robot is back at ``u`` having lost
``failure_cost`` s. Rewards are negative times (:mod:`mdp_planner.core.mdp`'s
convention), so ``-V[u]`` is the expected time [s] to the goal. :class:`RouteEnv` is the
same model as a gymnasium env, for :class:`mdp_planner.core.qlearning.QLearning`.
"""

from __future__ import annotations

from typing import Optional

import gymnasium as gym
import numpy as np
from scipy import sparse

from mdp_planner.core import robot
from mdp_planner.core.graph import Graph
from mdp_planner.core.mdp import MDP, Solution, policy_iteration, value_iteration
from mdp_planner.core.search import dijkstra_tree

NOMINAL_SPEED = robot.MAX_LINEAR_SPEED   # [m/s] edge length -> time
METHODS = ('value_iteration', 'policy_iteration')   # what RouteMDP.solve runs


class RouteMDP:
    """The route MDP of a roadmap toward one goal node.

    States are the nodes; in ``u`` there is one action per incident edge (padded to the
    maximum degree and masked), which gets through with probability ``p_uv``
    (``success``); the goal is absorbing. A failure's blocker may be
    transient (a person passing: back in ``u``, the robot may retry at once) or outlast
    the visit (a shut door): a share ``persistent_uv`` of the failures leads to an extra
    state "at ``u``, ``u -> v`` just found blocked" whose actions are ``u``'s others (at a
    dead end, the retry), so the MDP charges the detour instead of a cheap retry. Only
    edges with ``persistent > 0`` get such states (two at most per edge); from one, a
    persistent failure of a second edge forgets the first, a transient one keeps it.
    Edges with ``p == 0`` are absent; a node that cannot reach the goal gets a masked self
    loop and is unreachable (``expected_time == inf``, empty route). Value iteration
    starts from the Dijkstra values ``-dist / speed`` (every edge open: a bound the true
    value can only be below), so its first sweep is exact when every ``p == 1``.

    Parameters
    ----------
    roadmap : Roadmap
        Nodes (N, 2) [m], undirected edges (E, 2), lengths (E,) [m].
    goal : int
        Goal node index.
    success : float or (E,) array_like
        Probability that an attempt to traverse each edge gets through.
    nominal_speed : float
        [m/s]; an edge takes ``length / nominal_speed`` seconds.
    failure_cost : float or (E,) array_like, optional
        Seconds lost when an edge turns out blocked (default: the edge's own travel time,
        i.e. driving half way in and back).
    gamma : float
        Discount; 1.0 (default) makes ``-V`` the expected time to the goal.
    persistent : float or (E,) array_like
        Share of each edge's failures that last the visit (0, the default: every failure
        may be retried at once; 1: a failed try means going round).

    """

    def __init__(self, roadmap, goal: int, success=1.0, nominal_speed: float = NOMINAL_SPEED,
                 failure_cost=None, gamma: float = 1.0, persistent=0.0):
        self.roadmap = roadmap
        n, n_edges = roadmap.n_nodes, roadmap.n_edges
        if not 0 <= int(goal) < n:
            raise ValueError(f'goal node {goal} is not in the roadmap (0..{n - 1})')
        if not nominal_speed > 0.0:
            raise ValueError(f'nominal_speed must be > 0, got {nominal_speed}')
        self.goal = int(goal)
        self.nominal_speed = float(nominal_speed)
        self.gamma = float(gamma)
        self.success = np.broadcast_to(np.asarray(success, dtype=np.float64),
                                       (n_edges,)).copy()
        if np.any(~np.isfinite(self.success)) or np.any(self.success < 0.0) \
                or np.any(self.success > 1.0):
            raise ValueError('success probabilities must lie in [0, 1]')
        self.edge_time = roadmap.lengths / self.nominal_speed
        cost = self.edge_time if failure_cost is None else failure_cost
        self.failure_cost = np.broadcast_to(np.asarray(cost, dtype=np.float64),
                                            (n_edges,)).copy()
        if np.any(self.failure_cost < 0.0) or not np.isfinite(self.failure_cost).all():
            raise ValueError('failure_cost must be finite and >= 0')
        self.persistent = np.broadcast_to(np.asarray(persistent, dtype=np.float64),
                                          (n_edges,)).copy()
        if not (np.all(self.persistent >= 0.0) and np.all(self.persistent <= 1.0)):
            raise ValueError('persistent shares must lie in [0, 1]')
        self._build_actions()
        self._dijkstra()
        self._build_mdp()
        self.solution: Optional[Solution] = None
        self.set_policy(self._initial_policy(), V=self.lower_bound_values())

    # ------------------------------------------------------------------ structure
    def _build_actions(self):
        """Neighbour table (N, D): slot k of node u is its k-th incident edge (CSR order)."""
        rm = self.roadmap
        n = rm.n_nodes
        u = np.concatenate([rm.edges[:, 0], rm.edges[:, 1]])
        v = np.concatenate([rm.edges[:, 1], rm.edges[:, 0]])
        e = np.concatenate([np.arange(rm.n_edges), np.arange(rm.n_edges)])
        order = np.lexsort((v, u))
        u, v, e = u[order], v[order], e[order]
        degree = np.bincount(u, minlength=n)
        start = np.concatenate([[0], np.cumsum(degree)[:-1]])
        slot = np.arange(len(u)) - start[u]
        self.max_degree = d = max(1, int(degree.max(initial=0)))
        self.neighbors = np.full((n, d), -1, dtype=np.int64)
        self.neighbor_edge = np.full((n, d), -1, dtype=np.int64)
        self.neighbors[u, slot] = v
        self.neighbor_edge[u, slot] = e

    def _dijkstra(self):
        """Shortest distances [m] to the goal over edges with ``p > 0``, and the tree."""
        rm = self.roadmap
        open_ = self.success > 0.0
        graph = Graph.from_edges(rm.n_nodes, rm.edges[open_], rm.lengths[open_])
        tree = dijkstra_tree(graph, self.goal)
        self.distance = tree.dist                  # [m]
        self.tree_next = tree.pred                 # next node toward the goal, -1 none
        self.reachable = np.isfinite(tree.dist)

    def _build_mdp(self):
        n, d = self.neighbors.shape
        valid = (self.neighbors >= 0)
        edge = np.where(valid, self.neighbor_edge, 0)
        p = np.where(valid, self.success[edge], 0.0)
        valid &= (p > 0.0) & self.reachable[:, None]
        valid[self.goal] = False
        stay = ~valid.any(axis=1)            # goal, unreachable and isolated nodes
        valid[stay, 0] = True                # their one action: stay put, reward 0
        move = valid & ~stay[:, None]
        w = np.where(move, self.persistent[edge], 0.0)
        # States n.. : "at node u, slot k just found blocked", for slots that can be.
        au, ak = np.nonzero(move & (w > 0.0))
        self.n_states = S = n + len(au)
        self.state_node = np.concatenate([np.arange(n), au])
        self.blocked_slot = np.concatenate([np.full(n, -1), ak])
        self.extra_state = np.full((n, d), -1, dtype=np.int64)
        self.extra_state[au, ak] = np.arange(n, S)
        mask = valid[self.state_node].copy()
        dead_end = move[au].sum(axis=1) == 1          # nothing but the retry is left
        mask[np.arange(n, S)[~dead_end], ak[~dead_end]] = False
        self.action_mask = mask
        self.state_reachable = self.reachable[self.state_node]
        node = self.state_node
        move_s = mask & ~stay[node][:, None]
        ps, ws = p[node], w[node]
        t = self.edge_time[edge][node]
        f = self.failure_cost[edge][node]
        R = np.where(move_s, -(ps * t + (1.0 - ps) * f), 0.0)
        rows = np.arange(S)
        P = []
        for k in range(d):
            m = move_s[:, k]
            succ = np.where(m, ps[:, k], 0.0)
            lasting = np.where(m, (1.0 - ps[:, k]) * ws[:, k], 0.0)
            to = np.where(m, self.neighbors[node, k], rows)
            extra = np.where(lasting > 0.0, self.extra_state[node, k], rows)
            data = np.concatenate([succ, lasting, 1.0 - succ - lasting])
            P.append(sparse.csr_matrix(
                (data, (np.concatenate([rows, rows, rows]),
                        np.concatenate([to, extra, rows]))), shape=(S, S)))
        self.mdp = MDP(P, R, self.gamma, mask=mask)

    # ------------------------------------------------------------------ bounds and trees
    def lower_bound_values(self) -> np.ndarray:
        """(N,) ``-dist / speed``: the value with every edge open (0 where unreachable)."""
        return np.where(self.reachable, -self.distance / self.nominal_speed, 0.0)

    def shortest_path_policy(self) -> np.ndarray:
        """(N,) action following the Dijkstra tree (slot 0 where there is none)."""
        nxt = self.tree_next
        hit = ((self.neighbors == nxt[:, None]) & (nxt[:, None] >= 0)
               & self.action_mask[:self.roadmap.n_nodes])
        policy = hit.argmax(axis=1)
        policy[~hit.any(axis=1)] = 0
        return policy

    def _initial_policy(self) -> np.ndarray:
        """(S,) the Dijkstra tree at the nodes, the best other way on from an extra state."""
        n = self.roadmap.n_nodes
        q = self.optimistic_q()[n:]
        return np.concatenate([self.shortest_path_policy(), q.argmax(axis=1)])

    def optimistic_q(self) -> np.ndarray:
        """(S, D) ``Q`` with every edge open: ``-(t_uv + dist_v / speed)``; an upper bound."""
        v = np.where(self.neighbors >= 0, self.neighbors, 0)
        t = self.edge_time[np.where(self.neighbor_edge >= 0, self.neighbor_edge, 0)]
        q = -(t + np.where(self.reachable[v], self.distance[v], 0.0) / self.nominal_speed)
        q[self.goal] = 0.0
        q[~self.reachable] = 0.0
        return np.where(self.action_mask, q[self.state_node], -np.inf)

    def retry_q(self, success) -> np.ndarray:
        """(S, D) optimal ``Q`` when edges get through with ``success`` (E,), none lasting.

        Then a failed try is back at ``u``, an edge costs ``t + (1 - p) / p * f`` in
        expectation on the best way (a geometric number of retries), ``V`` is minus the
        Dijkstra distance under those costs, and ``Q(u, v) = p (-t + V(v)) + (1 - p) (-f
        + V(u))``: exact for ``gamma == 1``. With the beliefs' prior as ``success`` it
        is what the model says before any evidence (the Q-learning warm start); an extra
        state gets its node's row.
        """
        rm = self.roadmap
        p = np.broadcast_to(np.asarray(success, dtype=np.float64), (rm.n_edges,))
        open_ = p > 0.0
        cost = self.edge_time + (1.0 - p) / np.where(open_, p, 1.0) * self.failure_cost
        tree = dijkstra_tree(Graph.from_edges(rm.n_nodes, rm.edges[open_], cost[open_]),
                             self.goal)
        V = -np.where(np.isfinite(tree.dist), tree.dist, 0.0)        # [-s]
        v = np.where(self.neighbors >= 0, self.neighbors, 0)
        e = np.where(self.neighbor_edge >= 0, self.neighbor_edge, 0)
        q = p[e] * (-self.edge_time[e] + V[v]) \
            + (1.0 - p[e]) * (-self.failure_cost[e] + V[:, None])
        q[self.goal] = 0.0
        q[~self.reachable] = 0.0
        return np.where(self.action_mask, q[self.state_node], -np.inf)

    # ------------------------------------------------------------------ solving
    def solve(self, method: str = 'value_iteration', tol: float = 1e-6, V0=None,
              max_iter: int = 100_000) -> Solution:
        """Solve the MDP; stores and returns the :class:`Solution`.

        ``V0`` warm-starts value iteration (default: the Dijkstra bound), per node (N,) or
        per state (S,); policy iteration starts from the Dijkstra tree policy, which is
        proper whenever every ``p > 0``.
        """
        if method == 'value_iteration':
            V0 = self.lower_bound_values() if V0 is None else np.asarray(V0, np.float64)
            V0 = self._per_state(V0)
            V0 = np.where(self.state_reachable & np.isfinite(V0), V0, 0.0)
            sol = value_iteration(self.mdp, tol=tol, V0=V0, max_iter=max_iter)
        elif method == 'policy_iteration':
            sol = policy_iteration(self.mdp, policy0=self._initial_policy(),
                                   max_iter=max_iter, method='direct')
        else:
            raise ValueError(f'method must be one of {METHODS}, got {method!r}')
        self.solution = sol
        self.set_policy(sol.policy, sol.V)
        return sol

    def _per_state(self, x) -> np.ndarray:
        """A per-node (N,) array spread to the states (an extra state takes its node's)."""
        x = np.asarray(x)
        return x[self.state_node] if len(x) == self.roadmap.n_nodes else x.reshape(
            self.n_states)

    def set_policy(self, policy, V=None):
        """Adopt a policy from elsewhere (a Q-learning greedy policy), and its values.

        Both per state (S,) or per node (N,); ``policy`` and ``V`` are then the nodes' part,
        ``state_policy`` and ``state_V`` all of it.
        """
        n = self.roadmap.n_nodes
        policy = np.asarray(policy, dtype=np.int64).reshape(-1)
        if len(policy) == n and self.n_states > n:
            policy = np.concatenate([policy, self._initial_policy()[n:]])
        self.state_policy = policy.reshape(self.n_states)
        self.policy = self.state_policy[:n]
        if V is not None:
            self.state_V = self._per_state(np.asarray(V, dtype=np.float64))
            self.V = self.state_V[:n]

    # ------------------------------------------------------------------ reading the answer
    def expected_time(self, node: Optional[int] = None):
        """Expected time [s] to the goal (``-V``; inf where unreachable), of one node or all."""
        t = np.where(self.reachable, -self.V, np.inf)
        return t if node is None else float(t[int(node)])

    def most_likely_route(self, start: int, policy=None) -> np.ndarray:
        """Nodes from ``start`` to the goal when every attempt of the policy succeeds.

        Empty when the goal cannot be reached; stops before repeating a node (a policy
        that cycles, e.g. an untrained Q-table).
        """
        start = int(start)
        policy = self.policy if policy is None else np.asarray(policy, dtype=np.int64)
        if not self.reachable[start]:
            return np.zeros(0, dtype=np.int64)
        route, seen, u = [start], {start}, start
        while u != self.goal:
            v = int(self.neighbors[u, policy[u]])
            if v < 0 or not self.action_mask[u, policy[u]] or v in seen:
                break
            route.append(v)
            seen.add(v)
            u = v
        return np.array(route, dtype=np.int64)

    def shortest_route(self, start: int) -> np.ndarray:
        """Dijkstra route (nodes) from ``start`` to the goal over edges with ``p > 0``."""
        start = int(start)
        if not self.reachable[start]:
            return np.zeros(0, dtype=np.int64)
        route = [start]
        while route[-1] != self.goal:
            route.append(int(self.tree_next[route[-1]]))
        return np.array(route, dtype=np.int64)

    def route_edges(self, route) -> np.ndarray:
        """(len(route) - 1,) edge index of each hop of a node route (-1 if not an edge)."""
        route = np.asarray(route, dtype=np.int64)
        if len(route) < 2:
            return np.zeros(0, dtype=np.int64)
        u, v = route[:-1], route[1:]
        hit = self.neighbors[u] == v[:, None]
        slot = hit.argmax(axis=1)
        return np.where(hit.any(axis=1), self.neighbor_edge[u, slot], -1)

    def route_time(self, route) -> float:
        """Expected time [s] to drive a fixed node route, retrying each edge until it opens.

        With every ``persistent == 0`` each hop costs ``t + (1 - p) / p * failure_cost`` (a
        geometric number of failed tries). A failure that lasts the visit (share ``w``)
        leaves the route for the extra state's expected time ``J`` (:attr:`state_V`), so a
        hop is ``x = (p (t + x_next) + (1 - p) f + (1 - p) w J) / (p + (1 - p) w)``. Inf if
        a hop is not an edge or has ``p == 0``.
        """
        route = np.asarray(route, dtype=np.int64)
        e = self.route_edges(route)
        if np.any(e < 0):
            return np.inf
        p = self.success[e]
        if np.any(p <= 0.0):
            return np.inf
        t, f, w = self.edge_time[e], self.failure_cost[e], self.persistent[e]
        if not np.any(w > 0.0):
            return float(np.sum(t + (1.0 - p) / p * f))
        u = route[:-1]
        slot = (self.neighbors[u] == route[1:, None]).argmax(axis=1)
        extra = self.extra_state[u, slot]
        J = np.where(extra >= 0, -self.state_V[np.maximum(extra, 0)], 0.0)
        go = p + (1.0 - p) * w
        # x_k = a_k + b_k x_{k+1}: the time of each hop, times the chance of going on.
        a = (p * t + (1.0 - p) * f + (1.0 - p) * w * J) / go
        b = p / go
        return float(np.sum(a * np.concatenate([[1.0], np.cumprod(b)[:-1]])))


def should_switch(current_time: float, candidate_time: float, margin: float) -> bool:
    """Hysteresis: leave the current route only for one faster by more than ``margin``.

    ``margin`` is relative (0.1: the candidate must save more than 10 % of its own time),
    so two near-equal routes never make the robot flip-flop (Nav2 #2381).
    """
    if not np.isfinite(candidate_time):
        return False
    return bool(current_time > (1.0 + margin) * candidate_time)


class RouteChooser:
    """Which route to follow: the plan, or the MDP's most likely route, with hysteresis.

    The decision_node's rule, kept here so that the graph-level benchmark runs the very
    same code. ``mode`` is ``'plan'`` (follow the global plan, whose roadmap route from
    the current node is the Dijkstra route) or ``'roadmap'`` (follow ``route``, a node
    list). While no edge carries blocking evidence the plan is followed as it is; once
    one does, the route switches only to a route faster by more than ``margin``
    (:func:`should_switch`). The first decision after :meth:`reset` (a new plan) has no
    route yet to flip-flop from: when the plan's roadmap route crosses a doubted edge it
    takes the faster route outright.
    """

    def __init__(self, margin: float = 0.1):
        self.margin = float(margin)
        self.reset()

    def reset(self) -> None:
        """Back to following the plan (a new plan arrived)."""
        self.mode = 'plan'
        self.route = np.zeros(0, dtype=np.int64)
        self.switched = None          # (time before, time after) of the last switch
        self.fresh = True             # nothing decided since the reset

    def update(self, mdp: RouteMDP, current: int, doubted,
               near_plan: bool = True) -> np.ndarray:
        """Decide at node ``current``; returns the node route now followed.

        ``doubted``: some edge carries blocking evidence; a bool, or the (E,) bool mask of
        the edges that do. ``near_plan``: the robot is still on the plan, so going back to
        it is a short step.
        """
        self.switched = None
        fresh, self.fresh = self.fresh, False
        plan_route = mdp.shortest_route(current)
        margin = self.margin
        if np.ndim(doubted):
            hops = mdp.route_edges(plan_route)
            if fresh and np.asarray(doubted, dtype=bool)[hops[hops >= 0]].any():
                margin = 0.0
            doubted = bool(np.any(doubted))
        elif fresh:
            margin = 0.0
        if not doubted:
            if self.mode == 'roadmap' and not near_plan:
                self.route = plan_route           # Dijkstra from here: the plan, replanned
            else:
                self.mode = 'plan'
            return self.followed(plan_route)
        candidate = mdp.most_likely_route(current)
        if len(candidate) == 0 or candidate[-1] != mdp.goal:
            candidate = plan_route                # e.g. an untrained Q-table that cycles
        t_candidate = mdp.route_time(candidate)
        if self.mode == 'plan':
            t_current = mdp.route_time(plan_route)
        else:
            here = np.flatnonzero(self.route == current)
            self.route = self.route[here[0]:] if len(here) else np.zeros(0, np.int64)
            t_current = mdp.route_time(self.route) if len(self.route) else np.inf
        if should_switch(t_current, t_candidate, margin):
            same = np.array_equal(candidate, plan_route)
            self.mode = 'plan' if same and (self.mode == 'plan' or near_plan) else 'roadmap'
            self.route = candidate
            self.switched = (t_current, t_candidate)
        elif self.mode == 'roadmap' and len(self.route) == 0:
            self.route = candidate
        return self.followed(plan_route)

    def followed(self, plan_route) -> np.ndarray:
        """The node route being followed, given the plan's (Dijkstra) route from here."""
        return plan_route if self.mode == 'plan' else self.route


# ---------------------------------------------------------------------- gymnasium env
class RouteEnv(gym.Env):
    """Gymnasium env over a :class:`RouteMDP`: learn the route policy by driving it.

    Observation: the MDP state (``Discrete(S)``): the current node, or one of the extra
    states "at a node, an edge just found blocked" of edges whose failures can last the
    visit (``S == N`` when there are none). Action: the neighbour slot (``Discrete(D)``);
    ``action_mask`` (S, D) says which exist, and an unavailable action leaves the robot
    where it is at the cost of the longest edge. Reward: minus the seconds spent. An
    episode starts at ``start`` (or a node drawn uniformly from those that reach the goal,
    or ``options={'start': node}``) and terminates at the goal; it is truncated after
    ``max_episode_steps``.
    """

    metadata = {'render_modes': []}

    def __init__(self, route: RouteMDP, start: Optional[int] = None,
                 max_episode_steps: Optional[int] = None):
        self.route = route
        n, d = route.neighbors.shape
        self.observation_space = gym.spaces.Discrete(route.n_states)
        self.action_space = gym.spaces.Discrete(d)
        self.action_mask = route.action_mask.copy()
        self.start = start
        self.max_episode_steps = int(max_episode_steps or 4 * n + 10)
        self._starts = np.flatnonzero(route.reachable & (np.arange(n) != route.goal))
        if len(self._starts) == 0:
            self._starts = np.array([route.goal])
        self._invalid_cost = float(route.edge_time.max(initial=1.0))
        self.state = route.goal
        self._steps = 0

    def reset(self, *, seed=None, options=None):
        """Start an episode; returns ``(node, info)``."""
        super().reset(seed=seed)
        start = (options or {}).get('start', self.start)
        self.state = int(self.np_random.choice(self._starts)) if start is None else int(start)
        self._steps = 0
        return self.state, {}

    def reset_batch(self, n: int, rng) -> np.ndarray:
        """(n,) episode starts for :meth:`step_batch`, drawn as :meth:`reset` draws one."""
        if self.start is not None:
            return np.full(int(n), int(self.start), dtype=np.int64)
        return rng.choice(self._starts, size=int(n)).astype(np.int64)

    def step(self, action):
        """Try to move along neighbour slot ``action``; returns the gymnasium 5-tuple."""
        self._steps += 1
        s, reward, terminated = self.step_batch(np.array([self.state]),
                                                np.array([int(action)]), self.np_random)
        self.state = int(s[0])
        truncated = not terminated[0] and self._steps >= self.max_episode_steps
        return self.state, float(reward[0]), bool(terminated[0]), truncated, {}

    def step_batch(self, states, actions, rng) -> tuple:
        """The env's dynamics for many robots at once, drawing from generator ``rng``.

        ``states`` and ``actions`` (B,): each robot's state and slot; returns ``(next
        states (B,), rewards (B,) [-s], terminated (B,) bool)``. :meth:`step` is this for
        one robot; a batch is what :class:`~mdp_planner.core.qlearning.BatchQLearning`
        learns from.
        """
        r = self.route
        s = np.asarray(states, dtype=np.int64)
        a = np.asarray(actions, dtype=np.int64)
        u = r.state_node[s]
        at_goal = s == r.goal
        valid = self.action_mask[s, a] & ~at_goal
        e = np.where(valid, r.neighbor_edge[u, a], 0)
        x = rng.random(len(s))
        p = r.success[e]
        through = valid & (x < p)
        # A failure that lasts the visit leads to "just found blocked": go round.
        lasting = valid & ~through & (x < p + (1.0 - p) * r.persistent[e])
        nxt = np.where(through, r.neighbors[u, a], np.where(lasting, r.extra_state[u, a], s))
        reward = np.where(valid, -np.where(through, r.edge_time[e], r.failure_cost[e]),
                          np.where(at_goal, 0.0, -self._invalid_cost))
        return nxt, reward, nxt == r.goal
