"""Multi-stage pipelines and their nightly schedule: `python -m platform.pipeline pipelines/<x>.yaml`.

spec.py parses the pipeline file, fingerprint.py decides what is unchanged, runner.py runs the
stages with stages.py's executors, compare.py and report.py are the nightly comparison and
report, schedule.py the cron/systemd entries, cli.py the command line.
"""
