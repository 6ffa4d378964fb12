"""Positions between the cell's frame and the model's: the up axes' rotation, exact and cheap."""

from __future__ import annotations

import numpy as np

class CellRotation:
    """The one place that turns positions between the cell's frame and the model's (90 degrees about the
    remaining axis when their up axes differ; the identity, at no cost, when they agree)."""

    def __init__(self, cell_up: str, model_up: str):
        self.matrix = up_rotation(cell_up, model_up)
        if self.matrix is not None:  # a signed permutation of the axes: a gather and a sign, exact in x's dtype
            R = self.matrix  # (x @ R)[..., j] = x[..., i] R[i, j] for the one i where R[i, j] != 0
            self._to_cell = (np.abs(R).argmax(axis=0), R.sum(axis=0))
            self._to_model = (np.abs(R).argmax(axis=1), R.sum(axis=1))

    def to_model(self, x: np.ndarray) -> np.ndarray:
        """``x @ matrix.T`` (the identity when the up axes agree), in ``x``'s dtype."""
        return x if self.matrix is None else _signed_take(x, *self._to_model)

    def to_cell(self, x: np.ndarray) -> np.ndarray:
        """``x @ matrix``: a prediction's ~1 MB of hypotheses in a gather, not a float64 product per point."""
        return x if self.matrix is None else _signed_take(x, *self._to_cell)


def _signed_take(x: np.ndarray, take: np.ndarray, sign: np.ndarray) -> np.ndarray:
    out = x[..., take]
    out *= sign.astype(out.dtype)
    return out


def up_rotation(cell_up: str, model_up: str) -> np.ndarray | None:
    """The 90-degree rotation about the third axis that takes the cell's up axis to the model's (None if equal)."""
    if cell_up == model_up:
        return None
    a, b = "xyz".index(cell_up), "xyz".index(model_up)
    R = np.zeros((3, 3))
    R[3 - a - b, 3 - a - b] = 1.0
    R[b, a], R[a, b] = 1.0, -1.0  # e_a -> e_b, e_b -> -e_a: a proper rotation (det +1)
    return R
