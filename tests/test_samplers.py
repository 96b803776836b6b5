"""Samplers and schedules against the exact solution of a linear problem; eval-time sampling.

The linear test problem: data x0 ~ N(mu, s^2 I). Its exact denoiser is
D(x; sigma) = (s^2 x + sigma^2 mu) / (s^2 + sigma^2), and the probability-flow ODE from
x(sigma_max) has the closed form x(sigma) = mu + (x(sigma_max) - mu) sqrt(s^2 + sigma^2) /
sqrt(s^2 + sigma_max^2).
"""

from __future__ import annotations

import dataclasses
import math

import pytest
import torch

from models.diffusion.config import DiffusionConfig
from models.diffusion.sampling import (
    SAMPLERS,
    SCHEDULES,
    denoiser_calls,
    exponential_sigmas,
    karras_sigmas,
    make_sigmas,
    sample,
)
from models.mdt.policy import MDTPolicy
from models.policy import Goal
from tests.test_models_mdt import INSTR, make_obs, tiny_config

pytestmark = pytest.mark.usefixtures("torch_one_thread")

MU, S = 0.3, 0.5
SIGMA_MIN, SIGMA_MAX = 0.002, 80.0


def gaussian_denoiser(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Exact D(x; sigma) for x0 ~ N(MU, S^2 I); x (B, T, A), sigma (B,)."""
    sig2 = sigma.reshape(-1, 1, 1).to(x.dtype) ** 2
    return (S**2 * x + sig2 * MU) / (S**2 + sig2)


def exact_solution(x_start: torch.Tensor, sigma_start: float, sigma: float) -> torch.Tensor:
    """The probability-flow ODE solution at sigma from x_start at sigma_start."""
    return MU + (x_start - MU) * math.sqrt(S**2 + sigma**2) / math.sqrt(S**2 + sigma_start**2)


def relative_error(name: str, schedule: str, n: int, to_zero: bool = False) -> float:
    """max |x_sampler - x_exact| / max |x_exact - mu| after n steps, in float64."""
    x_start = torch.randn(4, 10, 7, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    x_start = x_start * SIGMA_MAX
    sigmas = make_sigmas(schedule, n, SIGMA_MIN, SIGMA_MAX, dtype=torch.float64)
    if not to_zero:
        sigmas = sigmas[:-1]  # stop at sigma_min, where the exact solution is non-degenerate
    out = sample(name, gaussian_denoiser, x_start.clone(), sigmas)
    exact = exact_solution(x_start, SIGMA_MAX, float(sigmas[-1]))
    return float((out - exact).abs().max() / (exact - MU).abs().max())


# ----- schedules ----------------------------------------------------------------------------


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_schedules_run_from_sigma_max_to_sigma_min_strictly_decreasing_then_zero(schedule: str) -> None:
    s = make_sigmas(schedule, 10, 0.001, 80.0)
    assert s.shape == (11,) and s.dtype == torch.float32
    assert s[0].item() == pytest.approx(80.0, rel=1e-6)
    assert s[-2].item() == pytest.approx(0.001, rel=1e-5)
    assert s[-1].item() == 0.0
    assert (s[1:] < s[:-1]).all()
    assert make_sigmas(schedule, 1, 0.001, 80.0).tolist() == [80.0, 0.0]


def test_karras_schedule_is_linear_in_sigma_to_the_one_over_rho() -> None:
    s = karras_sigmas(8, 0.01, 10.0, rho=7.0, dtype=torch.float64)[:-1]
    steps = s.pow(1 / 7).diff()
    assert torch.allclose(steps, steps[0].expand_as(steps), rtol=1e-9)
    # rho = 1 is a linear ramp in sigma; the karras schedule spends more steps at low sigma
    assert torch.allclose(karras_sigmas(3, 1.0, 3.0, rho=1.0, dtype=torch.float64)[:-1],
                          torch.tensor([3.0, 2.0, 1.0], dtype=torch.float64))
    expo = exponential_sigmas(10, 0.001, 80.0)
    assert (karras_sigmas(10, 0.001, 80.0)[1:-2] > expo[1:-2]).all()


def test_schedule_arguments_and_unknown_names_are_rejected_with_the_valid_names() -> None:
    with pytest.raises(ValueError, match="unknown schedule 'cosine'.*exponential, karras"):
        make_sigmas("cosine", 10, 0.001, 80.0)
    with pytest.raises(ValueError, match="n must be >= 1"):
        make_sigmas("karras", 0, 0.001, 80.0)
    with pytest.raises(ValueError, match="sigma_min <= sigma_max"):
        make_sigmas("exponential", 5, 2.0, 1.0)
    with pytest.raises(ValueError, match="rho must be > 0"):
        karras_sigmas(5, 0.1, 1.0, rho=0.0)


# ----- samplers on the linear problem -------------------------------------------------------


@pytest.mark.parametrize("schedule", SCHEDULES)
@pytest.mark.parametrize(("name", "tol"), [("ddim", 0.05), ("euler", 0.05), ("heun", 5e-3), ("dpmpp_2m", 5e-3)])
def test_sampler_matches_the_exact_ode_solution_at_sigma_min(name: str, tol: float, schedule: str) -> None:
    assert relative_error(name, schedule, 80) < tol


@pytest.mark.parametrize("schedule", SCHEDULES)
@pytest.mark.parametrize("name", sorted(SAMPLERS))
def test_sampler_error_shrinks_with_more_steps(name: str, schedule: str) -> None:
    errs = [relative_error(name, schedule, n) for n in (10, 20, 40, 80)]
    assert all(b < a for a, b in zip(errs, errs[1:], strict=False)), errs


@pytest.mark.parametrize("schedule", SCHEDULES)
@pytest.mark.parametrize(("name", "order"), [("ddim", 1), ("euler", 1), ("heun", 2), ("dpmpp_2m", 2)])
def test_sampler_converges_at_its_order(name: str, order: int, schedule: str) -> None:
    # doubling the steps divides the error by about 2^order once the steps are small
    ratio = relative_error(name, schedule, 40) / relative_error(name, schedule, 80)
    assert 0.8 * 2**order < ratio < 1.25 * 2**order


@pytest.mark.parametrize("name", sorted(SAMPLERS))
def test_last_step_to_zero_lands_on_the_exact_solution_at_zero(name: str) -> None:
    # from sigma_min = 0.002 the final denoising step is exact up to O(sigma_min^2 / s^2)
    assert relative_error(name, "karras", 80, to_zero=True) < 2 * relative_error(name, "karras", 80) + 1e-4


def test_euler_and_ddim_coincide_for_edm_sigma_equals_t() -> None:
    # Karras et al. 2022, Sec. 3: with sigma(t) = t and s(t) = 1, DDIM is the Euler method
    x = torch.randn(3, 10, 7, dtype=torch.float64) * 80.0
    sig = make_sigmas("exponential", 7, 0.01, 80.0, dtype=torch.float64)
    a = sample("ddim", gaussian_denoiser, x, sig)
    b = sample("euler", gaussian_denoiser, x, sig)
    assert torch.allclose(a, b, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("name", sorted(SAMPLERS))
def test_sampler_with_a_point_mass_denoiser_returns_the_data(name: str) -> None:
    data = torch.rand(2, 10, 7) * 2 - 1
    calls = []

    def oracle(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        assert sigma.shape == (2,)
        calls.append(float(sigma[0]))
        return data

    sigmas = exponential_sigmas(5, 0.001, 80.0)
    out = sample(name, oracle, torch.randn(2, 10, 7) * 80.0, sigmas)
    assert torch.allclose(out, data, atol=1e-5)
    assert len(calls) == denoiser_calls(name, sigmas) == (9 if name == "heun" else 5)


def test_dpmpp_2m_second_step_extrapolates_from_the_previous_denoised_output() -> None:
    # k-diffusion sample_dpmpp_2m by hand for 2 steps to a nonzero sigma, then the step to 0
    sig = torch.tensor([4.0, 1.0, 0.25, 0.0], dtype=torch.float64)
    x0 = torch.full((1, 1, 1), 3.0, dtype=torch.float64)
    den = {4.0: 0.5, 1.0: 0.2, 0.25: -0.1}

    def fake(x: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
        return torch.full_like(x, den[float(sigma[0])])

    h1, h2 = math.log(4.0), math.log(4.0)
    x1 = 0.25 * 3.0 - math.expm1(-h1) * 0.5
    r = h1 / h2
    x2 = 0.25 * x1 - math.expm1(-h2) * ((1 + 1 / (2 * r)) * 0.2 - (1 / (2 * r)) * 0.5)
    seen = []
    out = sample("dpmpp_2m", lambda x, s: (seen.append(float(x)), fake(x, s))[1], x0, sig)
    assert seen == pytest.approx([3.0, x1, x2], rel=1e-12)
    assert float(out) == pytest.approx(-0.1, rel=1e-12)


def test_dispatcher_rejects_unknown_samplers_and_bad_sigmas() -> None:
    x = torch.zeros(1, 2, 3)
    with pytest.raises(ValueError, match="unknown sampler 'lms'.*ddim, euler, heun, dpmpp_2m"):
        sample("lms", gaussian_denoiser, x, exponential_sigmas(3, 0.1, 1.0))
    with pytest.raises(ValueError, match="sigmas must be 1-D"):
        sample("ddim", gaussian_denoiser, x, torch.tensor([1.0]))


# ----- config and policy ----------------------------------------------------------------------


def test_diffusion_config_validates_sampler_schedule_and_sigma_range() -> None:
    with pytest.raises(ValueError, match="diffusion.sampler='lms'.*ddim, euler, heun, dpmpp_2m"):
        DiffusionConfig(sampler="lms")
    with pytest.raises(ValueError, match="diffusion.schedule='cosine'"):
        DiffusionConfig(schedule="cosine")
    with pytest.raises(ValueError, match="diffusion.sampling_sigma_min=2.0"):
        DiffusionConfig(sampling_sigma_min=2.0, sampling_sigma_max=1.0)
    with pytest.raises(ValueError, match="diffusion.sampling_sigma_max=-1.0"):
        DiffusionConfig(sampling_sigma_max=-1.0)
    d = DiffusionConfig()
    assert (d.sampler, d.schedule, d.sampling_steps, d.start_sigma) == ("ddim", "exponential", 10, 80.0)
    assert DiffusionConfig(sampling_sigma_max=20.0).start_sigma == 20.0


@pytest.mark.parametrize("schedule", SCHEDULES)
@pytest.mark.parametrize("name", sorted(SAMPLERS))
def test_policy_predicts_finite_deterministic_chunks_with_every_sampler(name: str, schedule: str) -> None:
    base = tiny_config()
    cfg = dataclasses.replace(base, diffusion=dataclasses.replace(
        base.diffusion, sampler=name, schedule=schedule, sampling_steps=3))
    torch.manual_seed(0)
    pol = MDTPolicy(cfg).eval()
    obs, goal = make_obs(cfg, 2), Goal(lang=INSTR[:2])
    noise = torch.randn(2, cfg.action_chunk, cfg.action_dim)
    a = pol.predict_actions(obs, goal, noise)
    assert a.shape == (2, cfg.action_chunk, cfg.action_dim)
    assert torch.isfinite(a).all() and a.abs().max() <= 1.0
    assert torch.equal(a, pol.predict_actions(obs, goal, noise))


def test_policy_sampler_change_needs_no_new_weights_and_changes_the_actions() -> None:
    cfg = tiny_config()
    torch.manual_seed(0)
    pol = MDTPolicy(cfg).eval()
    obs, goal, noise = make_obs(cfg, 2), Goal(lang=INSTR[:2]), torch.randn(2, 10, 7)
    ddim = pol.predict_actions(obs, goal, noise)
    pol.cfg = dataclasses.replace(cfg, diffusion=dataclasses.replace(cfg.diffusion, sampler="heun"))
    heun = pol.predict_actions(obs, goal, noise)
    pol.cfg = dataclasses.replace(cfg, diffusion=dataclasses.replace(cfg.diffusion, sampler="euler"))
    euler = pol.predict_actions(obs, goal, noise)
    assert not torch.allclose(ddim, heun, atol=1e-4)
    assert torch.allclose(ddim, euler, atol=1e-4)  # same method in exact arithmetic


def test_image_goal_inference_is_deterministic_and_depends_on_the_goal_image() -> None:
    # the authors' image-goal forward() is broken (docs/reference_impl.md, "Image-goal forward"); ours must condition on it.
    # 64 px: at 32 px the ResNet's last map is 1 x 1 and spatial-softmax keypoints are constant
    cfg = tiny_config(image_size_static=64)
    torch.manual_seed(0)
    pol = MDTPolicy(cfg).eval()
    obs, noise = make_obs(cfg, 2), torch.randn(2, 10, 7)
    goal_a = Goal(rgb_static=make_obs(cfg, 2, seed=7).rgb_static)
    goal_b = Goal(rgb_static=make_obs(cfg, 2, seed=8).rgb_static)
    a = pol.predict_actions(obs, goal_a, noise)
    assert a.shape == (2, 10, 7) and torch.isfinite(a).all()
    assert torch.equal(a, pol.predict_actions(obs, goal_a, noise))
    assert not torch.allclose(a, pol.predict_actions(obs, goal_b, noise), atol=1e-6)
    shared = MDTPolicy(dataclasses.replace(
        cfg, encoder=dataclasses.replace(cfg.encoder, goal_encoder="shared"))).eval()
    assert torch.isfinite(shared.predict_actions(obs, goal_a, noise)).all()


# ----- eval-time overrides on a checkpoint --------------------------------------------------


TINY_MODEL = [
    "model.image_size_static=32", "model.image_size_gripper=32", "model.mgf.image_size=32",
    "model.mgf.patch_size=8", "model.aug_shift_static=2", "model.aug_shift_gripper=2",
]


@pytest.fixture
def tiny_checkpoint(tmp_path):
    """A checkpoint written with write_checkpoint from a freshly initialised smoke-type policy."""
    from models.registry import build_policy
    from platform.benchmarks import finalize
    from platform.checkpoint import write_checkpoint
    from platform.config import dump_yaml, load_config

    cfg = finalize(load_config("configs/playtable_smoke.yaml", TINY_MODEL))
    torch.manual_seed(0)
    policy = build_policy(cfg.policy, cfg.model)
    state = policy.state_dict()
    return write_checkpoint(tmp_path / "checkpoints", 3, {"weights": state, "ema": state},
                            dump_yaml(cfg), {})


def _requested(ckpt, overrides: list[str]):
    from platform.benchmarks import finalize
    from platform.config import build_config, override_layers, read_yaml

    layers = [(str(ckpt / "config.yaml"), read_yaml(ckpt / "config.yaml"))]
    return finalize(build_config(layers + override_layers(overrides)))


def test_sampling_overrides_apply_to_the_loaded_policy_with_the_same_weights(tiny_checkpoint) -> None:
    from platform.checkpoint import load_policy
    from platform.evaluate import apply_eval_time_overrides

    policy, saved = load_policy(tiny_checkpoint)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    req = _requested(tiny_checkpoint, [
        "model.diffusion.sampling_steps=3", "model.diffusion.sampler=heun",
        "model.diffusion.sampling_sigma_min=1.0", "model.diffusion.schedule=karras",
        "eval.num_chains=2",
    ])
    changed = apply_eval_time_overrides(policy, saved, req, source=str(tiny_checkpoint))
    assert changed == {"model.diffusion.sampler": "heun", "model.diffusion.sampling_sigma_min": 1.0,
                       "model.diffusion.sampling_steps": 3, "model.diffusion.schedule": "karras"}
    d = policy.cfg.diffusion
    assert (d.sampler, d.sampling_steps, d.sampling_sigma_min, d.schedule) == ("heun", 3, 1.0, "karras")
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())
    # unchanged sampling settings leave the saved config in place
    policy2, saved2 = load_policy(tiny_checkpoint)
    assert apply_eval_time_overrides(policy2, saved2, _requested(tiny_checkpoint, [])) == {}


@pytest.mark.parametrize("override", [
    "model.transformer.n_dec_layers=3", "model.mgf.mask_ratio=0.5", "model.diffusion.sigma_data=1.0",
])
def test_architecture_or_training_overrides_on_a_checkpoint_are_rejected(tiny_checkpoint, override) -> None:
    from platform.checkpoint import load_policy
    from platform.config import ConfigError
    from platform.evaluate import apply_eval_time_overrides

    policy, saved = load_policy(tiny_checkpoint)
    key = override.split("=")[0]
    with pytest.raises(ConfigError, match=rf"cannot change '{key}' of a trained checkpoint.*sampling_steps"):
        apply_eval_time_overrides(policy, saved, _requested(tiny_checkpoint, [override]))


def test_evaluate_cli_rejects_an_architecture_override_before_running(tiny_checkpoint, capsys) -> None:
    from platform.evaluate import main

    code = main([str(tiny_checkpoint), "--no-ray", "--set", "model.transformer.dim=64",
                 "--set", "model.diffusion.sampler=heun"])
    assert code == 2
    err = capsys.readouterr().err
    assert "cannot change 'model.transformer.dim'" in err and str(tiny_checkpoint) in err


def test_sampling_sweep_trials_share_one_training_run(tmp_path) -> None:
    from platform.config import config_layers, from_yaml
    from platform.sweep.spec import load_sweep
    from platform.sweep.trials import (
        plan_trials,
        shared_train_dir,
        split_eval_time_params,
        trial_config,
    )

    spec = load_sweep("sweeps/sampling.yaml")
    layers = config_layers(spec.base)
    plans = plan_trials(spec, layers, "sweeps/sampling.yaml")
    assert len(plans) == 8
    model = trial_config(layers, {}, 0, "test").model
    dirs = {shared_train_dir(tmp_path, p.params, model, p.seed) for p in plans}
    assert dirs == {tmp_path / "train" / "base_seed0"}
    # the driver resolved the shared training once: the same config for every trial
    assert {p.train_key for p in plans} == {"base_seed0"} and len({p.train_yaml for p in plans}) == 1
    assert from_yaml(plans[0].train_yaml).model.diffusion == model.diffusion
    train, sampling = split_eval_time_params(
        {"model.mgf.mask_ratio": 0.5, "model.diffusion.sampler": "heun"}, model)
    assert train == {"model.mgf.mask_ratio": 0.5} and sampling == {"model.diffusion.sampler": "heun"}


@pytest.mark.slow
def test_sampling_sweep_trains_once_and_logs_each_evaluation_as_a_child_run(tmp_path, mlflow_uri, ray_local):
    import json

    import yaml
    from mlflow.tracking import MlflowClient

    from platform.sweep.cli import main as sweep_main
    from tests.test_sweep_e2e import TINY

    path = tmp_path / "tiny_sampling.yaml"
    path.write_text(yaml.safe_dump({
        "name": "tiny_sampling", "base": "configs/playtable_smoke.yaml",
        "metric": {"name": "eval/avg_len", "mode": "max"}, "search": {"algorithm": "grid", "seeds": [0]},
        "params": {"model.diffusion.sampler": {"grid": ["ddim", "heun"]}},
    }))
    sets = TINY + ["eval.num_chains=1", "model.diffusion.sampling_steps=2",
                   f"data.root={tmp_path / 'data'}", f"output_dir={tmp_path / 'runs'}",
                   f"tracking.uri={mlflow_uri}"]
    args = [str(path)] + [a for s in sets for a in ("--set", s)]
    assert sweep_main(args) == 0
    (sweep_dir,) = (tmp_path / "runs" / "sweeps" / "tiny_sampling").glob("playtable_smoke_*")
    # one training run, shared: no trial trained a checkpoint of its own
    assert [p.name for p in (sweep_dir / "train").iterdir() if p.is_dir()] == ["base_seed0"]
    assert len(list((sweep_dir / "train" / "base_seed0" / "checkpoints").glob("step_*"))) >= 1
    assert not list(sweep_dir.glob("trials/*/checkpoints"))
    rows = json.loads((sweep_dir / "results.json").read_text())["rows"]
    assert len(rows) == 2 and all("eval/avg_len" in r["metrics"] for r in rows)
    for trial in sweep_dir.glob("trials/*"):
        saved = yaml.safe_load((trial / "config.yaml").read_text())["model"]["diffusion"]
        assert saved["sampling_steps"] == 2 and trial.name.startswith(f"sampler={saved['sampler']},")
        result = json.loads((trial / "result.json").read_text())
        assert result["shared_checkpoint"].startswith(str(sweep_dir / "train" / "base_seed0"))
    client = MlflowClient(mlflow_uri)
    exp = client.get_experiment_by_name("mdt")
    parent_id = (sweep_dir / "mlflow_parent_run_id").read_text().strip()
    children = client.search_runs([exp.experiment_id], f"tags.mlflow.parentRunId = '{parent_id}'")
    assert len(children) == 2 and all(c.info.status == "FINISHED" for c in children)
    assert {c.data.params["model.diffusion.sampler"] for c in children} == {"ddim", "heun"}
