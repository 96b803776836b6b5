"""Play-data collection: chain random applicable tasks with the scripted expert into long
unsegmented episodes, write them in CALVIN's format, and label ~1% of frames with language.

The task set is the env config's (`task_set`: the 8 articulated tasks or CALVIN's 34)."""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from platform.calvin import rules as R
from platform.config.playtable import PlayTableConfig
from platform.data.calvin_writer import CalvinSplitWriter, StatsAccumulator, write_split_metadata
from platform.envs.playtable import states as ST
from platform.envs.playtable import tasks as T
from platform.envs.playtable.env import PlayTableEnv
from platform.envs.playtable.expert import ScriptedExpert
from platform.envs.playtable.language import TRAIN_INSTRUCTIONS

WINDOW_MAX = 64  # CALVIN's annotation window length (lang_ann.yaml: min = max = 64)
DONE_BEFORE_END = 16  # CALVIN's annotator: a task already done this many frames before the end is no label
PROGRESS_EVERY = 1000  # frames between progress lines of a part
WINDOW_TAIL = (1, 5)  # frames a window extends past the first frame showing success


@dataclass
class PartResult:
    """Picklable summary of one collection part (frame ids are global)."""

    split_dir: str
    start_frame_id: int
    n_frames: int
    segments: list[tuple[int, int]] = field(default_factory=list)
    task_segments: list[tuple[int, int, str]] = field(default_factory=list)
    windows: list[tuple[int, int, str]] = field(default_factory=list)
    stats_sums: dict = field(default_factory=dict)
    n_attempted: int = 0
    seconds: float = 0.0
    fps: float = 0.0


def _hold_action(rng: np.random.Generator, gripper: float) -> np.ndarray:
    """A small random drift, as idle moments in play data have."""
    a = np.zeros(7)
    a[:3] = rng.normal(0.0, 0.08, 3)
    a[6] = gripper
    return np.clip(a, -1, 1)


def _home_action(robot_obs: np.ndarray, home: np.ndarray, cfg: PlayTableConfig, gripper: float) -> np.ndarray:
    """One P-controller step back toward the home (reset) TCP pose."""
    a = np.zeros(7)
    a[:3] = (home[:3] - robot_obs[:3]) / cfg.max_rel_pos * 0.5
    a[3:6] = (np.angle(np.exp(1j * (home[3:6] - robot_obs[3:6])))) / cfg.max_rel_orn * 0.5
    a[6] = gripper
    return np.clip(a, -1, 1)


def label_window(infos: Sequence[dict], task_start: int, window_end: int, task: str,
                 oracle: T.TaskOracle) -> tuple[int, int] | None:
    """The labelled window (ws, window_end) of a task that started at task_start, or None.

    The window is at most WINDOW_MAX frames and starts no earlier than the task. As CALVIN's
    annotator does (docs/calvin.md, "Annotator labelling rules"), it gets a label only when exactly one task happened in it
    (the oracle, judged between its first and last frame, finds {task}) and that task was not
    already done DONE_BEFORE_END frames before the window's end.
    """
    ws = max(task_start, window_end - WINDOW_MAX + 1)
    got = oracle.get_task_info(infos[ws], infos[window_end])
    if got != {task}:
        return None
    early = window_end - DONE_BEFORE_END
    if early > ws and task in oracle.get_task_info(infos[ws], infos[early]):
        return None
    return ws, window_end


def collect_part(split_dir: Path, cfg: PlayTableConfig, seed: int, n_frames: int, start_frame_id: int,
                 tasks_per_episode: int = 8, home_prob: float = 0.0, action_noise: float = 0.0) -> PartResult:
    """Write exactly n_frames frames with ids start_frame_id.. into split_dir; return a PartResult.

    `home_prob`: chance that the robot returns near its reset pose between tasks, so that
    play data also shows tasks started from there (where every evaluation chain starts).
    `action_noise`: std of Gaussian noise added to the executed expert actions while the
    clean expert action is recorded as `rel_actions` (DART, Laskey et al. 2017): the data then
    shows how the expert corrects small deviations. With noise > 0 replaying `rel_actions`
    no longer reproduces the recorded trajectory exactly.
    """
    t0 = time.time()
    tasks = T.task_set(cfg.task_set)
    full_info = cfg.task_set != "articulated"
    oracle = T.TaskOracle(tasks)
    env = PlayTableEnv(cfg)
    expert = ScriptedExpert(env)
    rng = np.random.default_rng(seed)
    writer = CalvinSplitWriter(Path(split_dir), start_frame_id)
    res = PartResult(str(split_dir), int(start_frame_id), int(n_frames))
    end_id = start_frame_id + n_frames
    try:
        while writer.next_id < end_id:
            obs = env.reset(seed=int(rng.integers(2**31)))
            ep_start = writer.next_id
            scene_hist: list[np.ndarray] = [obs["scene_obs"]]  # scene_obs of frame ep_start + k
            # block tasks are judged on full infos (contacts); articulated ones on scene_obs
            info_hist: list[dict] = [env.get_info()] if full_info else []
            done_tasks: list[tuple[int, int, str]] = []
            last_cat = None

            home = obs["robot_obs"][:6].copy()

            def do_step(a: np.ndarray, noisy: bool = False) -> dict:
                nonlocal obs
                executed = a
                if noisy and action_noise > 0:
                    executed = a.copy()
                    executed[:6] = np.clip(a[:6] + rng.normal(0.0, action_noise, 6), -1, 1)
                new_obs, info = env.step(executed)
                # CALVIN: actions[t] is the TCP pose of frame t+1 plus the gripper action
                absolute = np.concatenate([new_obs["robot_obs"][:6], a[6:7]])
                writer.add_frame({"rgb_static": obs["rgb_static"], "rgb_gripper": obs["rgb_gripper"],
                                  "robot_obs": obs["robot_obs"], "scene_obs": obs["scene_obs"],
                                  "actions": absolute, "rel_actions": a})
                obs = new_obs
                if (writer.next_id - start_frame_id) % PROGRESS_EVERY == 0:
                    print(f"[collect] part at frame id {start_frame_id}: {writer.next_id - start_frame_id}"
                          f"/{n_frames} frames ({time.time() - t0:.0f}s)", flush=True)
                scene_hist.append(obs["scene_obs"])  # noqa: B023 - rebound per episode with do_step
                if full_info:
                    info_hist.append(info)  # noqa: B023 - rebound per episode with do_step
                return info

            for _ in range(tasks_per_episode):
                # idle between tasks; sometimes with the gripper opened, so play data shows both
                grip = 1.0 if rng.random() < 0.3 else float(obs["robot_obs"][14])
                for _ in range(int(rng.integers(2, 8))):
                    if writer.next_id >= end_id:
                        break
                    do_step(_hold_action(rng, grip))
                if done_tasks and rng.random() < home_prob:
                    for _ in range(60):
                        if writer.next_id >= end_id or np.abs(obs["robot_obs"][:3] - home[:3]).max() < 0.02:
                            break
                        do_step(_home_action(obs["robot_obs"], home, cfg, grip), noisy=True)
                if writer.next_id >= end_id:
                    break
                sym = ST.symbolic_from_scene_obs(obs["scene_obs"], blocks=full_info)
                options = [t for t in tasks if R.is_applicable(sym, t)
                           and T.TASK_SPECS[t].category != last_cat]
                if not options:  # e.g. a block fell off the desk: start a new episode
                    break
                task = options[int(rng.integers(len(options)))]
                last_cat = T.TASK_SPECS[task].category
                start_fid, start_info = writer.next_id, env.get_info()
                expert.reset(task, rng)
                res.n_attempted += 1
                completed = None
                while not expert.done and writer.next_id < end_id:
                    info = do_step(expert.act(), noisy=True)
                    if completed is None and T.TASK_SPECS[task].check(start_info, info):
                        completed = writer.next_id  # first frame whose state shows success
                if completed is not None:
                    done_tasks.append((start_fid, completed, task))
            seg = writer.end_episode()
            # the last state (after the last action) is not a frame; drop it from the history
            scene_hist = scene_hist[: seg[1] - seg[0] + 1]
            hist = info_hist if full_info else [T.info_from_scene_obs(so) for so in scene_hist]
            for s, c, task in done_tasks:
                if c > seg[1]:
                    continue
                res.task_segments.append((s, c, task))
                we = min(c + int(rng.integers(*WINDOW_TAIL)), seg[1])
                win = label_window(hist, s - ep_start, we - ep_start, task, oracle)
                if win is not None:
                    res.windows.append((win[0] + ep_start, win[1] + ep_start, task))
    finally:
        env.close()
    res.segments = list(writer.segments)
    res.stats_sums = writer.stats.sums
    res.seconds = time.time() - t0
    res.fps = res.n_frames / max(res.seconds, 1e-9)
    return res


def finalize_split(split_dir: Path, parts: list[PartResult], lang_fraction: float = 0.01, seed: int = 0,
                   embed_text: Callable[[list[str]], np.ndarray] | None = None,
                   instructions: dict[str, tuple[str, ...]] = TRAIN_INSTRUCTIONS) -> dict:
    """Pick ~lang_fraction * frames labelled windows (one per completed task at most) and write
    the split metadata; return a summary dict."""
    total = sum(pr.n_frames for pr in parts)
    cands = sorted(w for pr in parts for w in pr.windows)
    n_ann = min(len(cands), max(1, int(round(lang_fraction * total)))) if cands else 0
    rng = np.random.default_rng(seed)
    pick = sorted(rng.choice(len(cands), n_ann, replace=False).tolist()) if n_ann else []
    anns = []
    for i in pick:
        ws, we, task = cands[i]
        options = instructions[task]
        anns.append((ws, we, task, options[int(rng.integers(len(options)))]))
    segments = [s for pr in parts for s in pr.segments]
    sums = StatsAccumulator.merge([pr.stats_sums for pr in parts])
    meta = write_split_metadata(Path(split_dir), segments, anns, embed_text=embed_text, stats_sums=sums)
    seconds = sum(pr.seconds for pr in parts)
    return {**meta, "n_tasks_completed": sum(len(pr.task_segments) for pr in parts),
            "n_tasks_attempted": sum(pr.n_attempted for pr in parts), "n_windows_available": len(cands),
            "seconds": seconds, "frames_per_s": total / max(seconds, 1e-9)}


def part_ranges(n_frames: int, n_parts: int) -> list[tuple[int, int]]:
    """(start_frame_id, n_frames) of each part: contiguous ids from 0, ceil(n / parts) apiece."""
    stride = int(math.ceil(n_frames / n_parts))
    return [(start, min(stride, n_frames - start)) for start in range(0, n_frames, stride)]


def collect_split(split_dir: Path, cfg: PlayTableConfig, n_frames: int, seed: int, n_parts: int = 1,
                  lang_fraction: float = 0.01, embed_text: Callable[[list[str]], np.ndarray] | None = None,
                  tasks_per_episode: int = 8, home_prob: float = 0.0, action_noise: float = 0.0) -> dict:
    """Collect n_frames in n_parts sequential parts (contiguous ids from 0) and finalize the split."""
    if n_frames < 1 or n_parts < 1:
        raise ValueError(f"n_frames and n_parts must be >= 1, got {n_frames}, {n_parts}")
    parts = [collect_part(Path(split_dir), cfg, seed * 1_000_003 + i, n, start, tasks_per_episode,
                          home_prob, action_noise)
             for i, (start, n) in enumerate(part_ranges(n_frames, n_parts))]
    return finalize_split(Path(split_dir), parts, lang_fraction, seed, embed_text)
