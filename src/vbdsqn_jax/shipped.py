"""The configs shipped with the package: the paper's experiments, the quick start and
the smoke test, runnable by bare name from any directory.

    python -m vbdsqn_jax.sweep lunar        # the shipped lunar.yaml

They are written in one place, the repository's `configs/`; the package build copies
them into the package (`vbdsqn_jax/configs/`), and a source checkout or an editable
install reads the repository's own.
"""

from __future__ import annotations

import re
import textwrap
from importlib import resources
from pathlib import Path

_CHECKOUT = Path(__file__).resolve().parents[2]


def configs_dir() -> Path | None:
    """The directory of the shipped configs: the installed package's copy, else the
    source checkout's `configs/` (None when neither is there)."""
    packaged = Path(str(resources.files("vbdsqn_jax") / "configs"))
    if packaged.is_dir():
        return packaged
    checkout = _CHECKOUT / "configs"
    if checkout.is_dir() and (_CHECKOUT / "pyproject.toml").is_file():
        return checkout
    return None


def configs() -> dict[str, Path]:
    """Every shipped config by name (the file's stem), sorted by name."""
    root = configs_dir()
    return {p.stem: p for p in sorted(root.glob("*.yaml"), key=lambda p: p.stem)} if root else {}


def describe(path: Path) -> str:
    """A config's description: the first sentence of its leading comment (at most
    about 120 characters)."""
    words = []
    for line in path.read_text().splitlines():
        if not line.startswith("#"):
            break
        words.append(line.lstrip("#").strip())
    first = re.split(r"(?<=[.?!])\s+(?![0-9])", " ".join(words), maxsplit=1)[0]  # "Fig. 7" is no sentence end
    return textwrap.shorten(first, width=120, placeholder=" …")


def resolve(argument: str) -> Path | None:
    """The config file a sweep argument names: the file itself if it exists, else the
    shipped config of that bare name (no directory, no suffix). None when neither."""
    path = Path(argument)
    if path.is_file():
        return path
    if path.name == argument and not path.suffix:
        return configs().get(argument)
    return None
