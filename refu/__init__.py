"""refu: single-image 3D human reconstruction after ReFu (ACM MM 2022), in PyTorch.

Importing ``refu`` before ``torch`` sets OpenMP's wait policy to passive (``OMP_WAIT_POLICY=PASSIVE``)
unless the environment already names one. With OpenMP's default (active, spinning) wait, torch's idle
threads keep the cores busy between parallel regions; when anything else needs those cores (the viewer's
workers, a data loader, another job) two-thread runs were 4-30x slower than one thread on this 2-core CPU
(a 128^2 cached frame: 1357 ms against 39 ms). libgomp reads the variable once, when torch loads it, so a
program that imports torch first keeps the active policy: set the variable yourself there.
"""

import os
import sys

if "torch" not in sys.modules:
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
