"""``plant-emulator`` as users run it: usage errors, exit codes, a cross-process run over udp_multicast, SIGTERM."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import can
import pyarrow.parquet as pq
import pytest
from conftest import bus_kwargs, free_udp_port
from emulator_fakes import ENABLE, RESET, Controller

from firmware_proto import PROTOCOL_VERSION
from firmware_proto.calibration import load_calibration
from firmware_proto.frames import decode_feedback, decode_status
from hil.rig.arm import ArmModel
from plant_emulator import ccore, cli
from plant_emulator.truth import COLUMNS

CAL = load_calibration()
IDS = CAL.ids
ARM = ArmModel(0.3)  # the test knows the true payload: exact gravity compensation
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["--payload", "-0.1"], "--payload"),
        (["--rate", "0"], "--rate"),
        (["--delay", "0.001"], "--delay"),
        (["--node-id", "0"], "--node-id"),
        (["--node-id", "128"], "--node-id"),
        (["--disturbance", "1:step:0.1"], "--disturbance"),
        (["--watchdog-ms", "0.5"], "--watchdog-ms"),
        (["--current-lag", "-1"], "--current-lag"),
        (["--config", "/nonexistent/rig.toml"], "--config"),
        (["--lockstep-timeout", "0"], "--lockstep-timeout"),
        (["--duration", "0"], "--duration"),
        (["--nominal-payload", "-1"], "--nominal-payload"),
        (["--lockstep-timeout", "300"], "--lockstep-timeout"),  # beyond the core's 32-bit tick clock
        (["--drive-core", "rust"], "--drive-core"),
    ],
)
def test_impossible_settings_exit_2_naming_the_option(argv: list[str], option: str,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main([*argv, "-i", "virtual", "-c", "unused"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert option in err and "Traceback" not in err


@pytest.fixture
def no_compiler(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[None]:
    """No cc, gcc or clang on PATH, an empty build cache, nothing loaded yet."""
    from plant_emulator import engine

    monkeypatch.delenv("CC", raising=False)
    monkeypatch.setenv("PATH", str(tmp_path))
    monkeypatch.setenv(ccore.CACHE_ENV, str(tmp_path / "cache"))
    ccore.load_library.cache_clear()
    engine.load_engine.cache_clear()
    yield
    ccore.load_library.cache_clear()
    engine.load_engine.cache_clear()


@pytest.mark.parametrize("core", ["c", "native"])
def test_a_compiled_drive_core_without_a_compiler_says_so_and_exits_2(core: str, no_compiler: None,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli.main(["-i", "virtual", "-c", str(bus_kwargs("virtual")["channel"]), "--drive-core", core,
                  "--mode", "lockstep", "--duration", "0.01"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert f"--drive-core {core}: no C compiler found" in err and "--drive-core python" in err
    assert "Traceback" not in err


def test_drive_core_auto_without_a_compiler_runs_the_python_core_and_says_so(
        tmp_path: Path, no_compiler: None, caplog: pytest.LogCaptureFixture) -> None:  # fmt: skip
    """A fresh machine with no compiler: the default still serves (the same frames, only slower) and the
    recording's metadata names the core that ran."""
    from hil.rig.table import read_metadata

    record = tmp_path / "truth.parquet"
    with caplog.at_level("INFO", logger="plant_emulator.node"):
        code = cli.main(["-i", "virtual", "-c", str(bus_kwargs("virtual")["channel"]), "--mode", "lockstep",
                         "--duration", "0.01", "--lockstep-timeout", "0.3", "--record", str(record)])
    assert code == 1  # nobody answered: the lockstep timeout (the point is that it ran)
    assert read_metadata(record)["drive_core"] == "python"
    assert "--drive-core auto: the Python core runs" in caplog.text and "no C compiler found" in caplog.text


def test_lockstep_timeout_exits_1(tmp_path: Path) -> None:
    kw = bus_kwargs("virtual")
    record = tmp_path / "t.parquet"
    code = cli.main(["-i", "virtual", "-c", str(kw["channel"]), "--mode", "lockstep", "--lockstep-timeout", "0.25",
                     "--record", str(record)])
    assert code == 1
    assert pq.read_table(record).num_rows == 0  # nothing answered, nothing recorded, and the file is complete


def _emulator(port: int, *args: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "plant_emulator", "-i", "udp_multicast", "-c", "239.74.163.2",
         "--bus-kwargs", f"port={port}", *args],
        cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def pd_controller(bus: can.BusABC, n_last: int, target: tuple[float, float], deadline_s: float) -> dict[str, object]:
    """A scripted PD + gravity-compensation controller: answers each sample, repeats answer repeated samples."""
    ctl = Controller()
    j1_by_seq: dict[int, tuple[int, int, int]] = {}
    answered: dict[int, tuple[int, int, int]] = {}
    served = 0
    statuses = []
    q = (math.nan, math.nan)
    end = time.monotonic() + deadline_s
    while time.monotonic() < end:
        msg = bus.recv(0.5)
        if msg is None:
            continue
        ctl.observe(msg)
        if msg.arbitration_id == IDS.status:
            statuses.append(decode_status(msg.data))
        elif msg.arbitration_id == IDS.feedback_j1:
            fb = decode_feedback(msg.data)
            j1_by_seq[fb.seq] = tuple(fb)  # type: ignore[assignment]
        elif msg.arbitration_id == IDS.feedback_j2:
            c2, p2, seq = decode_feedback(msg.data)
            if seq not in j1_by_seq:
                continue
            if seq in answered:  # a repeated sample: the same command, next alive counter
                bus.send(ctl.msg(*answered[seq]))
                continue
            answered.pop((seq - 2) & 0xFF, None)
            c1, p1, _ = j1_by_seq[seq]
            q = (-math.pi / 2 + c1 * CAL.joints[0].rad_per_count, c2 * CAL.joints[1].rad_per_count)
            w = (CAL.velocity_from_period(0, p1), CAL.velocity_from_period(1, p2))
            g1, g2 = ARM.gravity(*q)
            u1 = 4.0 * (target[0] - q[0]) - 0.4 * w[0] + g1
            u2 = 0.6 * (target[1] - q[1]) - 0.06 * w[1] + g2
            last = served == n_last
            flags = 0 if last else ENABLE | (RESET if served == 0 else 0)
            cmd = (CAL.joints[0].torque_to_dac(u1), CAL.joints[1].torque_to_dac(u2), seq, flags)
            answered[seq] = cmd
            bus.send(ctl.msg(*cmd))
            served += 1
            if last:
                return {"q": q, "served": served, "statuses": statuses}
    raise AssertionError(f"controller gave up after {served} samples")


def test_cross_process_lockstep_over_udp_multicast(tmp_path: Path) -> None:
    port = free_udp_port()
    record = tmp_path / "truth.parquet"
    bus = can.Bus(interface="udp_multicast", channel="239.74.163.2", port=port)
    n = 1000
    proc = _emulator(port, "--mode", "lockstep", "--duration", str(n / 1000), "--record", str(record),
                     "--payload", "0.3", "--lockstep-timeout", "10")
    try:
        target = (-math.pi / 2 + 0.5, 0.4)
        got = pd_controller(bus, n, target, deadline_s=40.0)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        bus.shutdown()
    assert proc.returncode == 0, err
    assert "1001 samples" in err and "ended: done" in err  # the one-line summary
    q = got["q"]
    assert abs(q[0] - target[0]) < 0.05 and abs(q[1] - target[1]) < 0.05  # type: ignore[index]
    statuses = got["statuses"]
    assert statuses and all(s.version == PROTOCOL_VERSION for s in statuses)  # type: ignore[union-attr]
    table = pq.read_table(record)
    assert tuple(table.column_names) == COLUMNS and table.num_rows == n + 1
    t = table.column("t").to_pylist()
    assert t[0] == 0.0 and t[-1] == pytest.approx(n / 1000)
    # The truth the controller could not see agrees with what it measured.
    assert table.column("q1")[-1].as_py() == pytest.approx(q[0], abs=2 * CAL.joints[0].rad_per_count)  # type: ignore[index]


def test_sigterm_during_free_run_leaves_a_complete_recording(tmp_path: Path) -> None:
    port = free_udp_port()
    record = tmp_path / "free.parquet"
    bus = can.Bus(interface="udp_multicast", channel="239.74.163.2", port=port)
    proc = _emulator(port, "--mode", "free-run", "--record", str(record))
    try:
        frames = 0
        end = time.monotonic() + 15.0
        while frames < 1500 and time.monotonic() < end:  # wait until it really runs (~1.5 s of samples)
            msg = bus.recv(0.5)
            if msg is not None and msg.arbitration_id == IDS.feedback_j1:
                frames += 1
        assert frames >= 1500
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        bus.shutdown()
    assert proc.returncode == 143, err
    table = pq.read_table(record)
    assert tuple(table.column_names) == COLUMNS and table.num_rows >= 1500
    assert "ended: stopped" in err


def test_python_dash_m_and_entry_point_help() -> None:
    done = subprocess.run([sys.executable, "-m", "plant_emulator", "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=30, env={**os.environ})
    assert done.returncode == 0 and "--mode" in done.stdout and "--record" in done.stdout


def test_config_file_sets_node_id_and_rate(tmp_path: Path) -> None:
    rig = tmp_path / "rig.toml"
    text = (ROOT / "firmware_proto" / "rig.toml").read_text(encoding="utf-8")
    rig.write_text(text.replace("node_id = 1 ", "node_id = 5 ").replace("sample_rate_hz = 1000.0", "sample_rate_hz = 500.0"),
                   encoding="utf-8")
    kw = bus_kwargs("virtual")
    listener = can.Bus(**kw)
    try:
        code = cli.main(["-i", "virtual", "-c", str(kw["channel"]), "--config", str(rig), "--mode", "lockstep",
                         "--lockstep-timeout", "0.15"])
        ids = set()
        while (msg := listener.recv(0.05)) is not None:
            ids.add(msg.arbitration_id)
    finally:
        listener.shutdown()
    assert code == 1 and ids == {0x185, 0x285, 0x385}
    with pytest.raises(SystemExit) as exc:  # 500 Hz: a 2 ms period, so a 1.5 ms delay is fine, 2 ms is not
        cli.main(["-i", "virtual", "-c", "x", "--config", str(rig), "--delay", "0.002"])
    assert exc.value.code == 2


def test_options_reach_the_node_config() -> None:
    args = cli.build_parser().parse_args([
        "--payload", "0.1", "--friction", "none", "--disturbance", "1:const:0.05", "--disturbance", "2:sine:0.02@3hz",
        "--current-lag", "0.0005", "--watchdog-ms", "50", "--mode", "lockstep", "--delay", "0.0002",
        "--lockstep-timeout", "2", "--duration", "1.5", "--rate", "2000", "--node-id", "9",
    ])
    cfg = cli.config_from_args(args)
    assert cfg.plant.payload_kg == 0.1 and all(f.coulomb_nm == 0 and f.viscous_nms_per_rad == 0 for f in cfg.plant.friction)
    assert [d.spec() for d in cfg.plant.disturbances] == ["1:const:0.05", "2:sine:0.02@3hz"]
    assert cfg.plant.current_lag_s == 0.0005 and cfg.watchdog_s == 0.05 and cfg.delay_s == 0.0002
    assert cfg.calibration.node_id == 9 and cfg.calibration.sample_rate_hz == 2000.0
    assert cfg.last_sample == 3000 and cfg.lockstep_timeout_s == 2.0
