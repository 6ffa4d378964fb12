"""The rules by which bench/pipeline.py sorts and counts what it measured (its results table rests on them)."""

import os

import numpy as np
import pytest

from bench import pipeline, procs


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


def test_the_machine_busy_share_counts_neither_idle_iowait_nor_steal():
    # /proc/stat's cpu line: user nice system idle iowait irq softirq steal guest guest_nice (ticks)
    before = "cpu  1000 10 300 5000 40 5 15 20 70 0\ncpu0 500 5 150 2500 20 2 7 10 35 0\n"
    after = "cpu  1600 30 500 5600 100 15 35 120 470 0\ncpu0 800 15 250 2800 50 7 17 60 235 0\n"
    # differences: user 600, nice 20, system 200, idle 600, iowait 60, irq 10, softirq 20, steal 100 (guest 400
    # is already in user): 1610 ticks in all, 850 of them busy
    busy, stolen = procs.machine_shares(procs.machine_cpu(before), procs.machine_cpu(after))
    assert busy == pytest.approx(100 * 850 / 1610) and stolen == pytest.approx(100 * 100 / 1610)
    assert procs.machine_cpu(after)[2] - procs.machine_cpu(before)[2] == pytest.approx(1610 / procs.TICK)


def test_the_process_cpu_comes_from_proc():
    assert procs.process_cpu(os.getpid()) > 0
    assert np.isnan(procs.process_cpu(2**22 + 12345))  # no such process
