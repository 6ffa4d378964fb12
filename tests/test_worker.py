"""The model's own process (edge/runtime/host.py, pool.py, shm.py): the same hypotheses as in this process, a
second model beside the first, a dead process started again with its models, settings refused as they are in this
process."""

import dataclasses
import os
import signal
import time

import numpy as np
import pytest

from edge.model.checkpoint import load_checkpoint
from edge.model.predictor import SamplingConfig
from edge.runtime.host import ModelHost
from edge.runtime.model_spec import InProcessModel, ModelSpec


@pytest.fixture(scope="module")
def host():
    h = ModelHost(1)
    yield h
    h.close()


def _window(ckpt, tracks=2, seed=0):
    rng = np.random.default_rng(seed)
    return rng.normal(0, 0.3, (tracks, ckpt.model.observed, ckpt.skeleton.joints, 3)).astype(np.float32)


@pytest.mark.parametrize("buffer_bytes", [None, 4096, 0])  # shared memory; too small for these: the pipe; none
def test_hypotheses_come_back_as_their_own_arrays_through_shared_memory_or_the_pipe(tiny_checkpoint, buffer_bytes,
                                                                                  tmp_path, monkeypatch):
    import edge.runtime.shm

    monkeypatch.setattr(edge.runtime.shm, "SHARED_DIR", str(tmp_path))  # where this host's buffer file is made
    ckpt = load_checkpoint(tiny_checkpoint)
    spec = ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt), seed=3)
    h = ModelHost(1) if buffer_bytes is None else ModelHost(1, buffer_bytes)
    try:
        assert not list(tmp_path.iterdir())  # both processes have it mapped: its name is gone already
        assert (h._buffer is not None) == (buffer_bytes != 0)
        hosted, local = h.load(spec), InProcessModel(spec)
        first = hosted(_window(ckpt, 2, 0), 6)[0]
        second = hosted(_window(ckpt, 3, 1), 6)[0]  # written where the first one lay
        np.testing.assert_allclose(first, local(_window(ckpt, 2, 0), 6)[0], atol=1e-5)  # not overwritten
        np.testing.assert_allclose(second, local(_window(ckpt, 3, 1), 6)[0], atol=1e-5)
        assert h.shared_replies == (2 if buffer_bytes is None else 0)
    finally:
        h.close()


def test_shared_space_is_reserved_before_it_is_written_and_a_full_one_means_the_pipe(tmp_path, monkeypatch):
    import edge.runtime.shm

    path = tmp_path / "buffer"
    path.write_bytes(b"")
    os.truncate(path, 1 << 20)  # sparse, as the host makes it
    out = edge.runtime.shm.SharedOut(str(path), 1 << 20)
    assert out.fits(4096) and out.reserved == 4096 and os.stat(path).st_blocks * 512 >= 4096
    assert not out.fits((1 << 20) + 1)  # bigger than the buffer

    def full(fd, offset, length):  # a full /dev/shm: the one fault this test cannot cause for real
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(edge.runtime.shm.os, "posix_fallocate", full)
    assert out.fits(4096)  # already reserved: no new reservation needed
    assert not out.fits(8192) and out.reserved == 4096  # would need more: the pipe, no SIGBUS


def test_a_hosted_model_predicts_what_the_same_model_predicts_here(host, tiny_checkpoint):
    ckpt = load_checkpoint(tiny_checkpoint)
    spec = ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt), seed=7)
    hosted, local = host.load(spec), InProcessModel(spec)
    for tracks in (1, 3):  # the same seed, the same sequence of calls: the same random stream
        window = _window(ckpt, tracks, tracks)
        a, b = hosted(window, 6), local(window, 6)
        assert a[0].shape == (tracks, 6, ckpt.model.horizon, ckpt.skeleton.joints, 3)
        assert a[1].shape == (tracks, ckpt.model.horizon, ckpt.skeleton.joints, 3)
        assert a[2].shape == (tracks, ckpt.model.horizon, ckpt.skeleton.joints)
        for x, y in zip(a, b):
            np.testing.assert_allclose(x, y, atol=1e-5)
    other = host.load(dataclasses.replace(spec, seed=8))  # a second model beside the first (a swap's)
    assert not np.allclose(other(_window(ckpt), 6)[0], hosted(_window(ckpt), 6)[0])
    other.close()
    with pytest.raises(RuntimeError, match="KeyError"):
        other(_window(ckpt), 6)  # unloaded


def test_a_hosted_model_runs_the_network_exported_here_and_says_which_backend_serves(host, tiny_checkpoint):
    """edge-predict exports the network to ONNX in its own process and hands the bytes over, so that a model
    process (serving meanwhile) only opens a session: the host runs the bytes it is handed (a network exported
    with other weights predicts otherwise), and under ``auto`` reports the backend measured faster there."""
    import torch

    from edge.model.backend import FasterNetwork, export

    ckpt = load_checkpoint(tiny_checkpoint)
    onnx = export(ckpt.build())
    other = ckpt.build()
    with torch.no_grad():
        other.motion_out.weight.mul_(-1.0)
    spec = ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt, backend="onnxruntime"), seed=7, onnx=onnx)
    local = InProcessModel(dataclasses.replace(spec, sampling=SamplingConfig.for_checkpoint(ckpt)))  # torch
    window = _window(ckpt, 2, 5)
    np.testing.assert_allclose(host.load(spec)(window, 6)[0], local(window, 6)[0], atol=1e-4)
    assert host.backend_in_use == "onnxruntime"
    wrong = host.load(dataclasses.replace(spec, seed=8, onnx=export(other)))
    right = InProcessModel(dataclasses.replace(spec, seed=8, sampling=SamplingConfig.for_checkpoint(ckpt)))
    assert not np.allclose(wrong(window, 6)[0], right(window, 6)[0], atol=1e-3)  # its bytes, not an export there
    # a model of backend auto loaded where a network already ran (a swap) starts on that process's backend,
    # measured again at its first probe: the swap adds no comparison to the serving calls
    auto_spec = dataclasses.replace(spec, seed=9, sampling=SamplingConfig.for_checkpoint(ckpt, backend="auto"))
    auto = host.load(auto_spec)
    auto(window, 6)
    assert host.backend_in_use == "onnxruntime" and "the model it replaced" in host.backend_note
    fresh = host.load(dataclasses.replace(auto_spec, start_backend="torch"))  # told, not inherited
    fresh(window, 6)
    assert host.backend_in_use == "torch"
    measured = InProcessModel(auto_spec)  # a process where nothing ran yet: the first calls compare the two
    for _ in range(2 * FasterNetwork.TRIALS):
        measured(window, 6)
    assert measured.predictor.backend_in_use in ("torch", "onnxruntime")
    assert "pairs of calls side by side" in measured.predictor.net.net.note


def test_a_setting_the_model_cannot_take_is_refused_as_in_this_process(host, tiny_checkpoint):
    ckpt = load_checkpoint(tiny_checkpoint)
    bad = ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt, warm_start_step=5000), 0)
    with pytest.raises(ValueError, match="warm_start_step"):
        InProcessModel(bad)
    with pytest.raises(ValueError, match="warm_start_step"):
        host.load(bad)
    good = host.load(ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt), 0))
    assert good(_window(ckpt), 2)[0].shape[1] == 2  # the host still serves


def test_a_killed_model_process_is_started_again_with_its_models(tiny_checkpoint):
    ckpt = load_checkpoint(tiny_checkpoint)
    host = ModelHost(1)
    try:
        model = host.load(ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt), 0))
        model(_window(ckpt), 2)
        first = host.pid
        os.kill(first, signal.SIGKILL)
        time.sleep(0.5)
        assert model(_window(ckpt), 2)[0].shape[1] == 2  # the next call starts it again, the model reloaded
        assert host.pid != first and host.restarts == 1
    finally:
        host.close()
    assert host.pid is None


def test_a_pool_cuts_each_call_between_its_processes_and_joins_what_one_process_would_answer(tiny_checkpoint):
    """Two processes: an even count of tracks is cut by tracks (each process answers for its own), an odd one
    by hypotheses (each track's hypotheses drawn half in each process, the envelope taken of the joined set);
    a warm start's previous hypotheses are cut the same way; the processes draw different numbers."""
    from edge.model.calibration import spread
    from edge.runtime.pool import ModelPool

    ckpt = load_checkpoint(tiny_checkpoint)
    spec = ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt, warm_start_step=50), seed=5)
    pool = ModelPool(2, 1)
    try:
        assert pool.workers == 2 and len(set(pool.pids)) == 2
        model = pool.load(spec)
        shape = (ckpt.model.horizon, ckpt.skeleton.joints)
        for tracks in (1, 2, 3, 4):
            window = _window(ckpt, tracks, tracks)
            hyps, mean, radius = model(window, 6)
            assert hyps.shape == (tracks, 6, *shape, 3) and mean.shape == (tracks, *shape, 3)
            assert radius.shape == (tracks, *shape) and np.isfinite(hyps).all()
            expected = spread(hyps)  # the envelope is the joined hypotheses', however the call was cut
            np.testing.assert_allclose(mean, expected[0], atol=1e-5)
            np.testing.assert_allclose(radius, expected[1], atol=1e-5)
            if tracks == 1:  # both halves came from different random streams
                assert not np.allclose(hyps[0, :3], hyps[0, 3:])
            again = model(window, 6, previous=hyps, shift=np.arange(tracks))  # the warm start, cut alike
            assert again[0].shape == hyps.shape
            bare = model(window, 6, envelope=False)  # as the pool's caller may ask: hypotheses alone
            assert bare[0].shape == hyps.shape and bare[1] is None and bare[2] is None
        one = ModelHost(1)
        try:  # a process of the pool predicts what a host of its own does with that process's seed
            alone = one.load(dataclasses.replace(spec, seed=(5 + ModelPool.SEED_STRIDE) % 2**63))
            second = pool.load(spec).models[1]
            window = _window(ckpt, 2, 9)
            np.testing.assert_allclose(second(window, 4)[0], alone(window, 4)[0], atol=1e-5)
            # a shard cut by hypotheses is asked for its hypotheses alone: the envelope is the joined set's
            shard, no_mean, no_radius = alone(window, 4, envelope=False)
            assert shard.shape == (2, 4, *shape, 3) and no_mean is None and no_radius is None
        finally:
            one.close()
        before = [host.shared_replies for host in pool.hosts]
        # as its tuner decides when another load holds a core: the first process alone
        model.tuner.adapt, model.tuner.current = False, 1
        assert model(_window(ckpt, 3, 2), 6)[0].shape[:2] == (3, 6) and model.processes_in_use == 1
        assert [host.shared_replies - b for host, b in zip(pool.hosts, before)] == [1, 0]
        model.close()
        with pytest.raises(RuntimeError, match="KeyError"):
            model(_window(ckpt), 2)  # unloaded from every process
    finally:
        pool.close()


def test_a_pool_of_one_is_a_host_and_a_bad_setting_loads_into_no_process(tiny_checkpoint):
    from edge.runtime.host import HostedModel
    from edge.runtime.pool import ModelPool

    ckpt = load_checkpoint(tiny_checkpoint)
    pool = ModelPool(1, 1)
    try:
        assert isinstance(pool.load(ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt), 0)), HostedModel)
    finally:
        pool.close()
    pool = ModelPool(2, 1)
    try:
        with pytest.raises(ValueError, match="warm_start_step"):
            pool.load(ModelSpec(ckpt, SamplingConfig.for_checkpoint(ckpt, warm_start_step=5000), 0))
        assert all(not host._specs for host in pool.hosts)  # nothing left loaded anywhere
    finally:
        pool.close()
    with pytest.raises(ValueError, match="workers"):
        ModelPool(0, 1)
