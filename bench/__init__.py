"""Benchmarks, one module each (``python -m bench.<name>``).

Every bench waits passively in OpenMP, as ``foldloop`` does (see ``foldloop/cli.py``): set here,
before any bench imports torch or runs a parallel simulator kernel, because OpenMP reads it once.
Spinning waits starve the working threads whenever another process holds a core: on this 2-core
machine at load 6-7, two crumples and flings (4 cm grid) on 2 simulator threads took 28-35 s wall
and 17-22 s CPU spinning, 6.3-6.7 s and 3.1-3.5 s waiting passively (1 thread: 7.1-9.3 s,
3.1-3.4 s). On a quiet machine the policy changes the CPU spent, not the wall time.
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
