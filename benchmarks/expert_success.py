"""Scripted-expert success per task under CALVIN's oracle, on the 34-task play table.

Each trial resets to a random start state where the task applies (CALVIN's 192 initial states,
plus a block in the drawer, a stack, or a block lifted by the expert first, where a task needs
it) and runs the expert once; success is the oracle holding at some step, as in CALVIN's
evaluation. With --chains N it also runs the expert through the first N of CALVIN's official
1000 evaluation sequences (platform/calvin/sequences.py), 360 steps per task, stopping at
the first failure, and prints how many chains it completes (feasibility on this table) and
where each failed chain broke. Each chain has its own seed, so --workers does not change results.
Run: python -m benchmarks.expert_success [--trials 20] [--seed 0] [--tasks a,b]
     [--chains N [--chain-start 0] [--workers 1] [--retries 0]]   (--trials 0: only chains)
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from platform.calvin.sequences import get_sequences
from platform.config.playtable import PlayTableConfig
from platform.envs.playtable import tasks as T
from platform.envs.playtable.env import PlayTableEnv
from platform.envs.playtable.expert import ScriptedExpert
from platform.envs.playtable.trials import run_official_chain, trial


def _chain_worker(args: tuple[list[int], int]) -> list[tuple[int, int, str | None, int]]:
    """Run the given official chains in a fresh env; (index, tasks done, failed task, steps) each."""
    indices, seed = args
    env = PlayTableEnv(PlayTableConfig(image_size_static=32, image_size_gripper=32, task_set="all"))
    expert = ScriptedExpert(env)
    seqs = get_sequences(1000)  # once per worker, not once per chain
    out = [(i, *run_official_chain(env, expert, i, seed, sequence=seqs[i])) for i in indices]
    env.close()
    return out


def run_chains(n: int, seed: int, workers: int, start: int = 0, retries: int = 0) -> int:
    """Print the expert's results on official CALVIN sequences [start, start + n); a chain it
    fails is rerun with seeds seed+1..seed+retries (a chain is feasible when some run completes
    it). Returns the number of chains no run completed."""
    from concurrent.futures import ProcessPoolExecutor

    t0 = time.perf_counter()
    todo, fails = list(range(start, start + n)), {}
    for attempt in range(retries + 1):
        chunks = np.array_split(np.array(todo), max(1, min(len(todo), max(1, workers) * 8)))
        jobs = [(c.tolist(), seed + attempt) for c in chunks if len(c)]
        with ProcessPoolExecutor(max_workers=max(1, workers)) as ex:
            rows = sorted(r for part in ex.map(_chain_worker, jobs) for r in part)
        failed = [r for r in rows if r[2] is not None]
        if attempt == 0:
            for i, done, task, _ in failed:
                fails[task] = fails.get(task, 0) + 1
                print(f"  chain {i}: failed at position {done + 1} ({task}); tasks {get_chain_tasks(i)}",
                      flush=True)
            lengths = [r[1] for r in rows]
            print(f"official chains {start}..{start + n - 1}: {sum(k == 5 for k in lengths)}/{n} completed "
                  f"by the expert at the first try (seed {seed}), avg_len {np.mean(lengths):.3f}, failed "
                  f"subtasks {fails}; {workers} worker(s), {time.perf_counter() - t0:.0f}s", flush=True)
        else:
            done_now = sorted(set(todo) - {r[0] for r in failed})
            print(f"  retry with seed {seed + attempt}: completed {done_now or 'none'} of {todo}", flush=True)
        todo = [r[0] for r in failed]
        if not todo:
            break
    if retries:
        print(f"feasible (some run completed it): {n - len(todo)}/{n}; never completed: {todo or 'none'}")
    return len(todo)


def get_chain_tasks(i: int) -> list[str]:
    """The five tasks of official chain i."""
    return list(get_sequences(1000)[i][1])


def main(argv: list[str] | None = None) -> int:
    """Print one row per task (successes / trials, steps) and the overall rate."""
    ap = argparse.ArgumentParser(prog="python -m benchmarks.expert_success", description=__doc__)
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tasks", default="", help="comma-separated subset (default: all 34)")
    ap.add_argument("--chains", type=int, default=0, help="also run N official sequences")
    ap.add_argument("--chain-start", type=int, default=0, help="index of the first official sequence")
    ap.add_argument("--workers", type=int, default=1, help="processes for --chains")
    ap.add_argument("--retries", type=int, default=0, help="reruns (other seeds) of failed chains")
    args = ap.parse_args(argv)
    tasks = [t for t in args.tasks.split(",") if t] or list(T.TASKS)
    env = PlayTableEnv(PlayTableConfig(image_size_static=32, image_size_gripper=32, task_set="all"))
    expert = ScriptedExpert(env)
    t0 = time.perf_counter()
    total_ok = total = 0
    worst = (1.0, "")
    if args.trials:
        print(f"{'task':28s} {'success':>9s} {'rate':>6s} {'mean steps':>10s} {'max steps':>9s} "
              f"{'prefix fails':>12s}")
    for task in tasks if args.trials else []:
        rng = np.random.default_rng([args.seed, T.TASKS.index(task)])
        rows = [trial(env, expert, task, rng) for _ in range(args.trials)]
        ok = sum(r["ok"] for r in rows)
        steps = [r["steps"] for r in rows if r["ok"]] or [0]
        prefix_fail = sum(not r["prefix_ok"] for r in rows)
        rate = ok / args.trials
        worst = min(worst, (rate, task))
        total_ok, total = total_ok + ok, total + args.trials
        print(f"{task:28s} {ok:4d}/{args.trials:<4d} {rate:6.0%} {np.mean(steps):10.1f} {max(steps):9d} "
              f"{prefix_fail:12d}", flush=True)
    env.close()
    if args.chains:
        run_chains(args.chains, args.seed, args.workers, args.chain_start, args.retries)
    if total:
        print(f"overall {total_ok}/{total} = {total_ok / total:.1%}; lowest {worst[1]} {worst[0]:.0%}; "
              f"{time.perf_counter() - t0:.0f}s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
