"""CPU and memory of processes, threads and the whole machine, read from /proc."""

from __future__ import annotations

import collections
import os
from pathlib import Path

TICK = os.sysconf("SC_CLK_TCK")


def children(pid: int) -> list[int]:
    """edge-predict's model process: its children started by multiprocessing's spawn (not the resource
    tracker that multiprocessing may start beside it)."""
    out = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return out
    for task in tasks:
        try:
            for child in (task / "children").read_text().split():
                if b"spawn_main" in Path(f"/proc/{child}/cmdline").read_bytes():
                    out.append(int(child))
        except OSError:  # a thread or a child that ended meanwhile
            continue
    return out


def thread_cpu(pid: int, group: str | None = None) -> dict[int, tuple[str, float]]:
    """tid -> (OS thread name, CPU seconds so far) of every thread of ``pid`` and of its child processes
    (whose threads are grouped as ``model process``: it runs nothing else)."""
    out = {}
    for child in children(pid):
        out |= thread_cpu(child, "model process")
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:  # the process ended
        return out
    for task in tasks:
        try:
            stat = (task / "stat").read_text()
        except OSError:  # the thread ended
            continue
        name = group or stat[stat.index("(") + 1: stat.rindex(")")]
        out[int(task.name)] = (name, stat_cpu(stat))
    return out


def cpu_by_thread(before: dict, after: dict, seconds: float) -> dict[str, float]:
    """% of one core per thread group over ``seconds`` (torch's workers are named after the thread that
    made them, edge-predict; Zenoh's runtime threads are grouped as zenoh)."""
    groups: dict[str, float] = collections.defaultdict(float)
    for tid, (name, cpu) in after.items():
        used = cpu - before.get(tid, (name, 0.0))[1]
        group = name if name.startswith("edge-") or name == "model process" else \
            "zenoh" if name.split("-")[0] in ("rx", "tx", "app", "net", "acc", "zenoh") else "other"
        groups[group] += used
    total = sum(groups.values())
    return {k: 100 * v / seconds for k, v in sorted(groups.items(), key=lambda kv: -kv[1])} | \
        {"total": 100 * total / seconds}


def stat_cpu(stat: str) -> float:
    """User plus system CPU seconds from a /proc ``stat`` line (a process's or a thread's)."""
    fields = stat[stat.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def process_cpu(pid: int) -> float:
    """CPU seconds so far of the process ``pid`` (all its threads; NaN once it ended)."""
    try:
        return stat_cpu(Path(f"/proc/{pid}/stat").read_text())
    except OSError:
        return float("nan")


def machine_cpu(stat: str | None = None) -> tuple[float, float, float]:
    """(busy, stolen, total) CPU seconds of the whole machine so far, from /proc/stat's first eight fields
    (user nice system idle iowait irq softirq steal; guest time is already in user): busy is neither idle,
    iowait nor steal (the hypervisor's other guests). ``stat``: the text of /proc/stat (default: read now)."""
    text = Path("/proc/stat").read_text() if stat is None else stat
    ticks = [int(v) for v in text.split("\n", 1)[0].split()[1:9]]
    return (sum(ticks) - ticks[3] - ticks[4] - ticks[7]) / TICK, ticks[7] / TICK, sum(ticks) / TICK


def machine_shares(before: tuple[float, float, float], after: tuple[float, float, float]) -> tuple[float, float]:
    """(busy, stolen) % of all the machine's cores between two :func:`machine_cpu` readings."""
    total = max(1e-9, after[2] - before[2])
    return 100 * (after[0] - before[0]) / total, 100 * (after[1] - before[1]) / total


def memory_mb(pid: int) -> tuple[float, float]:
    """Resident memory and its peak, MB, of ``pid`` and its child processes together."""
    fields = dict(line.split(":", 1) for line in Path(f"/proc/{pid}/status").read_text().splitlines() if ":" in line)
    rss, peak = int(fields["VmRSS"].split()[0]) / 1024, int(fields["VmHWM"].split()[0]) / 1024
    for child in children(pid):
        more = memory_mb(child)
        rss, peak = rss + more[0], peak + more[1]
    return rss, peak


def rss_mb(pid: int) -> float:
    """Resident MB of ``pid`` and its model process (:func:`children`) together (NaN where none reports it)."""
    total = float("nan")
    for one in [pid, *children(pid)]:
        for line in Path(f"/proc/{one}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                total = (0.0 if total != total else total) + int(line.split()[1]) / 1024
    return total
