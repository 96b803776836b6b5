"""The random shift on raw uint8 pixels (today) against shifting the normalised float images (before),
on the smoke preset's training step (B=32+32, one thread: a default-sweep trial's step).

    python -m benchmarks.raw_shift [--reps 21] [--batch 32] [--threads 1]

Both arms train the same policy on the same batch, alternately in this process; they compute
the same numbers bit for bit (tests/test_fast_path.py). The step includes the three shifted
image batches of every window (static and gripper observations, the goal image) and the
channels-last copy the ResNets make of a contiguous input.
"""

from __future__ import annotations

import argparse

import torch

from benchmarks.mdt_speed import load_average, paired_medians, train_step_fn
from models.encoders.resnet import preprocess_images, random_shift
from models.mdt.config import smoke_config
from models.policy import CameraProprioPolicy


def normalise_then_shift(self: CameraProprioPolicy, images: torch.Tensor, size: int, pad: int) -> torch.Tensor:
    """CameraProprioPolicy._image before the raw-pixel shift: normalise, then shift."""
    x = preprocess_images(images.to(self.robot_obs_mean.device), size)
    return random_shift(x, pad) if self.training else x


def main() -> None:
    """Time the training step with each image path and print the ratio."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=21)
    ap.add_argument("--batch", type=int, default=32, help="windows per dataset (B + B)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    print(f"load average before: {load_average()}")
    today = CameraProprioPolicy._image
    step = train_step_fn(smoke_config(), args.batch, torch.device("cpu"))

    def before() -> None:
        CameraProprioPolicy._image = normalise_then_shift
        try:
            step()
        finally:
            CameraProprioPolicy._image = today

    t_before, t_today = paired_medians(before, step, torch.device("cpu"), warmup=2, reps=args.reps)
    print(f"smoke training step, B={args.batch}+{args.batch}, {args.threads} thread(s): "
          f"normalise then shift {1000 * t_before:.0f} ms, raw-pixel shift {1000 * t_today:.0f} ms, "
          f"x{t_before / t_today:.2f}")
    print(f"load average after: {load_average()}")


if __name__ == "__main__":
    main()
