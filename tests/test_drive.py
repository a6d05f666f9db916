"""The drive-node core through its HAL interface, on both cores: state machine, E2E verdicts, session tokens,
watchdog, STATUS, free-run pacing and slip, lockstep, the tach rule (PROTOCOL.md "Drive behaviour", "Timing")."""

from __future__ import annotations

import pytest
from conftest import c_core_or_skip
from emulator_fakes import ENABLE, RESET, Controller, FakeHal

from firmware_proto import PROTOCOL_VERSION
from firmware_proto.e2e import CommandChecker
from firmware_proto.frames import PERIOD_MAX, DriveState, Fault, decode_feedback, decode_status, frame_ids
from plant_emulator.drive import (
    NO_LAST_SAMPLE,
    Capture,
    CoreConfig,
    CoreConfigError,
    CoreMode,
    Event,
    JointCapture,
    TachState,
    tach_period,
)
from plant_emulator.node import CoreKind, NodeCore, make_core
from plant_emulator.sensors import JointSensor

IDS = frame_ids(1)
T = 10_000  # ticks per sample: 1 kHz at the 10 MHz tach clock
WATCHDOG = 200_000  # 20 ms


@pytest.fixture(params=["python", "c"])
def drive_core(request: pytest.FixtureRequest) -> str:
    """The cores alone on a fake HAL (the native node is a node: its HAL is its own plant, tests/test_native_engine.py)."""
    if request.param == "c":
        c_core_or_skip()
    return str(request.param)


def config(mode: CoreMode = CoreMode.FREE_RUN, **kw: int) -> CoreConfig:
    base = {"node_id": 1, "mode": mode, "period_ticks": T, "watchdog_ticks": WATCHDOG, "status_ticks": 100_000,
            "slip_periods": 3, "delay_ticks": 0, "repeat_ticks": 1_000_000, "timeout_ticks": 100_000_000,
            "last_sample": NO_LAST_SAMPLE}
    base.update(kw)
    return CoreConfig(**base)  # type: ignore[arg-type]


class Bench:
    """One core on a :class:`FakeHal`, with a controller that reads the session token from the STATUS it sends."""

    def __init__(self, kind: str, mode: CoreMode = CoreMode.FREE_RUN, hal: FakeHal | None = None, **kw: int) -> None:
        self.hal = hal or FakeHal()
        self.core: NodeCore = make_core(CoreKind(kind), config(mode, **kw), self.hal)
        self.ctl = Controller()

    def sample(self) -> Event:
        """Advance the time base to the next deadline and poll: one sample served (free-run)."""
        wait = self.core.wake_in(self.hal.now_ticks)
        self.hal.now_ticks += wait
        events = self.core.poll()
        self.learn()
        return events

    def learn(self) -> None:
        status = self.hal.frames(IDS.status)
        if status:
            self.ctl.session = decode_status(status[-1]).session

    def command(self, dac1: int, dac2: int, flags: int, *, seq: int | None = None, after: int = 100,
                **kw: int) -> Event:
        """A command answering the latest sample (or ``seq``), ``after`` ticks later."""
        self.hal.now_ticks += after
        latest = decode_feedback(self.hal.frames(IDS.feedback_j1)[-1]).seq if seq is None else seq
        events = self.core.on_command(self.ctl.data(dac1, dac2, latest, flags, **kw))
        self.learn()
        return events

    def status(self):  # type: ignore[no-untyped-def]
        return decode_status(self.core.status_data())


def enabled(kind: str, **kw: int) -> Bench:
    bench = Bench(kind, **kw)
    assert bench.sample() == Event.SERVED
    events = bench.command(100, -10, ENABLE | RESET)
    assert events == Event.APPLIED | Event.STATE
    assert bench.core.state is DriveState.ENABLED and (bench.core.dac1, bench.core.dac2) == (100, -10)
    assert bench.hal.dacs[-1] == (100, -10, 0, 100)  # acting from its arrival, 100 ticks after sample 0
    return bench


def test_power_up_sends_status_before_the_first_feedback_and_enable_then_disable(drive_core: str) -> None:
    bench = Bench(drive_core)
    bench.sample()
    assert [i for i, _ in bench.hal.sent] == [IDS.status, IDS.feedback_j1, IDS.feedback_j2]
    st = bench.status()
    assert (st.state, st.session, st.version) == (int(DriveState.DISABLED), 0x1111, PROTOCOL_VERSION)
    bench = enabled(drive_core)
    events = bench.command(500, 5, 0)
    assert events == Event.APPLIED | Event.STATE and bench.core.state is DriveState.DISABLED
    assert bench.hal.dacs[-1][:2] == (0, 0)
    assert bench.hal.sent[-1][0] == IDS.status  # the state change, and its new token, at once
    assert bench.status().session == 0x2222 == bench.core.session


def _bad_frames(ctl: Controller, seq: int) -> dict[str, tuple[bytes, Fault]]:
    good = ctl.data(300, 30, seq, ENABLE)  # alive advanced by 1: valid, never sent as is
    ctl.alive -= 1  # the bad frames below do not consume the controller's counter
    flipped = bytearray(good)
    flipped[0] ^= 0x01
    nxt = (ctl.alive + 1) & 0xFF
    return {
        "short dlc": (good[:7], Fault.LENGTH),
        "long dlc": (good + b"\x00", Fault.LENGTH),
        "bad crc": (bytes(flipped), Fault.CRC),
        "another session": (ctl.data(300, 30, seq, ENABLE, alive=nxt, session=(ctl.session or 0) ^ 0x0100),
                            Fault.CRC),
        "repeated alive": (ctl.data(300, 30, seq, ENABLE, alive=ctl.alive), Fault.ALIVE),
        "jumped alive": (ctl.data(300, 30, seq, ENABLE, alive=(ctl.alive + 16) & 0xFF), Fault.ALIVE),
        "dac1 out of range": (ctl.data(2048, 30, seq, ENABLE, alive=nxt), Fault.RANGE),
        "dac2 out of range": (ctl.data(0, -2049, seq, ENABLE, alive=nxt), Fault.RANGE),
        "unknown flag bit": (ctl.data(300, 30, seq, ENABLE | 0x04, alive=nxt), Fault.LENGTH),
        "stale seq_echo": (ctl.data(300, 30, (seq - 4) & 0xFF, ENABLE, alive=nxt), Fault.STALE),
        "a sample not sent yet": (ctl.data(300, 30, (seq + 1) & 0xFF, ENABLE, alive=nxt), Fault.STALE),
    }


CASES = list(_bad_frames(Controller(session=0), 0))


@pytest.mark.parametrize("case", CASES)
def test_each_rejection_is_counted_latched_and_moves_nothing(drive_core: str, case: str) -> None:
    bench = enabled(drive_core)
    for _ in range(5):
        bench.sample()
    bench.command(100, -10, ENABLE)
    dacs = len(bench.hal.dacs)
    data, cause = _bad_frames(bench.ctl, 5)[case]
    events = bench.core.on_command(data)
    assert events == Event.REJECTED and bench.core.last_reason == cause
    assert bench.core.rejected == 1 and bench.core.faults == cause and bench.core.rejected_by_cause == {cause: 1}
    assert bench.core.state is DriveState.ENABLED and (bench.core.dac1, bench.core.dac2) == (100, -10)
    assert len(bench.hal.dacs) == dacs  # the DAC was not touched
    if cause is Fault.STALE:  # a late command is authentic, only late: its alive counter was taken (PROTOCOL.md)
        bench.ctl.alive = (bench.ctl.alive + 1) & 0xFF
    # Latched until a fault reset, even across valid commands.
    bench.command(1, 2, ENABLE)
    assert bench.core.faults == cause and (bench.core.dac1, bench.core.dac2) == (1, 2)
    bench.command(1, 2, ENABLE | RESET)
    assert bench.core.faults == Fault.NONE and bench.core.state is DriveState.ENABLED


@pytest.mark.parametrize("case", CASES)
def test_a_rejected_enable_never_enables(drive_core: str, case: str) -> None:
    bench = Bench(drive_core)
    bench.sample()
    bench.command(0, 0, 0)  # a valid disable first, so that alive checks apply
    data, _ = _bad_frames(bench.ctl, 0)[case]
    bench.core.on_command(data)
    assert bench.core.state is DriveState.DISABLED and (bench.core.dac1, bench.core.dac2) == (0, 0)


def test_watchdog_trips_at_the_first_sample_past_its_window_and_only_when_enabled(drive_core: str) -> None:
    bench = enabled(drive_core)  # the command acted at drive time 100 ticks
    served = [bench.sample() for _ in range(21)]  # samples 1..21
    assert served[:19] == [Event.SERVED] * 19 and served[19] == Event.SERVED  # sample 20: 199,900 ticks later
    assert served[20] == Event.SERVED | Event.WATCHDOG | Event.STATE  # sample 21: 209,900 > 200,000
    assert bench.core.state is DriveState.FAULT and bench.core.faults == Fault.WATCHDOG
    assert bench.hal.dacs[-1] == (0, 0, 21, 0)
    ids = [i for i, _ in bench.hal.sent[-3:]]
    assert ids == [IDS.status, IDS.feedback_j1, IDS.feedback_j2]  # the FAULT STATUS before the sample's feedback
    assert bench.status().state == DriveState.FAULT and bench.status().session == 0x2222  # it left ENABLED
    idle = Bench(drive_core)
    for _ in range(300):
        assert idle.sample() == Event.SERVED
    assert idle.core.state is DriveState.DISABLED


def test_fault_needs_a_reset_and_never_goes_straight_to_enabled(drive_core: str) -> None:
    bench = enabled(drive_core)
    for _ in range(25):
        bench.sample()
    assert bench.core.state is DriveState.FAULT
    events = bench.command(100, 10, ENABLE)  # valid, but no reset
    assert events == Event.APPLIED and bench.core.state is DriveState.FAULT and bench.core.dac1 == 0
    events = bench.command(100, 10, ENABLE | RESET)  # reset + enable: DISABLED only
    assert events == Event.APPLIED | Event.STATE and bench.core.state is DriveState.DISABLED
    assert bench.core.faults == Fault.NONE and bench.core.session == 0x2222  # leaving FAULT draws no token
    bench.command(100, 10, ENABLE)
    assert bench.core.state is DriveState.ENABLED and bench.core.dac1 == 100


def test_fault_reset_with_enable_zero_disables(drive_core: str) -> None:
    bench = enabled(drive_core)
    for _ in range(25):
        bench.sample()
    bench.command(0, 0, RESET)
    assert bench.core.state is DriveState.DISABLED


def test_reset_plus_enable_in_disabled_clears_and_enables(drive_core: str) -> None:
    bench = Bench(drive_core)
    bench.sample()
    bench.core.on_command(b"\x00" * 7)
    assert bench.core.faults == Fault.LENGTH
    bench.command(7, 8, ENABLE | RESET)
    assert bench.core.state is DriveState.ENABLED and bench.core.faults == Fault.NONE and bench.core.dac1 == 7


def test_fault_reset_is_alive_free_and_restarts_the_window(drive_core: str) -> None:
    bench = enabled(drive_core)
    assert bench.command(0, 0, RESET, alive=200) & Event.APPLIED  # a new controller, any counter; disables
    assert bench.core.state is DriveState.DISABLED and bench.ctl.session == 0x2222  # a new token, read from STATUS
    assert bench.command(5, 5, ENABLE, alive=77) & Event.APPLIED  # first after the reset: free
    assert bench.core.state is DriveState.ENABLED
    assert bench.command(5, 5, ENABLE, alive=77) == Event.REJECTED and bench.core.last_reason == Fault.ALIVE


def test_rejected_and_overrun_counters_saturate_in_status(drive_core: str) -> None:
    bench = Bench(drive_core)
    bench.sample()
    for _ in range(65_540):
        bench.core.on_command(b"")
    assert bench.core.rejected == 65_535 and bench.status().rejected == 65_535
    assert bench.core.rejected_by_cause == {Fault.LENGTH: 65_540}  # the per-cause counts go on
    bench.hal.now_ticks += bench.core.wake_in(bench.hal.now_ticks) + 300 * T  # 300 periods past the deadline
    events = bench.core.poll()
    assert events == Event.SLIP | Event.SERVED
    assert bench.core.overruns == 300 and bench.status().overruns == 255 and bench.core.slips == 1


def test_status_carries_state_faults_counters_session_and_version(drive_core: str) -> None:
    bench = enabled(drive_core)
    bench.core.on_command(b"\x01")
    bench.command(1, 1, ENABLE)
    st = bench.status()
    assert (st.state, st.faults, st.rejected, st.session, st.overruns, st.version) == (
        int(DriveState.ENABLED), int(Fault.LENGTH), 1, 0x1111, 0, PROTOCOL_VERSION)


def test_status_at_100_hz_of_drive_time_and_at_state_changes(drive_core: str) -> None:
    bench = Bench(drive_core)
    for _ in range(100):
        bench.sample()
    assert len(bench.hal.frames(IDS.status)) == 10  # samples 0, 10, ..., 90
    bench.command(1, 1, ENABLE | RESET)
    assert len(bench.hal.frames(IDS.status)) == 11


def test_session_token_is_fresh_at_power_up_and_each_time_the_drive_leaves_enabled(drive_core: str) -> None:
    bench = enabled(drive_core)
    assert bench.core.session == 0x1111  # constant while ENABLED
    replay = bench.ctl.data(2, 2, 0, ENABLE)  # a command of this session, kept for later
    bench.ctl.alive -= 1
    bench.command(0, 0, 0)  # ENABLED -> DISABLED
    assert bench.core.session == 0x2222 == bench.status().session
    assert bench.core.on_command(replay) == Event.REJECTED and bench.core.last_reason == Fault.CRC
    bench.command(1, 1, ENABLE)
    for _ in range(25):
        bench.sample()  # ENABLED -> FAULT (watchdog)
    assert bench.core.session == 0x3333


def test_a_source_repeating_the_old_token_still_gives_a_fresh_one(drive_core: str) -> None:
    bench = Bench(drive_core, hal=FakeHal(tokens=(0x4242, 0x4242)))
    bench.sample()
    bench.command(1, 1, ENABLE)
    bench.command(0, 0, 0)
    assert bench.core.session == 0x4243


def test_free_run_freshness_and_no_command_before_the_first_sample(drive_core: str) -> None:
    bench = Bench(drive_core)
    bench.ctl.session = 0x1111
    events = bench.core.on_command(bench.ctl.data(1, 1, 0, ENABLE | RESET))
    assert events == Event.REJECTED and bench.core.last_reason == Fault.STALE  # no sample sent yet
    for _ in range(10):
        bench.sample()
    assert bench.command(1, 1, ENABLE | RESET, seq=6) & Event.APPLIED  # 3 samples old: fresh
    assert bench.command(1, 1, ENABLE, seq=5) == Event.REJECTED and bench.core.last_reason == Fault.STALE
    assert bench.core.state is DriveState.ENABLED and bench.core.dac1 == 1


def test_free_run_command_acts_at_its_arrival_inside_the_sample_interval(drive_core: str) -> None:
    bench = Bench(drive_core)
    bench.sample()
    bench.command(1, 1, ENABLE | RESET, after=2_500)
    assert bench.hal.dacs[-1] == (1, 1, 0, 2_500)
    bench.command(2, 2, ENABLE, after=50_000)  # late: held to the next sample's instant (the drive was waiting)
    assert bench.hal.dacs[-1] == (2, 2, 0, T)


def test_a_pause_of_the_node_slips_counts_overruns_and_the_watchdog_counts_drive_time(drive_core: str) -> None:
    bench = enabled(drive_core)  # the command acted at drive time 100 ticks
    bench.sample()
    bench.hal.now_ticks += 60 * T  # a 60 ms stop of the node (the controller was stopped with it)
    assert bench.core.poll() == Event.SLIP | Event.SERVED
    assert bench.core.overruns == 59 and bench.core.slips == 1
    # drive time stood still: the sample after the pause is sample 2, and the 60 ms were not counted against
    # the controller: a silent one trips at sample 21, as with no pause (no fresh window at the slip either)
    assert bench.hal.captured[-1] == (2, 0)
    served = [bench.sample() for _ in range(19)]  # samples 3..21
    assert not served[17] & Event.WATCHDOG and served[18] & Event.WATCHDOG


def test_lockstep_serves_on_answers_repeats_and_times_out(drive_core: str) -> None:
    bench = Bench(drive_core, CoreMode.LOCKSTEP, delay_ticks=400, repeat_ticks=1_000, timeout_ticks=3_500,
                  last_sample=2)
    assert bench.core.poll() == Event.SERVED
    bench.learn()
    assert bench.command(5, 5, ENABLE | RESET) == Event.APPLIED | Event.STATE | Event.SERVED
    assert bench.hal.dacs[-1] == (5, 5, 0, 400)  # from k*T + delay
    assert bench.command(6, 6, ENABLE, seq=0) == Event.IGNORED  # another sample: no fault
    assert bench.command(7, 7, ENABLE) == Event.APPLIED | Event.SERVED  # its alive was taken: this is one step on
    assert bench.core.rejected == 0 and bench.core.ignored == 1
    assert bench.core.wake_in(bench.hal.now_ticks) == 1_000
    bench.hal.now_ticks += 1_000
    assert bench.core.poll() == Event.REPEATED
    assert [i for i, _ in bench.hal.sent[-3:]] == [IDS.status, IDS.feedback_j1, IDS.feedback_j2]
    assert bench.hal.frames(IDS.feedback_j1)[-1] == bench.hal.frames(IDS.feedback_j1)[-2]  # unchanged
    assert bench.command(0, 0, 0) == Event.APPLIED | Event.STATE | Event.DONE  # sample 2, the last
    assert bench.core.wake_in(bench.hal.now_ticks) == 0xFFFFFFFF and bench.core.poll() == Event.NONE
    timeout = Bench(drive_core, CoreMode.LOCKSTEP, repeat_ticks=1_000, timeout_ticks=3_500)
    timeout.core.poll()
    polls = []
    for _ in range(4):
        timeout.hal.now_ticks += timeout.core.wake_in(timeout.hal.now_ticks)
        polls.append(timeout.core.poll())
    assert polls == [Event.REPEATED] * 3 + [Event.TIMEOUT | Event.STATE]  # 1, 2, 3 ms, then 3.5 ms: FAULT
    assert timeout.core.state is DriveState.FAULT and timeout.status().state == DriveState.FAULT


def test_lockstep_a_pause_of_the_node_is_not_the_controllers_silence(drive_core: str) -> None:
    """Lockstep's timeout counts the node's own running time: after a stall of the node (no poll for 100 repeat
    intervals) the sample is repeated, not given up; genuine silence polled as asked still times out."""
    bench = Bench(drive_core, CoreMode.LOCKSTEP, repeat_ticks=1_000, timeout_ticks=3_500)
    bench.core.poll()
    bench.hal.now_ticks += 100_000
    assert bench.core.poll() == Event.SLIP | Event.REPEATED and bench.core.state is DriveState.DISABLED
    polls = []
    while not polls or not polls[-1] & Event.TIMEOUT:
        bench.hal.now_ticks += bench.core.wake_in(bench.hal.now_ticks)
        polls.append(bench.core.poll())
    assert polls == [Event.REPEATED, Event.REPEATED, Event.TIMEOUT | Event.STATE]  # 1, 2, 2.5 ms after the stall
    assert bench.core.slips == 1


def _v1_lockstep_verdict(checker: CommandChecker, data: bytes, expect_seq: int) -> str:
    """Wire contract v1's lockstep drive: a valid command for another sample was ignored *without* taking its
    alive counter (the check ran with advance=False, and only an applied command moved the window)."""
    check = checker.check(data, advance=False)
    if check.command is None:
        return "rejected"
    if check.command.seq_echo != expect_seq:
        return "ignored"
    checker.check(data)
    return "applied"


def test_slow_controller_answering_many_repeats_faults_v1_but_not_v2(drive_core: str) -> None:
    """Issue 11's alive-window failure, as pure logic: the controller answers sample 0 and, because its answer was
    slow to arrive, each 100 ms repeat of it too (cached command, next alive counter). The drive applies the first
    and ignores the others, for another sample. Under v1 the 16th of them is already an alive jump and so is every
    later answer: the session is dead until the timeout. Under v2 the ignored answers moved the window."""
    repeats = 16  # "more than 15"
    bench = Bench(drive_core, CoreMode.LOCKSTEP)
    bench.core.poll()
    bench.learn()
    ctl = bench.ctl
    opening = ctl.data(100, 10, 0, ENABLE | RESET)  # sample 0 opens the session
    answers_1 = [ctl.data(100, 10, 1, ENABLE) for _ in range(1 + repeats)]  # sample 1 is the slow one
    answers_later = [ctl.data(100, 10, k, ENABLE) for k in (2, 3, 4)]

    # the drive awaits sample 1 for its first answer, then sample 2 (it moved on) for the late repeats' answers
    v1 = CommandChecker(IDS.command, ctl.session or 0, freshness=False)
    verdicts = [_v1_lockstep_verdict(v1, opening, 0)]
    verdicts += [_v1_lockstep_verdict(v1, a, 1 if i == 0 else 2) for i, a in enumerate(answers_1)]
    verdicts += [_v1_lockstep_verdict(v1, a, 2) for a in answers_later]  # v1 never gets past sample 2
    assert verdicts == ["applied"] * 2 + ["ignored"] * 15 + ["rejected"] * (repeats - 15 + 3)

    events = [bench.core.on_command(a) for a in [opening, *answers_1, *answers_later]]
    assert [bool(e & Event.APPLIED) for e in events] == [True] * 2 + [False] * repeats + [True] * 3
    assert all(e == Event.IGNORED for e in events[2:2 + repeats])
    assert bench.core.rejected == 0 and bench.core.faults == Fault.NONE and bench.core.ignored == repeats


# --- the tach rule ----------------------------------------------------------------------------------------------
def _joint(count: int = 0, edges: int = 2, last: int = 1000, prev: int = 900, last_dir: int = 1,
           prev_dir: int = 1) -> JointCapture:
    return JointCapture(count, edges & 0xFFFFFFFF, last & 0xFFFFFFFF, prev & 0xFFFFFFFF, last_dir, prev_dir)


def test_tach_rule_cases() -> None:
    assert tach_period(TachState(), _joint(edges=0, last=0, prev=0, last_dir=0, prev_dir=0), 50) == 0
    assert tach_period(TachState(), _joint(edges=1, prev=0, prev_dir=0), 1050) == 0  # one edge: no period
    assert tach_period(TachState(), _joint(), 1050) == 100  # the edge interval
    assert tach_period(TachState(), _joint(), 1300) == 300  # the time since, decaying
    assert tach_period(TachState(), _joint(last_dir=-1, prev_dir=-1), 1050) == -100
    assert tach_period(TachState(), _joint(last_dir=-1), 1050) == 0  # reversal
    assert tach_period(TachState(), _joint(), 1000 + PERIOD_MAX) == PERIOD_MAX
    assert tach_period(TachState(), _joint(), 1001 + PERIOD_MAX) == 0  # stalled


def test_tach_rule_survives_the_32_bit_latches_wrapping_during_a_long_stall() -> None:
    """A joint at rest for over 429 s (2^32 ticks at 10 MHz), then one edge: the interval is beyond anything the
    tach reports, even though the wrapped latches would say "100 ticks". Then a second edge gives a true period."""
    tach = TachState()
    assert tach_period(tach, _joint(), 1050) == 100
    assert tach_period(tach, _joint(), 1000 + PERIOD_MAX + 1) == 0 and tach.stalled
    wrapped = 1000 + (1 << 32) + 100  # the next edge, 2^32 + 100 ticks later
    assert tach_period(tach, _joint(edges=3, last=wrapped, prev=1000), wrapped + 10) == 0
    assert tach_period(tach, _joint(edges=3, last=wrapped, prev=1000), wrapped + 500) == 0  # still: not 500
    assert tach_period(tach, _joint(edges=4, last=wrapped + 800, prev=wrapped), wrapped + 850) == 800


@pytest.mark.parametrize("seed", range(5))
def test_tach_rule_equals_the_sensor_model_on_random_edge_histories(seed: int) -> None:
    """The core's 32-bit rule against the sensors' unbounded one (sensors.JointSensor.period), sample by sample."""
    import random

    rng = random.Random(seed)
    sensor, tach, t = JointSensor(), TachState(), 0

    def sample(edges: int, step: int) -> None:
        nonlocal t
        before, t = t, t + step
        for edge_t in sorted(rng.randrange(before + 1, t + 1) for _ in range(edges)):
            sensor.edge(edge_t, rng.choice([1, 1, 1, -1]), 0)
        cap = _joint(0, sensor.edges, sensor.last_tick, sensor.prev_tick, sensor.last_dir, sensor.prev_dir)
        assert tach_period(tach, cap, t & 0xFFFFFFFF) == sensor.period(t)

    for _ in range(3000):
        if rng.random() < 0.01:  # a stall: samples go on, no edge; some longer than the latches' 2^32 wrap
            stall = rng.choice([PERIOD_MAX - 2 * T, PERIOD_MAX, 5 << 30])
            while stall > 0:
                step = min(stall, rng.choice([T, 1 << 29]))  # big steps only to get past 2^32 ticks quickly
                sample(0, step)
                stall -= step
        sample(rng.choice([0, 0, 0, 1, 1, 2, 5]), rng.choice([T, T, T, 3 * T]))


# --- configuration ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("field", "value"), [
    ("node_id", 0), ("node_id", 128), ("period_ticks", 0), ("period_ticks", PERIOD_MAX + 1),
    ("watchdog_ticks", T), ("watchdog_ticks", 1 << 31), ("status_ticks", 0), ("slip_periods", 0),
    ("delay_ticks", T), ("repeat_ticks", 0), ("timeout_ticks", 0), ("timeout_ticks", 1 << 31),
])
def test_impossible_core_settings_are_named(field: str, value: int) -> None:
    with pytest.raises(CoreConfigError, match=field) as info:
        config(**{field: value})
    assert info.value.field == field and "allowed" in str(info.value)


def test_feedback_packs_counts_and_tach_from_the_captures(drive_core: str) -> None:
    caps = {0: Capture(5000, _joint(-7, 2, 4000, 3000), _joint(2**31 - 1, 2, 4900, 4800, -1, -1))}
    bench = Bench(drive_core, hal=FakeHal(captures=lambda k: caps[k]))
    bench.sample()
    assert decode_feedback(bench.hal.frames(IDS.feedback_j1)[0]) == (-7, 1000, 0)
    assert decode_feedback(bench.hal.frames(IDS.feedback_j2)[0]) == (2**31 - 1, -100, 0)
