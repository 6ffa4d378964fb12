import logging
import time

import numpy as np
import pytest
import torch

from edge.model.checkpoint import Checkpoint, CheckpointError, load_checkpoint, save_checkpoint
from edge.model.diffusion import NoiseSchedule, diffusion_loss
from edge.model.motion import Normalisation, Skeleton, from_features, to_features
from edge.model.network import ModelConfig, TransFusion
from edge.model.predictor import MotionPredictor, SamplingConfig

SKELETON = Skeleton(("Hip", "LHip", "RHip", "Spine"), (-1, 0, 0, 0))


def small(**kw):
    base = dict(observed=5, horizon=10, dct_rows=8, features=12, width=32, heads=4, depth=5, ff_width=64, dropout=0.0)
    return ModelConfig(**(base | kw))


def test_network_structure_and_zero_output():
    cfg = small()
    net = TransFusion(cfg)
    assert len(net.blocks) == 5 and len(net.long_skips) == 2  # first half -> mirrored second half
    out = net(torch.randn(3, 8, 12), torch.tensor([10, 20, 30]), net.embed_observation(torch.randn(3, 8, 12)))
    assert out.shape == (3, 8, 12)
    assert torch.count_nonzero(out) == 0  # zero-initialised output projection
    net.motion_out.weight.data.normal_()
    cond = net.embed_observation(torch.randn(1, 8, 12))
    a = net(torch.randn(3, 8, 12), torch.tensor([5]), cond)
    assert a.shape == (3, 8, 12) and torch.count_nonzero(a) > 0


def test_attention_is_torchs_softmax_attention():
    """The block's attention, written out for few tokens, computes what torch's fused kernel does."""
    import torch.nn.functional as F

    from edge.model.network import attention

    q, k, v = torch.randn(3, 5, 8, 21, 16).unbind(0)
    torch.testing.assert_close(attention(q, k, v), F.scaled_dot_product_attention(q, k, v), atol=1e-5, rtol=1e-5)
    torch.manual_seed(0)
    dropped = attention(q, k, v, dropout=0.5)  # training: a different result, still finite
    assert dropped.shape == q.shape and torch.isfinite(dropped).all()
    assert not torch.allclose(dropped, attention(q, k, v))


def test_paper_size_parameter_count():
    """The paper's Human3.6M network: 9 layers, width 512, about 20M parameters."""
    n = sum(p.numel() for p in TransFusion(ModelConfig()).parameters())
    assert 18e6 < n < 23e6, n


def test_config_validation():
    with pytest.raises(ValueError, match="divisible"):
        small(width=30, heads=4)
    with pytest.raises(ValueError, match="prediction"):
        small(prediction="score")


@pytest.mark.parametrize("coordinates", ["root_relative", "global"])
def test_features_round_trip(coordinates):
    pos = np.random.default_rng(0).normal(size=(2, 15, 4, 3)).astype(np.float32)
    feats, anchor = to_features(pos, 5, coordinates)
    back = from_features(feats, anchor, coordinates)
    if coordinates == "global":
        np.testing.assert_allclose(back, pos, atol=1e-5)
    else:  # the root is not modelled: it stays at the anchor, the pose is exact
        np.testing.assert_allclose(back - back[..., :1, :], pos - pos[..., :1, :], atol=1e-5)


def test_mirror_pairs_from_names():
    s = Skeleton(("Hip", "RHip", "LHip", "LeftArm", "RightArm", "spine", "l_knee", "r_knee"),
                 (-1, 0, 0, 0, 0, 0, 0, 0))
    assert s.mirror_permutation().tolist() == [0, 2, 1, 4, 3, 5, 7, 6]


def _checkpoint(cfg=None):
    cfg = cfg or small()
    net = TransFusion(cfg)
    return Checkpoint(cfg, SKELETON, 50.0, "global", Normalisation.identity(cfg.features), net.state_dict(),
                      {"sampling": {"ddim_steps": 3}})


def test_checkpoint_round_trip(tmp_path):
    ckpt = _checkpoint()
    ckpt.target, ckpt.heading = "residual", "canonical"
    ckpt.condition_normalisation = Normalisation(np.full(12, 0.5, np.float32), np.full(12, 2.0, np.float32))
    save_checkpoint(tmp_path / "m.safetensors", ckpt)
    back = load_checkpoint(tmp_path / "m.safetensors")
    assert back.model == ckpt.model and back.skeleton == ckpt.skeleton and back.rate == 50.0
    assert back.info == ckpt.info and back.target == "residual" and back.heading == "canonical"
    np.testing.assert_array_equal(back.condition_normalisation.std, 2.0)
    for k, v in ckpt.state.items():
        assert torch.equal(back.state[k], v)
    assert SamplingConfig.for_checkpoint(back).ddim_steps == 3
    assert not list(tmp_path.glob("*.tmp"))


def test_corrupt_checkpoint_fails_clearly(tmp_path):
    path = tmp_path / "m.safetensors"
    save_checkpoint(path, _checkpoint())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="m.safetensors.*truncated or corrupt"):
        load_checkpoint(path)
    path.write_bytes(b"\x00" * 100)
    with pytest.raises(CheckpointError, match="m.safetensors"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.safetensors")


def test_mismatched_checkpoint_fails_clearly(tmp_path):
    ckpt = _checkpoint()
    ckpt.state = TransFusion(small(width=64)).state_dict()  # weights of another width
    save_checkpoint(tmp_path / "m.safetensors", ckpt)
    with pytest.raises(CheckpointError, match="do not match"):
        load_checkpoint(tmp_path / "m.safetensors")
    bad = _checkpoint(small(features=9))  # 9 features cannot be a 4-joint global skeleton
    save_checkpoint(tmp_path / "b.safetensors", bad)
    with pytest.raises(CheckpointError, match="needs 12"):
        load_checkpoint(tmp_path / "b.safetensors")


@pytest.mark.e2e
@pytest.mark.parametrize("target", ["window", "residual"])
def test_tiny_model_overfits_one_clip(sample_dataset, target):
    """A tiny TransFusion learns one real window: loss falls by 10x and its sample follows the truth."""
    from trainer.train import BatchMaker

    clip = sample_dataset.clips["S35"]["35_02"][:60]  # walking, 1.2 s
    skeleton = sample_dataset.skeleton
    cfg = ModelConfig(observed=20, horizon=40, dct_rows=15, features=51, width=64, heads=4, depth=3, ff_width=128,
                      dropout=0.0, prediction="x0")
    maker = BatchMaker(cfg, "global", Normalisation.identity(51), target=target)
    x0, obs = maker(clip[None].repeat(32, 0))
    torch.manual_seed(0)
    net = TransFusion(cfg)
    opt = torch.optim.Adam(net.parameters(), lr=2e-3)
    schedule = NoiseSchedule()
    gen = torch.Generator().manual_seed(0)
    losses = []
    for i in range(400):
        loss = diffusion_loss(net, schedule, x0, obs, "x0", 0.0, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-20:]) < 0.1 * np.mean(losses[:20])
    ckpt = Checkpoint(cfg, skeleton, 50.0, "global", Normalisation.identity(51), net.state_dict(), target=target)
    predictor = MotionPredictor(ckpt, SamplingConfig(ddim_steps=10))
    hyps = predictor.predict(clip[None, :20], 4, torch.Generator().manual_seed(0))
    err = np.linalg.norm(hyps[0] - clip[None, 20:], axis=-1).mean()
    still = np.linalg.norm(clip[None, 19:20] - clip[20:], axis=-1).mean()
    assert err < 0.5 * still, (err, still)


def test_canonical_heading_turns_windows_to_face_one_way(sample_dataset):
    from edge.model.motion import canonicalise
    from trainer.data.dataset import augment

    sk = sample_dataset.skeleton
    w = augment(np.repeat(sample_dataset.clips["S35"]["35_02"][None, :40], 4, 0), sk, np.random.default_rng(0),
                mirror=False)  # four headings
    rotated, R = canonicalise(w, 20, sk)
    right, left = sk.hip_pair()
    hips = rotated[:, 19, left] - rotated[:, 19, right]
    assert np.allclose(hips[:, 2], 0, atol=1e-5) and (hips[:, 0] > 0).all()  # along +x, whatever the heading
    np.testing.assert_allclose(rotated, rotated[:1].repeat(4, 0), atol=1e-4)  # the four become one
    np.testing.assert_allclose(rotated @ R[:, None], w, atol=1e-5)  # and it is undone exactly
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)


def test_predictor_with_canonical_heading_is_rotation_equivariant(tmp_path):
    """Turning the observation turns the hypotheses the same way (the same noise gives the same motion)."""
    from edge.model.motion import canonicalise

    sk = Skeleton(("Hip", "RHip", "LHip", "Spine"), (-1, 0, 0, 0))
    cfg = small()
    torch.manual_seed(0)
    net = TransFusion(cfg)
    net.motion_out.weight.data.normal_(std=0.1)
    ckpt = Checkpoint(cfg, sk, 50.0, "global", Normalisation.identity(12), net.state_dict(), {}, "canonical")
    p = MotionPredictor(ckpt, SamplingConfig(ddim_steps=3))
    rng = np.random.default_rng(0)
    obs = rng.normal(0, 0.2, (1, 5, 4, 3)).astype(np.float32)
    turn, _ = canonicalise(obs, 5, sk)  # some rotation about y
    a = p.predict(obs, 3, torch.Generator().manual_seed(1))
    b = p.predict(turn, 3, torch.Generator().manual_seed(1))
    _, R = canonicalise(obs, 5, sk)
    np.testing.assert_allclose(a @ R[0].T, b, atol=1e-4)


def test_condition_rows_variant_conditions_every_motion_token():
    cfg = small(condition_rows=True)
    net = TransFusion(cfg)
    net.motion_out.weight.data.normal_()
    obs = torch.randn(2, 8, 12)
    cond = net.embed_observation(obs)
    assert cond.shape == (2, 1 + 8, 32)
    x = torch.randn(2, 8, 12)
    a = net(x, torch.tensor([5]), cond)
    b = net(x, torch.tensor([5]), net.embed_observation(obs, torch.zeros(2)))  # dropped (classifier-free)
    assert not torch.allclose(a, b)
    assert torch.count_nonzero(net.embed_observation(obs, torch.zeros(2))) == 0


def test_onnxruntime_backend_predicts_what_torch_predicts(tiny_checkpoint):
    """The same weights exported to ONNX at start-up: the same hypotheses to float precision, any batch."""
    from edge.model.checkpoint import load_checkpoint
    from edge.model.predictor import MotionPredictor, SamplingConfig

    ckpt = load_checkpoint(tiny_checkpoint)
    eager = MotionPredictor(ckpt, SamplingConfig.for_checkpoint(ckpt))
    onnx = MotionPredictor(ckpt, SamplingConfig.for_checkpoint(ckpt, backend="onnxruntime"))
    auto = MotionPredictor(ckpt, SamplingConfig.for_checkpoint(ckpt, backend="auto"))
    assert type(onnx.net.net).__name__ == "OnnxRuntimeNetwork"  # inside the chunking wrapper
    assert type(auto.net.net).__name__ == "FasterNetwork" and auto.backend_in_use is None
    assert (eager.backend_in_use, onnx.backend_in_use) == ("torch", "onnxruntime")
    for tracks in (1, 3):
        observed = np.random.default_rng(tracks).normal(0, 0.3, (tracks, ckpt.model.observed, ckpt.skeleton.joints, 3))
        a = eager.predict(observed.astype(np.float32), 6, torch.Generator().manual_seed(0))
        b = onnx.predict(observed.astype(np.float32), 6, torch.Generator().manual_seed(0))
        assert a.shape == b.shape == (tracks, 6, ckpt.model.horizon, ckpt.skeleton.joints, 3)
        assert np.abs(a - b).max() < 1e-4
        for _ in range(2 * auto.net.net.TRIALS):  # both backends serve while they are compared: the same futures
            c = auto.predict(observed.astype(np.float32), 6, torch.Generator().manual_seed(0))
            assert np.abs(a - c).max() < 1e-4
        assert auto.backend_in_use in ("torch", "onnxruntime")


class _Slowed(torch.nn.Module):
    """The same network, ``delay[0]`` seconds slower per call (a backend that is slower on this machine)."""

    def __init__(self, net, delay):
        super().__init__()
        self.net, self.delay, self.calls = net, delay, 0

    def forward(self, x_t, t, condition):
        self.calls += 1
        time.sleep(self.delay[0])
        return self.net(x_t, t, condition)


@pytest.mark.e2e
def test_backend_auto_serves_the_one_measured_faster_and_follows_the_machine_when_that_changes():
    """``backend: auto`` (edge.model.backend.FasterNetwork): the first calls are pairs on the two backends (of
    the same number of samples each), the faster serves, nothing is timed against it until a probe
    ``PROBE_S`` later, and a probe that finds the other faster hands the calls over. Real calls of a real
    network, one backend made slower."""
    from edge.model.backend import FasterNetwork

    net = TransFusion(small())
    net.motion_out.weight.data.normal_()
    slow_a, slow_b = [0.0], [0.02]
    a, b = _Slowed(net, slow_a), _Slowed(net, slow_b)
    now = [0.0]
    auto = FasterNetwork({"a": a, "b": b}, clock=lambda: now[0])
    x, cond = torch.randn(4, 8, 12), net.embed_observation(torch.randn(1, 8, 12))
    wide = torch.randn(9, 8, 12)
    with torch.no_grad():
        want = net(x, torch.tensor([5]), cond)
        for i in range(2 * auto.TRIALS - 4):  # two sample counts in turn: each pair is one count's
            if i % 4 == 0:
                auto(wide, torch.tensor([5]), cond)
            assert torch.equal(auto(x, torch.tensor([5]), cond), want)
        assert auto.choice is None  # not decided yet
        while auto.choice is None:
            auto(x, torch.tensor([5]), cond)
        assert auto.choice == "a" and "b's calls took" in auto.note and abs(a.calls - b.calls) <= 1
        served = b.calls
        for _ in range(20):  # served, not timed against the other, until the probe is due
            auto(x, torch.tensor([5]), cond)
        assert b.calls == served and auto.changes == 0
        slow_a[0], slow_b[0] = 0.02, 0.0  # the machine changed: "a" is the slow one now
        now[0] += auto.PROBE_S
        for _ in range(2 * auto.PROBE_PAIRS):
            auto(x, torch.tensor([5]), cond)
        assert auto.choice == "b" and auto.changes == 1 and "its calls took" in auto.note
        calls = a.calls
        for _ in range(5):
            auto(x, torch.tensor([5]), cond)
        assert a.calls == calls


@pytest.mark.e2e
def test_backend_auto_told_where_to_start_serves_there_until_its_first_probe():
    """A swap's model (edge.runtime.host.ModelHost.load) starts on the backend its process chose before: no pairs of
    calls until ``PROBE_S`` has passed, then the probe measures both and may hand the calls over."""
    from edge.model.backend import FasterNetwork

    net = TransFusion(small())
    slow_a, slow_b = [0.0], [0.02]
    a, b = _Slowed(net, slow_a), _Slowed(net, slow_b)
    now = [0.0]
    with pytest.raises(ValueError, match="start must be one of"):
        FasterNetwork({"a": a, "b": b}, start="c")
    auto = FasterNetwork({"a": a, "b": b}, clock=lambda: now[0], start="b")
    x, cond = torch.randn(4, 8, 12), net.embed_observation(torch.randn(1, 8, 12))
    now[0] += 2 * auto.PROBE_S  # a swap's gate ran long between the load and the first call: no probe is due yet
    with torch.no_grad():
        for _ in range(3 * auto.TRIALS):
            auto(x, torch.tensor([5]), cond)
        assert (auto.choice, a.calls) == ("b", 0)  # the slower one serves: it was told so, and is not measured yet
        now[0] += auto.PROBE_S
        for _ in range(2 * auto.PROBE_PAIRS + 2):
            auto(x, torch.tensor([5]), cond)
    assert auto.choice == "a" and auto.changes == 1 and a.calls > 0


def test_backend_auto_without_onnx_runtime_is_torch_and_onnxruntime_is_refused(tiny_checkpoint, monkeypatch):
    """Where ONNX Runtime is not installed (made so here: the one fault this test cannot cause otherwise),
    ``auto`` runs torch and says so; ``onnxruntime`` is an error naming what is missing."""
    import sys

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import onnxruntime -> ImportError
    ckpt = load_checkpoint(tiny_checkpoint)
    auto = MotionPredictor(ckpt, SamplingConfig.for_checkpoint(ckpt, backend="auto"))
    assert isinstance(auto.net.net, TransFusion) and auto.backend_in_use == "torch"
    with pytest.raises(ImportError, match="onnxruntime"):
        MotionPredictor(ckpt, SamplingConfig.for_checkpoint(ckpt, backend="onnxruntime"))


def test_backend_auto_whose_onnx_runtime_session_fails_runs_torch_and_onnxruntime_raises(tiny_checkpoint, caplog):
    """``auto`` is the edge's default, so an ONNX Runtime that cannot open the export (here a real one, handed
    bytes that are no ONNX model) costs the faster backend, not the predictor: torch, with the reason logged;
    the explicit ``onnxruntime`` is an error."""
    from onnxruntime.capi.onnxruntime_pybind11_state import InvalidProtobuf

    ckpt = load_checkpoint(tiny_checkpoint)
    with caplog.at_level(logging.WARNING, logger="edge.model.predictor"):
        auto = MotionPredictor(ckpt, SamplingConfig.for_checkpoint(ckpt, backend="auto"), onnx=b"not an onnx model")
    assert isinstance(auto.net.net, TransFusion) and auto.backend_in_use == "torch"
    assert "ONNX Runtime failed (InvalidProtobuf" in caplog.text
    with pytest.raises(InvalidProtobuf, match="INVALID_PROTOBUF"):  # ONNX Runtime's own error, raised as it came
        MotionPredictor(ckpt, SamplingConfig.for_checkpoint(ckpt, backend="onnxruntime"), onnx=b"not an onnx model")


def test_the_network_called_in_chunks_predicts_what_one_call_predicts(tiny_checkpoint):
    """More samples than a chunk (3 windows x 40 hypotheses, chunks of 50 and of 7): the same hypotheses,
    with the same random stream, as the network called on all of them at once; a condition of one row is
    shared by every chunk."""
    from edge.model.predictor import Chunked

    ckpt = load_checkpoint(tiny_checkpoint)
    predictor = MotionPredictor(ckpt, SamplingConfig.for_checkpoint(ckpt))
    assert isinstance(predictor.net, Chunked) and predictor.net.samples == Chunked.SAMPLES
    observed = np.random.default_rng(4).normal(0, 0.3, (3, ckpt.model.observed, ckpt.skeleton.joints, 3))
    observed = observed.astype(np.float32)
    calls = []
    net = predictor.net.net
    net.register_forward_pre_hook(lambda module, args: calls.append(len(args[0])))
    outputs, seen = {}, {}
    for samples in (10**6, 50, 7):
        predictor.net.samples, calls[:] = samples, []
        outputs[samples] = predictor.predict(observed, 40, torch.Generator().manual_seed(0))
        assert max(calls) == min(samples, 120) and sum(calls) % 120 == 0  # 120 samples per sampling step
        seen[samples] = sum(calls)
    assert seen[50] == seen[7] == seen[10**6]
    np.testing.assert_allclose(outputs[50], outputs[10**6], atol=1e-5)  # float rounding of other GEMM blockings
    np.testing.assert_allclose(outputs[7], outputs[10**6], atol=1e-5)
    with torch.no_grad():
        x, cond = torch.randn(9, ckpt.model.dct_rows, ckpt.model.features), torch.randn(1, ckpt.model.width)
        np.testing.assert_allclose(Chunked(net, 4)(x, torch.tensor([5]), cond), net(x, torch.tensor([5]), cond),
                                   atol=1e-6)


@pytest.mark.parametrize("coordinates", ["global", "root_relative"])
@pytest.mark.parametrize("heading", ["none", "canonical"])
@pytest.mark.parametrize("target", ["window", "residual"])
@pytest.mark.parametrize("per_coefficient", [False, True])
def test_positions_are_decoded_on_dct_rows_as_frame_by_frame(coordinates, heading, target, per_coefficient):
    """The predictor's fused decode (tree, rotation and time decode on the L rows, one offset per window) gives
    the positions of decoding every frame, making them positions and turning them back, in every layout."""
    from edge.model.motion import canonicalise

    sk = Skeleton(("Hip", "RHip", "LHip", "Spine"), (-1, 0, 0, 0))
    features = 12 if coordinates == "global" else 9
    cfg = small(features=features)
    g = np.random.default_rng(1)
    shape = (cfg.dct_rows, features) if per_coefficient else (features,)
    norm = Normalisation(g.normal(0, 0.3, shape).astype(np.float32), g.uniform(0.5, 1.5, shape).astype(np.float32))
    ckpt = Checkpoint(cfg, sk, 50.0, coordinates, norm, TransFusion(cfg).state_dict(), {}, heading, target)
    p = MotionPredictor(ckpt, SamplingConfig(ddim_steps=1))
    obs = torch.as_tensor(g.normal(0, 0.3, (3, cfg.observed, 4, 3)).astype(np.float32))
    R = None
    if heading == "canonical":
        obs, R = canonicalise(obs, cfg.observed, sk)
    feats, anchor = p._window_features(obs)
    coeffs = torch.as_tensor(g.normal(0, 1, (3, 7, cfg.dct_rows, features)).astype(np.float32))
    expected = from_features(p.codec.decode_window(coeffs, feats)[..., cfg.observed:, :], anchor[:, None, :], coordinates)
    if R is not None:
        expected = expected @ R[:, None, None]
    got = p._positions(coeffs, feats, anchor, R).permute(2, 3, 4, 0, 1)  # joint-major [J, 3, B, K, F]
    assert got.shape == (3, 7, cfg.horizon, 4, 3)
    np.testing.assert_allclose(got.numpy(), expected.numpy(), atol=1e-5)


@pytest.mark.parametrize("quantile", [0.0, 0.5, 0.9, 1.0])
def test_envelope_is_the_mean_and_numpys_quantile_of_the_distances(quantile):
    from edge.model.motion import envelope

    h = np.random.default_rng(int(quantile * 10)).normal(0, 1, (3, 50, 7, 4, 3)).astype(np.float32)
    mean, radius = envelope(h, quantile)
    expected = np.quantile(np.linalg.norm(h - h.mean(axis=1, keepdims=True), axis=-1), quantile, axis=1)
    np.testing.assert_allclose(mean, h.mean(axis=1), atol=1e-6)
    np.testing.assert_allclose(radius, expected, atol=1e-5)
    assert radius.shape == (3, 7, 4) and radius.dtype == np.float32
