"""Scripted LIBERO episodes, recorded in the official layout, and the per-task generation loop."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from platform.config.libero import LiberoEnvConfig
from platform.data.libero_writer import LiberoDemo, LiberoTaskInfo, write_demo_file
from platform.envs.libero import LiberoEnv, quat_to_axis_angle
from platform.envs.libero_expert.config import ExpertConfig
from platform.envs.libero_expert.controller import SequenceExpert


def run_episode(env: LiberoEnv, init_index: int, expert_cfg: ExpertConfig | None = None,
                record: bool = False, extra_steps: int = 10) -> dict:
    """One scripted episode from the task's init state `init_index`.

    Returns {"success", "steps", "init_index"} and, with `record`, the per-step arrays of the
    official layout (obs before each action, the action, states, rewards, dones).
    """
    env.reset(state={"init_index": init_index})
    expert = SequenceExpert(env, expert_cfg)
    cfg = expert.cfg
    rec: dict[str, list] = {k: [] for k in ("agentview_rgb", "eye_in_hand_rgb", "gripper_states",
                                            "joint_states", "ee_states", "actions", "states",
                                            "robot_states", "rewards", "dones")}
    steps, after, ok = 0, 0, False
    while steps < cfg.max_steps * len(expert.goals) and after < extra_steps:
        raw = env.raw_obs
        action = expert.act()
        if record:
            if env.cfg.render:
                rec["agentview_rgb"].append(raw["agentview_image"])  # raw: upside down, as LIBERO
                rec["eye_in_hand_rgb"].append(raw["robot0_eye_in_hand_image"])
            rec["gripper_states"].append(raw["robot0_gripper_qpos"])
            rec["joint_states"].append(raw["robot0_joint_pos"])
            rec["ee_states"].append(np.concatenate(
                [raw["robot0_eef_pos"], quat_to_axis_angle(raw["robot0_eef_quat"])]))
            rec["robot_states"].append(np.concatenate(
                [raw["robot0_gripper_qpos"], raw["robot0_eef_pos"], raw["robot0_eef_quat"]]))
            rec["states"].append(env.env.get_sim_state())
            rec["actions"].append(action)
        env.step_raw(action)
        steps += 1
        ok = env.check_success()
        if record:
            rec["rewards"].append(float(ok))
            rec["dones"].append(int(ok))
        if expert.finished:  # a few steps past the last waypoint, then judge the final state
            after += 1
    success = bool(ok) if steps else False
    out = {"success": success, "steps": steps, "init_index": init_index}
    if record:
        out["arrays"] = {k: np.asarray(v) for k, v in rec.items() if v}
    return out


def task_info(env: LiberoEnv) -> LiberoTaskInfo:
    """The task metadata a LIBERO task file stores, read off the env."""
    return LiberoTaskInfo(
        problem_name=env.inner.parsed_problem["problem_name"], domain_name=env.env.domain_name,
        language_instruction=env.language, env_kwargs=env.env_args,
        bddl_file_name=env.bddl_file, bddl_file_content=Path(env.bddl_file).read_text(),
        scripted_expert="platform.envs.libero_expert")


def write_task_file(path: Path, env: LiberoEnv, demos: list[dict]) -> None:
    """Write successful recorded episodes as one official-layout LIBERO HDF5 file, atomically."""
    write_demo_file(path, task_info(env), [
        LiberoDemo(d["arrays"], d["init_index"], env.init_states[d["init_index"]]) for d in demos])


def generate(suite: str, task_ids: list[int] | None, episodes: int, out: Path | None,
             render: bool, expert_cfg: ExpertConfig | None = None,
             env_cfg: LiberoEnvConfig | None = None) -> dict:
    """Run `episodes` scripted episodes per task (init states 0..episodes-1); write files if
    `out`. Returns {task_name: {"success_rate", "episodes", "mean_steps", "wall_s"}}."""
    from platform.envs.libero import canonical_suite, task_names

    suite = canonical_suite(suite)
    names = task_names(suite)
    ids = task_ids if task_ids is not None else list(range(len(names)))
    env_cfg = env_cfg or LiberoEnvConfig(render=render)
    report: dict = {}
    for tid in ids:
        t0 = time.time()
        env = LiberoEnv(suite, tid, env_cfg)
        try:
            results = [run_episode(env, i % env.num_init_states, expert_cfg, record=out is not None)
                       for i in range(episodes)]
            ok = [r for r in results if r["success"]]
            if out is not None and ok:
                write_task_file(Path(out) / suite / f"{env.task_name}_demo.hdf5", env, ok)
        finally:
            env.close()
        report[env.task_name] = {
            "success_rate": len(ok) / max(1, len(results)), "episodes": len(results),
            "mean_steps": float(np.mean([r["steps"] for r in results])) if results else 0.0,
            "wall_s": time.time() - t0,
        }
        print(f"[expert] {suite} task {tid} {env.task_name}: "
              f"{len(ok)}/{len(results)} ({report[env.task_name]['mean_steps']:.0f} steps avg, "
              f"{time.time() - t0:.0f}s)", flush=True)
    return report
