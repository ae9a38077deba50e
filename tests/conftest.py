"""Test set-up: `pipeline` is imported before anything loads torch (it sets OpenMP waits)."""

import pipeline  # noqa: F401
