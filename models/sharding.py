"""Per-sample random draws that do not depend on how a global batch is split over processes.

A training step draws per-sample randomness (noise levels, action noise, image shifts, MGF
masks) with the batch size as the leading dimension. In one process the batch is the whole
global batch; under data parallelism each rank holds a slice of it. Inside `sample_shard(shard)`
every such draw is made for the whole global batch from the shard's own generator (seeded like
the single process seeds torch for that step) and the rank keeps its rows, so rank r of N sees
exactly the numbers one process would give those samples. Outside the context a draw is
exactly today's call on torch's global generator.

The shard knows the layouts a policy draws over by their local size: each part alone (vis,
lang) and the parts concatenated in order (vis then lang), which is how the policies stack
their batches. Torch only; nothing here needs a process group.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Callable, Iterator

import torch

Draw = Callable[[int, "torch.Generator | None"], torch.Tensor]


class SampleShard:
    """Rank `rank` of `world` holds rows [rank * n_p, (rank + 1) * n_p) of every part p."""

    def __init__(self, part_sizes: list[int], rank: int, world: int, seed: int) -> None:
        """`part_sizes`: the global size of each part (vis, lang), each divisible by `world`."""
        if any(n % world for n in part_sizes):
            raise ValueError(f"global part sizes {part_sizes} must each divide by the world size {world}")
        self.seed, self.rank, self.world = int(seed), int(rank), int(world)
        self._layouts: dict[int, tuple[int, torch.Tensor]] = {}
        rows, offset = [], 0
        for n in part_sizes:
            local = n // world
            part_rows = torch.arange(rank * local, (rank + 1) * local)
            self._add(local, n, part_rows)
            rows.append(part_rows + offset)
            offset += n
        if len([n for n in part_sizes if n]) > 1:
            self._add(sum(part_sizes) // world, sum(part_sizes), torch.cat(rows))
        self._generators: dict[str, torch.Generator] = {}

    def _add(self, local: int, total: int, rows: torch.Tensor) -> None:
        known = self._layouts.get(local)
        if known is not None and (known[0] != total or not torch.equal(known[1], rows)):
            raise ValueError(f"two layouts of {local} local rows differ; give the parts other sizes")
        self._layouts[local] = (total, rows)

    def rows(self, local: int) -> tuple[int, torch.Tensor]:
        """(global size, this rank's row indices) of a draw over `local` rows."""
        if local not in self._layouts:
            raise ValueError(f"a per-sample draw over {local} rows matches no part of this shard "
                             f"(local sizes {sorted(self._layouts)})")
        return self._layouts[local]

    def generator(self, device: torch.device | str | None) -> torch.Generator:
        """The shard's generator on `device`, seeded with `seed` on first use (as torch.manual_seed
        seeds the CPU and every CUDA device of one process)."""
        device = torch.device(device if device is not None else "cpu")
        key = str(device)
        if key not in self._generators:
            self._generators[key] = torch.Generator(device=device).manual_seed(self.seed)
        return self._generators[key]


_ACTIVE: contextvars.ContextVar[SampleShard | None] = contextvars.ContextVar("sample_shard", default=None)


@contextlib.contextmanager
def sample_shard(shard: SampleShard | None) -> Iterator[None]:
    """Make the per-sample draws inside the block global-batch draws of `shard` (None: no-op)."""
    token = _ACTIVE.set(shard)
    try:
        yield
    finally:
        _ACTIVE.reset(token)


def per_sample(draw: Draw, n: int, device: torch.device | str | None = None) -> torch.Tensor:
    """`draw(n, None)` in one process; inside `sample_shard`, `draw(global n, generator)` keeping
    this rank's rows. `draw(k, gen)` must return k rows along dim 0 drawn from `gen` (None: the
    global generator) on `device`."""
    shard = _ACTIVE.get()
    if shard is None:
        return draw(n, None)
    total, rows = shard.rows(n)
    out = draw(total, shard.generator(device))
    return out[rows.to(out.device)]


__all__ = ["SampleShard", "sample_shard", "per_sample"]
