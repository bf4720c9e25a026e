"""Where the shield's files live on disk: the cache directory of value functions and the
compiled kernel. A leaf module (standard library only), so that any module may import it."""

from __future__ import annotations

import os
from pathlib import Path

ENV_VAR = "DUALSHIELD_CACHE_DIR"  # overrides the XDG and home-directory defaults


def cache_directory(cache_dir: str | os.PathLike | None = None) -> Path:
    """The cache directory: ``cache_dir``, else ``$DUALSHIELD_CACHE_DIR``, else
    ``$XDG_CACHE_HOME/dualshield``, else ``~/.cache/dualshield``."""
    if cache_dir is not None:
        return Path(cache_dir).expanduser()
    if os.environ.get(ENV_VAR):
        return Path(os.environ[ENV_VAR]).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg).expanduser() if xdg else Path.home() / ".cache"
    return base / "dualshield"
