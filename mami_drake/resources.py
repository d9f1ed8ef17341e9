"""Where the shipped models live, from a source checkout or an installed wheel."""

from __future__ import annotations

from importlib import resources
from pathlib import Path

__all__ = ["models_dir"]


def models_dir() -> Path:
    """The folder holding ``package.xml`` and the model files, from a wheel or a checkout.

    An installed wheel carries the models as ``mami_drake/models`` (pyproject.toml maps
    the top-level ``models/`` there). The package's own folder is tried first: next to an
    installed package, ``parents[1] / "models"`` is ``site-packages/models``, which
    belongs to no one.

    Raises:
        FileNotFoundError: neither place holds ``package.xml``.
    """
    installed = Path(str(resources.files("mami_drake") / "models"))
    if (installed / "package.xml").is_file():
        return installed
    checkout = Path(__file__).resolve().parents[1] / "models"
    if (checkout / "package.xml").is_file():
        return checkout
    raise FileNotFoundError(
        f"cannot find the mami_drake models: neither {checkout} nor {installed} holds package.xml"
    )
