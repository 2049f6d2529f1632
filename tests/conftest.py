"""Test-wide settings: a private cache folder, so tests never read or write the user's cache."""

from __future__ import annotations

import os
import tempfile

import matplotlib

matplotlib.use("Agg")
os.environ["SMG_CACHE_DIR"] = tempfile.mkdtemp(prefix="smg-test-cache-")
