"""CALVIN's symbolic task model and evaluation-sequence generator (docs/calvin.md,
"Evaluation-sequence generator", "Scene reset from a symbolic state")."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from platform.calvin import rules as CR
from platform.calvin import sequences as CS
from platform.eval.chains import make_chains, official_chains

# docs/calvin.md, "Evaluation-sequence generator": the first of CALVIN's 1000 sequences (numpy 2.4.6, legacy RandomState)
FIRST = (
    {"led": 1, "lightbulb": 1, "slider": "left", "drawer": "open", "red_block": "slider_left",
     "blue_block": "table", "pink_block": "slider_right", "grasped": 0},
    ("rotate_blue_block_right", "move_slider_right", "lift_red_block_slider", "place_in_slider",
     "turn_off_lightbulb"),
)


def test_first_official_sequence_is_calvins():
    state, tasks = CS.get_sequence(0)
    assert state == FIRST[0] and list(state) == list(FIRST[0])  # key order feeds the FNV seed
    assert tasks == FIRST[1]


def test_task_table_has_calvins_34_tasks_in_dict_order_and_11_categories():
    assert len(CR.TASKS) == 34 and set(CR.TASKS) == set(CR.TASK_CATEGORIES)
    # np.random.choice indexes the dict order, so the order is part of the algorithm
    assert CR.TASKS[:2] == ("rotate_red_block_right", "rotate_red_block_left")
    assert CR.TASKS[12:16] == ("move_slider_left", "move_slider_right", "open_drawer", "close_drawer")
    assert CR.TASKS[25:] == ("place_in_slider", "place_in_drawer", "stack_block", "unstack_block",
                             "turn_on_lightbulb", "turn_off_lightbulb", "turn_on_led", "turn_off_led",
                             "push_into_drawer")
    assert sorted(set(CR.TASK_CATEGORIES.values())) == list(range(1, 12))
    assert CR.TASK_CATEGORIES["push_red_block_left"] == CR.TASK_CATEGORIES["rotate_pink_block_right"]
    assert len({CR.TASK_CATEGORIES[t] for t in ("turn_on_led", "turn_off_lightbulb")}) == 1
    assert [len(CR.TASK_RULES[t]) for t in ("lift_red_block_slider", "place_in_slider",
                                            "place_in_drawer", "stack_block", "push_into_drawer")] \
        == [2, 6, 3, 6, 3]


def test_there_are_192_initial_states_with_one_or_two_blocks_on_the_table():
    states = CR.initial_states()
    assert len(states) == 192 and len({tuple(s.items()) for s in states}) == 192
    for s in states:
        where = [s[f"{c}_block"] for c in CR.BLOCKS]
        assert where.count("table") in (1, 2) and s["grasped"] == 0
        assert where.count("slider_left") <= 1 and where.count("slider_right") <= 1


def test_a_task_counts_only_when_exactly_one_rule_matches():
    state = dict(CR.initial_states()[0], red_block="grasped", blue_block="table",
                 pink_block="table", grasped=1)
    assert len(CR.next_states(state, "stack_block")) == 2  # two blocks to stack on
    assert not CR.is_valid_sequence(state, ["stack_block"])
    with pytest.raises(ValueError, match="matches 2 rules"):
        CR.apply_task(state, "stack_block")
    # push_into_drawer: only when the other two blocks are off the table
    s = dict(state, red_block="table", blue_block="slider_left", pink_block="slider_right",
             grasped=0, drawer="open")
    assert CR.apply_task(s, "push_into_drawer")["red_block"] == "drawer"
    assert not CR.next_states(dict(s, blue_block="table"), "push_into_drawer")
    # lifting from the cabinet needs the door over the other side
    assert not CR.next_states(dict(s, slider="left"), "lift_blue_block_slider")
    assert CR.apply_task(dict(s, slider="right"), "lift_blue_block_slider")["grasped"] == 1


def test_sequences_are_deterministic_valid_and_use_five_categories():
    a = CS.get_sequences(12)
    CS._sequences.cache_clear()
    assert a == CS.get_sequences(12) and len(a) == 12
    assert a != CS.get_sequences(12, seed=1)
    for state, tasks in a:
        assert len(tasks) == 5 and CR.is_valid_sequence(state, tasks)
        assert len({CR.TASK_CATEGORIES[t] for t in tasks}) == 5
        s = state
        for t in tasks:
            s = CR.apply_task(s, t)  # every step applicable: exactly one rule
    assert [CS.get_sequence(i, 12) for i in range(12)] == a


def test_generation_leaves_the_global_numpy_stream_alone():
    np.random.seed(123)
    want = np.random.rand()
    np.random.seed(123)
    CS.get_sequences(5, seed=2)
    assert np.random.rand() == want


def test_fnv1_32_is_pyhash_fnv1_32():
    # pyhash README: fnv1_32()("hello world") == 2805756500 (bytes; starts from seed 0)
    assert CS.fnv1_32(b"hello world") == 2805756500
    assert CS.fnv1_32(b"world", seed=CS.fnv1_32(b"hello ")) == 2805756500
    # a Python 3 str is hashed as UTF-16-LE by pyhash; the key order is part of the string
    s = str(FIRST[0].values())
    assert s == "dict_values([1, 1, 'left', 'open', 'slider_left', 'table', 'slider_right', 0])"
    assert CS.initial_condition_seed(FIRST[0]) == CS.fnv1_32(s.encode("utf-16-le"))
    assert CS.initial_condition_seed(FIRST[0]) != CS.initial_condition_seed(dict(FIRST[0], led=0))


def test_official_chains_carry_calvins_scene_seed_and_are_cached(tmp_path):
    chains = official_chains(8, cache_dir=tmp_path)
    assert (tmp_path / "calvin_sequences_8.json").is_file()
    again = official_chains(8, cache_dir=tmp_path)
    assert chains == again
    for c, (state, tasks) in zip(chains, CS.get_sequences(8), strict=True):
        assert c.initial_state == state and c.tasks == tasks
        assert c.seed == CS.initial_condition_seed(state)
    assert [c.tasks for c in official_chains(8, chain_length=3, cache_dir=tmp_path)] == \
        [c.tasks[:3] for c in chains]
    with pytest.raises(ValueError, match="chain_length"):
        official_chains(8, chain_length=6)
    (tmp_path / "calvin_sequences_8.json").write_text("{not json")
    assert official_chains(8, cache_dir=tmp_path) == chains  # a broken cache is regenerated
    with pytest.raises(ValueError, match="sequences must be one of"):
        make_chains("calvin", 8, 5, 0)


def test_play_table_oracle_and_the_sequence_generator_share_one_rule_table():
    """The play table's tasks carry CALVIN's rules and categories (one table, not a copy), and
    official chains step through those rules."""
    T = pytest.importorskip("platform.envs.playtable.tasks")
    assert T.TASKS == CR.TASKS
    for task in CR.TASKS:
        assert T.TASK_SPECS[task].rules == tuple(CR.TASK_RULES[task])
        assert T.TASK_SPECS[task].calvin_category == CR.TASK_CATEGORIES[task]
    for state, tasks in CS.get_sequences(12):
        ours = dict(state)
        for task in tasks:
            assert len(CR.matching_rules(ours, task)) == 1, (task, ours)
            ours = CR.apply_task(ours, task)


@pytest.mark.slow
def test_all_1000_official_sequences_match_calvins_statistics():
    seqs = CS.get_sequences(1000, num_workers=2)
    assert seqs[0] == FIRST and len(seqs) == 1000
    counts = Counter(t for _, tasks in seqs for t in tasks)
    assert len(counts) == 34
    # docs/calvin.md, "Evaluation-sequence generator": place_in_slider 398, open_drawer 379; lift_*_drawer rarest at 17-23
    assert counts["place_in_slider"] == 398 and counts["open_drawer"] == 379
    assert sorted(counts[f"lift_{c}_block_drawer"] for c in CR.BLOCKS) == [17, 23, 23]
    per_state = Counter(tuple(s.items()) for s, _ in seqs)
    assert sorted(Counter(per_state.values()).items()) == [(5, 152), (6, 40)]
    # the process pool does not change the result (each state reseeds itself; 100 keeps it quick)
    assert CS.get_sequences(100, num_workers=2) == CS.get_sequences(100)


@pytest.mark.slow
def test_every_official_chain_is_feasible_under_calvins_rules():
    """All 1000 CALVIN chains step through the rule table (exactly one matching rule per
    step), so none asks a simulator for an impossible task."""
    for state, tasks in CS.get_sequences(1000, num_workers=2):  # the cached call above
        s = dict(state)
        for task in tasks:
            assert len(CR.matching_rules(s, task)) == 1, (state, tasks, task)
            s = CR.apply_task(s, task)
