"""One thin script per ``dvc.yaml`` stage (``python -m stages.<name>``).

numpy picks its SIMD kernels by CPU at import; on a CPU with AVX-512 its float64
transcendental functions (sin, cos, exp, ...) round differently in the last bit
from the AVX2 ones, and such a bit can reach the physics. The stages keep numpy
on the AVX2 kernels everywhere, so a stage's output does not depend on whether
the CPU has AVX-512 (docs/rig.md, "Reproducibility"). Set
``NPY_DISABLE_CPU_FEATURES`` yourself (even to "") to override.
"""

import os

os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", "X86_V4 AVX512_ICL AVX512_SPR")
