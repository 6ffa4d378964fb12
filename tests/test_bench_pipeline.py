"""The rules by which bench/pipeline.py sorts and counts what it measured (its README table rests on them)."""

import importlib.util
import os
from pathlib import Path

import numpy as np

_spec = importlib.util.spec_from_file_location("bench_pipeline", Path(__file__).parents[1] / "bench/pipeline.py")
pipeline = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(pipeline)


def test_a_prediction_counts_as_after_a_pause_only_when_its_frame_had_no_successor_within_a_quarter_second():
    period = 1 / 120
    clip = np.arange(240) * period  # 2 s of input, a 0.1 s stall, 1 s more, the replay's 1 s pause, 1 s more
    stall = clip[-1] + 0.1 + np.arange(120) * period  # after the stall: input that flowed, slowly
    stamps = np.concatenate([clip, stall, stall[-1] + 1.0 + np.arange(120) * period])
    last_before_pause = stall[-1]
    assert pipeline.after_pause(stamps, last_before_pause)
    assert pipeline.after_pause(stamps, stamps[-1])  # the input's last frame: nothing came after it
    assert not pipeline.after_pause(stamps, clip[100])
    assert not pipeline.after_pause(stamps, clip[-1])  # before the stall: stays in the latency figures
    assert not pipeline.after_pause(None, clip[0]) and not pipeline.after_pause(np.array([]), clip[0])


def test_the_rate_while_tracked_leaves_out_the_pauses_between_clips():
    first = np.arange(30) * 0.1  # 10/s for 3 s, ~1.5 s without a prediction, then 10/s again
    stamps = np.concatenate([first, first[-1] + 1.5 + np.arange(30) * 0.1]).tolist()
    assert abs(pipeline.rate_while_tracked(stamps) - 10.0) < 1e-6
    assert abs(pipeline.rate_while_tracked(stamps, longer_than=2.0) - 59 / 7.3) < 1e-6  # the pause kept: 2.9 + 1.5 + 2.9 s


def test_the_machine_and_process_cpu_come_from_proc():
    busy, stolen, total = pipeline.machine_cpu()
    assert 0 <= busy <= total and 0 <= stolen <= total
    assert pipeline.process_cpu(os.getpid()) > 0
    assert np.isnan(pipeline.process_cpu(2**22 + 12345))  # no such process
