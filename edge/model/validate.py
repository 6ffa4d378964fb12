"""The one way a setting says it is impossible: ``Invalid(field, message)``, raised from ``__post_init__``.

Pure Python. The model's settings (:mod:`edge.model.network`, :mod:`edge.model.sampling`) raise it
and so do the configuration sections built on them; :mod:`edge.typedconfig` turns the field into the
YAML key (``predictor.ddim_steps``) and names the file.
"""

from __future__ import annotations


class Invalid(ValueError):
    """``Invalid('ddim_steps', 'ddim_steps must be at least 1, got 0')``."""

    def __init__(self, field: str, message: str):
        self.field = field
        super().__init__(message)


def require(condition: bool, field: str, message: str) -> None:
    if not condition:
        raise Invalid(field, message)
