"""The independent evaluator (findjax.agent.evaluate, behind every reported success rate) run to each task's full
time limit with the perfect scripted expert: it must report the expert's successes.

In the suite: one episode per task (8 workspaces, 400 steps). The expert's measured per-task rates are 96-100 %
(test_demos.py), so at least 7 of the 8 succeed except with probability ~0.5 % (seven tasks at 99 %, one at
96.2 %). Opt-in (FINDJAX_EXPERT_BAR=1, minutes on a GPU, far longer on 2 CPU cores): BAR_EPISODES per task,
each task held to BAR successes."""
import math
import os

import jax
import numpy as np
import pytest

from findjax.agent.evaluate import make_evaluator, task_rates
from findjax.policy.base import Imperfection, make_base_policy
from findjax.tasks import NAMES, TIME_LIMIT

# the per-task bar: 188 of 200. A task at 90 % passes it with probability 3.2 %, a task at 99 % fails it with
# probability < 1e-5, the worst measured task (96.2 %) with probability 4.3 % (binomial, see binomial_tail)
BAR_EPISODES, BAR = 200, 188


def binomial_tail(n, k, p):
    """P(X >= k) for X ~ Binomial(n, p)."""
    return sum(math.comb(n, i) * p ** i * (1 - p) ** (n - i) for i in range(k, n + 1))


def test_the_bar_has_the_stated_odds():
    assert binomial_tail(BAR_EPISODES, BAR, 0.90) < 0.035
    assert 1 - binomial_tail(BAR_EPISODES, BAR, 0.99) < 1e-5
    assert 1 - binomial_tail(BAR_EPISODES, BAR, 0.962) < 0.05


def expert_eval(ws, episodes, key):
    reset, act = make_base_policy(Imperfection.perfect())
    r = jax.jit(make_evaluator(ws, reset, act, episodes))(key)
    return jax.device_get(r)


def test_evaluator_at_full_length_reports_the_experts_successes(sim):
    r = expert_eval(sim.ws, 1, jax.random.PRNGKey(0))
    assert r.feasible.all()  # each task's layouts are starts of that task
    rates, counts = task_rates(r.success, r.feasible)
    assert counts.tolist() == [1] * 8
    wins = {NAMES[t]: bool(r.success[t, 0]) for t in range(8)}
    assert sum(wins.values()) >= 7, wins
    # the episodes ran to the expert's end, never past their task's limit, most beyond the tiny run's
    # evaluation horizon (tests/tiny_run.py: 50 steps)
    assert (r.length <= np.asarray(TIME_LIMIT)[:, None]).all() and (r.length > 0).all()
    assert (r.length > 50).sum() >= 4, r.length.ravel()


@pytest.mark.skipif(os.environ.get("FINDJAX_EXPERT_BAR") != "1",
                    reason="1,600 full-length expert episodes: minutes on a GPU; set FINDJAX_EXPERT_BAR=1")
def test_scripted_expert_clears_the_per_task_bar(sim):
    r = expert_eval(sim.ws, BAR_EPISODES, jax.random.PRNGKey(1))
    wins = (r.success & r.feasible).sum(1)
    assert r.feasible.all()
    assert all(w >= BAR for w in wins), dict(zip(NAMES, wins.tolist()))
