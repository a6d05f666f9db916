"""The C drive-node core (``firmware_proto/c/drive_core.c``) in this process, through ctypes: ``--drive-core c``.

The same interface as :class:`plant_emulator.drive.DriveCore`, so the node cannot tell them apart: the physics
and sensors stay in Python and feed the core's HAL callbacks, the C code does everything a board would.

The shared library is built at first use with the system C compiler (``$CC``, else ``cc``, ``gcc`` or ``clang``)
into a cache directory, named by a hash of everything that goes into it (the C sources, ``hil.dbc`` from which
the frame codec is generated, the cantools version, the compiler and the flags), so a changed source builds a new
library and an unchanged one is reused. Without a compiler :func:`load_library` raises :class:`CCoreUnavailable`
naming ``--drive-core c``; the default Python core needs none.

A Python exception inside a HAL callback cannot cross the C frames: it is kept and re-raised when the core call
returns.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.util
import logging
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import firmware_proto
from firmware_proto.frames import DriveState, Fault

from .drive import FAULT_CAUSES, SNAPSHOT_WORDS, U32, Capture, CoreConfig, Hal

log = logging.getLogger(__name__)

# Paths, not imports: cantools (the codec generator) costs a quarter of a second to import, seconds on an emulated
# VM, and is needed only when a library is actually built.
C_DIR = Path(firmware_proto.__file__).resolve().parent / "c"
GENERATOR = C_DIR / "generate.py"
DBC = C_DIR.parent / "hil.dbc"
SOURCES = ("drive_core.c", "e2e.c")
HEADERS = ("drive_core.h", "e2e.h")
CFLAGS = ("-std=c99", "-O2", "-fPIC", "-shared", "-Wall", "-Wextra", "-Werror")
CACHE_ENV = "HIL_CCORE_CACHE"
"""Overrides the cache directory of built libraries."""


class CCoreUnavailable(RuntimeError):
    """The C core cannot be built or loaded here; the message says why and what to do."""


# --- ctypes mirror of drive_core.h --------------------------------------------------------------------------
class _JointCapture(ctypes.Structure):
    _fields_ = [("count", ctypes.c_int32), ("edges", ctypes.c_uint32), ("last_tick", ctypes.c_uint32),
                ("prev_tick", ctypes.c_uint32), ("last_dir", ctypes.c_int8), ("prev_dir", ctypes.c_int8)]


class _Capture(ctypes.Structure):
    _fields_ = [("tick", ctypes.c_uint32), ("joint", _JointCapture * 2)]


_NOW = ctypes.CFUNCTYPE(ctypes.c_uint32, ctypes.c_void_p)
_CAPTURE = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_uint32, ctypes.c_uint32, ctypes.POINTER(_Capture))
_DAC = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_int16, ctypes.c_int16, ctypes.c_uint32, ctypes.c_uint32)
_SEND = ctypes.CFUNCTYPE(None, ctypes.c_void_p, ctypes.c_uint16, ctypes.c_void_p)
_RANDOM = ctypes.CFUNCTYPE(ctypes.c_uint16, ctypes.c_void_p)


class _Hal(ctypes.Structure):
    _fields_ = [("ctx", ctypes.c_void_p), ("now", _NOW), ("capture", _CAPTURE), ("dac", _DAC), ("send", _SEND),
                ("random16", _RANDOM)]


class _Config(ctypes.Structure):
    _fields_ = [("node_id", ctypes.c_uint8), ("mode", ctypes.c_uint8), ("period_ticks", ctypes.c_uint32),
                ("watchdog_ticks", ctypes.c_uint32), ("status_ticks", ctypes.c_uint32),
                ("slip_periods", ctypes.c_uint32), ("delay_ticks", ctypes.c_uint32),
                ("repeat_ticks", ctypes.c_uint32), ("timeout_ticks", ctypes.c_uint32),
                ("last_sample", ctypes.c_uint32)]


# --- build ---------------------------------------------------------------------------------------------------
def find_compiler() -> str | None:
    """``$CC`` if set, else the first of cc, gcc, clang on PATH."""
    cc = os.environ.get("CC")
    if cc:
        return shutil.which(cc) or cc
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path:
            return path
    return None


def cache_dir() -> Path:
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "can-hil-rig" / "ccore"


def _digest(compiler: str, flags: tuple[str, ...], sources: tuple[Path, ...]) -> str:
    h = hashlib.sha256()
    for part in (compiler, " ".join(flags)):
        h.update(part.encode() + b"\0")
    for path in (*sources, *(C_DIR / s for s in HEADERS), GENERATOR, DBC, _cantools_generator()):
        h.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _cantools_generator() -> Path:
    """cantools' C generator source, found without importing cantools (its version decides the generated code)."""
    spec = importlib.util.find_spec("cantools")
    if spec is None or spec.origin is None:
        raise CCoreUnavailable("--drive-core c: cantools (which generates the frame codec) is not installed")
    return Path(spec.origin).parent / "database" / "can" / "c_source.py"


def build_library(directory: Path | None = None) -> Path:
    """The path of the built shared library, compiling it first if this exact build is not cached yet."""
    return build("drive_core", tuple(C_DIR / s for s in SOURCES), CFLAGS, ".so", "--drive-core c", directory)


def build(name: str, sources: tuple[Path, ...], flags: tuple[str, ...], suffix: str, option: str,
          directory: Path | None = None) -> Path:  # fmt: skip
    """``name-<digest><suffix>`` built from ``sources``, the drive core's headers and the generated frame codec.

    ``option`` is what the user asked for (it names the error). The digest covers the compiler, the flags, every
    source and header, the DBC and cantools' generator: a changed input builds a new file, an unchanged one is
    reused."""
    compiler = find_compiler()
    if compiler is None:
        raise CCoreUnavailable(
            f"{option}: no C compiler found (looked for $CC, cc, gcc and clang on PATH); install one "
            "(e.g. `apt-get install gcc`) or run the default --drive-core python"
        )
    out_dir = directory or cache_dir()
    target = out_dir / f"{name}-{_digest(compiler, flags, sources)}{suffix}"
    if target.exists():
        return target
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CCoreUnavailable(f"{option}: cannot create the build cache {out_dir}: {exc}") from exc
    from firmware_proto.c.generate import generate  # cantools: only to build

    with tempfile.TemporaryDirectory(prefix=f"{name}-") as tmp:
        codec = generate(tmp)
        partial = out_dir / f".{target.name}.{os.getpid()}.tmp"
        cmd = [compiler, *flags, f"-I{C_DIR}", *(f"-I{d}" for d in codec.include_dirs),
               *(str(s) for s in sources), str(codec.source), "-o", str(partial)]
        log.info("building %s: %s", name, " ".join(cmd))
        try:
            result = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=False)
        except OSError as exc:
            raise CCoreUnavailable(f"{option}: cannot run the C compiler {compiler}: {exc}") from exc
        if result.returncode != 0:
            partial.unlink(missing_ok=True)
            raise CCoreUnavailable(f"{option}: building {name} failed ({' '.join(cmd)}):\n{result.stderr.strip()}")
        os.replace(partial, target)  # atomic: a concurrent build of the same sources writes the same file
    return target


@functools.cache
def load_library() -> ctypes.CDLL:
    """The C core, built if needed and loaded once per process."""
    path = build_library()
    try:
        # PyDLL: the GIL stays held through each core call, as with the Python core. The core calls back into
        # Python several times per call; with CDLL every callback would have to win the GIL back from whatever
        # other thread holds it (up to the 5 ms switch interval each), which starves a node thread on a busy VM.
        lib = ctypes.PyDLL(str(path))
    except OSError as exc:
        raise CCoreUnavailable(f"--drive-core c: cannot load {path}: {exc}") from exc
    lib.dn_init.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Config), ctypes.POINTER(_Hal)]
    lib.dn_init.restype = ctypes.c_int
    lib.dn_poll.argtypes = [ctypes.c_void_p]
    lib.dn_poll.restype = ctypes.c_uint16
    lib.dn_on_frame.argtypes = [ctypes.c_void_p, ctypes.c_uint32, ctypes.c_bool, ctypes.c_bool, ctypes.c_char_p,
                                ctypes.c_size_t]
    lib.dn_on_frame.restype = ctypes.c_uint16
    lib.dn_on_command.argtypes = [ctypes.c_void_p, ctypes.c_char_p, ctypes.c_size_t]
    lib.dn_on_command.restype = ctypes.c_uint16
    lib.dn_wake_in.argtypes = [ctypes.c_void_p, ctypes.c_uint32]
    lib.dn_wake_in.restype = ctypes.c_uint32
    lib.dn_status.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
    lib.dn_status.restype = None
    lib.dn_snapshot.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint32)]
    lib.dn_snapshot.restype = None
    lib.dn_core_size.argtypes = []
    lib.dn_core_size.restype = ctypes.c_size_t
    return lib


_INIT_ERRORS = {-1: "node_id", -2: "mode", -3: "period_ticks", -4: "watchdog_ticks", -5: "status_ticks",
                -6: "slip_periods", -7: "delay_ticks", -8: "repeat_ticks", -9: "timeout_ticks", -10: "hal"}


class SnapshotViews:
    """The :class:`plant_emulator.node.NodeCore` properties of a C core, read from its ``dn_snapshot`` words."""

    def snapshot(self) -> tuple[int, ...]:
        raise NotImplementedError

    def _word(self, index: int) -> int:
        return self.snapshot()[index]

    @staticmethod
    def _signed(word: int) -> int:
        return word - (1 << 32) if word & 0x80000000 else word

    @property
    def state(self) -> DriveState:
        return DriveState(self._word(0))

    @property
    def faults(self) -> Fault:
        return Fault(self._word(1))

    @property
    def last_reason(self) -> Fault:
        return Fault(self._word(2))

    @property
    def session(self) -> int:
        return self._word(3)

    @property
    def dac1(self) -> int:
        return self._signed(self._word(4))

    @property
    def dac2(self) -> int:
        return self._signed(self._word(5))

    @property
    def last_valid(self) -> int:
        return self._word(6)

    @property
    def rejected(self) -> int:
        return self._word(7)

    @property
    def rejected_by(self) -> list[int]:
        return list(self.snapshot()[8:8 + FAULT_CAUSES])

    @property
    def rejected_by_cause(self) -> dict[Fault, int]:
        return {Fault(1 << bit): n for bit, n in enumerate(self.rejected_by) if n}

    @property
    def ignored(self) -> int:
        return self._word(14)

    @property
    def overruns(self) -> int:
        return self._word(15)

    @property
    def slips(self) -> int:
        return self._word(16)

    @property
    def served(self) -> int:
        return self._word(17)

    @property
    def finished(self) -> bool:
        return bool(self._word(19))

    @property
    def sample(self) -> int:
        return self._word(20)


class CDriveCore(SnapshotViews):
    """:class:`plant_emulator.drive.DriveCore`'s interface on the C core."""

    def __init__(self, config: CoreConfig, hal: Hal) -> None:
        self.config = config
        self.hal = hal
        self._lib = lib = load_library()
        words = (lib.dn_core_size() + 7) // 8
        self._core = (ctypes.c_uint64 * words)()  # 8-byte aligned storage for dn_core
        self._error: BaseException | None = None
        self._snap = (ctypes.c_uint32 * SNAPSHOT_WORDS)()
        self._fresh = False
        self._in_call = False
        # The callbacks must outlive the core (it keeps pointers to them): held here.
        self._callbacks = (
            _NOW(self._guard(lambda ctx: hal.now() & U32, 0)),
            _CAPTURE(self._guard(self._capture, None)),
            _DAC(self._guard(lambda ctx, c1, c2, sample, offset: hal.dac(c1, c2, sample, offset), None)),
            _SEND(self._guard(lambda ctx, can_id, data: hal.send(can_id, ctypes.string_at(data, 8)), None)),
            _RANDOM(self._guard(lambda ctx: hal.random16() & 0xFFFF, 0)),
        )
        self._hal_struct = _Hal(None, *self._callbacks)
        cfg = _Config(config.node_id, int(config.mode), config.period_ticks, config.watchdog_ticks,
                      config.status_ticks, config.slip_periods, config.delay_ticks, config.repeat_ticks,
                      config.timeout_ticks, config.last_sample)
        self._enter()
        rc = lib.dn_init(self._core, ctypes.byref(cfg), ctypes.byref(self._hal_struct))
        self._raise_pending()
        if rc != 0:
            raise ValueError(f"dn_init refused the configuration: {_INIT_ERRORS.get(rc, rc)} ({config})")

    # --- callbacks -------------------------------------------------------------------------------------------
    def _guard(self, fn: Callable[..., Any], default: Any) -> Callable[..., Any]:
        def call(*args: Any) -> Any:
            if self._error is not None:
                return default
            try:
                return fn(*args)
            except Exception as exc:  # re-raised when the core call returns (it cannot unwind C frames)
                self._error = exc
                return default

        return call

    def _capture(self, ctx: int, sample: int, offset: int, out: Any) -> None:
        cap: Capture = self.hal.capture(sample, offset)
        c = out.contents
        c.tick = cap.tick & U32
        for slot, joint in zip(c.joint, (cap.joint1, cap.joint2)):
            slot.count, slot.edges, slot.last_tick, slot.prev_tick, slot.last_dir, slot.prev_dir = joint

    def _enter(self) -> None:
        self._in_call = True  # a view read from inside a callback must see the live state

    def _raise_pending(self) -> None:
        self._in_call = False
        self._fresh = False
        if self._error is not None:
            error, self._error = self._error, None
            raise error

    # --- entry points -----------------------------------------------------------------------------------------
    def poll(self) -> int:
        self._enter()
        events = self._lib.dn_poll(self._core)
        self._raise_pending()
        return int(events)

    def on_frame(self, can_id: int, extended: bool, remote: bool, data: bytes | bytearray) -> int:
        raw = bytes(data)
        self._enter()
        events = self._lib.dn_on_frame(self._core, can_id & U32, extended, remote, raw, len(raw))
        self._raise_pending()
        return int(events)

    def on_command(self, data: bytes | bytearray) -> int:
        raw = bytes(data)
        self._enter()
        events = self._lib.dn_on_command(self._core, raw, len(raw))
        self._raise_pending()
        return int(events)

    def wake_in(self, now: int) -> int:
        return int(self._lib.dn_wake_in(self._core, now & U32))

    def status_data(self) -> bytes:
        out = ctypes.create_string_buffer(8)
        self._lib.dn_status(self._core, out)
        return out.raw

    def snapshot(self) -> tuple[int, ...]:
        if not self._fresh or self._in_call:
            self._lib.dn_snapshot(self._core, self._snap)
            self._fresh = True
        return tuple(self._snap)

