"""The package's version: the one place it is written.

``pyproject.toml`` reads it from here (``[tool.setuptools.dynamic]``), so the
installed distribution's metadata, ``pendulum-mhe --version`` and
``pendulum_mhe.__version__`` cannot disagree.
"""

__all__ = ["__version__"]

__version__ = "0.1.0"
