"""PolicyModule: the LightningModule that trains any registered `models.Policy`.

It owns what every policy shares: AdamW (paper Tab. hyperparameters), warm-up + cosine
learning rate, EMA weights (used for evaluation, as in the authors' code), and per-step
seeding so a resumed run reproduces an uninterrupted one.
"""

from __future__ import annotations

import math
from typing import Any

import lightning as L
import numpy as np
import torch

from models.policy import Observation, PlayBatch, Policy, TrainBatch
from platform.data import keys


def to_train_batch(stacked: dict[str, Any], with_lang: bool) -> TrainBatch:
    """Stacked numpy Sample arrays (see platform.data.keys) -> a TrainBatch of tensors."""

    def t(name: str) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(stacked[name]))

    def opt(name: str) -> torch.Tensor | None:  # cached frozen-encoder outputs, when attached
        return t(name) if name in stacked else None

    return TrainBatch(
        obs=Observation(rgb_static=t(keys.RGB_STATIC), rgb_gripper=t(keys.RGB_GRIPPER),
                        robot_obs=t(keys.ROBOT_OBS).float(),
                        frozen_static=opt(keys.RGB_STATIC_EMBEDDING), frozen_gripper=opt(keys.RGB_GRIPPER_EMBEDDING)),
        actions=t(keys.ACTIONS).float(),
        goal_rgb_static=t(keys.GOAL_RGB_STATIC),
        future_rgb_static=t(keys.FUTURE_RGB_STATIC),
        future_rgb_gripper=t(keys.FUTURE_RGB_GRIPPER),
        lang=list(stacked[keys.LANG_TEXT]) if with_lang else None,
        goal_embedding=opt(keys.GOAL_EMBEDDING),
    )


def to_play_batch(batch: dict[str, Any]) -> PlayBatch:
    """`PlayBatchSampler.batch(step)` output -> PlayBatch."""
    lang = batch.get("lang")
    return PlayBatch(
        vis=to_train_batch(batch["vis"], with_lang=False),
        lang=to_train_batch(lang, with_lang=True) if lang is not None else None,
    )


class StepBatches(torch.utils.data.IterableDataset):
    """Yields the batches of steps start_step .. max_steps-1; batch k depends only on (seed, k)."""

    def __init__(self, sampler, start_step: int, max_steps: int) -> None:
        super().__init__()
        self.sampler = sampler
        self.start_step = start_step
        self.max_steps = max_steps

    def steps(self) -> range:
        """The steps this DataLoader worker makes."""
        # with n DataLoader workers, worker i makes steps i, i + n, ...; the DataLoader takes
        # the workers' batches round-robin, so the steps still arrive in order, each once
        info = torch.utils.data.get_worker_info()
        wid, n = (0, 1) if info is None else (info.id, info.num_workers)
        return range(self.start_step + wid, self.max_steps, n)

    def __iter__(self):
        for step in self.steps():
            yield to_play_batch(self.sampler.batch(step))


def lr_factor(step: int, warmup: int, total: int, start: float, final: float) -> float:
    """Linear warm-up from `start` to 1, then cosine decay to `final` at `total` steps."""
    if warmup > 0 and step < warmup:
        return start + (1.0 - start) * step / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return final + (1.0 - final) * 0.5 * (1.0 + math.cos(math.pi * progress))


def ema_decay(step: int, power: float, max_decay: float) -> float:
    """EMA decay with warm-up, 1 - (1 + step)^-power, capped (authors' EMA without apex)."""
    return min(max_decay, 1.0 - (1.0 + step) ** (-power))


class NonFiniteError(RuntimeError):
    """Training produced a NaN or infinite loss or gradient; raised before the step applies.

    `step` is the 1-based step that failed (the step its metrics would be logged at) and
    `metrics` what it computed, so the caller can log the non-finite values as they were.
    """

    def __init__(self, step: int, what: list[str], metrics: dict[str, float]) -> None:
        self.step, self.what, self.metrics = step, what, dict(metrics)
        shown = ", ".join(f"{k}={metrics[k]}" for k in what if k in metrics) or ", ".join(what)
        super().__init__(
            f"step {step}: non-finite {shown}; training stopped before applying this step, so "
            "no checkpoint holds it (the last one written is the last good state). Look for NaN "
            "or huge values in the data this step read, or lower train.lr")


def adamw_impl(params: list[torch.Tensor], fused: bool) -> dict[str, bool]:
    """AdamW's implementation: fused (one kernel over all parameters; CPU and CUDA) when asked
    and every parameter lives there, else torch's default (foreach)."""
    if fused and params and all(p.device.type in ("cpu", "cuda") for p in params):
        return {"fused": True}
    return {}


class PolicyModule(L.LightningModule):
    """Wraps a Policy for Lightning; `ema_state` holds the evaluation weights."""

    def __init__(self, policy: Policy, train_cfg, seed: int) -> None:
        super().__init__()
        self.policy = policy
        self.train_cfg = train_cfg
        self.seed = seed
        self.ema_state = {k: v.detach().clone() for k, v in policy.state_dict().items()}
        self.last_metrics: dict[str, float] = {}

    def on_train_batch_start(self, batch: PlayBatch, batch_idx: int) -> None:
        """Seed torch from (seed, step): noise levels, masks and dropout replay on resume."""
        torch.manual_seed(self.seed * 1_000_003 + self.global_step)

    def training_step(self, batch: PlayBatch, batch_idx: int) -> torch.Tensor:
        """One optimisation step of the policy's own loss."""
        loss, metrics = self.policy.compute_loss(batch)
        self.last_metrics = {f"train/{k}": float(v) for k, v in self.reduce_metrics(metrics).items()}
        self.last_metrics["train/lr"] = float(self.optimizers().param_groups[0]["lr"])
        bad = [k for k, v in self.last_metrics.items() if not math.isfinite(v)]
        if bad or not bool(torch.isfinite(loss.detach())):
            raise NonFiniteError(self.global_step + 1, bad or ["train/loss"], self.last_metrics)
        return loss

    def reduce_metrics(self, metrics: dict[str, float]) -> dict[str, float]:
        """The step's metrics as logged; one process logs its own (data-parallel training
        averages them over the ranks, platform/ddp.py)."""
        return metrics

    def on_before_optimizer_step(self, optimizer: torch.optim.Optimizer) -> None:
        """Refuse a non-finite gradient (before clipping, which would spread it over every
        weight) and record the gradient norm as `train/grad_norm`."""
        grads = [p.grad.detach() for p in self.policy.parameters() if p.grad is not None]
        norm = float(torch.linalg.vector_norm(torch.stack([torch.linalg.vector_norm(g) for g in grads]))) if grads else 0.0
        self.last_metrics["train/grad_norm"] = norm
        if not math.isfinite(norm):
            raise NonFiniteError(self.global_step + 1, ["train/grad_norm"], self.last_metrics)

    def optimizer_step(self, *args: Any, **kwargs: Any) -> None:
        """Step the optimiser, then the EMA weights.

        Done here rather than in `on_train_batch_end` because Lightning runs callbacks' hooks
        before the module's, so a checkpoint written there would miss this step's EMA update.
        """
        super().optimizer_step(*args, **kwargs)
        self._update_ema()

    def _update_ema(self) -> None:
        cfg = self.train_cfg
        decay = ema_decay(self.global_step, cfg.ema_power, cfg.ema_decay)
        with torch.no_grad():
            for name, value in self.policy.state_dict().items():
                ema = self.ema_state[name]
                if ema.device != value.device:
                    ema = self.ema_state[name] = ema.to(value.device)
                if value.dtype.is_floating_point:
                    ema.mul_(decay).add_(value.detach(), alpha=1.0 - decay)
                else:
                    ema.copy_(value)

    def configure_optimizers(self):
        """AdamW over all parameters with warm-up + cosine schedule, stepped per step."""
        cfg = self.train_cfg
        params = [p for p in self.policy.parameters() if p.requires_grad]
        opt = torch.optim.AdamW(params, lr=cfg.lr, betas=tuple(cfg.betas), weight_decay=cfg.weight_decay,
                                **adamw_impl(params, getattr(cfg, "fused_adamw", False)))
        sched = torch.optim.lr_scheduler.LambdaLR(
            opt,
            lambda step: lr_factor(
                step, cfg.warmup_steps, cfg.max_steps, cfg.warmup_start_factor, cfg.final_lr_factor
            ),
        )
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}

    def on_save_checkpoint(self, checkpoint: dict) -> None:
        """Keep the EMA weights in the Lightning state for resuming."""
        checkpoint["ema_state"] = {k: v.detach().cpu() for k, v in self.ema_state.items()}

    def on_load_checkpoint(self, checkpoint: dict) -> None:
        """Restore the EMA weights on resume. Buffers newer than the checkpoint (the policy's
        DEFAULTED_BUFFERS, e.g. action normalisation) keep their initial values, in the weights
        and the EMA: Lightning calls this hook before it loads the state dict strictly."""
        defaulted = getattr(self.policy, "DEFAULTED_BUFFERS", ())
        fill = {k: v.detach().clone() for k, v in self.policy.state_dict().items()
                if k.rsplit(".", 1)[-1] in defaulted}
        state = checkpoint.setdefault("state_dict", {})
        for key, value in fill.items():
            state.setdefault(f"policy.{key}", value)
        self.ema_state = {k: v.clone() for k, v in {**fill, **checkpoint["ema_state"]}.items()}

    def export_weights(self) -> dict[str, Any]:
        """What `policy.pt` holds: EMA and raw weights on the CPU."""
        return {
            "ema": {k: v.detach().cpu().clone() for k, v in self.ema_state.items()},
            "weights": {k: v.detach().cpu().clone() for k, v in self.policy.state_dict().items()},
        }
