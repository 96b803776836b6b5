"""Ablation sweeps on Ray Tune + Optuna: `python -m platform.sweep sweeps/<x>.yaml`.

spec.py parses the sweep file, trials.py resolves and runs each trial, search.py feeds Tune,
callback.py mirrors trials into MLflow, results.py builds the table, driver.py runs it all.
"""
