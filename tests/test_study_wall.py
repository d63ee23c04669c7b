"""benchmarks/study_wall.py's list scheduling, against walls worked out by hand."""

import importlib.util
from pathlib import Path

_SCRIPT = Path(__file__).parent.parent / "benchmarks" / "study_wall.py"
_spec = importlib.util.spec_from_file_location("study_wall", _SCRIPT)
study_wall = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(study_wall)


def test_fifo_packs_independent_stages_on_free_slots():
    order, upstream = ["a", "b", "c"], dict.fromkeys("abc")
    # a and b start at 0; c takes b's slot at 2 and ends at 4, after a's 3
    assert study_wall.simulate(order, upstream, {"a": 3, "b": 2, "c": 2}, 2, lambda k: 0) == 4


def test_longest_chain_first_starts_the_chain_that_fifo_leaves_for_last():
    order = ["c", "d", "a", "b"]  # b runs after a; c and d are alone
    upstream = {"c": None, "d": None, "a": None, "b": "a"}
    seconds = {"c": 3, "d": 3, "a": 1, "b": 5}
    # fifo: c, d at 0-3, then a 3-4, then b 4-9
    assert study_wall.simulate(order, upstream, seconds, 2, lambda k: 0) == 9
    # longest chain first: a (6 s of chain) and c at 0; b at 1-6; d at 3-6: the floor, 12 s / 2 slots
    chain = {"a": 6, "b": 5, "c": 3, "d": 3}
    assert study_wall.simulate(order, upstream, seconds, 2, lambda k: -chain[k]) == 6
    assert study_wall.simulate(order, upstream, seconds, 1, lambda k: 0) == 12
