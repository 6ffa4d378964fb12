"""The adaptation loop end to end, small: sessions recorded through the real pipeline, imported with a
session split, a teacher fine-tuned on them with the original data mixed in, distilled, compared, and the
student swapped into a running predictor. Small models and short sessions: this checks that the steps
compose, not that the result is better (``python -m bench.adaptation`` measures that)."""

from __future__ import annotations

import json
import os
import shutil
import time

import pytest

from edge.runtime.app import EdgeApp
from edge.config import CellConfig
from edge.model.checkpoint import load_checkpoint
from edge.pipeline.predict_stage import checkpoint_id
from edge.typedconfig import from_dict
from tests.conftest import SAMPLE, free_port
from tests.zenoh_util import Collector, Streamer, open_client, wait_connected
from trainer.cli import main as trainer

pytestmark = pytest.mark.e2e


def _record(folder, checkpoint, clips: dict, seconds: float) -> None:
    """One session: a predictor recording to ``folder`` while ``clips`` (track -> clip) stream at 120 Hz."""
    port = free_port()
    app = EdgeApp(from_dict(CellConfig, {
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]}, "source": {"kind": "zenoh"},
        "predictor": {"checkpoint": str(checkpoint), "hypotheses": 4, "rate_hz": 5},
        "recording": {"folder": str(folder)}, "log": {"status_line": False}}, "test")).start()
    client = open_client(port)
    try:
        wait_connected(client, "hrc/cell1/alive/predictor")
        from trainer.data.dataset import load_dataset

        s = Streamer(client, "hrc/cell1", list(load_dataset(SAMPLE).skeleton.joint_names))
        s.stream(clips, seconds=seconds)
        time.sleep(0.3)
        s.close()
    finally:
        app.stop()
        client.close()
        time.sleep(1.1)  # session names have a one-second resolution: the next one is another session


def test_record_import_finetune_distil_compare_and_swap(tmp_path, tiny_checkpoint):
    from trainer.data.dataset import load_dataset

    data = load_dataset(SAMPLE)
    rec = tmp_path / "recordings"
    walk, other = data.clips["S35"]["35_02"], data.clips["S01"]["01_01"]
    for k in range(3):  # three sessions: train, validation, test (the last)
        _record(rec, tiny_checkpoint, {f"person{k}": walk[k * 40:], f"visitor{k}": other}, seconds=4.0)
    cell = tmp_path / "cell.npz"
    assert trainer(["import-recordings", str(rec), "--out", str(cell), "--min-seconds", "1.0",
                    "--report", str(tmp_path / "quality.json")]) == 0
    report = json.loads((tmp_path / "quality.json").read_text())
    assert [len(report["splits"][s]["sessions"]) for s in ("train", "validation", "test")] == [1, 1, 1]

    config = tmp_path / "finetune.yaml"
    config.write_text(f"""
data: {{path: {cell}, validation_fraction: 0.0, mix: [{{path: {SAMPLE}, weight: 0.5}}]}}
model: {{width: 32, heads: 4, depth: 3, ff_width: 64, dropout: 0.0, prediction: x0, coordinates: global,
         normalise: dct}}
optim: {{batch_size: 8, iterations: 20, lr: 1.0e-4}}
sampling: {{ddim_steps: 5}}
run: {{out: {tmp_path / 'teacher'}, init_from: {tiny_checkpoint}, log_every: 10, checkpoint_every: 100, threads: 1}}
""")
    assert trainer(["train", "--config", str(config)]) == 0
    teacher = tmp_path / "teacher" / "model.safetensors"
    assert load_checkpoint(teacher).info["fine_tuned_from"]["checkpoint"] == str(tiny_checkpoint)

    distill = tmp_path / "distill.yaml"
    distill.write_text(f"""
teacher: {teacher}
data: {cell}
teacher_sampling: {{sampler: ddim, ddim_steps: 3}}
windows: 64
noises_per_window: 2
generate_batch: 64
batch_size: 16
iterations: 20
out: {tmp_path / 'student'}
log_every: 10
validate_every: 10
checkpoint_every: 100
threads: 1
""")
    assert trainer(["distill", "--config", str(distill)]) == 0
    student = tmp_path / "student" / "model.safetensors"
    assert load_checkpoint(student).info["distilled_by"] == "trainer distill"

    verdict = trainer(["compare", str(tiny_checkpoint), str(student), "--data", str(cell), "--seeds", "2",
                       "--samples", "4", "--max-windows", "8", "--json", str(tmp_path / "compare.json")])
    result = json.loads((tmp_path / "compare.json").read_text())
    assert verdict == (0 if result["verdict"] == "promote" else 1)  # the gate's exit status is its verdict
    rows = [row for d in result["datasets"].values() for row in d["metrics"].values()]
    assert rows and all(row["verdict"] in ("better", "worse", "tie") for row in rows)

    # deploy: the student replaces the configured file of a running predictor, which swaps it in
    serving = tmp_path / "serving.safetensors"
    shutil.copyfile(tiny_checkpoint, serving)
    port = free_port()
    app = EdgeApp(from_dict(CellConfig, {
        "zenoh": {"listen": [f"tcp/127.0.0.1:{port}"]}, "source": {"kind": "zenoh"},
        "predictor": {"checkpoint": str(serving), "hypotheses": 4, "rate_hz": 5},
        "recording": {"enabled": False}, "log": {"status_line": False}}, "test")).start()
    client = open_client(port)
    try:
        wait_connected(client, "hrc/cell1/alive/predictor")
        preds = Collector(client, "hrc/cell1/prediction/*")
        s = Streamer(client, "hrc/cell1", list(data.skeleton.joint_names))
        shutil.copyfile(student, f"{serving}.new")
        os.replace(f"{serving}.new", serving)
        # the swap exports the new network beside the serving one (backend auto: a process importing torch,
        # seconds on a loaded machine); the person walks on until the new model has served for 2 s
        served_since = []

        def new_model_served() -> bool:
            if app.models.swaps >= 1 and not served_since:
                served_since.append(time.time())
            return bool(served_since) and time.time() - served_since[0] > 2.0

        s.stream({"walker": walk}, seconds=60.0, until=new_model_served)
        time.sleep(0.3)
        from edge import messages

        models = {messages.decode(p, messages.PREDICTION).model for _, p, _, _ in preds.samples}
        assert f"serving.safetensors@{checkpoint_id(student).split('@')[1]}" in models
        assert app.models.swaps == 1
        preds.close()
        s.close()
    finally:
        app.stop()
        client.close()
