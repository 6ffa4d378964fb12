"""Hot swap against a running predictor with frames streaming at 120 Hz: the configured file replaced,
a query, SIGHUP; the new model serves between two predictions, every track kept, no frame lost; a
checkpoint that does not fit is refused with the reason and the old one keeps serving."""

from __future__ import annotations

import dataclasses
import json
import re
import os
import shutil
import signal
import threading
import time

import numpy as np
import pytest
from mcap.reader import make_reader

from edge import messages
from edge.runtime.app import EdgeApp
from edge.config import CellConfig
from edge.model.checkpoint import load_checkpoint, save_checkpoint
from edge.pipeline.predict_stage import checkpoint_id
from edge.typedconfig import from_dict
from tests.conftest import SAMPLE, SHIPPED_CHECKPOINT, free_port
from tests.test_faults_box import EdgePredict
from tests.zenoh_util import Collector, Streamer, open_client, wait_connected

pytestmark = pytest.mark.e2e

BASE = "hrc/swapcell"
RATE_HZ = 5.0


def _id(src) -> str:
    """How predictions name the model once it is the configured file (its name, its content's hash)."""
    return "model.safetensors@" + checkpoint_id(src).split("@")[1]


def _replace(src, dst) -> None:
    """As an operator deploys: copy beside, then rename over (the watcher never sees half a file)."""
    shutil.copyfile(src, f"{dst}.new")
    os.replace(f"{dst}.new", dst)


@pytest.fixture(scope="module")
def swap_run(tmp_path_factory, tiny_checkpoint):
    from trainer.data.dataset import load_dataset

    tmp = tmp_path_factory.mktemp("swap")
    model = tmp / "model.safetensors"
    shutil.copyfile(SHIPPED_CHECKPOINT, model)
    wrong_rate = tmp / "wrong-rate.safetensors"
    ckpt = load_checkpoint(tiny_checkpoint)
    save_checkpoint(wrong_rate, dataclasses.replace(ckpt, rate=60.0))
    port = free_port()
    cfg = from_dict(CellConfig, {
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"], "cell": "swapcell"},
        "source": {"kind": "zenoh"},
        "predictor": {"checkpoint": str(model), "hypotheses": 8, "rate_hz": RATE_HZ, "seed": 0},
        "recording": {"folder": str(tmp / "rec"), "prediction_every": 1},
        "log": {"status_line": False, "status_period_s": 0.5},
    }, "test")
    app = EdgeApp(cfg).start()
    events = []
    app.tracks.listen(lambda event, track: events.append((time.time(), event, track)))
    client = open_client(port)
    wait_connected(client, f"{BASE}/alive/predictor")
    preds = Collector(client, f"{BASE}/prediction/*")
    status = Collector(client, f"{BASE}/predictor/status")
    data = load_dataset(SAMPLE)
    s = Streamer(client, BASE, list(data.skeleton.joint_names))
    done = threading.Event()
    streaming = threading.Thread(target=s.stream, args=({"person1": data.clips["S35"]["35_02"]}, 60.0),
                                 kwargs={"until": done.is_set})
    streaming.start()
    time.sleep(2.0)
    swapped_at = time.time()
    _replace(tiny_checkpoint, model)  # the watcher sees it replaced, then still: swap
    # the swap exports the new network beside the serving one (seconds of a new process importing torch)
    deadline = time.time() + 60
    while app.snapshot()["model_swaps"] < 1 and time.time() < deadline:
        time.sleep(0.1)
    time.sleep(1.5)  # the new model's predictions
    refused_at = time.time()
    _replace(wrong_rate, model)
    replies = [json.loads(r.ok.payload.to_string()) for r in client.get(f"{BASE}/predictor/model", timeout=30) if r.ok]
    time.sleep(1.0)
    done.set()
    streaming.join()
    time.sleep(0.5)
    snapshot = app.snapshot()
    app.stop()
    yield {"preds": preds.samples, "status": status.samples, "events": events, "replies": replies,
           "snapshot": snapshot, "sent": len(s.sent), "files": app.recorder.files, "swapped_at": swapped_at,
           "refused_at": refused_at,
           "old": _id(SHIPPED_CHECKPOINT), "new": _id(tiny_checkpoint)}
    preds.close()
    status.close()
    s.close()
    client.close()


def test_the_replaced_file_serves_between_two_predictions_and_keeps_the_track(swap_run):
    decoded = [(t, messages.decode(p, messages.PREDICTION)) for _, p, _, t in swap_run["preds"]]
    models = [m.model for _, m in decoded]
    old, new = swap_run["old"], swap_run["new"]
    first_new = models.index(new)
    assert set(models[:first_new]) == {old} and set(models[first_new:]) == {new}, models  # one switch, for good
    assert first_new >= 5 and len(models) - first_new >= 10
    arrivals = np.array([t for t, _ in decoded])
    gaps = np.diff(arrivals)
    # the swap's gaps: from the file's replacement to the new model's second prediction; no longer than two
    # periods, or than the longest gap this (shared, at times stalled) machine had while nothing was loaded
    during = (arrivals[1:] > swap_run["swapped_at"]) & (np.arange(len(gaps)) <= first_new)
    elsewhere = gaps[~during & (arrivals[1:] < swap_run["refused_at"])].max()
    assert gaps[during].max() <= max(2.0 / RATE_HZ, elsewhere), \
        f"longest gap of the swap {gaps[during].max():.3f} s, elsewhere {elsewhere:.3f} s: {gaps[during]}"
    assert np.median(gaps) <= 1.2 / RATE_HZ, np.median(gaps)  # the rate held
    assert [(e, t) for _, e, t in swap_run["events"]] == [("appeared", "person1")]  # no reset, no expiry: kept
    snap = swap_run["snapshot"]
    assert snap["frames_received"] == snap["frames_accepted"] == swap_run["sent"]  # not a frame lost
    assert snap["model_swaps"] == 1


def test_an_unfit_checkpoint_is_refused_with_the_reason_and_the_old_one_serves(swap_run):
    assert len(swap_run["replies"]) == 1
    reply = swap_run["replies"][0]
    assert reply["result"] == "refused" and reply["model"] == swap_run["new"] and "rate 60 Hz" in reply["why"]
    snap = swap_run["snapshot"]
    assert snap["model"] == swap_run["new"] and "rate 60 Hz" in snap["model_error"]
    last = messages.decode(swap_run["status"][-1][1], messages.PREDICTOR_STATUS)
    assert last.model == swap_run["new"] and last.model_swaps == 1 and "refused" in last.model_error
    last_pred = messages.decode(swap_run["preds"][-1][1], messages.PREDICTION)
    assert last_pred.model == swap_run["new"]  # still serving after the refusal


def test_the_recording_shows_the_switch(swap_run):
    models = []
    for path in swap_run["files"]:
        with open(path, "rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                if channel.topic.startswith(f"/{BASE}/prediction/"):
                    models.append(messages.decode(message.data, messages.PREDICTION).model)
                elif channel.topic == f"/{BASE}/predictor/status":
                    models.append(("status", messages.decode(message.data, messages.PREDICTOR_STATUS).model_swaps))
    preds = [m for m in models if isinstance(m, str)]
    assert preds[0] == swap_run["old"] and preds[-1] == swap_run["new"]
    assert ("status", 0) in models and ("status", 1) in models


def test_sighup_asks_for_a_swap_and_does_not_kill_even_when_another_thread_receives_it(tmp_path):
    port = free_port()
    config = tmp_path / "cell.yaml"
    config.write_text(f"zenoh:\n  listen: [tcp/127.0.0.1:{port}]\nsource:\n  kind: zenoh\n"
                      f"predictor:\n  checkpoint: {SHIPPED_CHECKPOINT}\nrecording:\n  folder: {tmp_path / 'rec'}\n"
                      "log:\n  status_line: false\n")
    edge = EdgePredict(config)
    try:
        edge.wait_for("running: SIGHUP loads", 120)
        # the kernel may hand a process's signal to any of its threads; on Linux, kill() of a thread's id
        # prefers that thread: here one of Zenoh's or torch's, never the main thread that runs the handlers
        others = sorted(int(t) for t in os.listdir(f"/proc/{edge.proc.pid}/task") if int(t) != edge.proc.pid)
        os.kill(others[-1], signal.SIGHUP)
        edge.wait_for("model swap refused", 30)
        assert edge.proc.poll() is None  # still running
        edge.stop(signal.SIGTERM, 30)  # exit code 0
    finally:
        edge.close()
    assert "SIGHUP received" in edge.text and "it is the model already serving" in edge.text
    footer = list(tmp_path.glob("rec/*.mcap"))
    assert footer and all(open(p, "rb").read()[-8:] == b"\x89MCAP0\r\n" for p in footer)  # closed properly


def test_the_swap_gate_refuses_a_worse_model_saying_by_how_much_and_promotes_an_equal_one(tmp_path):
    import torch

    from edge.pipeline.predict_stage import PredictStage
    from edge.runtime.swap import ModelSlot

    model = tmp_path / "model.safetensors"
    shutil.copyfile(SHIPPED_CHECKPOINT, model)
    ckpt = load_checkpoint(SHIPPED_CHECKPOINT)
    gen = torch.Generator().manual_seed(0)
    noisy = {k: v + 0.3 * v.std().nan_to_num() * torch.randn(v.shape, generator=gen) if v.is_floating_point() else v
             for k, v in ckpt.state.items()}
    worse, same = tmp_path / "worse.safetensors", tmp_path / "same.safetensors"
    save_checkpoint(worse, dataclasses.replace(ckpt, state=noisy))  # deliberately damaged weights
    save_checkpoint(same, dataclasses.replace(ckpt, info=ckpt.info | {"note": "the same weights, re-saved"}))
    cfg = from_dict(CellConfig, {"predictor": {"checkpoint": str(model), "hypotheses": 8, "swap_gate": {
        "data": [str(SAMPLE)], "seeds": 2, "samples": 8, "max_windows": 24}}, "source": {"kind": "zenoh"}}, "test")
    slot = ModelSlot(cfg, PredictStage.from_config(cfg))
    try:
        serving = slot.stage.model_id
        _replace(worse, model)
        refused = slot.request("test")
        assert refused["result"] == "refused" and slot.stage.model_id == serving
        assert "swap gate refused it" in refused["why"] and re.search(r"ADE worse by \d+\.\d+%", refused["why"]), \
            refused
        _replace(same, model)
        promoted = slot.request("test")
        assert promoted["result"] == "swapped", promoted
        assert slot.stage.model_id != serving and slot.swaps == 1
    finally:  # every stage's model processes ended here, not left to the interpreter's exit
        slot.close()
