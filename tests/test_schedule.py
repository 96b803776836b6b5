"""Scheduling with the real crontab: install, list and remove an entry; other entries survive."""

import os
import shutil

import pytest
import yaml

from platform.config import ConfigError

needs_crontab = pytest.mark.skipif(shutil.which("crontab") is None,
                                   reason="crontab not installed (apt-get install cron)")


@needs_crontab
def test_schedule_installs_lists_and_removes_a_real_cron_entry(tmp_path, capsys):
    from platform.pipeline import schedule
    from platform.pipeline.cli import main

    name = f"sched_test_{os.getpid()}"
    path = tmp_path / "p.yaml"
    path.write_text(yaml.safe_dump({"name": name, "stages": [
        {"name": "t", "kind": "train", "config": "configs/playtable_smoke.yaml"}]}))
    before = schedule.read_crontab()
    try:
        assert main(["schedule", str(path), "--at", "02:30", "--tracking-uri", "http://127.0.0.1:5000"]) == 0
        crontab = schedule.read_crontab()
        (line,) = [raw for raw in crontab.splitlines() if raw.endswith(f"# mdt-pipeline:{name}")]
        assert line.startswith("30 2 * * * cd ")
        assert f"-m platform.pipeline {path} --tracking-uri http://127.0.0.1:5000" in line
        assert crontab.startswith(before)  # what was there before is kept
        capsys.readouterr()
        assert main(["schedule", "--list"]) == 0
        assert f"{name}: 30 2 * * *" in capsys.readouterr().out
        # installing again replaces the entry instead of adding a second one
        assert main(["schedule", str(path), "--at", "03:00"]) == 0
        assert schedule.read_crontab().count(f"# mdt-pipeline:{name}") == 1
        assert "0 3 * * * cd " in schedule.entries()[name]
        assert main(["schedule", "--remove", name]) == 0
        assert name not in schedule.read_crontab()
        assert schedule.read_crontab() == before
        assert main(["schedule", "--remove", name]) == 1
    finally:
        schedule.remove(name)


def test_bad_time_is_refused_before_touching_crontab(tmp_path, capsys):
    from platform.pipeline.cli import main
    from platform.pipeline.schedule import parse_at

    with pytest.raises(ConfigError, match="expected HH:MM"):
        parse_at("25:00")
    assert main(["schedule", "pipelines/nightly.yaml", "--at", "2am"]) == 2
    assert "--at '2am'" in capsys.readouterr().err


def test_systemd_units_match_the_cron_command(tmp_path):
    from platform.pipeline.cli import main

    assert main(["schedule", "pipelines/nightly.yaml", "--at", "02:00", "--systemd", str(tmp_path)]) == 0
    timer = (tmp_path / "mdt-pipeline-nightly.timer").read_text()
    service = (tmp_path / "mdt-pipeline-nightly.service").read_text()
    assert "OnCalendar=*-*-* 02:00:00" in timer and "Unit=mdt-pipeline-nightly.service" in timer
    assert "Type=oneshot" in service and "-m platform.pipeline" in service and "nightly.yaml" in service
