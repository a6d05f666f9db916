"""Rerun wired into the real commands: ``hil run`` + ``plant-emulator`` as two processes, ``hil demo``, signals."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from conftest import free_udp_port
from rerun.chunk import RrdReader
from rig_helpers import run_pair

from hil.viz import APP_ID, RECORDING_ID_ENV, merge_rrd, new_recording_id

ROOT = Path(__file__).resolve().parents[1]
GROUP = "239.74.163.2"


def _headless_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY", RECORDING_ID_ENV)}
    return {**env, "PYTHONUNBUFFERED": "1", **extra}


def _rows(path: Path, entity: str, store: object | None = None) -> int:
    stream = RrdReader(path).stream(store=store)  # type: ignore[arg-type]
    chunks = stream.filter(content=entity, is_static=False).to_chunks()
    return sum(c.num_rows for c in chunks)


def _bus(port: int) -> list[str]:
    return ["-i", "udp_multicast", "-c", GROUP, "--bus-kwargs", f"port={port}"]


def test_hil_run_and_plant_emulator_write_one_recording_with_one_row_per_sample(tmp_path: Path) -> None:
    """Two real processes in lockstep over udp_multicast, each with --save; the recording id from the environment
    for the emulator and --recording-id for the controller: the merge is one recording holding both."""
    port, rid, duration_s = free_udp_port(), new_recording_id(), 1.0
    ctl_rrd, emu_rrd = tmp_path / "controller.rrd", tmp_path / "emulator.rrd"
    pair = run_pair(
        [*_bus(port), "--mode", "lockstep", "--duration", f"{duration_s:g}", "--record", str(tmp_path / "truth.parquet"),
         "--save", str(emu_rrd)],
        [*_bus(port), "--mode", "lockstep", "--duration", f"{duration_s:g}", "--reference", "cardioid",
         "--record", str(tmp_path / "ctl.parquet"), "--save", str(ctl_rrd), "--recording-id", rid],
        cwd=ROOT, env=_headless_env(), emulator_env=_headless_env(**{RECORDING_ID_ENV: rid}), timeout_s=60,
    )  # fmt: skip
    pair.assert_ok()
    run = pair.controller
    assert f"recording id {rid}" in run.stdout
    merged = tmp_path / "run.rrd"
    merge_rrd([ctl_rrd, emu_rrd], merged)
    (store,) = RrdReader(merged).recordings()
    assert (store.recording_id, store.application_id) == (rid, APP_ID)
    controlled = pq.read_table(tmp_path / "ctl.parquet").num_rows
    served = pq.read_table(tmp_path / "truth.parquet").num_rows
    assert controlled == round(duration_s * 1000)
    for entity in ("/joint/1/q", "/joint/2/u", "/joint/1/d_hat", "/joint/2/sigma", "/loop/latency_us",
                   "/loop/compute_us"):  # fmt: skip
        assert _rows(merged, entity) == controlled, entity
    for entity in ("/joint/1/d_true", "/joint/2/q_true", "/joint/1/tau", "/drive/state", "/drive/rejected"):
        assert _rows(merged, entity) == served, entity


def test_sigterm_of_hil_run_and_plant_emulator_leaves_complete_rrd_files(tmp_path: Path) -> None:
    """Free-run, stopped by SIGTERM mid-run: both files have their footer and every sample the loops handled."""
    port = free_udp_port()
    ctl_rrd, emu_rrd = tmp_path / "controller.rrd", tmp_path / "emulator.rrd"
    emulator = subprocess.Popen(
        # What is tested is the shutdown; both timing allowances are 2 s, so that an OS pause of one process on a
        # busy shared VM (the demo's 100 ms were seen to be exceeded under the full suite) cannot end the run before
        # the SIGTERM does: a loop that ended by itself is in its shutdown, and exits with its own code.
        [sys.executable, "-m", "plant_emulator", *_bus(port), "--record", str(tmp_path / "truth.parquet"),
         "--save", str(emu_rrd), "--watchdog-ms", "2000"],
        cwd=ROOT, env=_headless_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    controller = subprocess.Popen(
        [sys.executable, "-m", "hil", "run", *_bus(port), "--duration", "60", "--stale-periods", "2000",
         "--record", str(tmp_path / "ctl.parquet"), "--save", str(ctl_rrd)],
        cwd=ROOT, env=_headless_env(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    try:
        assert controller.stdout is not None
        for line in controller.stdout:  # the run line comes once the logger is up and the loop starts
            if " samples at " in line:
                break
        time.sleep(1.5)
        assert controller.poll() is None, controller.stdout.read()
        controller.send_signal(signal.SIGTERM)
        ctl_out = controller.communicate(timeout=60)[0]
        emulator.send_signal(signal.SIGTERM)
        emu_out = emulator.communicate(timeout=60)[0]
    finally:
        for proc in (controller, emulator):
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert controller.returncode == 143, ctl_out
    assert emulator.returncode == 143, emu_out
    for path in (ctl_rrd, emu_rrd):
        RrdReader(path).store()  # reads the footer: raises for a file cut off without one
    controlled = pq.read_table(tmp_path / "ctl.parquet").num_rows
    assert controlled > 500
    assert _rows(ctl_rrd, "/loop/latency_us") == controlled
    assert _rows(emu_rrd, "/joint/1/d_true") == pq.read_table(tmp_path / "truth.parquet").num_rows


@pytest.mark.slow  # heavy end to end; .ci/run runs the slow tier after the default suite
def test_headless_demo_saves_one_rrd_with_a_recording_per_run_and_says_how_to_open_it(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "demo", "--out", str(out), "--duration", "0.5",
         "--bus-kwargs", f"port={free_udp_port()}"],
        cwd=ROOT, env=_headless_env(), capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    merged = out / "demo.rrd"
    assert f"rerun {merged}" in proc.stdout
    assert sorted(p.name for p in out.glob("*.rrd")) == ["demo.rrd"]  # the per-process halves are merged away
    stores = RrdReader(merged).recordings()
    assert len({s.recording_id for s in stores}) == 2  # nominal and isdob, each its own recording
    controlled = sorted(pq.read_table(out / f"step-{name}.parquet").num_rows for name in ("nominal", "isdob"))
    assert sorted(_rows(merged, "/joint/1/q", store) for store in stores) == controlled
    for store in stores:  # the emulator child's half is in the same recording as the controller's
        assert _rows(merged, "/joint/1/d_true", store) >= _rows(merged, "/joint/1/q", store) > 0


def test_demo_without_rerun_writes_no_rrd(tmp_path: Path) -> None:
    out = tmp_path / "demo"
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "demo", "--out", str(out), "--duration", "0.3", "--no-rerun",
         "--bus-kwargs", f"port={free_udp_port()}"],
        cwd=ROOT, env=_headless_env(), capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert list(out.glob("*.rrd")) == [] and "rerun " not in proc.stdout
