"""What a model needs (:class:`ModelSpec`), and the model called in the calling thread (:class:`InProcessModel`).

Every model call of edge-predict is a callable ``model(observed [B, H, J, 3], hypotheses, previous, shift) ->
(hypotheses [B, K, F, J, 3], mean [B, F, J, 3], spread [B, F, J])`` in the model's frame (``spread``: the radius
holding 90% of the hypotheses, which the envelope calibrates): this one, a model in a process of its own
(:class:`~edge.runtime.host.HostedModel`) or in several (:class:`~edge.runtime.pool.PooledModel`), so
:class:`~edge.pipeline.predict_stage.PredictStage` cannot tell them apart (``envelope=False``: mean and spread
None, for a shard whose caller takes the envelope of the joined set).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from edge.model.calibration import spread
from edge.model.checkpoint import Checkpoint
from edge.model.predictor import MotionPredictor, SamplingConfig


@dataclass(frozen=True)
class ModelSpec:
    """What a model needs, in a form a child process can be handed (the checkpoint pickles with its tensors)."""

    checkpoint: Checkpoint
    sampling: SamplingConfig
    seed: int
    onnx: bytes | None = None  # the network exported (edge.model.backend.export) for the backends that run it
    # backend auto: the backend to serve on until measured (a swap: what the process chose for the model before)
    start_backend: str | None = None


class InProcessModel:
    """The model called in the calling thread (``predictor.process: false``, and inside a model process)."""

    def __init__(self, spec: ModelSpec):
        self.predictor = MotionPredictor(spec.checkpoint, spec.sampling, spec.onnx, spec.start_backend)
        self.generator = torch.Generator()
        self.generator.manual_seed(spec.seed)

    def __call__(self, observed: np.ndarray, hypotheses: int, previous: np.ndarray | None = None, shift=0,
                 envelope: bool = True):
        hyps = self.predictor.predict(observed, hypotheses, self.generator, previous=previous, shift=shift)
        return (hyps, *spread(hyps)) if envelope else (hyps, None, None)

    def close(self) -> None:
        pass
