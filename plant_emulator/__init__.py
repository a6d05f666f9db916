"""The paper's two-link direct-drive arm behind an emulated CAN drive node (wire contract v2), plus its truth.
from hil.rig.process import Mode

As a child process (how ``hil demo`` / ``hil experiment`` use it)::

    python -m plant_emulator --mode lockstep --duration 6 --payload 0.3 --record truth.parquet \
        -i udp_multicast -c 239.74.163.2 --bus-kwargs port=43113

In-process (tests, tools)::

    from plant_emulator.node import DriveNode, NodeConfig
    from plant_emulator.physics import PlantConfig
    from plant_emulator.truth import TruthRecorder

    with TruthRecorder("truth.parquet") as rec:
        result = DriveNode(bus, NodeConfig(mode=Mode.LOCKSTEP, duration_s=6.0, plant=PlantConfig(payload_kg=0.3)),
                           recorder=rec).run(stop_event)
    print(result.summary(), result.exit_code)

Modules: :mod:`.physics` (true arm, friction, disturbances, actuator, RK4), :mod:`.sensors` (encoder, tach),
:mod:`.drive` (state machine, pure), :mod:`.ccore` (the board's C core, ``--drive-core c``), :mod:`.engine` (that
core with the plant and the sensors in C, ``--drive-core native``, the default where it builds), :mod:`.node` (bus
loop, free-run / lockstep), :mod:`.truth` (Parquet), :mod:`.cli` (``plant-emulator``). Imports ``hil.rig.arm`` and ``hil.rig.buses``; nothing in ``hil``'s core imports this.
"""
