"""The executors' two operations: map, and map_then (a second stage per result, started
as soon as that result is in)."""
import time

import pytest

from cloudaug.executor import make_executor


def stages():
    """The two stages, made here so Ray ships them by value (a test module does not import
    on a Ray worker)."""
    def first(item, shared):
        time.sleep(item)                        # the item is its own duration
        return {"item": item, "done": time.time(), "offset": shared}

    def then(x, shared):
        r, offset = shared
        return {"sub": x + r["item"] + offset, "start": time.time()}
    return first, then


def _expand(i, r):
    return [10 * i, 10 * i + 1] if i != 1 else []      # item 1 fans out into nothing


@pytest.mark.parametrize("name", ["local", "ray"])
def test_map_then_returns_both_stages_in_item_order(name):
    if name == "ray":
        pytest.importorskip("ray")
    ex = make_executor(name, num_cpus=2, progress=False)
    try:
        first, second = ex.map_then(stages()[0], [0.0, 0.05, 0.0], 100, stages()[1], _expand)
    finally:
        ex.close()
    assert [r["item"] for r in first] == [0.0, 0.05, 0.0]
    assert [[s["sub"] for s in subs] for subs in second] == [[100.0, 101.0], [], [120.0, 121.0]]


def test_on_ray_the_second_stage_starts_before_the_first_stage_ends():
    """Item 1 takes 3 s on one worker; item 0's second-stage tasks run on the other worker
    meanwhile instead of waiting at a barrier for the whole first stage."""
    pytest.importorskip("ray")
    ex = make_executor("ray", num_cpus=2, progress=False)
    try:
        fn, then = stages()
        first, second = ex.map_then(fn, [0.0, 3.0], 0, then, lambda i, r: [0] if i == 0 else [])
    finally:
        ex.close()
    assert second[0][0]["start"] < first[1]["done"] - 1.0
