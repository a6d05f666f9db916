"""``plant-emulator`` (also ``python -m plant_emulator``): the paper's arm as a CAN drive node.

Exit status: 0 done (duration reached / lockstep answered its last sample), 1 lockstep timeout (FAULT), 2 usage
error (an impossible setting, named), 130 interrupted by SIGINT, 143 by SIGTERM. Both signals stop the loop
cleanly and close the truth recording (and the Rerun recording, whose .rrd gets its footer).

Live view: the same Rerun options as ``hil run`` (``--save``, ``--connect --url``, ``--recording-id`` ...); the
served samples go to a logger process through a shared-memory ring (hil.viz). Off unless one is given.
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

import can
import can.cli

from firmware_proto.calibration import RigCalibration, load_calibration
from firmware_proto.errors import CalibrationError
from firmware_proto.frames import NODE_ID_MAX, NODE_ID_MIN
from hil.rig.buses import DEFAULT_CHANNEL, DEFAULT_INTERFACE, BusOpenError, open_bus
from hil.rig.cli_types import mass_kg, node_id, positive
from hil.rig.faultbus import FaultInjectingBus, add_inject_args, inject_config_from_args, wrap_bus
from hil.rig.process import ExitCode, Mode, StopSignals, UsageError, software_versions
from hil.rig.realtime import raise_priority
from hil.viz import (
    EMULATOR,
    EmulatorFeed,
    RerunLogger,
    VizLoggerError,
    VizSetupError,
    add_rerun_args,
    options_from_args,
)

from .ccore import CCoreUnavailable
from .cia402 import cli as cia402_cli
from .node import DRIVE_CORE_HELP, CoreKind, DriveNode, EndReason, NodeConfig, NodeConfigError, resolve_core
from .physics import (
    DEFAULT_FRICTION,
    DISTURBANCE_FORMS,
    NO_FRICTION,
    PlantConfig,
    PlantConfigError,
    parse_disturbance,
)
from .truth import TruthRecorder

log = logging.getLogger(__name__)

def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="plant-emulator",
        description=(
            "The two-link direct-drive arm of Lu & Chiu behind an emulated CAN drive node (wire contract v2). "
            f"Default bus: -i {DEFAULT_INTERFACE} -c {DEFAULT_CHANNEL}."
        ),
        epilog=ExitCode.table(),
    )
    can.cli.add_bus_arguments(p, filter_arg=False)
    g = p.add_argument_group("drive node")
    g.add_argument("--protocol", choices=["v1", "cia402"], default="v1",
                   help="v1: one drive node of wire contract v1 (PROTOCOL.md); cia402: two CANopen CiA 402 drives, "
                        "cyclic synchronous torque (CIA402.md) (default: v1)")
    cia402_cli.add_arguments(p, g)
    g.add_argument("--config", type=Path, metavar="RIG.TOML",
                   help="rig calibration file (default: the paper's rig, firmware_proto/rig.toml)")
    g.add_argument("--node-id", type=node_id, metavar="N", help=f"CAN node id {NODE_ID_MIN}..{NODE_ID_MAX} (default: rig file)")
    g.add_argument("--rate", type=positive, metavar="HZ", help="sample rate in Hz (default: rig file, 1000)")
    g.add_argument("--mode", choices=[m.value for m in Mode], default=Mode.FREE_RUN.value,
                   help="free-run: wall-clock paced, the drive is the clock master; lockstep: one sample per "
                        "command, deterministic (default: free-run)")
    g.add_argument("--delay", type=float, default=0.0, metavar="S",
                   help="lockstep: a command for sample k acts from k*T + delay; 0 <= delay < T (default 0)")
    g.add_argument("--watchdog-ms", type=float, default=20.0, metavar="MS",
                   help="zero torque and FAULT after this long without a valid command while enabled (default 20)")
    g.add_argument("--lockstep-timeout", type=float, default=10.0, metavar="S",
                   help="lockstep: give up (FAULT, exit 1) after this much wall time with no answer (default 10)")
    g.add_argument("--duration", type=float, metavar="S",
                   help="free-run: wall time to run; lockstep: serve samples 0..round(S*rate) (default: until stopped)")
    g.add_argument("--session-seed", type=int, metavar="N",
                   help="draw the drive's session tokens from a PRNG seeded with N, for reproducible captures "
                        "(default: os.urandom, a fresh token each power-up and each time the drive leaves ENABLED)")
    g.add_argument("--drive-core", choices=[k.value for k in CoreKind], default=CoreKind.AUTO.value,
                   help=DRIVE_CORE_HELP)
    g.add_argument("--record", type=Path, metavar="PATH", help="write the ground truth to this Parquet file")
    a = p.add_argument_group("the true arm")
    a.add_argument("--payload", type=float, default=0.2, metavar="KG", help="true payload mass (default 0.2 kg)")
    a.add_argument("--friction", choices=["default", "none"], default="default",
                   help="joint friction: plausible SGMAH viscous + Coulomb values, or none (default: default)")
    a.add_argument("--disturbance", action="append", default=[], metavar="SPEC",
                   help=f"external torque, repeatable: {DISTURBANCE_FORMS}")
    a.add_argument("--current-lag", type=float, default=0.0, metavar="S",
                   help="first-order current-loop time constant (default 0 = off)")
    a.add_argument("--nominal-payload", type=mass_kg, default=None, metavar="KG",
                   help="payload of the controller's model, which the true disturbance d is measured against "
                   "(default: the rig file's model.nominal_payload_kg, 0.2); give it the controller's value")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    add_inject_args(p)
    add_rerun_args(p)
    return p


def calibration_and_plant(args: argparse.Namespace) -> tuple[RigCalibration, PlantConfig]:
    """The rig calibration (--config, --node-id, --rate, --nominal-payload) and the true arm (--payload ...)."""
    try:
        cal = load_calibration(args.config)
    except CalibrationError as exc:
        raise UsageError(f"--config: {exc}") from exc
    changes: dict[str, object] = {}
    if args.node_id is not None:  # checked by its argparse type, as hil run's
        changes["node_id"] = args.node_id
    if args.rate is not None:
        changes["sample_rate_hz"] = args.rate
    if changes:
        try:
            cal = cal.replace(**changes)
        except CalibrationError as exc:
            raise UsageError(str(exc)) from exc
    if args.nominal_payload is not None:  # the model d refers to: the rig file's [model], or this
        try:
            cal = cal.replace(nominal_payload_kg=args.nominal_payload)
        except CalibrationError as exc:
            raise UsageError(f"--nominal-payload: {exc}") from exc
    try:
        disturbances = tuple(parse_disturbance(spec) for spec in args.disturbance)
    except PlantConfigError as exc:
        raise UsageError(f"--disturbance: {exc}") from exc
    try:
        plant = PlantConfig(
            payload_kg=args.payload,
            friction=DEFAULT_FRICTION if args.friction == "default" else NO_FRICTION,
            disturbances=disturbances,
            current_lag_s=args.current_lag,
        )
    except PlantConfigError as exc:
        option = "--payload" if str(exc).startswith("payload") else "--current-lag"
        raise UsageError(f"{option}: {exc}") from exc
    return cal, plant


def config_from_args(args: argparse.Namespace) -> NodeConfig:
    cal, plant = calibration_and_plant(args)
    try:
        return NodeConfig(
            calibration=cal,
            mode=Mode(args.mode),
            plant=plant,
            delay_s=args.delay,
            watchdog_s=args.watchdog_ms / 1e3,
            lockstep_timeout_s=args.lockstep_timeout,
            duration_s=args.duration,
            session_seed=args.session_seed,
            drive_core=resolve_core(CoreKind(args.drive_core)),  # the metadata says which one ran
        )
    except NodeConfigError as exc:
        raise UsageError(str(exc)) from exc


def truth_metadata(
    calibration: RigCalibration, plant: PlantConfig, mode: Mode, duration_s: float | None, **extra: object
) -> dict[str, object]:
    """How the truth recording was made: the true arm, the model d refers to, timing, rig, versions."""
    return {
        "made_by": "plant-emulator",
        "mode": str(mode),
        "sample_rate_hz": calibration.sample_rate_hz,
        "duration_s": duration_s,
        "payload_kg": plant.payload_kg,
        "nominal_payload_kg": calibration.nominal_payload_kg,
        "friction": [[f.viscous_nms_per_rad, f.coulomb_nm, f.v_eps_rad_s] for f in plant.friction],
        "disturbances": [d.spec() for d in plant.disturbances],
        "current_lag_s": plant.current_lag_s,
        "calibration": calibration.as_dict(),
        "versions": software_versions(),
        **extra,
    }


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose + 1, 2),  # INFO by default: the summary line is INFO
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    if args.protocol == "cia402":
        return cia402_cli.run(args, parser, calibration_and_plant, truth_metadata, serve)
    try:
        cia402_cli.check_protocol_options(args)
        config = config_from_args(args)
        if config.mode is Mode.FREE_RUN and config.delay_s:
            log.warning("--delay acts only in lockstep; in free-run the real arrival time is the delay")
    except UsageError as exc:
        parser.exit(ExitCode.USAGE, f"plant-emulator: error: {exc}\n")
    metadata = truth_metadata(config.calibration, config.plant, config.mode, config.duration_s, protocol="v1",
                              delay_s=config.delay_s, watchdog_s=config.watchdog_s,
                              drive_core=str(config.drive_core))

    def make(bus: can.BusABC, recorder: TruthRecorder | None) -> tuple[DriveNode, Any]:
        node = DriveNode(bus, config, recorder=recorder)
        return node, node.drive

    return serve(args, parser, make, metadata)


class _Node(Protocol):
    on_sample: Callable[[Any], None] | None

    def run(self, stop: threading.Event | None = None) -> Any: ...


def serve(
    args: argparse.Namespace,
    parser: argparse.ArgumentParser,
    make_node: Callable[[can.BusABC, TruthRecorder | None], tuple[_Node, Any]],
    metadata: dict[str, object],
) -> int:
    """The run of either protocol's drive node(s): signals, the bus (with --inject faults), the truth recording,
    Rerun, the loop, and the way out (recordings complete on every path; one exit-code table)."""
    try:
        viz_options = options_from_args(args)
        inject = inject_config_from_args(args)
    except (VizSetupError, UsageError) as exc:
        parser.exit(ExitCode.USAGE, f"plant-emulator: error: {exc}\n")
    stop = threading.Event()
    with StopSignals(stop) as signals:
        try:
            bus = wrap_bus(open_bus(args), inject)
        except BusOpenError as exc:  # the same table as hil run: a bus that cannot be opened is a stop for cause
            parser.exit(ExitCode.STOPPED, f"plant-emulator: error: {exc}\n")
        try:
            recorder = TruthRecorder(args.record, metadata) if args.record else None
        except OSError as exc:
            bus.shutdown()
            parser.exit(ExitCode.USAGE, f"plant-emulator: error: --record: cannot write {args.record}: {exc}\n")
        faulty = bus if isinstance(bus, FaultInjectingBus) else None
        try:
            try:
                node, counters = make_node(bus, recorder)
            except CCoreUnavailable as exc:
                parser.exit(ExitCode.USAGE, f"plant-emulator: error: {exc}\n")  # the finally closes bus, recording
            try:
                viz = RerunLogger(viz_options, EMULATOR).start()
            except VizLoggerError as exc:
                log.error("%s", exc)
                return ExitCode.STOPPED
            with viz:  # closes (drains, writes the .rrd footer) before the truth recording and the bus
                if viz.writer is not None:
                    injected = (lambda: sum(faulty.counts().values())) if faulty is not None else None
                    node.on_sample = EmulatorFeed(viz.writer, counters, injected)
                log.info("loop scheduling: %s", raise_priority())
                result = node.run(stop)
        finally:
            if recorder is not None:
                if faulty is not None:
                    recorder.update_metadata({"inject": {"specs": faulty.config.specs(), "seed": faulty.config.seed,
                                                         "counts": faulty.counts()}})
                recorder.close()
            bus.shutdown()
    log.info("plant-emulator: %s", result.summary())
    if faulty is not None:
        log.info("plant-emulator: %s", faulty.summary())
    if result.reason is EndReason.STOPPED:
        return signals.exit_code
    return int(result.exit_code)

if __name__ == "__main__":
    sys.exit(main())
