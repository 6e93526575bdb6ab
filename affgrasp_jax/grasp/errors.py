"""The one error type of the grasp module."""

from __future__ import annotations

from affgrasp_jax.errors import InputError


class GraspError(InputError):
    """Input the grasp module cannot work with: a wrong shape, a bad pose, no valid depth, ..."""
