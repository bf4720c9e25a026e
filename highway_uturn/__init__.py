"""The unprotected U-turn world on highway-env: ``gymnasium.make("uturn-v0")``.

Importing this package registers ``uturn-v0`` (idempotently). The environment module, and
with it highway-env and pygame, is imported only when the environment is made, so
``highway_uturn.constants`` and ``highway_uturn.kinematics`` stay cheap to import.
"""

from __future__ import annotations

import gymnasium

ENV_ID = "uturn-v0"


def register_envs() -> None:
    """Register ``uturn-v0`` with gymnasium unless it is registered already."""
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(id=ENV_ID, entry_point="highway_uturn.env:make_env")


register_envs()

__all__ = ["ENV_ID", "register_envs"]
