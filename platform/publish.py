"""Published results: a table a command wrote, with the command, the commit, the date and the
machine, kept in `results/` and copied verbatim into the README.

`python -m platform.sweep ... --publish results/default_sweep.md` and `python -m
platform.pipeline ... --publish results/<name>.md` write such a file after a successful run.
The README holds each file between `<!-- begin results/<name>.md -->` and `<!-- end ... -->`
markers; `python -m platform.publish` copies the files into those blocks, and a test fails
when a block and its file differ, so no README figure outlives the command that wrote it.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from pathlib import Path

import platform as std_platform
from platform.files import atomic_write_text
from platform.paths import PROJECT_ROOT

README = PROJECT_ROOT / "README.md"
BLOCK = re.compile(r"(<!-- begin (?P<path>results/[\w.-]+\.md) -->\n)(?P<body>.*?)(<!-- end (?P=path) -->)",
                   re.S)


def code_version(mark_dirty: bool = False) -> str:
    """The git commit of the checkout (`unknown` outside git); with `mark_dirty`, `+dirty`
    when tracked files have uncommitted changes."""
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], cwd=PROJECT_ROOT, capture_output=True,
                             text=True, timeout=10).stdout.strip()
        dirty = mark_dirty and subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"], cwd=PROJECT_ROOT,
            capture_output=True, text=True, timeout=10).stdout.strip()
        return (sha or "unknown") + ("+dirty" if sha and dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def cpu_model() -> str:
    """The CPU's model name (`/proc/cpuinfo` on Linux, else what the OS reports, else `unknown`)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return std_platform.processor() or "unknown"


def cpu_flags() -> set[str]:
    """The CPU's feature flags (`/proc/cpuinfo` on Linux; empty where it cannot be read)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                return set(line.split(":", 1)[1].split())
    except OSError:
        pass
    return set()


def torch_dispatch() -> str | None:
    """The vector ISA torch's CPU kernels dispatch to (`AVX512`, `AVX2`, `DEFAULT`; lowered by
    ATEN_CPU_CAPABILITY), or None without torch."""
    try:
        import torch

        return str(torch.backends.cpu.get_cpu_capability())
    except (ImportError, AttributeError):
        return None


def cpu_isa() -> str:
    """`AVX-512`, `AVX2` or `no AVX2` from the CPU's flags, with torch's dispatch when it runs
    lower than the hardware (`AVX-512, torch dispatch AVX2`): float rounding, hence one trained
    policy's results, follows the kernels that ran."""
    flags = cpu_flags()
    hardware = "AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags else "no AVX2" if flags else "unknown ISA"
    dispatch = torch_dispatch()
    same = {"AVX-512": "AVX512", "AVX2": "AVX2"}.get(hardware)
    if dispatch and same and dispatch != same:
        return f"{hardware}, torch dispatch {dispatch}"
    return hardware


def machine() -> str:
    """`2 cores (AMD EPYC, AVX-512), Linux x86_64, Python 3.11.7`: what the timing was measured on.
    The CPU and its vector ISA are named because one seed's results move with float rounding,
    which differs between CPUs and kernels."""
    return (f"{os.cpu_count()} cores ({cpu_model()}, {cpu_isa()}), {std_platform.system()} "
            f"{std_platform.machine()}, Python {std_platform.python_version()}")


def publish(dest: str | Path, title: str, body: str, command: str, wall_s: float | None) -> Path:
    """Write a published result: provenance lines, then `body` (markdown). `wall_s` None: the
    command measured no time of its own (it read earlier runs)."""
    dest = Path(dest)
    when = time.strftime("%Y-%m-%d", time.gmtime())
    took = f"; wall time {wall_s / 60:.1f} min" if wall_s is not None else ""
    text = (f"**{title}.** Written by `{command}` on {when}, commit `{code_version(mark_dirty=True)}`, "
            f"{machine()}{took}.\n\n{body.strip()}\n")
    atomic_write_text(dest, text)
    print(f"[publish] {dest}", flush=True)
    return dest


def command_line() -> str:
    """This process's command as a user would type it (`python -m platform.x ...`)."""
    args = list(sys.argv[1:])
    path = Path(sys.argv[0]).resolve()
    try:
        parts = path.relative_to(PROJECT_ROOT).with_suffix("").parts
    except ValueError:
        return " ".join([sys.argv[0], *args])
    module = ".".join(parts[:-1] if parts[-1] == "__main__" else parts)
    return " ".join(["python -m", module, *args])


def readme_blocks(readme: Path = README) -> dict[str, str]:
    """{results file: the README's copy of it}."""
    return {m["path"]: m["body"] for m in BLOCK.finditer(readme.read_text())}


def sync_readme(readme: Path = README) -> tuple[list[str], list[str]]:
    """Copy every published file into its README block; returns the blocks that changed and
    the files not written yet (their blocks stay as they are)."""
    text = readme.read_text()
    changed, missing = [], []

    def fill(m: re.Match) -> str:
        path = PROJECT_ROOT / m["path"]
        if not path.is_file():
            missing.append(m["path"])
            return m.group(0)
        body = path.read_text()
        if body != m["body"]:
            changed.append(m["path"])
        return m.group(1) + body + m.group(4)

    new = BLOCK.sub(fill, text)
    if new != text:
        atomic_write_text(readme, new)
    return changed, missing


if __name__ == "__main__":
    updated, absent = sync_readme()
    for name in updated:
        print(f"README: updated the block of {name}")
    for name in absent:
        print(f"README: {name} is not written yet (run the command named above its block)", file=sys.stderr)
    sys.exit(1 if absent else 0)
