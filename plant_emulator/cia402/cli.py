"""``plant-emulator --protocol cia402``: the options of the CiA 402 drives and their run (called by ``plant_emulator.cli``).

Options: ``--node-ids J1,J2`` (default 1,2); the bus, rig, mode, duration, truth and Rerun options are v1's.
Hidden options (not in ``--help``) make a drive the controller must refuse: ``--x-device-type N``,
``--x-cst {yes,refused,ignored}``, ``--x-without INDEX`` (repeatable); see :mod:`plant_emulator.cia402.config`.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable

import can

from firmware_proto.calibration import RigCalibration
from hil.rig.cli_types import node_ids
from hil.rig.process import ExitCode, Mode, UsageError
from plant_emulator.physics import PlantConfig
from plant_emulator.truth import TruthRecorder

from .config import Cia402Config, Cia402ConfigError, CstSupport
from .node import Cia402Node

log = logging.getLogger(__name__)

V1_ONLY_DEFAULTS = {"node_id": None, "delay": 0.0, "watchdog_ms": 20.0, "session_seed": None, "drive_core": "auto"}
"""v1 options and their defaults: given with --protocol cia402 they are an error (they mean nothing there)."""


def _whole(allowed: str, low: int, high: int) -> Callable[[str], int]:
    def parse(text: str) -> int:
        try:
            value = int(text, 0)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a whole number; allowed: {allowed}") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(f"{text!r} is out of range; allowed: {allowed}")
        return value

    return parse


def add_arguments(parser: argparse.ArgumentParser, group: argparse._ArgumentGroup) -> None:
    group.add_argument("--node-ids", type=node_ids, metavar="J1,J2",
                       help="--protocol cia402: the CANopen node ids of the joint 1 and joint 2 drives (default 1,2)")
    hidden = argparse.SUPPRESS
    parser.add_argument("--x-device-type", type=_whole("0..0xFFFFFFFF", 0, 0xFFFF_FFFF), help=hidden)
    parser.add_argument("--x-cst", choices=[c.value for c in CstSupport], help=hidden)
    parser.add_argument("--x-without", type=_whole("an object index 0x1000..0x9FFF", 0x1000, 0x9FFF),
                        action="append", default=[], help=hidden)


def check_protocol_options(args: argparse.Namespace) -> None:
    """Options of the other protocol are a usage error, not silently ignored."""
    if args.protocol == "cia402":
        for dest, default in V1_ONLY_DEFAULTS.items():
            if getattr(args, dest) != default:
                option = "--" + dest.replace("_", "-")
                why = {
                    "node_id": "use --node-ids J1,J2",
                    "delay": "a synchronous RPDO acts at the next SYNC; use --protocol v1 for a delay",
                    "watchdog_ms": "the master sets the drive's watchdog, the RPDO event timer 0x1400:05",
                    "session_seed": "CANopen has no session token",
                    "drive_core": "the C core is the v1 drive node's",
                }[dest]
                raise UsageError(f"{option}: only for --protocol v1 ({why})")
        return
    extra = [o for o, v in (("--node-ids", args.node_ids), ("--x-device-type", args.x_device_type),
                            ("--x-cst", args.x_cst), ("--x-without", args.x_without)) if v]
    if extra:
        raise UsageError(f"{extra[0]}: only for --protocol cia402")


CalibrationAndPlant = Callable[[argparse.Namespace], tuple[RigCalibration, PlantConfig]]
"""v1's reading of --config/--rate and the true-arm options (plant_emulator.cli): one definition for both."""


def config_from_args(args: argparse.Namespace, calibration_and_plant: CalibrationAndPlant) -> Cia402Config:
    cal, plant = calibration_and_plant(args)
    changes: dict[str, object] = {}
    if args.node_ids is not None:
        changes["node_ids"] = args.node_ids
    if args.x_device_type is not None:
        changes["device_type"] = args.x_device_type
    if args.x_cst is not None:
        changes["cst"] = CstSupport(args.x_cst)
    try:
        return Cia402Config(
            calibration=cal, mode=Mode(args.mode), plant=plant, lockstep_timeout_s=args.lockstep_timeout,
            duration_s=args.duration, hidden_objects=frozenset(args.x_without), **changes,  # type: ignore[arg-type]
        )
    except Cia402ConfigError as exc:
        raise UsageError(str(exc)) from exc


def run(
    args: argparse.Namespace,
    parser: argparse.ArgumentParser,
    calibration_and_plant: CalibrationAndPlant,
    truth_metadata: Callable[..., dict[str, object]],
    serve: Callable[..., int],
) -> int:
    """The whole run of ``--protocol cia402`` (exit codes as v1: 0 done, 1 lockstep timeout, 2 usage, 130/143);
    ``serve`` is plant_emulator.cli's, the one way both protocols run (signals, bus, recording, Rerun)."""
    try:
        check_protocol_options(args)
        config = config_from_args(args, calibration_and_plant)
    except UsageError as exc:
        parser.exit(ExitCode.USAGE, f"plant-emulator: error: {exc}\n")
    logging.getLogger("canopen").setLevel(logging.WARNING)  # its SDO server logs every transfer at INFO
    metadata = truth_metadata(config.calibration, config.plant, config.mode, config.duration_s, protocol="cia402",
                              node_ids=list(config.node_ids))

    def make(bus: can.BusABC, recorder: TruthRecorder | None) -> tuple[Cia402Node, object]:
        node = Cia402Node(bus, config, recorder=recorder)
        return node, node.viz_counters

    return serve(args, parser, make, metadata)
