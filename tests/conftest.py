"""Test-wide settings: one torch thread (results repeat within a run whatever the machine's core
count, and a test run next to another job does not oversubscribe the cores) and headless MuJoCo."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)


@pytest.fixture
def short_episodes():
    """DMC episodes of 50 agent steps instead of 500, for tests of properties (determinism,
    seeding, bookkeeping) that do not need a whole episode."""
    from helpers import short_episodes as patch

    with patch() as length:
        yield length
