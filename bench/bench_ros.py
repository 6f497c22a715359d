"""Benchmark of the live ROS 2 mirror: lag and dropped messages at the device rate.

Starts ``exotwin mirror`` as its own process (as deployed), publishes a crank ramp at the
device rate from a stand-in device node, listens to the bridge's full joint states, stops
the bridge with SIGINT and prints one table:

- sent / received by the bridge / published / received by the listener, and the drops
  between them (device → bridge from the bridge's own count, bridge → listener from the
  listener's);
- device lateness: header stamp → the stand-in device actually published it (its thread
  shares a process with the listener), p50 / p95 — part of every lag below;
- bridge lag: header stamp → all outputs of that sample published (the bridge's clock,
  same host), p50 / p95 / max;
- end-to-end lag: header stamp → full joint state received by the listener, p50 / p95;
- processing: message taken → outputs published, p50 / p95;
- bridge CPU per message: the bridge process's CPU time (all threads, start-up excluded)
  per device message — the load-independent cost; above 1 ms the bridge cannot keep a
  1 kHz device on one core.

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


def run(seconds: float = 5.0, rate: float = 1000.0) -> dict[str, Any]:
    """Run the benchmark once.

    Args:
        seconds: Length of the ramp [s].
        rate: Device rate [Hz].

    Returns:
        The measurements (lags in ms).
    """
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(10 + os.getpid() % 90))
    import numpy as np
    import rclpy
    from rclpy.context import Context
    from sensor_msgs.msg import JointState

    from app.live.replay import JointStateRecord
    from app.live.ros_bridge import OUTPUT_QOS, DevicePlayer, Spinner, stamp_to_seconds

    ns, device_topic = "/bench", "/bench_device/joint_states"
    command = ["-m", "app.cli", "mirror", "--namespace", ns, "--device-topic", device_topic]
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
    spinner = None
    try:
        player = DevicePlayer(node, device_topic)
        node.create_subscription(
            JointState,
            f"{ns}/joint_states",
            lambda msg: arrivals.append((time.time(), stamp_to_seconds(msg.header.stamp))),
            OUTPUT_QOS,
        )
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
        published_at = player.play(records)
        end = time.monotonic() + 15
        while len(arrivals) < n and time.monotonic() < end:
            time.sleep(0.05)
        time.sleep(0.2)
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
    if bridge.returncode != 0 or not out.strip():
        raise RuntimeError(f"bridge failed ({bridge.returncode}): {err[-2000:]}")
    final = json.loads(out.strip().splitlines()[-1])
    lag = np.array([arrival - stamp for arrival, stamp in arrivals]) * 1e3
    late = np.array([at - r.stamp for at, r in zip(published_at, records, strict=True)]) * 1e3
    received = final["mirror"]["received"]
    published = final["bridge"]["published"]
    return {
        "rate_hz": rate,
        "seconds": seconds,
        "sent": n,
        "bridge_received": received,
        "published": published,
        "listener_received": len(arrivals),
        "dropped_device_to_bridge": n - received,
        "dropped_bridge_to_listener": published - len(arrivals),
        "rejected": final["mirror"]["rejected_total"],
        "device_late_ms_p50": float(np.percentile(late, 50)),
        "device_late_ms_p95": float(np.percentile(late, 95)),
        "bridge_lag_ms_p50": final["bridge"]["lag_ms_p50"],
        "bridge_lag_ms_p95": final["bridge"]["lag_ms_p95"],
        "bridge_lag_ms_max": final["bridge"]["lag_ms_max"],
        "end_to_end_lag_ms_p50": float(np.percentile(lag, 50)) if lag.size else None,
        "end_to_end_lag_ms_p95": float(np.percentile(lag, 95)) if lag.size else None,
        "processing_ms_p50": final["bridge"]["processing_ms_p50"],
        "processing_ms_p95": final["bridge"]["processing_ms_p95"],
        "bridge_cpu_ms_per_message": final["bridge"]["cpu_ms_per_message"],
        "load_average_1min": os.getloadavg()[0],
    }


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="ramp length [s]")
    parser.add_argument("--rate", type=float, default=1000.0, help="device rate [Hz]")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = parser.parse_args(argv)
    result = run(args.seconds, args.rate)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    width = max(len(k) for k in result)
    for key, value in result.items():
        shown = f"{value:.3f}" if isinstance(value, float) else str(value)
        print(f"{key:<{width}}  {shown}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(REPO))
    sys.exit(main())
