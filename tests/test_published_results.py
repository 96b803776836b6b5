"""Every figure in the README's results sections comes from a file in results/ that a named
command wrote (with its commit and date), copied verbatim: a stale copy fails here."""

from __future__ import annotations

import re

from platform.paths import PROJECT_ROOT
from platform.publish import README, readme_blocks

PROVENANCE = re.compile(r"Written by `python -m (platform|benchmarks)\.[\w.]+ [^`]+` on \d{4}-\d{2}-\d{2}, "
                        r"commit `[0-9a-f]{40}")


def test_readme_result_blocks_are_the_files_the_commands_wrote():
    blocks = readme_blocks(README)
    assert {"results/default_sweep.md", "results/reproduce_smoke.md"} <= set(blocks)
    for path, body in blocks.items():
        written = (PROJECT_ROOT / path).read_text()
        assert body == written, f"README's copy of {path} is stale: run `python -m platform.publish`"
        assert PROVENANCE.search(written), f"{path} does not say which command and commit wrote it"


def test_published_tables_state_n_and_intervals():
    for path in sorted((PROJECT_ROOT / "results").glob("*.md")):
        text = path.read_text()
        assert "95 %" in text and "n" in text and "±" not in text.split("\n\n", 1)[1], path


def test_a_published_header_names_the_cpus_vector_isa(tmp_path, monkeypatch):
    from platform import publish

    monkeypatch.setattr(publish, "cpu_flags", lambda: {"fpu", "avx2", "avx512f"})
    monkeypatch.setattr(publish, "torch_dispatch", lambda: "AVX512")
    out = publish.publish(tmp_path / "r.md", "T", "| a |", "python -m platform.sweep x", 60.0)
    assert ", AVX-512), " in out.read_text()  # "2 cores (<model>, AVX-512), Linux ..."
    monkeypatch.setattr(publish, "torch_dispatch", lambda: "AVX2")  # ATEN_CPU_CAPABILITY=avx2
    assert publish.cpu_isa() == "AVX-512, torch dispatch AVX2"
    monkeypatch.setattr(publish, "cpu_flags", lambda: {"fpu", "avx2"})
    assert publish.cpu_isa() == "AVX2"
    assert "AVX" in publish.cpu_isa.__doc__ and publish.cpu_isa() in publish.machine()
