"""The server's request budget per client id (teleserver/server/budget.py): a peer flooding control queries on its
own key is answered "refused" beyond its budget, before anything is decoded, and no other client is affected."""

from __future__ import annotations

import time

import pytest

from teleserver.control.client import request_control
from teleserver.server.budget import BudgetConfig, RequestBudget

from test_teleop_e2e import teleop, wait_for

S = 1_000_000_000


def test_bucket_allows_a_burst_then_the_rate_per_client():
    b = RequestBudget(BudgetConfig(rate_hz=10.0, burst=5, max_clients=2))
    assert [b.allow("a", 0) for _ in range(6)] == [True] * 5 + [False]
    assert b.allow("b", 0)  # another client has its own budget
    assert not b.allow("a", S // 20)  # 0.05 s: half a request earned
    assert b.allow("a", S // 10 + S // 20)  # 0.15 s: one earned (rounded down, the failed try cost nothing)
    assert not b.allow("a", S // 10 + S // 20)
    assert [b.allow("a", 100 * S) for _ in range(6)] == [True] * 5 + [False]  # refills to the burst, no more


def test_the_table_is_bounded_and_forgets_the_least_recent_id():
    b = RequestBudget(BudgetConfig(rate_hz=1.0, burst=1, max_clients=2))
    assert b.allow("a", 0) and not b.allow("a", 0)
    assert b.allow("b", 0) and b.allow("c", 0)  # "a" is forgotten: the table holds b, c
    assert len(b._buckets) == 2
    assert b.allow("a", 0)  # a forgotten id starts again with a full bucket (lenient, never blocking)


def test_config_is_validated():
    for bad in ({"rate_hz": 0.0}, {"burst": 0}, {"max_clients": 0}):
        with pytest.raises(ValueError):
            BudgetConfig(**bad)


def test_a_flood_of_control_requests_is_refused_beyond_the_budget_and_others_are_served():
    budget = BudgetConfig(rate_hz=20.0, burst=40)
    with teleop(requests=budget) as (server, session, rec, port):
        t0 = time.monotonic()
        replies = [request_control(session, server.keys, "flooder", "disengage", timeout_s=10.0) for _ in range(300)]
        elapsed = time.monotonic() - t0
        assert all(r is not None for r in replies)  # every query answered, none left to time out
        refused = [r for r in replies if "over 20 requests/s" in r.reason]
        served = len(replies) - len(refused)
        assert refused and served <= budget.burst + budget.rate_hz * elapsed + 1, (served, elapsed)
        assert server.status().counters["refused.rate_limit.control"] == len(refused)
        # Another client is not starved by the flooder's spent budget; control changes as it asks.
        r = request_control(session, server.keys, "op-b", "engage", timeout_s=10.0)
        assert r is not None and r.ok, r
        wait_for(lambda: server.arbiter.state[1] == "op-b", what="op-b's request applied")
        print(f"flood: {len(replies)} control queries in {elapsed:.2f} s, {served} served, {len(refused)} refused")
