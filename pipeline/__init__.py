"""The pipeline library (see docs/dataflow.md for the module map).

d3rlpy 2.8 imports the unmaintained ``gym`` package (for ``gym.spaces``),
whose ``__init__`` prints a multi-line "Gym has been unmaintained since
2022..." notice to stderr on every ``python -m stages.train``. That one
notice is dropped here, before anything imports gym, by removing the entry
for the installed gym version from ``gym_notices``' table: gym's own lookup
then finds nothing to print. No other warning is touched.
"""

from __future__ import annotations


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
