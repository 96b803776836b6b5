"""CALVIN's evaluation-sequence generator and scene seed, reproduced exactly.

Re-implements `get_sequences` of `calvin_models/calvin_agent/evaluation/multistep_sequences.py`
(docs/calvin.md, "Evaluation-sequence generator") over the rule table of platform/calvin/rules.py:
  1. 192 initial states: every combination with 1 or 2 blocks on the table, at most one block
     on each slider side, nothing grasped;
  2. `np.array_split(range(num_sequences), 192)` sequences per state;
  3. per state i, legacy `np.random.seed(i)`, then draws of `np.random.choice(34 tasks, 5,
     replace=False)` until enough are valid: each step matches EXACTLY ONE rule, and the five
     tasks come from five different categories;
  4. (state, sequence) pairs, repeated per state in order, shuffled by `np.random.shuffle`
     under seed 0.
CALVIN runs step 3 in a process pool; each state reseeds itself, so running them in order in
one process with private `RandomState`s gives the same draws (and leaves the global numpy
state alone). Only numpy; nothing here knows about a simulator.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping

import numpy as np

from platform.calvin.rules import TASK_CATEGORIES, TASKS, initial_states, is_valid_sequence

SEQUENCE_LENGTH = 5  # CALVIN's seq_len


def sequences_for_state(state: Mapping, num: int, seed: int) -> list[tuple[str, ...]]:
    """`num` valid sequences for one state: CALVIN's get_sequences_for_state2 with seed i."""
    rng = np.random.RandomState(seed)  # legacy MT19937, the same stream as np.random.seed(i)
    # np.random.choice(34 names, 5, replace=False) is permutation(34)[:5], i.e. a shuffle of
    # arange(34) on the same stream; shuffling a reused buffer is the same draw, 6x cheaper.
    base = np.arange(len(TASKS))
    perm = base.copy()
    shuffle = rng.shuffle
    cats = [TASK_CATEGORIES[t] for t in TASKS]
    results: list[tuple[str, ...]] = []
    while len(results) < num:
        perm[:] = base
        shuffle(perm)
        idx = perm[:SEQUENCE_LENGTH].tolist()
        # the category test needs no state: run it first, it rejects most draws
        if len({cats[i] for i in idx}) != SEQUENCE_LENGTH:
            continue
        seq = tuple(TASKS[i] for i in idx)
        if is_valid_sequence(state, seq):
            results.append(seq)
    return results


def _sequences_for_state_args(args: tuple) -> list[tuple[str, ...]]:
    return sequences_for_state(*args)


@functools.lru_cache(maxsize=8)
def _sequences(num_sequences: int, seed: int, num_workers: int) -> tuple:
    states = initial_states()
    per_state = [len(a) for a in np.array_split(range(num_sequences), len(states))]
    # seed 0 is CALVIN's: state i draws from seed i; other seeds use disjoint blocks of seeds
    jobs = [(s, k, seed * len(states) + i) for i, (s, k) in enumerate(zip(states, per_state, strict=True))]
    if num_workers > 1:
        # every state reseeds itself, so the result does not depend on the pool (as CALVIN's)
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=num_workers) as pool:
            per_state_seqs = list(pool.map(_sequences_for_state_args, jobs, chunksize=8))
    else:
        per_state_seqs = [sequences_for_state(*job) for job in jobs]
    pairs = [(state, seq) for (state, _, _), seqs in zip(jobs, per_state_seqs, strict=True)
             for seq in seqs]
    np.random.RandomState(seed).shuffle(pairs)  # CALVIN: np.random.shuffle under temp_seed(0)
    return tuple((tuple(s.items()), q) for s, q in pairs)


def get_sequences(
    num_sequences: int = 1000, seed: int = 0, num_workers: int = 1
) -> list[tuple[dict, tuple[str, ...]]]:
    """CALVIN's evaluation sequences: [(initial symbolic state, 5 task names)]; seed 0 = official.

    About 9 M candidate draws for 1000 sequences (tens of seconds in one process); results are
    cached per process, and `num_workers` > 1 spreads the 192 states over processes.
    """
    if num_sequences < 1:
        raise ValueError(f"num_sequences must be >= 1, got {num_sequences}")
    if seed < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    if num_workers < 1:
        raise ValueError(f"num_workers must be >= 1, got {num_workers}")
    pairs = _sequences(int(num_sequences), int(seed), int(num_workers))
    return [(dict(s), q) for s, q in pairs]


def get_sequence(index: int, num_sequences: int = 1000, seed: int = 0) -> tuple[dict, tuple[str, ...]]:
    """Entry `index` of get_sequences(num_sequences, seed), generating only its own state.

    The final shuffle permutes positions independently of the contents, so shuffling the
    indices tells which state (and which of its sequences) lands at `index`.
    """
    if not 0 <= index < num_sequences:
        raise IndexError(f"index must be in [0, {num_sequences}), got {index}")
    states = initial_states()
    per_state = [len(a) for a in np.array_split(range(num_sequences), len(states))]
    owner = [(i, k) for i, n in enumerate(per_state) for k in range(n)]
    np.random.RandomState(seed).shuffle(owner)  # the same swaps as on the list of pairs
    i, k = owner[index]
    seqs = sequences_for_state(states[i], k + 1, seed * len(states) + i)
    return dict(states[i]), seqs[k]


def fnv1_32(data: bytes, seed: int = 0) -> int:
    """32-bit FNV-1 (multiply, then xor; not 1a) exactly as `pyhash.fnv1_32()(data)`.

    Note: pyhash starts from its `seed` argument (default 0), not from FNV's offset basis
    0x811C9DC5 (pyhash README: fnv1_32()(b"hello world") == 2805756500).
    """
    h = seed & 0xFFFFFFFF
    for byte in data:
        h = (h * 0x01000193) & 0xFFFFFFFF
        h ^= byte
    return h


def initial_condition_seed(state: Mapping) -> int:
    """CALVIN's scene seed: `pyhash.fnv1_32()(str(initial_condition.values()))`.

    See docs/calvin.md, "Scene reset from a symbolic state".

    pyhash hashes a Python 3 str as its UTF-16 (little-endian, no BOM) bytes, so that is what
    is hashed here; the string is the literal "dict_values([...])" of the state in key order.
    """
    return fnv1_32(str(dict(state).values()).encode("utf-16-le"))
