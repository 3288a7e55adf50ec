"""Shared test setup: a persistent compilation cache and a repo-local airway cache."""

import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("JAXBRONCHO_CACHE", str(ROOT / ".cache" / "jaxbroncho"))

import jax  # noqa: E402

jax.config.update("jax_compilation_cache_dir", str(ROOT / ".cache" / "jax"))
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
