"""The transport floor against the rig's own cycle, on the same bus, in the same run.

Two processes, each pinned to a core of its own where the machine has two:

- a *probe* (:data:`_PROBE`, bare python-can and the wire codec, nothing of the rig) plays the drive's side;
- this process holds the other side: a bare python-can echo (one frame in, the same data back: the floor) and the
  real controller, :class:`hil.loop.ControlLoop` with the I-SDOB through the v1 drive link, as ``hil run`` has it.

The probe alternates blocks of samples between the two, paced at 1 kHz, so both see the same machine weather:

- floor: one frame out, one frame back; the probe times send -> receive of the echo;
- rig cycle: what a drive sees of the rig, STATUS every 10 samples, FEEDBACK_J1, FEEDBACK_J2 out, COMMAND back; the
  probe times its first frame's send -> receive of the command answering the sample (feedback in, command out).

The controller runs in lockstep so that it waits for the probe's floor blocks (the per-sample path is the same code
in both modes). Each side is on its own bus (a private udp_multicast port each; on SocketCAN the ids keep them
apart). Every udp_multicast bus here is opened as the rig opens its own (:func:`hil.rig.buses.tune_bus`: loopback,
receive buffer, :mod:`hil.rig.udpframing`'s codec of python-can's framing), the floor's too, so the ratio compares
the rig with the same transport. Result: the rig / floor ratio of the medians and of the p99s. Target (issue 14):
median ratio <= 1.5.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
from collections.abc import Sequence
from typing import Any

import can

from firmware_proto.calibration import load_calibration
from hil.benchmarks import Report, quantiles_us
from hil.controllers import load_law
from hil.law import RigContext
from hil.loop import ControlLoop, LoopConfig
from hil.references import StepReference
from hil.rig.buses import free_udp_port, receive_only, tune_bus
from hil.rig.process import Mode
from hil.rig.realtime import pinned, usable_cpus

NAME = "transport"
DESCRIPTION = "transport floor (bare python-can ping-pong) vs the rig's cycle (J1, J2 -> COMMAND), same bus, 1 kHz"
TARGET_RATIO = 1.5
PING_ID = 0x7E0
ECHO_ID = 0x7E1

_PROBE = r"""
import json, os, sys, time
import can
from firmware_proto import PROTOCOL_VERSION
from firmware_proto.frames import encode_feedback, encode_status, frame_ids
from hil.rig.buses import tune_bus
floor_kw, rig_kw = json.loads(sys.argv[1]), json.loads(sys.argv[2])
blocks, per_block, period_s, cpu = int(sys.argv[3]), int(sys.argv[4]), float(sys.argv[5]), int(sys.argv[6])
if cpu >= 0:
    os.sched_setaffinity(0, {cpu})
PING, ECHO = 0x7E0, 0x7E1
ids = frame_ids(1)
floor, rig = can.Bus(**floor_kw), can.Bus(**rig_kw)
for b in (floor, rig):
    tune_bus(b)
floor.set_filters([{"can_id": ECHO, "can_mask": 0x7FF, "extended": False}])
rig.set_filters([{"can_id": ids.command, "can_mask": 0x7FF, "extended": False}])
print("ready", flush=True)
sys.stdin.readline()  # the controller is up
perf, sleep = time.perf_counter_ns, time.sleep
period_ns = round(period_s * 1e9)
out = {"floor": [], "rig": [], "lost": 0}
seq = 0
state = 0

def wait_until(deadline):
    left = deadline - perf()
    if left > 0:
        sleep(left / 1e9)

def rig_sample(k):
    global state
    frames = []
    if k % 10 == 0:
        frames.append(can.Message(arbitration_id=ids.status, is_extended_id=False,
                                  data=encode_status(state, 0, 0, 0x1234, 0, PROTOCOL_VERSION)))
    s = k & 0xFF
    frames.append(can.Message(arbitration_id=ids.feedback_j1, is_extended_id=False, data=encode_feedback(0, 0, s)))
    frames.append(can.Message(arbitration_id=ids.feedback_j2, is_extended_id=False, data=encode_feedback(0, 0, s)))
    t0 = perf()
    for f in frames:
        rig.send(f)
    while True:
        m = rig.recv(1.0)
        if m is None:
            return None
        if m.data[4] == s:
            state = 1
            return perf() - t0

deadline = perf()
k = 0
for b in range(blocks):
    for i in range(per_block):
        deadline += period_ns
        wait_until(deadline)
        seq = (seq + 1) & 0xFFFFFFFF
        t0 = perf()
        floor.send(can.Message(arbitration_id=PING, is_extended_id=False, data=seq.to_bytes(8, "little")))
        while True:
            m = floor.recv(1.0)
            if m is None:
                out["lost"] += 1
                break
            if int.from_bytes(m.data, "little") == seq:
                out["floor"].append(perf() - t0)
                break
    for i in range(per_block + (1 if b == blocks - 1 else 0)):  # the last sample gets the disable
        deadline += period_ns
        wait_until(deadline)
        rtt = rig_sample(k)
        k += 1
        if rtt is None:
            out["lost"] += 1
        elif i < per_block:
            out["rig"].append(rtt)
floor.shutdown(); rig.shutdown()
print(json.dumps(out), flush=True)
"""


def _echo(bus: can.BusABC, stop: threading.Event) -> None:
    """The floor's far end: bare python-can, every ping answered with its data."""
    while not stop.is_set():
        msg = bus.recv(0.05)
        if msg is not None and msg.arbitration_id == PING_ID:
            bus.send(can.Message(arbitration_id=ECHO_ID, data=msg.data, is_extended_id=False))


def measure(bus_kwargs: tuple[dict[str, Any], dict[str, Any]], blocks: int, per_block: int) -> dict[str, Any]:
    """One side-by-side run on the given (floor, rig) buses: rtt lists in ns and the controller's summary."""
    cpus = usable_cpus()
    mine, probe_cpu = ({cpus[0]}, cpus[1]) if len(cpus) >= 2 else (None, -1)
    floor_kw, rig_kw = bus_kwargs
    cal = load_calibration()
    probe = subprocess.Popen([sys.executable, "-c", _PROBE, json.dumps(floor_kw), json.dumps(rig_kw), str(blocks),
                              str(per_block), str(cal.period_s), str(probe_cpu)],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert probe.stdin is not None and probe.stdout is not None
    try:
        if probe.stdout.readline().strip() != "ready":
            raise RuntimeError("the transport probe did not start")
        with pinned(mine):
            floor_bus, rig_bus = can.Bus(**floor_kw), can.Bus(**rig_kw)
            stop = threading.Event()
            echo = threading.Thread(target=_echo, args=(floor_bus, stop), name="bench-echo")
            try:
                for b in (floor_bus, rig_bus):
                    tune_bus(b)
                floor_bus.set_filters([{"can_id": PING_ID, "can_mask": 0x7FF, "extended": False}])
                law = load_law("isdob", RigContext.for_rig(cal)).law
                loop = ControlLoop(rig_bus, LoopConfig(cal, StepReference(), mode=Mode.LOCKSTEP,
                                                       duration_s=blocks * per_block * cal.period_s), law)  # fmt: skip
                receive_only(rig_bus, loop.link.receive_ids)
                echo.start()
                probe.stdin.write("go\n")
                probe.stdin.flush()
                result = loop.run()
            finally:
                stop.set()
                if echo.is_alive():
                    echo.join()
                floor_bus.shutdown()
                rig_bus.shutdown()
        line = probe.stdout.readline()
        probe.wait(30)
    finally:
        if probe.poll() is None:
            probe.kill()
            probe.wait()
    if not line:
        raise RuntimeError("the transport probe gave no result")
    return {**json.loads(line), "result": result}


def _buses() -> list[tuple[str, tuple[dict[str, Any], dict[str, Any]]]]:
    udp = [{"interface": "udp_multicast", "channel": "239.74.163.2", "port": free_udp_port()} for _ in range(2)]
    out: list[tuple[str, tuple[dict[str, Any], dict[str, Any]]]] = [("udp_multicast", (udp[0], udp[1]))]
    if os.path.exists("/sys/class/net/vcan0"):
        vcan = {"interface": "socketcan", "channel": "vcan0"}
        out.append(("socketcan", (vcan, dict(vcan))))
    return out


def run(report: Report, quick: bool, buses: Sequence[str] | None = None) -> None:
    blocks, per_block = (4, 250) if quick else (10, 500)
    per_bus: dict[str, Any] = {}
    for name, kwargs in _buses():
        if buses is not None and name not in buses:
            continue
        got = measure(kwargs, blocks, per_block)
        floor, rig = quantiles_us(got["floor"]), quantiles_us(got["rig"])
        result = got["result"]
        ratio, ratio_p99 = rig["median"] / floor["median"], rig["p99"] / floor["p99"]
        entry: dict[str, Any] = {
            "floor_rtt_us": floor,
            "rig_cycle_us": rig,
            "rig_over_floor": ratio,
            "rig_over_floor_p99": ratio_p99,
            "controller_latency_us": {"median": result.summary.latency_median_us,
                                      "p99": result.summary.latency_p99_us},
            "samples": {"floor": len(got["floor"]), "rig": len(got["rig"]), "lost": got["lost"]},
        }
        per_bus[name] = entry
        verdict = "meets" if ratio <= TARGET_RATIO else "MISSES"
        report.add(NAME, f"{name}: floor rtt median / p99", f"{floor['median']:.1f} / {floor['p99']:.1f}", "us")
        report.add(NAME, f"{name}: rig cycle median / p99", f"{rig['median']:.1f} / {rig['p99']:.1f}", "us")
        report.add(NAME, f"{name}: rig / floor, medians (target <= {TARGET_RATIO:g}: {verdict})",
                   ratio, "x")  # fmt: skip
        report.add(NAME, f"{name}: rig / floor, p99s", ratio_p99, "x")
        report.add(NAME, f"{name}: controller's own latency median (recv -> send)",
                   result.summary.latency_median_us, "us")  # fmt: skip
        if not result.ok:
            report.add(NAME, f"{name}: controller run", f"{result.reason}: {result.message}")
    if "udp_multicast" in per_bus:
        main = per_bus["udp_multicast"]
        report.put("floor_rtt_us", {"median": main["floor_rtt_us"]["median"], "p99": main["floor_rtt_us"]["p99"]})
        report.put("rig_cycle_us", {"median": main["rig_cycle_us"]["median"], "p99": main["rig_cycle_us"]["p99"]})
        report.put("rig_over_floor", main["rig_over_floor"])
        report.put("rig_over_floor_p99", main["rig_over_floor_p99"])
    report.put("transport", per_bus)
