"""Fixtures shared across the suite."""

from __future__ import annotations

from pathlib import Path

import pytest


@pytest.fixture(scope="session")
def synth_root(tmp_path_factory) -> Path:
    """A tiny synthetic dataset in RAGNet's layout, generated once for the whole run."""
    from affgrasp_jax.config import SynthConfig, preset
    from affgrasp_jax.data.synthetic import generate

    root = tmp_path_factory.mktemp("synth")
    generate(preset(SynthConfig, "tiny"), root)
    return root
