"""The one name rule for materials, runs, train groups, studies and experiments.

These names become DVC stage keys and words of ``dvc.yaml``'s commands
(``${item}``, ``${key}``, run by DVC in a shell), output paths that DVC
deletes before a stage runs (``processed/models/<group>/<run>``), git refs
(a sweep's experiment) and MLflow names. A *plain name* is 1 to
:data:`MAX_NAME_CHARS` characters of ``[A-Za-z0-9_-]`` that does not start
with ``-``: so no ``/`` or ``..`` (a path out of its folder), no dot at all
(DVC's ``-S`` splits keys on dots), no space or shell metacharacter, and not
an option. :func:`pipeline.core.config.check_name` raises the ConfigError
naming the key; the pre-``dvc repro`` check (:mod:`pipeline.tools.check_params`)
applies it to every name of ``params.yaml`` before DVC sees one.

No imports from the rest of the package: the config loader and the sweep both use it.
"""

from __future__ import annotations

import re

MAX_NAME_CHARS = 80  # git ref components may be longer; names also label tqdm bars and MLflow tags
NAME_RULE = f"1-{MAX_NAME_CHARS} characters of [A-Za-z0-9_-], not starting with '-'"
_NAME = re.compile(rf"[A-Za-z0-9_][A-Za-z0-9_-]{{0,{MAX_NAME_CHARS - 1}}}")


def is_plain_name(name: object) -> bool:
    """Whether ``name`` follows the rule (a ``str`` of ``[A-Za-z0-9_-]``, no leading ``-``, at most 80 characters)."""
    return isinstance(name, str) and _NAME.fullmatch(name) is not None
