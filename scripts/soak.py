#!/usr/bin/env python3
"""Soak probe for `sight node`: valid camera images at a steady rate for N minutes over DDS on
loopback, with a report per minute of what the node did.

    .venv/bin/python scripts/soak.py [--minutes 10] [--rate 30] [--size 256] [--domain 140]
                                     [--sight target/release/sight] [--task "pour kettle"]
                                     [-- NODE ROS ARGS ...]

Starts the node (`sight node --ros-args -p loopback_only:=true -p domain_id:=D ...`), publishes a
task and then rgb8 images of SIZE x SIZE at RATE Hz (a moving gradient), and reads the node's
answers (sight_msgs/HoiTrajectories) and diagnostics. Every minute it prints images sent,
answers, the latency p50 / p95 / p99 of that minute's answers (InferenceInfo.latency: seconds
from the image's arrival to the answer), the node's counters (dropped, rejected, failed) and
its resident memory (VmRSS, min-max over the minute, and VmHWM); at the end one JSON line with
the totals. Needs the Python test peers (`bash .ci/run` creates .venv) and a release build.
"""
import argparse
import json
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
sys.path.insert(0, os.path.join(ROOT, "tests", "peers"))
import ros_types as rt  # noqa: E402  (sets CYCLONEDDS_URI: loopback only)
from cyclonedds.domain import DomainParticipant  # noqa: E402
from cyclonedds.pub import DataWriter  # noqa: E402
from cyclonedds.sub import DataReader  # noqa: E402
from cyclonedds.topic import Topic  # noqa: E402


def mem(pid):
    """(VmRSS, VmHWM) of `pid`, bytes."""
    out = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                out[k] = int(v.split()[0]) * 1024
    return out.get("VmRSS", 0), out.get("VmHWM", 0)


def pct(xs, q):
    if not xs:
        return float("nan")
    s = sorted(xs)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=30.0, help="images per second")
    ap.add_argument("--size", type=int, default=256, help="image side, pixels")
    ap.add_argument("--domain", type=int, default=140)
    ap.add_argument("--sight", default=os.path.join(ROOT, "target", "release", "sight"))
    ap.add_argument("--task", default="pour kettle")
    ap.add_argument("--log", default=None, help="write the node's log here (default: discarded)")
    ap.add_argument("node_args", nargs="*", help="more ROS arguments for the node (after --)")
    a = ap.parse_args()

    log = open(a.log, "w") if a.log else subprocess.DEVNULL
    node = subprocess.Popen(
        [a.sight, "node", "--ros-args", "-p", "loopback_only:=true", "-p", f"domain_id:={a.domain}", *a.node_args],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=log, env={**os.environ, "RUST_LOG": os.environ.get("RUST_LOG", "warn")},
    )
    try:
        run(a, node)
    finally:
        node.terminate()
        try:
            node.wait(10)
        except subprocess.TimeoutExpired:
            node.kill()


def run(a, node):
    dp = DomainParticipant(a.domain)
    task_w = DataWriter(dp, Topic(dp, "rt/sight/task", rt.String), qos=rt.RELIABLE)
    image_w = DataWriter(dp, Topic(dp, "rt/camera/image_raw", rt.Image), qos=rt.BEST_EFFORT)
    traj_r = DataReader(dp, Topic(dp, "rt/sight/trajectories", rt.HoiTrajectories), qos=rt.RELIABLE)
    diag_r = DataReader(dp, Topic(dp, "rt/diagnostics", rt.DiagnosticArray), qos=rt.RELIABLE)
    for e, what in [(task_w, "task writer"), (image_w, "image writer"), (traj_r, "trajectory reader")]:
        rt.wait_matched(e, what, timeout=60)
    n = a.size
    base = bytes((x * 255 // n) if c == 0 else (y * 255 // n) if c == 1 else 128 for y in range(n) for x in range(n) for c in range(3))
    frames = [list(base[k * 3 * n:] + base[:k * 3 * n]) for k in range(0, n, max(1, n // 8))]
    task_w.write(rt.String(data=a.task))
    time.sleep(0.5)

    period = 1.0 / a.rate
    t0 = time.time()
    end = t0 + a.minutes * 60
    minute_end = t0 + 60
    sent = answered = 0
    lat_all, lat_min = [], []
    rss_min = []
    diag = {}
    last_task = t0
    rows = []
    print(f"soak: {a.size}x{a.size} rgb8 at {a.rate:g} Hz for {a.minutes:g} min, node pid {node.pid}, domain {a.domain}", flush=True)
    print("minute  sent  answered  p50_s  p95_s  p99_s  dropped  rejected  failed  rss_MB(min-max)  hwm_MB", flush=True)
    minute = 1
    sent_min = answered_min = 0
    next_tick = t0

    def report():
        rss, hwm = mem(node.pid)
        rss_min.append(rss)
        row = {"minute": minute, "sent": sent_min, "answered": answered_min, "p50": pct(lat_min, 50), "p95": pct(lat_min, 95), "p99": pct(lat_min, 99),
               "dropped": diag.get("dropped_images", 0), "rejected": diag.get("rejected_messages", 0), "failed": diag.get("failed_requests", 0),
               "rss_min_mb": min(rss_min) / 1e6, "rss_max_mb": max(rss_min) / 1e6, "hwm_mb": hwm / 1e6}
        rows.append(row)
        print(f"{minute:6d} {sent_min:5d} {answered_min:9d}  {row['p50']:.3f}  {row['p95']:.3f}  {row['p99']:.3f} {row['dropped']:8d} {row['rejected']:9d} {row['failed']:7d}"
              f"  {row['rss_min_mb']:6.0f}-{row['rss_max_mb']:<6.0f}  {row['hwm_mb']:6.0f}", flush=True)

    while time.time() < end:
        if node.poll() is not None:
            sys.exit(f"the node exited with {node.returncode} after {time.time() - t0:.0f} s")
        now = time.time()
        if now >= next_tick:
            sec, nsec = int(now), int((now % 1) * 1e9)
            img = rt.Image(header=rt.Header(stamp=rt.Time(sec=sec, nanosec=nsec), frame_id="camera_color_optical_frame"),
                           height=n, width=n, encoding="rgb8", is_bigendian=0, step=3 * n, data=frames[sent % len(frames)])
            image_w.write(img)
            sent += 1
            sent_min += 1
            next_tick += period
            if next_tick < now - 1.0:  # fell behind by a second: do not burst to catch up
                next_tick = now + period
        if now - last_task > 5:
            task_w.write(rt.String(data=a.task))
            last_task = now
        for m in traj_r.take(20):
            if isinstance(m, rt.HoiTrajectories):
                answered += 1
                answered_min += 1
                lat_min.append(m.info.latency)
                lat_all.append(m.info.latency)
        for d in diag_r.take(20):
            if isinstance(d, rt.DiagnosticArray):
                diag.update(rt.counters(d))
        if sent % 6 == 0:
            rss_min.append(mem(node.pid)[0])
        if now >= minute_end:
            report()
            minute += 1
            minute_end += 60
            sent_min = answered_min = 0
            lat_min, rss_min = [], []
        time.sleep(max(0.0, min(next_tick - time.time(), 0.005)))
    if sent_min:  # the last, partial minute
        report()
    # Answers still in flight.
    t1 = time.time()
    while time.time() - t1 < 3:
        for m in traj_r.take(20):
            if isinstance(m, rt.HoiTrajectories):
                answered += 1
                lat_all.append(m.info.latency)
        for d in diag_r.take(20):
            if isinstance(d, rt.DiagnosticArray):
                diag.update(rt.counters(d))
        time.sleep(0.05)
    rss, hwm = mem(node.pid)
    summary = {"minutes": a.minutes, "rate_hz": a.rate, "size": a.size, "sent": sent, "answered": answered,
               "node_answered": diag.get("answered", 0), "dropped": diag.get("dropped_images", 0),
               "rejected": diag.get("rejected_messages", 0), "failed": diag.get("failed_requests", 0),
               "latency_p50": pct(lat_all, 50), "latency_p95": pct(lat_all, 95), "latency_p99": pct(lat_all, 99),
               "rss_mb_end": rss / 1e6, "hwm_mb": hwm / 1e6,
               "rss_mb_range": [min(r["rss_min_mb"] for r in rows), max(r["rss_max_mb"] for r in rows)] if rows else None}
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
