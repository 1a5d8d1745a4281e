"""Decision-layer benchmark: value iteration at scale, Taxi-v4 Q-learning, route decisions.

Three parts, each a table, all written to ``benchmarks/results/decision.json``
(``decision_quick.json`` with ``--quick``):

1. Value iteration on random sparse MDPs (A = 4, 5 successors per (s, a) drawn with
   replacement, rewards U[0, 1], gamma = 0.95, tolerance 1e-6 on the value) for S = 1k, 10k,
   100k, 1M: ours (stacked CSR, MacQueen-Porteus bounds stop) against the plain per-action
   scipy CSR Bellman loop (stopped by the textbook rule that guarantees the same 1e-6) and
   pymdptoolbox's ValueIteration. Each size runs in a child process, so its peak RSS is its
   own; V* comes from exact policy iteration (BiCGSTAB solves to 1e-12) started from our
   policy. pymdptoolbox runs in a child with a 6 GB address-space limit and a time limit.
2. Taxi-v4: episodes until the greedy policy's mean return over 1,000 seeded evaluation
   episodes equals the optimal policy's (value iteration on ``env.unwrapped.P``) on the
   same seeds. Taxi is deterministic, so the evaluation replays the model table; the final
   policy is checked once more in the real env.
3. Decision quality on a graph-level simulator of a two-corridor world (no physics): the
   short corridor (20 m) has a door, seen from 12 m in, that is shut with probability q
   in each trial; the long corridor is 21 m. Mean time to goal of Dijkstra that replans
   when it meets the shut door, of always taking the long corridor, of decision_node's
   decision layer (the shipped :class:`mdp_planner.core.decider.Decider` with the settings
   of config/params.yaml, fed the robot's poses and scans at the roadmap nodes; beliefs
   carried across back-to-back trials), and of an oracle that knows the door in advance.
   The door is shut independently in each trial, so no policy without foresight beats the
   better of the two fixed ones (always short with replanning = Dijkstra, always long):
   MDP / oracle splits into that floor over the oracle (the cost of not knowing the door)
   and the MDP over the floor (the cost of learning q from what the robot sees). Rows vary
   belief_half_life and blocked_cost; the shipped pair is always among them, marked ``*``.
   Each runs with the decider's ``solver`` value_iteration and q_learning on the same
   trials: "vs VI" is q_learning's mean time over value iteration's, "solve ms" the
   median and slowest re-solve. A second table does the same on the roadmaps the stack
   builds (tb3_sandbox ~740 nodes, warehouse ~6900): seeded trials with one to three
   doubted edges a few hops ahead on the plan (some lasting), where both solvers decide
   once from the same beliefs; each chosen route is timed in value iteration's MDP.

Run: ``.venv/bin/python benchmarks/decision.py [--quick] [--part vi|taxi|routes]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import resource
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np
from scipy import sparse
from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'benchmarks' / 'results'
sys.path.insert(0, str(ROOT))

from mdp_planner import package_paths  # noqa: E402
from mdp_planner.core.mdp import MDP, policy_iteration, value_iteration  # noqa: E402

SOLVERS = ('value_iteration', 'q_learning')     # part 3 compares these on the same trials

GAMMA, TOL, ACTIONS, SUCCESSORS = 0.95, 1e-6, 4, 5
PYMDP_MEMORY = 6 * 2**30        # [B] address-space limit of the pymdptoolbox child
PYMDP_TIMEOUT = 300             # [s]


# ---------------------------------------------------------------------- part 1: VI
def random_mdp_arrays(S, seed=0):
    """``(P list of A CSR, R (S, A))`` of the benchmark's random sparse MDP."""
    rng = np.random.default_rng(seed)
    P = []
    indptr = np.arange(0, S * SUCCESSORS + 1, SUCCESSORS, dtype=np.int64)
    for _ in range(ACTIONS):
        idx = rng.integers(0, S, S * SUCCESSORS).astype(np.int32)
        w = rng.random((S, SUCCESSORS))
        w /= w.sum(axis=1, keepdims=True)
        P.append(sparse.csr_matrix((w.ravel(), idx, indptr), shape=(S, S)))
    return P, rng.random((S, ACTIONS))


def plain_value_iteration(P, R, gamma, tol, max_iter=100_000):
    """The straightforward baseline: one CSR mat-vec per action per sweep.

    Stops on ``max |V' - V| <= tol (1 - gamma) / gamma``, which guarantees
    ``max |V' - V*| <= tol`` (the same accuracy ours guarantees).
    """
    V = np.zeros(R.shape[0])
    threshold = tol * (1.0 - gamma) / gamma
    for it in range(1, max_iter + 1):
        Q = np.column_stack([R[:, a] + gamma * (P[a] @ V) for a in range(len(P))])
        V_new = Q.max(axis=1)
        if np.abs(V_new - V).max() <= threshold:
            return V_new, Q.argmax(axis=1), it
        V = V_new
    return V, Q.argmax(axis=1), max_iter


def _peak_rss():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024   # [B] (Linux: KiB)


def vi_worker(S, mode):
    """One size in a fresh process; prints a JSON line."""
    P, R = random_mdp_arrays(S)
    out = {'S': S, 'nnz': int(sum(p.nnz for p in P))}
    if mode == 'ours-memory':
        base = _peak_rss()
        t0 = time.perf_counter()
        mdp = MDP(P, R, GAMMA)
        sol = value_iteration(mdp, tol=TOL)
        out.update(time=time.perf_counter() - t0, iterations=sol.iterations,
                   rss_peak=_peak_rss(), rss_before_solve=base)
        print(json.dumps(out))
        return
    # Ours: construction (validation, stacking) + solve, timed without tracemalloc.
    t0 = time.perf_counter()
    mdp = MDP(P, R, GAMMA)
    mdp.stacked()
    t_build = time.perf_counter() - t0
    sol = value_iteration(mdp, tol=TOL)
    out['ours'] = dict(build=t_build, solve=sol.time, time=t_build + sol.time,
                       iterations=sol.iterations, bound=sol.bound)
    # Same code with the textbook residual stop: what the bounds alone buy.
    res = value_iteration(mdp, tol=TOL, stopping='residual')
    out['ours_residual_stop'] = dict(time=res.time, iterations=res.iterations)
    t0 = time.perf_counter()
    V_plain, pol_plain, it_plain = plain_value_iteration(P, R, GAMMA, TOL)
    out['plain'] = dict(time=time.perf_counter() - t0, iterations=it_plain)
    # Exact V*: policy iteration from our policy (usually already optimal: one solve).
    t0 = time.perf_counter()
    exact = policy_iteration(mdp, policy0=sol.policy, method='iterative')
    out['exact'] = dict(time=time.perf_counter() - t0, iterations=exact.iterations,
                        converged=exact.converged)
    V_star = exact.V
    out['ours']['max_err'] = float(np.abs(sol.V - V_star).max())
    out['ours']['policy_optimal'] = bool(np.array_equal(sol.policy, exact.policy))
    out['ours_residual_stop']['max_err'] = float(np.abs(res.V - V_star).max())
    out['plain']['max_err'] = float(np.abs(V_plain - V_star).max())
    out['plain']['policy_optimal'] = bool(np.array_equal(pol_plain, exact.policy))
    # Peak memory of our construction + solve, by tracemalloc (numpy buffers).
    del mdp, res
    tracemalloc.start()
    mdp = MDP(P, R, GAMMA)
    value_iteration(mdp, tol=TOL)
    out['ours']['tracemalloc_peak'] = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    np.save(_vstar_path(S), V_star)
    np.save(_policy_path(S), exact.policy)
    print(json.dumps(out))


def _vstar_path(S):
    return Path(os.environ.get('TMPDIR', '/tmp')) / f'decision_bench_vstar_{S}.npy'


def _policy_path(S):
    return Path(os.environ.get('TMPDIR', '/tmp')) / f'decision_bench_policy_{S}.npy'


def pymdp_worker(S):
    """Run pymdptoolbox's ValueIteration on the same MDP; prints a JSON line."""
    import warnings

    import mdptoolbox.mdp as mdptoolbox
    warnings.simplefilter('ignore')
    P, R = random_mdp_arrays(S)
    transitions = np.empty(len(P), dtype=object)
    for a, p in enumerate(P):
        transitions[a] = p
    t0 = time.perf_counter()
    vi = mdptoolbox.ValueIteration(transitions, R, GAMMA, epsilon=TOL, max_iter=100_000)
    t_build = time.perf_counter() - t0
    vi.run()
    t_total = time.perf_counter() - t0
    V = np.array(vi.V)
    V_star = np.load(_vstar_path(S))
    policy_star = np.load(_policy_path(S))
    print(json.dumps({'S': S, 'build': t_build, 'time': t_total, 'iterations': int(vi.iter),
                      'max_err': float(np.abs(V - V_star).max()),
                      'policy_optimal': bool(np.array_equal(np.array(vi.policy),
                                                            policy_star))}))


def _child(args, limit_bytes=None, timeout=None):
    def limit():
        if limit_bytes:
            resource.setrlimit(resource.RLIMIT_AS, (limit_bytes, limit_bytes))
    try:
        proc = subprocess.run([sys.executable, __file__, *args], capture_output=True,
                              text=True, timeout=timeout, preexec_fn=limit)
    except subprocess.TimeoutExpired:
        return None, f'over the {timeout} s time limit'
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith('{')]
    if proc.returncode != 0 or not lines:
        tail = (proc.stderr.strip().splitlines() or ['no output'])[-1]
        return None, tail[:160]
    return json.loads(lines[-1]), None


def part_vi(sizes, pymdp_sizes):
    """Part 1: every size in its own child process; pymdptoolbox where asked."""
    rows = []
    for S in tqdm(sizes, desc='value iteration', unit='size'):
        row, err = _child(['--vi-worker', str(S)])
        if row is None:
            rows.append({'S': S, 'error': err})
            continue
        mem, err = _child(['--vi-worker', str(S), '--mode', 'ours-memory'])
        row['ours']['rss_peak'] = mem['rss_peak'] if mem else None
        row['ours']['rss_before_solve'] = mem['rss_before_solve'] if mem else None
        if S in pymdp_sizes:
            pm, err = _child(['--pymdp-worker', str(S)], PYMDP_MEMORY, PYMDP_TIMEOUT)
            if pm is None and 'MemoryError' in (err or ''):
                err = (f'out of memory under a {PYMDP_MEMORY >> 30} GB limit: its check '
                       f'"(P[a] >= 0).all()" builds an S x S matrix, {S * S:.0e} entries')
            row['pymdptoolbox'] = pm if pm else {'skipped': err}
        else:
            row['pymdptoolbox'] = {'skipped': 'not run at this size with --quick'}
        for f in (_vstar_path(S), _policy_path(S)):
            f.unlink(missing_ok=True)
        rows.append(row)
    return rows


def _print_head(title, head):
    """A table's title, column heads and rule."""
    print(f'\n{title}')
    print(head)
    print('-' * len(head))


def print_vi(rows):
    """Print part 1's table."""
    _print_head('Value iteration, random sparse MDPs (A=4, 5 successors, gamma 0.95, tol 1e-6)',
                f'{"S":>8} | {"ours s":>7} {"it":>4} {"max|V-V*|":>9} {"peak MB":>8} '
                f'{"RSS MB":>7} {"res-stop s":>10} | {"plain s":>7} {"it":>4} '
                f'{"max|V-V*|":>9} {"x":>5} | {"pymdptoolbox":<40}')
    for r in rows:
        if 'error' in r:
            print(f'{r["S"]:>8} | failed: {r["error"]}')
            continue
        o, p, m = r['ours'], r['plain'], r['pymdptoolbox']
        rss = o.get('rss_peak')
        rss = rss / 2**20 if rss else float('nan')
        if 'skipped' in m:
            pm = ('not run (--quick)' if m['skipped'].startswith('not run')
                  else 'cannot run: ' + m['skipped'][:28])
        else:
            pm = (f'{m["time"]:.2f} s (build {m["build"]:.2f}) {m["iterations"]} it '
                  f'err {m["max_err"]:.2g} pol {"=" if m["policy_optimal"] else "!="}')
        print(f'{r["S"]:>8} | {o["time"]:7.3f} {o["iterations"]:4d} {o["max_err"]:9.1e} '
              f'{o["tracemalloc_peak"] / 2**20:8.0f} {rss:7.0f} '
              f'{r["ours_residual_stop"]["time"]:10.3f} | {p["time"]:7.3f} '
              f'{p["iterations"]:4d} {p["max_err"]:9.1e} {p["time"] / o["time"]:5.1f} | {pm}')
    for r in rows:
        if not r.get('pymdptoolbox', {}).get('skipped', 'not run').startswith('not run'):
            print(f'pymdptoolbox at {r["S"]}: {r["pymdptoolbox"]["skipped"]}')
    print('ours s: construction + stacking + solve; peak MB: tracemalloc peak of that; '
          'RSS MB: peak RSS of a process that generates the MDP and solves it with ours; '
          'res-stop s: ours with the textbook residual stop (same sweeps as the plain '
          'loop); x: plain loop time / ours.')


# ---------------------------------------------------------------------- part 2: Taxi
TAXI_CONFIGS = {
    'dyna50+optimistic': dict(learning_rate=1.0, exploration_initial_eps=0.0,
                              exploration_final_eps=0.0, q_init=20.0, planning_steps=50),
    'optimistic only': dict(learning_rate=1.0, exploration_initial_eps=0.0,
                            exploration_final_eps=0.0, q_init=20.0, planning_steps=0),
    'plain eps=0.1 a=0.1': dict(learning_rate=0.1, exploration_initial_eps=0.1,
                                exploration_final_eps=0.1, q_init=0.0, planning_steps=0),
}


class TaxiJudge:
    """Mean greedy return on 1,000 seeded episodes, by replaying Taxi's model table."""

    def __init__(self, env, seeds):
        from mdp_planner.core.qlearning import tabular_model, toy_text_mdp
        nxt, _, rew, term = tabular_model(env)
        self.nxt, self.rew, self.term = nxt[..., 0], rew[..., 0], term[..., 0]
        self.starts = np.array([env.reset(seed=int(s))[0] for s in seeds])
        mdp, n = toy_text_mdp(env, gamma=0.99)
        self.optimal_policy = value_iteration(mdp, tol=1e-9).policy[:n]
        self.optimal = self.mean_return(self.optimal_policy)

    def mean_return(self, policy, max_steps=200):
        s = self.starts.copy()
        total = np.zeros(len(s))
        alive = np.ones(len(s), dtype=bool)
        for _ in range(max_steps):
            a = policy[s]
            total += np.where(alive, self.rew[s, a], 0.0)
            alive &= ~self.term[s, a]
            s = self.nxt[s, a]
            if not alive.any():
                break
        return float(total.mean())


def part_taxi(seeds, max_episodes):
    """Part 2: episodes to the optimal greedy policy per configuration and seed."""
    import gymnasium as gym

    from mdp_planner.core.qlearning import QLearning
    env = gym.make('Taxi-v4')
    judge = TaxiJudge(env, range(10_000, 11_000))
    rows = []
    for name, kw in TAXI_CONFIGS.items():
        limit = max_episodes[name]
        every = 1 if limit <= 1000 else 10
        for seed in tqdm(seeds, desc=f'taxi {name}', unit='seed'):
            agent = QLearning(gym.make('Taxi-v4'), gamma=0.99, seed=seed, **kw)
            state = {'hit': None, 'eval_time': 0.0, 'seen': 0, 'steps': None}

            def callback(locals_, globals_, agent=agent, state=state, limit=limit,
                         every=every):
                n = agent.num_episodes
                if n == state['seen']:
                    return True
                state['seen'] = n
                if n % every == 0:
                    t0 = time.perf_counter()
                    ok = judge.mean_return(agent.greedy_policy()) >= judge.optimal - 1e-9
                    state['eval_time'] += time.perf_counter() - t0
                    if ok:
                        state['hit'], state['steps'] = n, agent.num_timesteps
                        return False
                return n < limit

            t0 = time.perf_counter()
            agent.learn(10**8, callback=callback)
            train = time.perf_counter() - t0 - state['eval_time']
            verified = None
            if state['hit'] is not None:
                verified = _real_env_check(gym.make('Taxi-v4'), agent, judge)
            rows.append({'config': name, 'seed': seed, 'episodes': state['hit'],
                         'steps': state['steps'], 'train_time': train,
                         'eval_every': every, 'limit': limit, 'real_env_equal': verified})
    return {'optimal_mean_return': judge.optimal, 'runs': rows}


def _real_env_check(env, agent, judge):
    """The same 1,000 seeds played in the gymnasium env itself: returns equal the optimum's."""
    def play(act):
        out = []
        for seed in range(10_000, 11_000):
            obs, _ = env.reset(seed=seed)
            total, done = 0.0, False
            while not done:
                obs, r, terminated, truncated, _ = env.step(act(obs))
                total += r
                done = terminated or truncated
            out.append(total)
        return np.mean(out)
    return bool(play(lambda s: agent.predict(s)[0]) == play(lambda s: int(
        judge.optimal_policy[s])))


def print_taxi(result):
    """Print part 2's table."""
    print(f'\nTaxi-v4: episodes until the greedy policy is optimal on 1,000 seeded episodes '
          f'(optimal mean return {result["optimal_mean_return"]:.3f})')
    head = f'{"config":<22} {"episodes per seed":<44} {"median":>7} {"max":>6} {"train s":>8}'
    print(head)
    print('-' * len(head))
    runs = result['runs']
    for name in dict.fromkeys(r['config'] for r in runs):
        rs = [r for r in runs if r['config'] == name]
        eps = [r['episodes'] for r in rs]
        shown = ' '.join(str(e) if e is not None else f'>{r["limit"]}'
                         for e, r in zip(eps, rs))
        done = [e for e in eps if e is not None]
        med = f'{np.median(done):.0f}' if len(done) == len(eps) else 'n/a'
        mx = f'{max(done)}' if len(done) == len(eps) else 'n/a'
        t = max(r['train_time'] for r in rs)
        print(f'{name:<22} {shown:<44} {med:>7} {mx:>6} {t:8.2f}')
    print('train s: the slowest seed, training only (the evaluations are not counted); '
          'plain and optimistic-only runs are evaluated every 10 episodes.')


# ---------------------------------------------------------------------- part 3: routes
SPEED = 0.22             # [m/s]
SCAN_PERIOD = 0.1        # [s] sim_node scans at 10 Hz
BLOCKED_COST = 100.0     # [s] ~ 12 m in, 12 m back and the 1 m longer corridor at 0.22 m/s
N_BEAMS = 360            # LDS-01-like lidar: 1 degree a beam, 0.12 - 3.5 m
RANGE_MIN, RANGE_MAX = 0.12, 3.5    # [m]
DOOR_AHEAD, DOOR_HALF_WIDTH = 1.0, 0.5   # [m] the shut door, seen from the viewpoint


def shipped_settings():
    """decision_node's settings in config/params.yaml (its section over the shared one)."""
    from mdp_planner.core.decider import DeciderSettings
    return DeciderSettings.from_dict(package_paths.shipped_parameters('decision_node'))


def shipped_config():
    """The shipped decision_node half-life [s] and blocked_cost [s], from params.yaml."""
    s = shipped_settings()
    return {'half_life': float(s.belief_half_life), 'blocked_cost': float(s.blocked_cost)}


def corridor_world():
    """Start S=0, door viewpoint A=1, B=2, goal G=3 on the short corridor; C=4 on the long."""
    from mdp_planner.core.roadmap import Roadmap
    h = float(np.sqrt(10.5 ** 2 - 10.0 ** 2))
    nodes = np.array([[0.0, 0.0], [12.0, 0.0], [14.0, 0.0], [20.0, 0.0], [10.0, h]])
    rm = Roadmap.from_graph(nodes, [(0, 1), (1, 2), (2, 3), (0, 4), (4, 3)])
    door = int(np.flatnonzero((rm.edges == [1, 2]).all(axis=1))[0])
    return rm, door


class CorridorSim:
    """Graph-level world: drive edges at SPEED; the door edge is shut or open per trial."""

    def __init__(self):
        from mdp_planner.core.route_mdp import RouteMDP
        self.rm, self.door = corridor_world()
        self.start, self.goal = 0, 3
        self.edge_time = self.rm.lengths / SPEED
        self.open_plan = RouteMDP(self.rm, self.goal, nominal_speed=SPEED)

    def edge(self, u, v):
        a, b = min(u, v), max(u, v)
        return int(np.flatnonzero((self.rm.edges == [a, b]).all(axis=1))[0])

    def dijkstra(self, shut):
        """Replanning Dijkstra: believes every edge open until it sees the door shut."""
        from mdp_planner.core.route_mdp import RouteMDP
        known = np.ones(self.rm.n_edges)
        c, t = self.start, 0.0
        while c != self.goal:
            nxt = RouteMDP(self.rm, self.goal, success=known,
                           nominal_speed=SPEED).shortest_route(c)[1]
            e = self.edge(c, nxt)
            if shut and e == self.door:
                known[e] = 0.0            # one scan shows it: replan at once
                t += SCAN_PERIOD
                continue
            t += self.edge_time[e]
            c = nxt
        return t

    def always_long(self, shut):
        """Always the long corridor, whatever the door: nothing blocks it."""
        return self.open_plan.route_time(self.long_route)

    @property
    def long_route(self):
        """Start, C, goal."""
        return np.array([self.start, 4, self.goal])

    def oracle(self, shut):
        from mdp_planner.core.route_mdp import RouteMDP
        known = np.ones(self.rm.n_edges)
        known[self.door] = 0.0 if shut else 1.0
        mdp = RouteMDP(self.rm, self.goal, success=known, nominal_speed=SPEED)
        return self.open_plan.route_time(mdp.shortest_route(self.start))


def clear_scan():
    """One return, 1 m to the robot's left and off every edge: a scan that blocks nothing."""
    ranges = np.full(N_BEAMS, np.inf)
    ranges[N_BEAMS // 4] = 1.0
    return ranges


def door_scan():
    """The shut door across the corridor ``DOOR_AHEAD`` in front of the robot."""
    angles = np.arange(N_BEAMS) * (2.0 * np.pi / N_BEAMS)
    ranges = np.full(N_BEAMS, np.inf)
    hit = (np.cos(angles) > 0.0) & (np.abs(DOOR_AHEAD * np.tan(angles)) <= DOOR_HALF_WIDTH)
    ranges[hit] = DOOR_AHEAD / np.cos(angles[hit])
    return ranges


class DeciderAgent:
    """The shipped decision layer (:class:`~mdp_planner.core.decider.Decider`) on the graph.

    The robot is at roadmap nodes: at each arrival the decider gets the pose and a scan
    that blocks nothing (out of range of a sighted edge, it ends the sighting); in front
    of the shut door the controller holds, facing it, and the decider gets one door scan
    per SCAN_PERIOD until it chooses another route. Each trial starts with a new plan
    (the roadmap's shortest route), as when a goal is sent.
    """

    def __init__(self, sim, settings):
        from mdp_planner.core.decider import Decider
        self.sim = sim
        self.decider = Decider(settings)
        self.solve_times = []      # [s] of every re-solve
        self.decider.step(0.0, roadmap=(sim.rm.nodes, sim.rm.edges))
        assert self.decider.edge_index(1, 2) == sim.door
        self.plan = sim.rm.nodes[sim.open_plan.shortest_route(sim.start)]

    def _step(self, now, node, ranges, facing=None, **inputs):
        """The decider at ``node`` (facing node ``facing``); returns the next node."""
        from mdp_planner.core.decider import Scan
        nodes = self.sim.rm.nodes
        d = nodes[facing] - nodes[node] if facing is not None else (1.0, 0.0)
        pose = np.array([*nodes[node], np.arctan2(d[1], d[0])])
        scan = Scan(pose, ranges, 0.0, 2.0 * np.pi / N_BEAMS, RANGE_MIN, RANGE_MAX)
        solves = self.decider.solves
        status = self.decider.step(now, pose=pose, scans=[scan], **inputs).status
        if self.decider.solves != solves:
            self.solve_times.append(status['solve_time'])
        route = status['route_nodes']
        if node == self.sim.goal:
            return node
        if len(route) < 2:
            raise RuntimeError(f'no route from node {node}')
        return int(route[1])

    def trial(self, shut, clock):
        """Drive one trial from ``clock`` [s]; returns (time [s], tried the door, waited [s])."""
        sim = self.sim
        c, t, tried, waited = sim.start, 0.0, False, 0.0
        nxt = self._step(clock, c, clear_scan(), plan=self.plan)
        while c != sim.goal:
            e = sim.edge(c, nxt)
            tried |= e == sim.door
            if shut and e == sim.door:
                t += SCAN_PERIOD
                waited += SCAN_PERIOD
                if waited > 3600.0:
                    raise RuntimeError('the agent waits at the door for ever')
                nxt = self._step(clock + t, c, door_scan(), facing=nxt)
                continue
            t += sim.edge_time[e]
            c = nxt
            nxt = self._step(clock + t, c, clear_scan())
        return t, tried, waited


def run_routes(q, trials, half_life, blocked_cost=BLOCKED_COST, seed=0,
               solver='value_iteration'):
    """One shut-probability ``q``: the strategies on the same seeded trials.

    The decider runs with the shipped settings but ``half_life`` [s], ``blocked_cost``
    [s] and ``solver``.
    """
    sim = CorridorSim()
    rng = np.random.default_rng(seed)
    shut = rng.random(trials) < q
    settings = dataclasses.replace(shipped_settings(), belief_half_life=half_life,
                                   blocked_cost=blocked_cost, solver=solver)
    agent = DeciderAgent(sim, settings)
    beliefs = agent.decider.beliefs
    clock, times, tried, waits, door_belief = 0.0, [], [], [], []
    for s in shut:
        beliefs.relax(clock)
        door_belief.append(float(beliefs.mean[sim.door]))
        t, tr, w = agent.trial(bool(s), clock)
        clock += t                      # trials back to back
        times.append(t)
        tried.append(tr)
        waits.append(w)
    d = np.array([sim.dijkstra(bool(s)) for s in shut])
    o = np.array([sim.oracle(bool(s)) for s in shut])
    long_ = np.array([sim.always_long(bool(s)) for s in shut])
    m = np.array(times)
    # The best policy without foresight, even knowing q: always short (and replan) or
    # always long, whichever is faster on these trials.
    blind = min(float(d.mean()), float(long_.mean()))
    solve = np.array(agent.solve_times) * 1e3
    return {'q': q, 'half_life': half_life, 'blocked_cost': blocked_cost, 'trials': trials,
            'solver': solver, 'solves': len(solve),
            'solve_ms_median': float(np.median(solve)), 'solve_ms_max': float(solve.max()),
            'shut_fraction': float(shut.mean()),
            'dijkstra': float(d.mean()), 'always_long': float(long_.mean()),
            'best_blind': blind,
            'best_blind_policy': 'dijkstra' if float(d.mean()) <= blind else 'always_long',
            'mdp': float(m.mean()), 'oracle': float(o.mean()),
            'mdp_over_oracle': float(m.mean() / o.mean()),
            'information_cost': float(blind / o.mean()),
            'learning_cost': float(m.mean() / blind),
            'mdp_faster_than_dijkstra': float(1.0 - m.mean() / d.mean()),
            'tried_short': float(np.mean(tried)), 'mean_wait_at_door': float(np.mean(waits)),
            'mean_door_belief': float(np.mean(door_belief)),
            'final_door_belief': float(beliefs.mean[sim.door]),
            'sim_hours': clock / 3600.0}


def part_routes(qs, trials, configs, solvers=SOLVERS):
    """Part 3: every q and solver for each (half-life [s], blocked_cost [s]) configuration."""
    shipped = shipped_config()
    rows = []
    jobs = [(q, h, f, solver) for h, f in configs for q in qs for solver in solvers]
    for q, h, f, solver in tqdm(jobs, desc='corridor world', unit='run'):
        try:
            rows.append(run_routes(q, trials, h, f, solver=solver))
        except RuntimeError as exc:
            rows.append({'q': q, 'half_life': h, 'blocked_cost': f, 'solver': solver,
                         'error': str(exc)})
        rows[-1]['shipped'] = (h, f) == (shipped['half_life'], shipped['blocked_cost'])
    for r in rows:
        vi = next((v for v in rows if v.get('solver') == 'value_iteration' and 'mdp' in v
                   and (v['q'], v['half_life'], v['blocked_cost'])
                   == (r['q'], r['half_life'], r['blocked_cost'])), None)
        if 'mdp' in r and vi is not None:
            r['vs_value_iteration'] = r['mdp'] / vi['mdp']
    return rows


STACK_MAPS = ('tb3_sandbox', 'warehouse')
DOUBTED_BELIEFS = (0.02, 0.05, 0.3, 0.6)    # open-belief of the doubted edges


def stack_roadmap(name):
    """The roadmap map_node builds on ``config/maps/<name>.yaml`` (cached)."""
    from mdp_planner.core.occupancy import OccupancyGrid
    from mdp_planner.core.roadmap import auto_samples, build_prm
    grid = OccupancyGrid.from_yaml(str(ROOT / 'config' / 'maps' / f'{name}.yaml'))
    settings = shipped_settings()
    n = auto_samples(grid, settings.robot_radius, settings.allow_unknown)
    return build_prm(grid, n_samples=n, robot_radius=settings.robot_radius, seed=0,
                     cache=True)


def decide_once(rm, start, goal, doubted, belief, lasting, solver):
    """A decider with the shipped settings and ``solver``: plan, then doubted edges.

    ``doubted``: (u, v) node pairs given open-belief ``belief`` (lasting or not); returns
    ``(decider, status)`` of the decision at ``start``.
    """
    from mdp_planner.core.decider import Decider
    from mdp_planner.core.route_mdp import RouteMDP
    d = Decider(dataclasses.replace(shipped_settings(), solver=solver))
    pose = (*rm.nodes[start], 0.0)
    plan = rm.nodes[RouteMDP(rm, goal).shortest_route(start)]
    d.step(0.0, roadmap=(rm.nodes, rm.edges), plan=plan, pose=pose)
    b, e = d.beliefs, [d.edge_index(u, v) for u, v in doubted]
    b.beta[e] = b.alpha[e] * (1.0 - belief) / belief
    b.persistent[e] = lasting
    return d, d.step(0.1, pose=pose).status


def part_stack_roadmaps(trials, maps=STACK_MAPS, seed=0):
    """Both solvers on the same doubted-edge trials on each stack roadmap."""
    from mdp_planner.core.route_mdp import RouteMDP
    rows = []
    for name in maps:
        rm = stack_roadmap(name)
        rng = np.random.default_rng(seed)
        ratios, same, times = [], 0, {solver: [] for solver in SOLVERS}
        for k in tqdm(range(trials), desc=f'{name} roadmap', unit='trial'):
            while True:
                start, goal = (int(x) for x in rng.integers(rm.n_nodes, size=2))
                route = RouteMDP(rm, goal).shortest_route(start)
                if len(route) >= 6:
                    break
            first = int(rng.integers(4))
            doubted = list(zip(route[first:], route[first + 1:]))[:int(rng.integers(1, 4))]
            belief = float(rng.choice(DOUBTED_BELIEFS))
            decided = {solver: decide_once(rm, start, goal, doubted, belief, k % 2 == 1,
                                           solver) for solver in SOLVERS}
            vi_decider = decided['value_iteration'][0]
            route_time = {solver: vi_decider.route_mdp.route_time(status['route_nodes'])
                          for solver, (_, status) in decided.items()}
            ratios.append(route_time['q_learning'] / route_time['value_iteration'])
            same += (decided['q_learning'][1]['route_nodes']
                     == decided['value_iteration'][1]['route_nodes'])
            for solver, (_, status) in decided.items():
                times[solver].append(status['solve_time'] * 1e3)
        r = np.array(ratios)
        rows.append({'map': name, 'nodes': rm.n_nodes, 'edges': rm.n_edges, 'trials': trials,
                     'q_over_vi_mean': float(r.mean()), 'q_over_vi_max': float(r.max()),
                     'q_within_5pct': float(np.mean(r <= 1.05)), 'same_route': same / trials,
                     'solve_ms': {solver: {'median': float(np.median(t)),
                                           'max': float(np.max(t))}
                                  for solver, t in times.items()}})
    return rows


def print_stack_roadmaps(rows):
    """Print the second routes table."""
    _print_head('Decisions on the stack\'s roadmaps: q_learning against value iteration on '
                'the same doubted-edge trials (route time in value iteration\'s MDP)',
                f'{"map":<12} {"nodes":>6} {"trials":>6} | {"QL/VI mean":>10} {"max":>6} '
                f'{"<= 1.05":>7} {"same":>5} | {"VI solve ms":>11} {"max":>6} | '
                f'{"QL solve ms":>11} {"max":>6}')
    for r in rows:
        vi, ql = r['solve_ms']['value_iteration'], r['solve_ms']['q_learning']
        print(f'{r["map"]:<12} {r["nodes"]:>6} {r["trials"]:>6} | {r["q_over_vi_mean"]:10.4f} '
              f'{r["q_over_vi_max"]:6.3f} {100 * r["q_within_5pct"]:6.0f}% '
              f'{100 * r["same_route"]:4.0f}% | {vi["median"]:11.0f} {vi["max"]:6.0f} | '
              f'{ql["median"]:11.0f} {ql["max"]:6.0f}')
    print('QL/VI: time of the route q_learning chose over value iteration\'s; <= 1.05: share '
          'of trials within 5 %; same: identical routes; solve ms: the decider\'s re-solve '
          '(route MDP build + solve or learning), median and slowest.')


def print_routes(rows, shipped=None):
    """Print part 3's table."""
    shipped = shipped or shipped_config()
    print('\nDecision quality, two-corridor world (short 20 m with a door seen 12 m in, '
          'long 21 m), mean time to goal [s]')
    ran = any(r.get('shipped') for r in rows)
    print(f'* = the shipped decision_node configuration (config/params.yaml: belief_half_life '
          f'{shipped["half_life"]:.0f} s, blocked_cost {shipped["blocked_cost"]:.0f} s)'
          + ('' if ran else '; not among these rows'))
    head = (f'  {"half-life s":>11} {"fail s":>6} {"q":>4} {"solver":<15} | {"Dijkstra":>8} '
            f'{"long":>6} {"MDP":>7} {"oracle":>7} | '
            f'{"MDP/oracle":>10} {"blind/orc":>9} {"MDP/blind":>9} {"vs Dijkstra":>11} '
            f'{"vs VI":>6} | {"tried short":>11} {"door belief":>11} {"wait s":>6} | '
            f'{"solve ms":>11}')
    print(head)
    print('-' * len(head))
    for r in rows:
        mark = '*' if r.get('shipped') else ' '
        key = (f'{mark} {r["half_life"]:>11.0f} {r["blocked_cost"]:>6.0f} {r["q"]:>4.1f} '
               f'{r.get("solver", "value_iteration"):<15}')
        if 'error' in r:
            print(f'{key} | {r["error"]}')
            continue
        vs_vi = r.get('vs_value_iteration')
        print(f'{key} | {r["dijkstra"]:8.1f} {r["always_long"]:6.1f} {r["mdp"]:7.1f} '
              f'{r["oracle"]:7.1f} | {r["mdp_over_oracle"]:10.3f} '
              f'{r["information_cost"]:9.3f} {r["learning_cost"]:9.3f} '
              f'{100 * r["mdp_faster_than_dijkstra"]:10.1f}% '
              f'{vs_vi if vs_vi is not None else float("nan"):6.3f} | '
              f'{r["tried_short"]:11.3f} {r["mean_door_belief"]:11.3f} '
              f'{r["mean_wait_at_door"]:6.2f} | '
              f'{r["solve_ms_median"]:5.1f} {r["solve_ms_max"]:5.0f}')
    print('fail s: blocked_cost, the MDP\'s time lost per failed try (decision_node default '
          '10 s; 100 s fits this world: 12 m in and back plus the 1 m longer corridor)')
    print('long: always the long corridor. blind: the better of Dijkstra and long, the best '
          'policy without foresight; blind/orc is the cost of not knowing the door, MDP/blind '
          'the cost of learning q (MDP/oracle is their product).')
    print('vs Dijkstra: how much faster the MDP is; vs VI: this solver\'s MDP time over '
          'value iteration\'s on the same trials; tried short: fraction of trials that '
          'drove to the door; door belief: mean open-belief of the door edge at trial start; '
          'solve ms: median and slowest re-solve of the decider.')


# ---------------------------------------------------------------------- main
def main(argv=None):
    """Run the benchmark; prints the tables and writes the JSON results."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--quick', action='store_true', help='small configuration (a minute or two)')
    p.add_argument('--part', choices=['all', 'vi', 'taxi', 'routes'], default='all')
    p.add_argument('--out', default='', help='JSON output path')
    p.add_argument('--vi-worker', type=int, help=argparse.SUPPRESS)
    p.add_argument('--mode', default='full', help=argparse.SUPPRESS)
    p.add_argument('--pymdp-worker', type=int, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.vi_worker:
        return vi_worker(args.vi_worker, args.mode)
    if args.pymdp_worker:
        return pymdp_worker(args.pymdp_worker)
    quick = args.quick
    out = Path(args.out) if args.out else RESULTS / ('decision_quick.json' if quick
                                                     else 'decision.json')
    results = {'quick': quick, 'machine': f'{platform.node()} {platform.processor()} '
               f'{os.cpu_count()} cpus', 'python': platform.python_version()}
    if args.part in ('all', 'vi'):
        sizes = [1_000, 10_000, 100_000] if quick else [1_000, 10_000, 100_000, 1_000_000]
        pymdp = [1_000] if quick else sizes
        results['value_iteration'] = part_vi(sizes, pymdp)
        print_vi(results['value_iteration'])
    if args.part in ('all', 'taxi'):
        seeds = range(3) if quick else range(10)
        limits = {'dyna50+optimistic': 1000, 'optimistic only': 10_000,
                  'plain eps=0.1 a=0.1': 3000 if quick else 20_000}
        if quick:
            limits['optimistic only'] = 3000
        results['taxi'] = part_taxi(seeds, limits)
        print_taxi(results['taxi'])
    if args.part in ('all', 'routes'):
        trials = 300 if quick else 2000
        shipped = shipped_config()
        configs = ([(3600.0, BLOCKED_COST)] if quick else
                   [(300.0, BLOCKED_COST), (3600.0, BLOCKED_COST)])
        configs += [c for c in [(shipped['half_life'], shipped['blocked_cost'])]
                    if c not in configs]
        results['routes'] = part_routes([0.0, 0.2, 0.5, 0.8], trials, configs)
        results['routes_shipped_config'] = dict(shipped,
                                                settings=dataclasses.asdict(shipped_settings()))
        print_routes(results['routes'], shipped)
        results['routes_stack_roadmaps'] = part_stack_roadmaps(10 if quick else 50)
        print_stack_roadmaps(results['routes_stack_roadmaps'])
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.exists() and args.part != 'all':
        merged = json.loads(out.read_text())
        merged.update(results)
        results = merged
    out.write_text(json.dumps(results, indent=1))
    print(f'\nresults written to {out.relative_to(ROOT) if out.is_relative_to(ROOT) else out}')


if __name__ == '__main__':
    main()
