"""The benchmark registry: one entry per benchmark, looked up by `data.benchmark` and
`eval.benchmark` instead of branching on names.

An entry bundles what a benchmark brings: how its dataset comes to exist (`prepare`, e.g. the
play table collects one), its reader (`dataset`), the config fields it derives (`finalize`),
its evaluation protocol (`evaluate`, an environment factory inside) and the names of its
metrics. Parts a benchmark lacks stay None: `calvin_env` has no training data (it evaluates
policies trained on CALVIN data), a dataset-only benchmark has no protocol.

Adding a benchmark: one folder (its config section dataclass, reader, env, protocol and a
`Benchmark(...)` entry) and one line in `platform/benchmarks/registry.py`; see the README,
"Adding a benchmark". Code outside the package can `register()` an entry at run time.
"""

from platform.benchmarks.base import Benchmark, Metrics, with_model_window
from platform.benchmarks.registry import (
    check_eval,
    check_model_paths,
    data_benchmark,
    dataset,
    eval_benchmark,
    finalize,
    get,
    metrics,
    names,
    prepare,
    register,
    units,
    unregister,
)

__all__ = ["Benchmark", "Metrics", "check_eval", "check_model_paths", "register", "unregister", "names",
           "get", "data_benchmark", "eval_benchmark", "finalize", "metrics", "prepare", "dataset", "units",
           "with_model_window"]
