"""Benchmark of the live ROS 2 mirror: CPU per message, lag and drops at the device rate.

Starts ``exotwin mirror`` as its own process (as deployed, default output rate 100 Hz),
publishes a crank ramp at the device rate from a stand-in device node, listens to 1, 3 or
all of the bridge's outputs, idle or beside a busy neighbour process (one core spinning),
stops the bridge with SIGINT and prints one row per case:

- bridge CPU per message: the bridge process's CPU time (all threads, DDS included) per
  device message — the load-independent cost (target ≤ 0.1 ms at 1 kHz);
- bridge lag: header stamp → all outputs of the published sample published, p50 / p95 /
  max (the bridge's clock, same host); it contains the stand-in device's own lateness;
- publish → out: the device's DDS write of that sample → its outputs published, p50 / p95
  / max — the lag the mirror adds (target p95 ≤ 5 ms);
- CPU by thread (a second table): the device thread (``exotwin-device``: take, validate,
  evaluate, publish), Fast DDS's receive (``dds.shm``, ``dds.udp``) and event threads, the
  executor (``python``: status, parameters), from ``/proc`` while the ramp played;
- drops: device messages the bridge never saw (sent − received) plus those it counted from
  the publisher's sequence numbers; rejected (should be 0: the ramp is clean);
- device lateness p95: header stamp → the stand-in actually published (part of every lag).

Usage::

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python bench/bench_ros.py \\
        [--seconds 5] [--rate 1000] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

__all__ = ["main", "run"]

REPO = Path(__file__).resolve().parents[1]


_OUTPUTS = {
    "1": ("joint_states",),
    "3": ("joint_states", "fingertip_wrench", "torque_error"),
    "all": (
        "joint_states",
        "fingertip_wrench",
        "cuff_wrench/loop1",
        "cuff_wrench/loop2",
        "cuff_wrench/loop3",
        "closure_residual",
        "torque_error",
    ),
}


def _thread_cpu(pid: int) -> dict[str, tuple[str, float]]:
    """CPU time [s] of each thread of process ``pid`` (Linux ``/proc``): tid → (name, s)."""
    out: dict[str, tuple[str, float]] = {}
    tick = os.sysconf("SC_CLK_TCK")
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                text = f.read()
        except OSError:
            continue
        name = text[text.index("(") + 1 : text.rindex(")")]
        fields = text[text.rindex(")") + 2 :].split()
        out[tid] = (name, (int(fields[11]) + int(fields[12])) / tick)
    return out


def _thread_cpu_delta(
    before: dict[str, tuple[str, float]], after: dict[str, tuple[str, float]]
) -> dict[str, float]:
    """CPU time [s] per thread name between two :func:`_thread_cpu` snapshots."""
    totals: dict[str, float] = {}
    for tid, (name, cpu) in after.items():
        spent = cpu - before.get(tid, (name, 0.0))[1]
        if spent > 0:
            totals[name] = totals.get(name, 0.0) + spent
    return dict(sorted(totals.items(), key=lambda item: -item[1]))


def _busy() -> subprocess.Popen:
    """A neighbour process spinning one core."""
    return subprocess.Popen([sys.executable, "-c", "while True: pass"])


def run(
    seconds: float = 5.0,
    rate: float = 1000.0,
    outputs: str = "all",
    busy: bool = False,
    output_rate: float = 100.0,
) -> dict[str, Any]:
    """Run the benchmark once.

    Args:
        seconds: Length of the ramp [s].
        rate: Device rate [Hz].
        outputs: Which outputs are subscribed: ``"1"``, ``"3"`` or ``"all"``.
        busy: Run a busy neighbour process (one core spinning) meanwhile.
        output_rate: The bridge's output rate [Hz] (0 = every sample).

    Returns:
        The measurements (lags in ms).
    """
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(10 + os.getpid() % 90))
    import numpy as np
    import rclpy
    from geometry_msgs.msg import WrenchStamped
    from rclpy.context import Context
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64

    from app.live.replay import JointStateRecord
    from app.live.ros_bridge import OUTPUT_QOS, DevicePlayer, Spinner, stamp_to_seconds

    ns, device_topic = "/bench", "/bench_device/joint_states"
    command = ["-m", "app.cli", "mirror", "--namespace", ns, "--device-topic", device_topic]
    command += ["--output-rate", str(output_rate)]
    neighbour = _busy() if busy else None
    bridge = subprocess.Popen(
        [sys.executable, *command],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    context = Context()
    rclpy.init(context=context)
    node = rclpy.create_node("bench_device", context=context)
    arrivals: list[tuple[float, float]] = []
    other = [0]
    spinner = None
    try:
        player = DevicePlayer(node, device_topic)
        node.create_subscription(
            JointState,
            f"{ns}/joint_states",
            lambda msg: arrivals.append((time.time(), stamp_to_seconds(msg.header.stamp))),
            OUTPUT_QOS,
        )

        def count(_msg: Any) -> None:
            other[0] += 1

        for topic in _OUTPUTS[outputs][1:]:
            kind = WrenchStamped if "wrench" in topic else Float64
            node.create_subscription(kind, f"{ns}/{topic}", count, OUTPUT_QOS)
        spinner = Spinner(node)
        if not player.wait_for_subscribers(timeout=60):
            raise RuntimeError("the bridge never subscribed to the device topic")
        deadline = time.monotonic() + 30
        while node.count_publishers(f"{ns}/joint_states") < 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.5)
        n = round(seconds * rate)
        start_ns = round((time.time() + 0.05) * 1e9)
        period_ns = round(1e9 / rate)
        records = []
        for k in range(n):
            total = start_ns + k * period_ns
            records.append(
                JointStateRecord(
                    total // 1_000_000_000,
                    total % 1_000_000_000,
                    ("crank",),
                    (-0.3 + 1.8 * k / n,),
                    (1.8 * rate / n,),
                    (0.01,),
                )
            )
        before = _thread_cpu(bridge.pid)
        published_at = player.play(records)
        threads = _thread_cpu_delta(before, _thread_cpu(bridge.pid))
        time.sleep(0.5)
    finally:
        if spinner is not None:
            spinner.stop()
        node.destroy_node()
        rclpy.shutdown(context=context)
        bridge.send_signal(signal.SIGINT)
        try:
            out, err = bridge.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            bridge.kill()
            out, err = bridge.communicate()
        if neighbour is not None:
            neighbour.kill()
            neighbour.wait()
    if bridge.returncode != 0 or not out.strip():
        raise RuntimeError(f"bridge failed ({bridge.returncode}): {err[-2000:]}")
    final = json.loads(out.strip().splitlines()[-1])
    lag = np.array([arrival - stamp for arrival, stamp in arrivals]) * 1e3
    late = np.array([at - r.stamp for at, r in zip(published_at, records, strict=True)]) * 1e3
    received = final["mirror"]["received"]
    return {
        "outputs": outputs,
        "neighbour": "busy" if busy else "idle",
        "rate_hz": rate,
        "output_rate_hz": output_rate,
        "sent": n,
        "bridge_received": received,
        "accepted": final["mirror"]["accepted"],
        "published": final["bridge"]["published"],
        "dropped": n - received + final["mirror"]["dropped"],
        "rejected": final["mirror"]["rejected_total"],
        "bridge_cpu_ms_per_message": final["bridge"]["cpu_ms_per_message_active"],
        "bridge_cpu_ms_per_message_with_startup": final["bridge"]["cpu_ms_per_message"],
        "bridge_lag_ms_p50": final["bridge"]["lag_ms_p50"],
        "bridge_lag_ms_p95": final["bridge"]["lag_ms_p95"],
        "bridge_lag_ms_max": final["bridge"]["lag_ms_max"],
        "pipeline_ms_p50": final["bridge"]["pipeline_ms_p50"],
        "pipeline_ms_p95": final["bridge"]["pipeline_ms_p95"],
        "pipeline_ms_max": final["bridge"]["pipeline_ms_max"],
        "end_to_end_lag_ms_p50": float(np.percentile(lag, 50)) if lag.size else None,
        "end_to_end_lag_ms_p95": float(np.percentile(lag, 95)) if lag.size else None,
        "device_late_ms_p95": float(np.percentile(late, 95)),
        "max_batch": final["bridge"]["max_batch"],
        "cpu_ms_per_message_by_thread": {name: spent * 1e3 / n for name, spent in threads.items()},
        "load_average_1min": os.getloadavg()[0],
    }


_COLUMNS = (
    ("outputs", "outputs", "{}"),
    ("neighbour", "neighbour", "{}"),
    ("bridge_cpu_ms_per_message", "CPU/msg ms", "{:.3f}"),
    ("bridge_lag_ms_p50", "lag p50 ms", "{:.2f}"),
    ("bridge_lag_ms_p95", "lag p95 ms", "{:.2f}"),
    ("bridge_lag_ms_max", "lag max ms", "{:.1f}"),
    ("pipeline_ms_p50", "publish→out p50 ms", "{:.2f}"),
    ("pipeline_ms_p95", "publish→out p95 ms", "{:.2f}"),
    ("pipeline_ms_max", "publish→out max ms", "{:.1f}"),
    ("dropped", "dropped", "{}"),
    ("rejected", "rejected", "{}"),
    ("published", "published", "{}"),
    ("device_late_ms_p95", "device late p95 ms", "{:.2f}"),
    ("load_average_1min", "load", "{:.1f}"),
)


def _cell(fmt: str, value: Any) -> str:
    return "n/a" if value is None else fmt.format(value)


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="ramp length [s]")
    parser.add_argument("--rate", type=float, default=1000.0, help="device rate [Hz]")
    parser.add_argument(
        "--output-rate", type=float, default=100.0, help="bridge output rate [Hz] (0 = all)"
    )
    parser.add_argument("--outputs", nargs="+", default=["1", "3", "all"], choices=sorted(_OUTPUTS))
    parser.add_argument(
        "--neighbour", nargs="+", default=["idle", "busy"], choices=["idle", "busy"]
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    results = [
        run(args.seconds, args.rate, outputs, neighbour == "busy", args.output_rate)
        for neighbour in args.neighbour
        for outputs in args.outputs
    ]
    if args.json:
        print(json.dumps(results, indent=2))
        return 0
    print("| " + " | ".join(title for _, title, _ in _COLUMNS) + " |")
    print("|" + "|".join("---" for _ in _COLUMNS) + "|")
    for result in results:
        cells = (_cell(fmt, result[key]) for key, _, fmt in _COLUMNS)
        print("| " + " | ".join(cells) + " |")
    # where the CPU goes: per thread of the bridge process, while the ramp played
    names: list[str] = []
    for result in results:
        for name in result["cpu_ms_per_message_by_thread"]:
            group = _thread_group(name)
            if group not in names:
                names.append(group)
    print()
    print("| outputs | neighbour | " + " | ".join(f"{n} CPU/msg ms" for n in names) + " |")
    print("|---|---|" + "|".join("---" for _ in names) + "|")
    for result in results:
        by_group: dict[str, float] = {}
        for name, value in result["cpu_ms_per_message_by_thread"].items():
            group = _thread_group(name)
            by_group[group] = by_group.get(group, 0.0) + value
        cells = (f"{by_group.get(n, 0.0):.3f}" for n in names)
        print(f"| {result['outputs']} | {result['neighbour']} | " + " | ".join(cells) + " |")
    return 0


def _thread_group(name: str) -> str:
    """Thread name without its per-process number (``dds.shm.4711`` → ``dds.shm``)."""
    head, _, tail = name.rpartition(".")
    return head if head and tail.isdigit() else name


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
