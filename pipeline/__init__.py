"""The pipeline library (see docs/dataflow.md for the module map).

d3rlpy 2.8 imports the unmaintained ``gym`` package (for ``gym.spaces``),
whose ``__init__`` prints a multi-line "Gym has been unmaintained since
2022..." notice to stderr on every ``python -m stages.train``. That one
notice is dropped here, before anything imports gym, by removing the entry
for the installed gym version from ``gym_notices``' table: gym's own lookup
then finds nothing to print. No other warning is touched.

``model.d3`` files name the project's D2RL encoder type ``d2rl``, which
``d3rlpy.load_learnable`` finds only once :mod:`pipeline.train.networks` has
registered it. So that ``import pipeline`` alone is enough,

    import pipeline, d3rlpy
    algo = d3rlpy.load_learnable("processed/models/soft-8/soft-8x-sel-s1/model.d3")

the registration runs as soon as d3rlpy is imported, by whoever: at once if
it already is, else from a one-shot import hook (:class:`_D3rlpyHook`) that
runs d3rlpy's own import and then imports the networks. ``import pipeline``
itself never loads torch or d3rlpy: stages that do not train start as fast as
before (``python -X importtime -c "import pipeline"``, docs/benchmarks.md).
"""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import sys
from types import ModuleType
from typing import Any


def _drop_gym_notice() -> None:
    import sys
    from importlib import metadata

    if "gym" in sys.modules:
        return
    try:
        version = metadata.version("gym")
        import gym_notices.notices as gym_notices
    except (metadata.PackageNotFoundError, ImportError):
        return
    gym_notices.notices.pop(version, None)


_drop_gym_notice()


_NETWORKS = "pipeline.train.networks"


class _D3rlpyHook(importlib.abc.MetaPathFinder):
    """Finds ``d3rlpy`` as the normal path finder does, and registers the D2RL encoder after it has loaded."""

    def find_spec(self, fullname: str, path: Any = None, target: ModuleType | None = None) -> Any:
        if fullname != "d3rlpy":
            return None
        sys.meta_path.remove(self)  # one shot; also keeps the networks' own import of d3rlpy out of here
        spec = importlib.machinery.PathFinder.find_spec(fullname, path)
        if spec is None or spec.loader is None:
            return spec
        exec_module = spec.loader.exec_module

        def exec_then_register(module: ModuleType) -> None:
            exec_module(module)
            __import__(_NETWORKS)

        spec.loader.exec_module = exec_then_register  # type: ignore[method-assign]
        return spec


def _register_d2rl_on_d3rlpy_import() -> None:
    if "d3rlpy" in sys.modules:
        __import__(_NETWORKS)
    elif not any(isinstance(f, _D3rlpyHook) for f in sys.meta_path):
        sys.meta_path.insert(0, _D3rlpyHook())


_register_d2rl_on_d3rlpy_import()
