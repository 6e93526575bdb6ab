"""Fixtures of the grasp tests: the loop reference and the analytic scenes, loaded by path."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"grasp_tests_{name}", Path(__file__).with_name(f"{name}.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def reference():
    return _load("reference")


@pytest.fixture(scope="session")
def scenes():
    return _load("scenes")


@pytest.fixture(scope="session")
def mug_scene(scenes):
    return scenes.mug()
