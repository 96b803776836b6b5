"""CALVIN's symbolic task model: the state, the 34 tasks' rules and categories, rule matching.

The one rule table of the project (CALVIN's `multistep_sequences.py`; docs/calvin.md,
"Symbolic state"): the play table's oracle and chain generator, the official sequence
generator and the calvin_env reset all read it. A symbolic state maps the keys led, lightbulb (0/1), slider (right/left),
drawer (closed/open), red/blue/pink_block (table, slider_right, slider_left, drawer, grasped,
stacked_top, stacked_bottom) and grasped (0/1) to values. A task is a list of
(condition, effect) rules; it applies in a state when EXACTLY ONE rule's condition holds
(CALVIN's feasibility test), and the state after it is the state updated by that rule's
effect. States may omit keys: the play table's 8-task states have only the four articulated
keys, and a missing key takes `DEFAULTS` (grasped: 0) or matches nothing. Only plain Python.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence

BLOCKS = ("red", "blue", "pink")
BLOCK_NAMES = tuple(f"{c}_block" for c in BLOCKS)

# Symbolic keys and the values an initial state may take (CALVIN's possible_conditions, in order).
INITIAL_VALUES: dict[str, tuple] = {
    "led": (0, 1),
    "lightbulb": (0, 1),
    "slider": ("right", "left"),
    "drawer": ("closed", "open"),
    "red_block": ("table", "slider_right", "slider_left"),
    "blue_block": ("table", "slider_right", "slider_left"),
    "pink_block": ("table", "slider_right", "slider_left"),
    "grasped": (0,),
}
ARTICULATED_KEYS = ("led", "lightbulb", "slider", "drawer")
# Every value a key can take along a chain.
DOMAINS: dict[str, tuple] = {
    **{k: INITIAL_VALUES[k] for k in ARTICULATED_KEYS},
    **{b: ("table", "slider_right", "slider_left", "drawer", "grasped", "stacked_top", "stacked_bottom")
       for b in BLOCK_NAMES},
    "grasped": (0, 1),
}
DEFAULTS: dict = {"grasped": 0}  # the value of a key a state omits

Rule = tuple[dict[str, tuple], dict]  # (condition: key -> allowed values, effect: key -> value)


def _rule(condition: Mapping, effect: Mapping) -> Rule:
    """A rule whose condition values are normalised to tuples of allowed values."""
    cond = {k: tuple(v) if isinstance(v, list | tuple) else (v,) for k, v in condition.items()}
    return cond, dict(effect)


def _build_tasks() -> dict[str, list[Rule]]:
    """The 34 tasks in CALVIN's dict order (the order `np.random.choice` indexes into)."""
    tasks: dict[str, list[Rule]] = {}
    for kind in ("rotate", "push"):
        for c in BLOCKS:
            for side in ("right", "left"):
                b = f"{c}_block"
                tasks[f"{kind}_{b}_{side}"] = [_rule({b: "table", "grasped": 0}, {b: "table"})]
    tasks["move_slider_left"] = [_rule({"slider": "right", "grasped": 0}, {"slider": "left"})]
    tasks["move_slider_right"] = [_rule({"slider": "left", "grasped": 0}, {"slider": "right"})]
    tasks["open_drawer"] = [_rule({"drawer": "closed", "grasped": 0}, {"drawer": "open"})]
    tasks["close_drawer"] = [_rule({"drawer": "open", "grasped": 0}, {"drawer": "closed"})]
    for c in BLOCKS:
        b = f"{c}_block"
        lifted = {b: "grasped", "grasped": 1}
        tasks[f"lift_{b}_table"] = [_rule({b: "table", "grasped": 0}, lifted)]
        # a block on one slider side can only be reached when the door covers the other side
        tasks[f"lift_{b}_slider"] = [
            _rule({b: "slider_left", "slider": "right", "grasped": 0}, lifted),
            _rule({b: "slider_right", "slider": "left", "grasped": 0}, lifted),
        ]
        tasks[f"lift_{b}_drawer"] = [_rule({b: "drawer", "drawer": "open", "grasped": 0}, lifted)]
    # CALVIN's rule: with the door right the block goes to slider_right, i.e. behind the door
    tasks["place_in_slider"] = [
        _rule({f"{c}_block": "grasped", "slider": side, "grasped": 1},
              {f"{c}_block": f"slider_{side}", "grasped": 0})
        for c in BLOCKS for side in ("right", "left")
    ]
    tasks["place_in_drawer"] = [
        _rule({f"{c}_block": "grasped", "drawer": "open", "grasped": 1},
              {f"{c}_block": "drawer", "grasped": 0})
        for c in BLOCKS
    ]
    pairs = [(top, bottom) for top in BLOCKS for bottom in BLOCKS if top != bottom]
    tasks["stack_block"] = [
        _rule({f"{t}_block": "grasped", f"{b}_block": "table", "grasped": 1},
              {f"{t}_block": "stacked_top", f"{b}_block": "stacked_bottom", "grasped": 0})
        for t, b in pairs
    ]
    tasks["unstack_block"] = [
        _rule({f"{t}_block": "stacked_top", f"{b}_block": "stacked_bottom", "grasped": 0},
              {f"{t}_block": "table", f"{b}_block": "table"})
        for t, b in pairs
    ]
    tasks["turn_on_lightbulb"] = [_rule({"lightbulb": 0, "grasped": 0}, {"lightbulb": 1})]
    tasks["turn_off_lightbulb"] = [_rule({"lightbulb": 1, "grasped": 0}, {"lightbulb": 0})]
    tasks["turn_on_led"] = [_rule({"led": 0, "grasped": 0}, {"led": 1})]
    tasks["turn_off_led"] = [_rule({"led": 1, "grasped": 0}, {"led": 0})]
    on_slider = ["slider_right", "slider_left"]
    tasks["push_into_drawer"] = [
        # only when the other two blocks are on the slider, so "the block" is unambiguous
        _rule({f"{c}_block": "table", **{f"{o}_block": on_slider for o in BLOCKS if o != c},
               "drawer": "open", "grasped": 0},
              {f"{c}_block": "drawer", "grasped": 0})
        for c in BLOCKS
    ]
    return tasks


TASK_RULES: dict[str, list[Rule]] = _build_tasks()
TASKS: tuple[str, ...] = tuple(TASK_RULES)

# CALVIN's task_categories: a chain never holds two tasks of one category.
TASK_CATEGORIES: dict[str, int] = {
    **{f"{k}_{c}_block_{s}": 1 for k in ("rotate", "push") for c in BLOCKS for s in ("right", "left")},
    "move_slider_left": 2, "move_slider_right": 2,
    "open_drawer": 3, "close_drawer": 3,
    **{f"lift_{c}_block_table": 4 for c in BLOCKS},
    **{f"lift_{c}_block_slider": 5 for c in BLOCKS},
    **{f"lift_{c}_block_drawer": 6 for c in BLOCKS},
    "place_in_slider": 7, "place_in_drawer": 7,
    "turn_on_lightbulb": 8, "turn_off_lightbulb": 8, "turn_on_led": 8, "turn_off_led": 8,
    "push_into_drawer": 9,
    "stack_block": 10,
    "unstack_block": 11,
}  # fmt: skip


# (key, allowed values, value when the state omits the key) per condition: the sequence
# generator tests millions of candidate chains, so matching is kept to a plain loop
_CONDITIONS: dict[str, list[tuple[tuple, Rule]]] = {
    task: [(tuple((k, allowed, DEFAULTS.get(k)) for k, allowed in rule[0].items()), rule) for rule in rules]
    for task, rules in TASK_RULES.items()
}


def _holds(state: Mapping, condition: tuple) -> bool:
    for key, allowed, default in condition:
        if state.get(key, default) not in allowed:
            return False
    return True


def matching_rules(state: Mapping, task: str) -> list[Rule]:
    """The rules of `task` whose condition holds in `state`."""
    return [rule for condition, rule in _CONDITIONS[task] if _holds(state, condition)]


def next_states(state: Mapping, task: str) -> list[dict]:
    """The states reachable by `task` from `state`, one per rule whose condition holds."""
    return [{**state, **rule[1]} for condition, rule in _CONDITIONS[task] if _holds(state, condition)]


def is_applicable(state: Mapping, task: str) -> bool:
    """True when some rule of `task` holds in `state`."""
    return bool(matching_rules(state, task))


def apply_task(state: Mapping, task: str) -> dict:
    """The state after `task`; ValueError unless exactly one rule matches (CALVIN's test)."""
    states = next_states(state, task)
    if len(states) != 1:
        raise ValueError(f"task {task!r} matches {len(states)} rules (need exactly 1) in state {dict(state)}")
    return states[0]


def is_valid_sequence(state: Mapping, tasks: Sequence[str]) -> bool:
    """CALVIN's check_sequence: one matching rule per step and all categories distinct."""
    for task in tasks:
        states = next_states(state, task)
        if len(states) != 1:
            return False
        state = states[0]
    cats = [TASK_CATEGORIES[t] for t in tasks]
    return len(cats) == len(set(cats))


def initial_states() -> list[dict]:
    """CALVIN's 192 initial states, in `itertools.product` order: 1 or 2 blocks on the table, at
    most one block on each side of the cabinet, nothing grasped."""
    keys = list(INITIAL_VALUES)
    states = []
    for vals in itertools.product(*INITIAL_VALUES.values()):
        where = vals[4:7]
        if where.count("table") in (1, 2) and where.count("slider_right") < 2 \
                and where.count("slider_left") < 2:
            states.append(dict(zip(keys, vals, strict=True)))
    return states


def articulated_states() -> list[dict]:
    """Every combination of the four articulated keys (16 states: no blocks, nothing grasped)."""
    return [dict(zip(ARTICULATED_KEYS, vals, strict=True))
            for vals in itertools.product(*(INITIAL_VALUES[k] for k in ARTICULATED_KEYS))]
