"""The table configs shipped with the package (``config/*.yaml`` in the source tree), found through
:mod:`importlib.resources`, so that an installed (non-editable) package finds them too."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["CONFIG_NAMES", "DEFAULT_CONFIG", "config_path"]

_PACKAGE = resources.files("amb_model") / "config"
CONFIG_NAMES = tuple(sorted(p.name[:-5] for p in _PACKAGE.iterdir() if p.name.endswith(".yaml")))


def config_path(name: str | Path) -> Path:
    """Path of a table config: a shipped one by name (``"rtp1"``, ``"rtp2.yaml"``) or any existing
    file path. Raises FileNotFoundError naming the shipped configs."""
    path = Path(name)
    if path.is_file():
        return path
    stem = path.name.removesuffix(".yaml")
    if stem in CONFIG_NAMES and str(path.parent) in (".", "config"):
        return Path(str(_PACKAGE / f"{stem}.yaml"))
    raise FileNotFoundError(f"table config {str(name)!r}: no such file, and not one of the "
                            f"shipped configs ({', '.join(CONFIG_NAMES)})")


DEFAULT_CONFIG = config_path("rtp1")
