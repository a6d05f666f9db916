"""``hil demo``: the first end-to-end slice. A free-running emulator child with a 0.3 kg payload (the model
says 0.2 kg), step (24) twice: nominal control, then the I-SDOB; a side-by-side table of what happened.

Each run powers up a fresh emulator (the arm hanging at rest, counters 0), runs the controller in this process
against it over the bus (:func:`hil.lab.run_against_emulator`), and ends the emulator with SIGTERM, as a user's
Ctrl-C would; both recordings land in ``--out``. The same python-can options as ``hil run`` point it at vcan or a
real bus.

Rerun: each step run is one Rerun recording (its own recording id, named "step nominal" / "step isdob") that both
processes write, the controller from this process and the emulator child with ``--recording-id``. Where it goes:

- no Rerun option: with a display a viewer is spawned and both connect to it live; headless, each process saves
  an .rrd and the four files are merged into ``--out/demo.rrd``;
- ``--save PATH``: the same merge, into PATH; ``--headless``: save (as headless), even with a display;
- ``--connect [--url URL]``: stream to a viewer that is already running (checked before the first run);
- ``--serve``: start a web viewer server (``rerun --serve-web``) that outlives the demo, and stream to it;
- ``--spawn``: spawn a viewer (even without DISPLAY, where it fails with a clear message); ``--no-rerun``: none.

``--drive cia402 [--node-ids J1,J2] [--rpdo sync|event]``: the same two runs against ``plant-emulator --protocol
cia402`` (two CANopen drives); ``--watchdog-ms`` is then the RPDO event timer (0x1400:05) the controller writes.
"""

from __future__ import annotations

import argparse
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

import can.cli
import numpy as np
import pyarrow.parquet as pq

from firmware_proto.calibration import RigCalibration, load_calibration
from firmware_proto.errors import CalibrationError
from hil.cia402 import Cia402Settings
from hil.cli.run import add_drive_args, drive_settings
from hil.controllers import load_law
from hil.experiments.metrics import run_metrics
from hil.lab import BusSpec, EmulatorSpec, LabError, LabOutcome, run_against_emulator
from hil.law import RigContext
from hil.loop import LoopConfig, SampleCounts, law_signals
from hil.references import load_reference
from hil.rig.arm import ArmModel
from hil.rig.buses import BusOpenError
from hil.rig.cli_types import number, positive
from hil.rig.faultbus import inject_seed, inject_spec
from hil.rig.fields import controller_fields
from hil.rig.process import ExitCode, Mode, UsageError, software_versions
from hil.rig.realtime import raise_priority
from hil.viz import (
    ControllerFeed,
    NoViewerError,
    RerunLogger,
    RerunOptions,
    VizLoggerError,
    VizSetupError,
    add_rerun_args,
    check_viewer_listening,
    display_available,
    merge_rrd,
    new_recording_id,
    spawn_viewer,
)
from hil.viz.ring import controller_layout
from hil.viz.scene import scene_for
from plant_emulator.node import DRIVE_CORE_HELP, CoreKind

DEMO_PAYLOAD_KG = 0.3
DEMO_DURATION_S = 3.0
DEMO_CONTROLLERS = ("nominal", "isdob")
DEMO_WATCHDOG_MS = 100.0
"""The same allowance on the drive's side (PROTOCOL.md: 20 ms, configurable): the emulator's watchdog counts only
its own running time, so a controller paused by the OS while the emulator runs on trips it; the demo gives the
controller the 100 ms it gives the emulator. A real drive keeps its 20 ms."""
DEMO_ATTEMPTS = 3
"""A run stopped by a timing fault (stale feedback, drive watchdog) is repeated with a fresh emulator: on a shared
VM such stops are the safety checks working, not the law failing, and the demo is there to show the law."""
DEMO_STALE_PERIODS = 100.0
"""The demo's drive is an emulator process on a general-purpose OS. Measured on a shared 2-core VM: one vCPU is
now and then taken away for 20-75 ms while the other runs on, so the controller sees the emulator fall silent and
cannot tell that from a dead drive; the emulator freezes its simulated arm while it is stopped, so nothing moves
unobserved. The demo therefore allows 100 periods (100 ms at 1 kHz); ``hil run`` keeps the issue's 5 periods, the
right limit for a real drive, which is never paused."""


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "demo",
        help="emulator child + step response, nominal vs I-SDOB, in real time",
        description=(
            "Starts plant-emulator as a child process (free-run, true payload 0.3 kg against the nominal 0.2 kg) "
            "and runs the step (24) twice: nominal control, then the I-SDOB. Without -i/-c the embedded default "
            "bus is used (udp_multicast on 239.74.163.2: no vcan, no root)."
        ),
        epilog=ExitCode.table(),
    )
    can.cli.add_bus_arguments(p)
    p.add_argument("--out", type=Path, default=Path("hil-demo"), metavar="DIR",
                   help="directory for the recordings and logs (default: ./hil-demo)")
    p.add_argument("--payload", type=number("a mass 0..1 kg", lambda v: 0.0 <= v <= 1.0), default=DEMO_PAYLOAD_KG,
                   metavar="KG", help=f"true payload of the emulated arm (default: {DEMO_PAYLOAD_KG})")
    p.add_argument("--duration", type=positive, default=DEMO_DURATION_S, metavar="S",
                   help=f"length of each step run (default: {DEMO_DURATION_S:g})")
    p.add_argument("--config", metavar="RIG.TOML", default=None, help="rig calibration file (default: the paper's rig)")
    p.add_argument("--friction", choices=["none", "default"], default="none",
                   help="joint friction of the emulated arm (default: none, the paper's payload study; with the "
                   "default friction a 0.3 kg elbow cannot reach the step: gravity plus Coulomb exceed 0.3 N*m)")
    p.add_argument("--watchdog-ms", type=positive, default=DEMO_WATCHDOG_MS, metavar="MS",
                   help=f"the emulator's watchdog, with --drive cia402 the RPDO event timer 0x1400:05 the controller "
                   f"writes (default: {DEMO_WATCHDOG_MS:g}, for a controller the OS may pause; a real drive uses 20)")
    p.add_argument("--stale-periods", type=positive, default=DEMO_STALE_PERIODS, metavar="N",
                   help=f"stop after N periods of running time without a complete sample (default: "
                   f"{DEMO_STALE_PERIODS:g}, for an emulator that the OS may pause; hil run uses 5)")
    p.add_argument("--inject", action="append", type=inject_spec, metavar="DIR:FAULT=VALUE[,FAULT=VALUE...]",
                   help="faults on purpose on the emulator's bus, passed on to it (repeatable; the drive's tx/rx; "
                   "see `hil run --help`), e.g. --inject rx:corrupt=0.01")
    p.add_argument("--inject-seed", type=inject_seed, default=0, metavar="N",
                   help="seed of the injected faults (default: 0)")
    p.add_argument("--drive-core", choices=[k.value for k in CoreKind], default=CoreKind.AUTO.value,
                   help=f"passed on to the emulator: {DRIVE_CORE_HELP}")
    p.add_argument("--no-rerun", action="store_true",
                   help="no Rerun output (default: a live viewer with a display, else --out/demo.rrd)")
    add_drive_args(p, eds=False)
    add_rerun_args(p)
    return p


def _drive(args: argparse.Namespace) -> Cia402Settings | None:
    """``--drive cia402``'s settings with the demo's watchdog allowance as the RPDO event timer (None: v1)."""
    drive = drive_settings(args)
    if drive is None:
        return None
    return Cia402Settings(drive.node_ids, drive.rpdo, rpdo_timeout_ms=round(args.watchdog_ms))


@dataclass(frozen=True)
class _Run:
    controller: str
    outcome: LabOutcome
    record: Path
    truth: Path
    metrics: dict[str, float]
    rrd: tuple[Path, ...] = ()  # saving Rerun: the controller's and the emulator's .rrd of this run


@dataclass(frozen=True)
class _Sink:
    """Where the demo's Rerun data goes: live to a viewer URL, or saved per process and merged into ``merged``."""

    url: str | None = None
    merged: Path | None = None

    def for_run(self, out: Path, controller: str) -> tuple[RerunOptions, list[str]]:
        """Both processes' settings for one run: one new recording id, live to the viewer or saved per process."""
        rid = new_recording_id()
        name = f"step {controller}"
        if self.url is not None:
            return RerunOptions(rid, connect=True, url=self.url, recording_name=name), [
                "--connect", "--url", self.url, "--recording-id", rid]  # fmt: skip
        ctl, emu = out / f"step-{controller}-controller.rrd", out / f"step-{controller}-emulator.rrd"
        return RerunOptions(rid, save=str(ctl), recording_name=name), ["--save", str(emu), "--recording-id", rid]


def _rerun_sink(args: argparse.Namespace) -> _Sink | None:
    """The demo's Rerun destination from its options (module docstring); raises VizSetupError for a bad one."""
    if args.no_rerun:
        return None
    if args.stdout:
        raise VizSetupError("--stdout: hil demo runs two processes per run and cannot share one stdout; "
                            "use --save PATH or --connect")
    chosen = [name for name in ("save", "connect", "serve", "spawn") if getattr(args, name)]
    if args.url is not None and "connect" not in chosen:
        chosen.append("connect")
    if len(chosen) > 1:
        raise VizSetupError(f"Rerun options: expected at most one of --save, --connect/--url, --serve, --spawn; "
                            f"got {', '.join('--' + c for c in chosen)}")
    if args.save is not None:
        if not args.save.endswith(".rrd"):
            raise VizSetupError(f"--save: expected a path ending in .rrd, got {args.save!r}")
        return _Sink(merged=Path(args.save))
    if "connect" in chosen:
        from hil.viz import viewer_url
        from hil.viz.options import DEFAULT_VIEWER_PORT

        url = args.url or viewer_url(DEFAULT_VIEWER_PORT)
        check_viewer_listening(url)
        return _Sink(url=url)
    if args.serve:
        _, url, web = spawn_viewer(serve_web=True)
        print(f"  Rerun: serving a web viewer at {web} (it keeps running after the demo; stop it with Ctrl-C in "
              "its terminal or `pkill -f 'rerun --serve-web'`)")
        return _Sink(url=url)
    if args.spawn or (not args.headless and display_available()):
        _, url, _ = spawn_viewer()  # the viewer outlives the demo: the user closes it
        print(f"  Rerun: viewer at {url}; both processes of each run log to it live")
        return _Sink(url=url)
    return _Sink(merged=args.out / "demo.rrd")


def _one_run(args: argparse.Namespace, cal: RigCalibration, controller: str, stop: threading.Event,
             sink: _Sink | None) -> _Run:
    out: Path = args.out
    record = out / f"step-{controller}.parquet"
    truth = out / f"step-{controller}-truth.parquet"
    rerun, rerun_argv = sink.for_run(out, controller) if sink is not None else (None, [])
    drive = _drive(args)
    emulator = EmulatorSpec(
        mode=Mode.FREE_RUN, payload_kg=args.payload, nominal_payload_kg=cal.nominal_payload_kg,
        friction=args.friction, watchdog_ms=args.watchdog_ms if drive is None else None, config=args.config,
        record=truth, inject=tuple(args.inject or ()), inject_seed=args.inject_seed, drive_core=args.drive_core,
        extra=tuple(rerun_argv), protocol="v1" if drive is None else "cia402",
        node_ids=None if drive is None else drive.node_ids,
    )  # fmt: skip
    ctx = RigContext.for_rig(cal, name=controller,
                             actuation_delay_periods=0 if drive is None else drive.actuation_delay_periods)
    law = load_law(controller, ctx)
    reference, origin = load_reference("step", ctx)
    bus = BusSpec.from_namespace(args)
    config = LoopConfig(
        calibration=cal, reference=reference, mode=Mode.FREE_RUN, duration_s=args.duration,
        stale_periods=args.stale_periods,
        metadata={"law": {"spec": law.spec, "origin": law.origin, "config": {}},
                  "reference": {"spec": "step", "origin": origin}, "nominal_payload_kg": cal.nominal_payload_kg,
                  "drive": {"protocol": "v1"} if drive is None else {"protocol": "cia402", **drive.describe()},
                  "bus": bus.describe(), "versions": software_versions(), "made_by": "hil demo"},
    )  # fmt: skip
    enter: list[RerunLogger] = []
    callbacks: list[ControllerFeed] = []
    if rerun is not None:
        # The logger starts (~1 s) before the bus opens and the emulator starts, so that no feedback queues up
        # unanswered meanwhile and both processes' streams begin at the same drive sample.
        viz = RerunLogger(rerun, controller_layout(controller_fields(law_signals(law.law))),
                          scene=scene_for(cal, reference, args.duration))  # fmt: skip
        viz.start()
        enter.append(viz)
        if viz.writer is not None:
            callbacks.append(ControllerFeed(viz.writer, cal.period_s))
    outcome = run_against_emulator(bus, emulator, config, law.law, log_path=out / f"emulator-{controller}.log",
                                   record=record, callbacks=callbacks, stop=stop, enter=enter,
                                   drive=drive)  # fmt: skip
    if not outcome.ok and not stop.is_set() and outcome.emulator_log:
        print(f"emulator log ({out / f'emulator-{controller}.log'}):\n{outcome.emulator_log}", file=sys.stderr)
    table = pq.read_table(record)
    cols = {name: table.column(name).to_numpy() for name in table.column_names}
    limits = [(j.torque_min_nm, j.torque_max_nm) for j in cal.joints]
    metrics = run_metrics("step", cols, None, torque_limits_nm=limits, isdob=False) if table.num_rows else {}
    rrd = (Path(rerun.save), Path(rerun_argv[1])) if rerun is not None and rerun.save is not None else ()
    return _Run(controller, outcome, record, truth, metrics, rrd)


def _table(runs: list[_Run]) -> str:
    head = f"{'':28}" + "".join(f"{r.controller:>14}" for r in runs)
    rows = [head]

    def row(label: str, values: list[str]) -> None:
        rows.append(f"{label:28}" + "".join(f"{v:>14}" for v in values))

    for j in (1, 2):
        row(f"steady-state |e{j}| mrad", [f"{1e3 * r.metrics.get(f'ss_e{j}', np.nan):.2f}" for r in runs])
    for j in (1, 2):
        row(f"overshoot {j} %", [f"{r.metrics.get(f'overshoot{j}', np.nan):.1f}" for r in runs])
    for j in (1, 2):
        row(f"time at torque limit {j} %", [f"{100 * r.metrics.get(f'sat_frac{j}', np.nan):.1f}" for r in runs])
    row("latency median us", [f"{r.outcome.result.summary.latency_median_us:.0f}" for r in runs])
    row("latency p99 us", [f"{r.outcome.result.summary.latency_p99_us:.0f}" for r in runs])
    row("late commands", [str(r.outcome.result.summary.late_commands) for r in runs])
    counts: list[SampleCounts] = [r.outcome.result.summary.counts for r in runs]
    row("samples reached", [str(c.reached) for c in counts])
    row("  answered (= rows)", [str(c.answered) for c in counts])
    row("  skipped after a pause", [str(c.skipped) for c in counts])
    row("  missed (seq gaps)", [str(c.missed) for c in counts])
    return "\n".join(rows)


def main(args: argparse.Namespace) -> int:
    try:
        cal = load_calibration(args.config)
        BusSpec.from_namespace(args)
        drive = _drive(args)
        sink = _rerun_sink(args)
    except (CalibrationError, LabError, VizSetupError, UsageError) as exc:
        print(f"hil demo: {exc}", file=sys.stderr)
        return ExitCode.USAGE
    except NoViewerError as exc:  # not bad input: the viewer is not there (hil run says the same, exit 1)
        print(f"hil demo: {exc}", file=sys.stderr)
        return ExitCode.STOPPED
    bus = BusSpec.from_namespace(args)
    scheduling = raise_priority()  # the controller loop runs in this process; children start in the normal class
    drives = "" if drive is None else (f", CiA 402 drives {drive.node_ids[0]},{drive.node_ids[1]} "
                                       f"(RPDO {drive.rpdo})")
    print(
        f"hil demo: emulated arm with a {args.payload:g} kg payload (controller model: {cal.nominal_payload_kg:g} kg), "
        f"step (24) for {args.duration:g} s, free-run on {bus.interface} {bus.channel}{drives}; controller loop: "
        f"{scheduling}"
    )
    args.out.mkdir(parents=True, exist_ok=True)
    stop = threading.Event()
    runs: list[_Run] = []
    exit_code: int = ExitCode.OK
    for controller in DEMO_CONTROLLERS:
        for attempt in range(1, DEMO_ATTEMPTS + 1):
            print(f"  running {controller} control ...", flush=True)
            try:
                run = _one_run(args, cal, controller, stop, sink)
            except VizLoggerError as exc:
                print(f"hil demo: {exc}; run again with --no-rerun to skip the live view", file=sys.stderr)
                return ExitCode.STOPPED
            except (BusOpenError, LabError, OSError) as exc:
                print(f"hil demo: {exc}", file=sys.stderr)
                return ExitCode.STOPPED
            except KeyboardInterrupt:
                print("hil demo: interrupted", file=sys.stderr)
                return ExitCode.SIGINT
            result = run.outcome.result
            print(f"    {result.reason}: {result.message}")
            if result.ok or not run.outcome.timing_fault or attempt == DEMO_ATTEMPTS or stop.is_set():
                break
            print(
                f"    the safety stop above is a timing fault: this OS paused one of the two processes for longer "
                f"than the limits allow; a fresh emulator and run, attempt {attempt + 1} of {DEMO_ATTEMPTS}"
            )
        runs.append(run)
        if not run.outcome.result.ok:
            exit_code = run.outcome.result.exit_code
            break
    print()
    print(_table(runs))
    _notes(runs, args, cal)
    print()
    print(f"recordings in {args.out}/:")
    for r in runs:
        print(f"  {r.record.name} (controller), {r.truth.name} (emulator ground truth)")
    halves = [p for r in runs for p in r.rrd]
    if halves and sink is not None and sink.merged is not None:
        _merge(halves, sink.merged)
    return exit_code


def _notes(runs: list[_Run], args: argparse.Namespace, cal: RigCalibration) -> None:
    for r in runs:
        for j in (1, 2):
            if r.metrics.get(f"sat_frac{j}", 0.0) > 0.5:
                hold = ArmModel(args.payload).gravity(0.0, 0.0)[j - 1]
                limit = cal.joints[j - 1].torque_max_nm
                print(f"note: {r.controller}: joint {j} at its torque limit {100 * r.metrics[f'sat_frac{j}']:.0f} % of "
                      f"the run; with {args.payload:g} kg, holding the arm level takes {hold:.3f} N*m at joint {j} "
                      f"against the {limit:.3f} N*m its DAC can give")


def _merge(halves: list[Path], merged: Path) -> None:
    """One file for the viewer (a recording per run, both processes in each); the halves go once merged."""
    present = [p for p in halves if p.exists()]
    try:
        merge_rrd(present, merged)
    except VizSetupError as exc:
        print(f"hil demo: {exc}", file=sys.stderr)
        print(f"Rerun: open the runs with: uv run rerun {' '.join(map(str, present))}")
        return
    for p in present:
        p.unlink()
    print(f"Rerun: {merged} (one recording per run: step nominal, step isdob); open it with: uv run rerun {merged}")
