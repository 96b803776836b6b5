"""Project orchestration package; also re-exports the stdlib `platform` module it shadows.

Run from the repo root (`python -m platform.<cmd>`): this folder then shadows the stdlib
module, which torch, ray, mlflow and pytest all call (`platform.system()`, ...). So we load
the stdlib file under the name `platform` and copy its public names here (docs/environment.md,
"The stdlib platform name").
"""

import importlib.util as _ilu
import sysconfig as _sysconfig

_spec = _ilu.spec_from_file_location(
    "platform", _sysconfig.get_paths()["stdlib"] + "/platform.py"
)
_stdlib = _ilu.module_from_spec(_spec)
_spec.loader.exec_module(_stdlib)
globals().update({k: v for k, v in vars(_stdlib).items() if not k.startswith("__")})
