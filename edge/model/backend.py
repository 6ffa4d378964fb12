"""Where the network runs: eager torch, the same weights exported to ONNX and run by ONNX Runtime
(``predictor.backend: onnxruntime``), or both, the faster measured on this machine serving (``auto``, the
edge's default, so also in ``bench/pipeline.py`` and ``bench/calibration.py``, which run edge-predict;
``trainer eval`` and ``bench/model_call.py`` run torch unless told). The samplers call ``net(x_t, t, condition)`` and ``net.embed_observation(...)`` and cannot
tell the difference: the outputs agree to float rounding (``tests/test_model.py``).

Which is faster depends on the CPU, so it is measured, not assumed: ONNX Runtime multiplies matrices with
kernels of its own, torch with the BLAS it was built with (MKL on x86), and which of the two is faster for the
network's small products differs from one CPU to the next (``python -m bench.model_call`` compares them).
``auto`` (:class:`FasterNetwork`) times both on the calls it serves.

The export (:func:`export`; nothing written to disk) holds the GIL for its whole duration, longer the first
time in a process (importing ``onnx``), so it is made where it costs no prediction: ``edge-predict`` makes it
in its own process at start-up, while the model processes start, and for a swap in a process of its own at
a lower priority (``edge.runtime.export.export_beside``), and hands the bytes to the model processes, which
only open a session on them; with ``predictor.process: false`` edge-predict exports the same way and hands
the bytes to its own model (a swap's export beside it too). ``trainer eval --backend`` exports in its own
process, holding its GIL for the export's duration.
The batch axis is dynamic, so one session serves every number of tracks per call.
"""

from __future__ import annotations

import io
import logging
import math
import time
import warnings

import numpy as np
import torch

log = logging.getLogger(__name__)


class _Forward(torch.nn.Module):
    def __init__(self, net: torch.nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x_t, t, condition):
        return self.net(x_t, t, condition)


def export(net: torch.nn.Module) -> bytes:
    """``net``'s forward as an ONNX model (opset 17, the batch axis dynamic). Needs the ``onnx`` package."""
    cfg = net.cfg
    rows = (cfg.dct_rows + 1, cfg.width) if cfg.condition_rows else (cfg.width,)
    example = (torch.zeros(2, cfg.dct_rows, cfg.features), torch.full((1,), cfg.diffusion_steps - 1),
               torch.zeros(2, *rows))
    buffer = io.BytesIO()
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the exporter's notes on traced constants (t is an input here)
        torch.onnx.export(_Forward(net.eval()), example, buffer, input_names=["x_t", "t", "condition"],
                          output_names=["out"], dynamo=False, opset_version=17,
                          dynamic_axes={"x_t": {0: "batch"}, "condition": {0: "batch"}, "out": {0: "batch"}})
    return buffer.getvalue()


class OnnxRuntimeNetwork(torch.nn.Module):
    """``net``'s forward run by an ONNX Runtime CPU session with ``threads`` threads, on ``model`` (the bytes
    :func:`export` made of ``net``; none: exported here)."""

    def __init__(self, net: torch.nn.Module, threads: int, model: bytes | None = None):
        super().__init__()
        import onnxruntime as ort

        self.net = net.eval()
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # its workers must not spin between calls: torch's own threads run the sampler's other steps then
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(model or export(self.net), options, providers=["CPUExecutionProvider"])

    def embed_observation(self, *args, **kwargs):
        return self.net.embed_observation(*args, **kwargs)

    def forward(self, x_t, t, condition):
        t = torch.as_tensor(t).reshape(-1)[:1].to(torch.int64)
        out = self.session.run(None, {"x_t": x_t.detach().numpy().astype(np.float32, copy=False),
                                      "t": t.numpy(), "condition": condition.detach().numpy()})[0]
        return torch.from_numpy(out)


class FasterNetwork(torch.nn.Module):
    """``backend: auto``: the same network on two backends (``nets``, by name, the incumbent first; the same
    outputs to float rounding), every call served by the one measured faster on this machine.

    The backends are compared in pairs of calls: a call on one, then the next call of the same number of
    samples on the other (which opens a pair alternates), so both see the machine of the same moment, and
    one whose speed drifts over seconds is compared fairly. After ``TRIALS`` pairs, the ratio of the
    challenger's fastest call to the serving one's, per number of samples (weighed by its pairs), decides:
    the challenger serves if it is at most ``MARGIN``. The fastest, because what else runs on the cores
    (edge-predict's own threads, the other model process) only ever adds to a call, and pulls a median of
    the pairs' ratios toward 1 whatever the backends' own speeds. Every ``PROBE_S``, ``PROBE_PAIRS`` pairs
    are timed again, so a change of the machine (another load, a throttled clock) is followed, for a few
    calls on the slower backend a minute. A backend's first call of a number of samples is not timed (ONNX
    Runtime plans its memory for a new shape then). :attr:`choice` is the serving backend (None until the
    first comparison ends), :attr:`note` what it was chosen on, :attr:`changes` the switches after the first
    choice.

    ``start``: the backend to serve on from the first call, as if already chosen (a model swapped into a
    model process starts on what that process measured for the model it replaces, so that a swap adds no
    comparison, and none of its first calls, to the serving calls; it is measured again after ``PROBE_S``)."""

    TRIALS = 15
    PROBE_PAIRS = 5
    PROBE_S = 30.0
    MARGIN = 0.95

    def __init__(self, nets: dict[str, torch.nn.Module], clock=time.monotonic, timer=time.perf_counter,
                 start: str | None = None):
        super().__init__()
        if len(nets) != 2:
            raise ValueError(f"FasterNetwork compares two backends, got {list(nets)}")
        self.nets = torch.nn.ModuleDict(nets)
        self.names = list(nets)
        self._clock, self._timer = clock, timer
        self.choice: str | None = None
        self.note = "not measured yet"
        self.changes = 0
        self._serving = self.names[0]
        self._comparing, self._probe_at = True, math.inf
        self._pairs: dict[int, list[tuple[float, float]]] = {}  # samples -> (challenger's, serving's seconds)
        self._half: dict[int, tuple[str, float]] = {}  # samples -> the first call of a pair under way
        self._opens = 0  # which backend opens the next pair
        self._seen: set[tuple[str, int]] = set()  # (backend, samples) called before
        if start is not None:
            if start not in self.names:
                raise ValueError(f"start must be one of {self.names}, got {start!r}")
            self.choice = self._serving = start
            self.note = "the choice of the model it replaced, measured again within a probe period"
            # the probe is due PROBE_S after the first call, not the load (a swap's gate may run long): None
            self._comparing, self._probe_at = False, None

    def embed_observation(self, *args, **kwargs):
        return self.nets[self.names[0]].embed_observation(*args, **kwargs)

    def forward(self, x_t, t, condition):
        if self._probe_at is None:
            self._probe_at = self._clock() + self.PROBE_S
        key = len(x_t)
        name = self._next(key)
        t0 = self._timer()
        out = self.nets[name](x_t, t, condition)
        self._record(key, name, self._timer() - t0)
        return out

    def _other(self, name: str) -> str:
        return self.names[1 - self.names.index(name)]

    def _next(self, key: int) -> str:
        if not self._comparing and self._clock() >= self._probe_at:
            self._comparing, self._pairs, self._half = True, {}, {}
        if not self._comparing:
            return self._serving
        if key in self._half:
            return self._other(self._half[key][0])
        self._opens = 1 - self._opens
        return self.names[1 - self._opens]

    def _record(self, key: int, name: str, seconds: float) -> None:
        if not self._comparing:
            return
        if (name, key) not in self._seen:
            self._seen.add((name, key))
            return
        half = self._half.pop(key, None)
        if half is None or half[0] == name:
            self._half[key] = (name, seconds)
            return
        times = {name: seconds, half[0]: half[1]}
        challenger = self._other(self._serving)
        self._pairs.setdefault(key, []).append((times[challenger], times[self._serving]))
        needed = self.TRIALS if self.choice is None else self.PROBE_PAIRS
        if sum(len(v) for v in self._pairs.values()) < needed:
            return
        ratio = float(np.average([min(c for c, _ in v) / max(min(s for _, s in v), 1e-9) for v in self._pairs.values()],
                                 weights=[len(v) for v in self._pairs.values()]))
        said = f"fastest of {needed} pairs of calls side by side"
        if ratio <= self.MARGIN:
            self.changes += self.choice is not None
            self.choice = self._serving = challenger
            self.note = f"its calls took {ratio:.2f}x {self._other(challenger)}'s, {said}"
            log.info("network backend: %s (%s)", self.choice, self.note)
        elif self.choice is None:
            self.choice = self._serving
            self.note = f"{challenger}'s calls took {ratio:.2f}x its, {said}"
            log.info("network backend: %s (%s)", self.choice, self.note)
        self._comparing, self._half = False, {}
        self._probe_at = self._clock() + self.PROBE_S
