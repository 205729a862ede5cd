"""nopg-cli: learn controllers from a handful of demonstrations with NOPG."""

import os
from importlib.metadata import PackageNotFoundError, version

# torch's OpenMP threads busy-wait after each parallel op (libgomp's default: 300 000
# spins). A fit hands the second core to μ's solve on its own thread right after such ops
# (and did the same with numpy's top-k selection until a80d8ee), and the spinning took it
# back: at 10⁴ transitions that selection took 6.8–7.6 ms instead of 4.0–4.4 and an
# evaluation 37–39 ms instead of 30–34. 10 000 spins (well under a millisecond) keep that
# gain without making torch's own back-to-back small ops wait for sleeping threads (passive
# waiting cost 2–8 ms per update at 10³). libgomp reads this when torch loads it, so it
# must be set before the first ``import torch``; a wait policy or spin count the user set
# is kept.
if "OMP_WAIT_POLICY" not in os.environ:
    os.environ.setdefault("GOMP_SPINCOUNT", "10000")

try:
    __version__ = version("nopg-cli")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"

__all__ = ["__version__"]
