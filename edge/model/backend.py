"""Where the network runs: eager torch (the default), or the same weights exported to ONNX and run by ONNX
Runtime (``predictor.backend: onnxruntime``, ``pip install '.[onnx]'``). The samplers call
``net(x_t, t, condition)`` and ``net.embed_observation(...)`` and cannot tell the difference. In the
edge process ONNX Runtime's win is the GIL: one session call runs the whole network in C++, where eager
torch returns to Python between ~100 small ops, each a chance to wait for the ingest thread. Its cost: the
export takes ~2 s of Python, holding the GIL, so a hot swap to an exported model stalls predictions that
long (tests/test_swap.py caught a 0.66 s gap), which is why it is not the default.

The export happens at start-up from the loaded checkpoint (a second or two, nothing written to disk);
the batch axis is dynamic, so one session serves every number of tracks per call.
"""

from __future__ import annotations

import io
import warnings

import numpy as np
import torch

class _Forward(torch.nn.Module):
    def __init__(self, net: torch.nn.Module):
        super().__init__()
        self.net = net

    def forward(self, x_t, t, condition):
        return self.net(x_t, t, condition)


class OnnxRuntimeNetwork(torch.nn.Module):
    """``net``'s forward exported to ONNX and run by an ONNX Runtime CPU session with ``threads`` threads."""

    def __init__(self, net: torch.nn.Module, threads: int):
        super().__init__()
        import onnxruntime as ort

        self.net = net.eval()
        cfg = net.cfg
        rows = (cfg.dct_rows + 1, cfg.width) if cfg.condition_rows else (cfg.width,)
        example = (torch.zeros(2, cfg.dct_rows, cfg.features), torch.full((1,), cfg.diffusion_steps - 1),
                   torch.zeros(2, *rows))
        buffer = io.BytesIO()
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the exporter's notes on traced constants (t is an input here)
            torch.onnx.export(_Forward(self.net), example, buffer, input_names=["x_t", "t", "condition"],
                              output_names=["out"], dynamo=False, opset_version=17,
                              dynamic_axes={"x_t": {0: "batch"}, "condition": {0: "batch"}, "out": {0: "batch"}})
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = threads, 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        # its workers must not spin between calls: torch's own threads run the sampler's other steps then
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        self.session = ort.InferenceSession(buffer.getvalue(), options, providers=["CPUExecutionProvider"])

    def embed_observation(self, *args, **kwargs):
        return self.net.embed_observation(*args, **kwargs)

    def forward(self, x_t, t, condition):
        t = torch.as_tensor(t).reshape(-1)[:1].to(torch.int64)
        out = self.session.run(None, {"x_t": x_t.detach().numpy().astype(np.float32, copy=False),
                                      "t": t.numpy(), "condition": condition.detach().numpy()})[0]
        return torch.from_numpy(out)
