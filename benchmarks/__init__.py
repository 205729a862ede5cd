"""Reproducible benchmarks of nopg-cli; each module runs with ``python -m benchmarks.NAME``."""

import nopg_cli  # noqa: F401  (first: it sets torch's OpenMP wait policy before torch loads)
