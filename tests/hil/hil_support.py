"""Processes on vcan0 for the HIL tests: the service, the simulator, can-utils.

``rollover`` processes start one of two ways (:class:`Spawner`):

* ``exec``: the console script as a subprocess (``.venv/bin/rollover …``), the way
  a user or systemd starts it. Natively this is the default.
* ``fork``: a child forked from the test process, which has imported the CLI and
  compiled the numba kernels once (:func:`warm_up`), running ``service.cli.main``
  with the same argv. It is a separate process all the same (own PID, own
  sockets, signals, ``/proc/PID/stat``), but starts in well under a second where
  a fresh interpreter takes about 50 s (the emulated guest: imports over 9p). The
  default inside the qemu guest.

``ROLLOVER_HIL_SPAWN=exec|fork`` overrides the default. Every wait is bounded and
every process is killed (by its PID) when its test ends.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import signal
import subprocess
import sys
import time
import traceback
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

TOP = Path(__file__).resolve().parent.parent.parent
DBC = TOP / "dbc" / "rollover.dbc"
IN_GUEST = os.environ.get("ROLLOVER_HIL_GUEST") == "1"
SLOW = 30.0 if IN_GUEST else 1.0
"""How much slower Python is here than on the host (HIL.md: about 30× in the guest)."""
SPEEDUP = float(os.environ.get("ROLLOVER_HIL_SPEEDUP", "") or (0.1 if IN_GUEST else 1.0))
"""Sensor seconds per wall second of the drives on the bus [-]: the simulator's and the
service's ``--speedup`` both, and ``canplayer`` logs with their timestamps stretched by
1/SPEEDUP (:func:`rig.play`). The service then runs every timeout, deadline, schedule
and hold on the sensors' timebase, so a slowed drive is the real-time drive (not one
with stale inputs). 1 natively; 0.1 in the qemu TCG guest, where the service manages
about 25 cycles/s (measured on the 2-core build machines; see docs/deployment.md's HIL part)."""
REALTIME_OK = not IN_GUEST or SPEEDUP <= 0.2 or os.environ.get("ROLLOVER_HIL_REALTIME") == "1"
"""The service can keep its cycle at the drive's pace here: natively, or in the guest at
a speedup of 0.2 or below (at 1 it runs about 25 cycles/s there: cycle_overruns 571
of 951), so the ``realtime`` tests are skipped in the guest at a higher speedup unless
ROLLOVER_HIL_REALTIME=1."""
IFACE = "vcan0"
SERVICE_SA = 0x2A


def console_script() -> Path:
    """The ``rollover`` console script of this interpreter's environment."""
    return Path(sys.executable).parent / "rollover"


def default_spawn_mode() -> str:
    mode = os.environ.get("ROLLOVER_HIL_SPAWN", "").strip().lower()
    if mode in ("exec", "fork"):
        return mode
    return "fork" if IN_GUEST else "exec"


_WARM = False


def warm_up(tmp: Path) -> float:
    """Import the CLI and compile (or load from NUMBA_CACHE_DIR) every kernel the service
    and the simulator run, in this process; returns the seconds it took."""
    global _WARM
    t0 = time.monotonic()
    if not _WARM:
        from service.cli import main
        from service.onboard.warmup import warm_up as service_warm_up

        service_warm_up()
        t1 = time.monotonic()
        log = tmp / "w.log"
        rc = main(["sim", "--scenario", "j-turn", "--candump", str(log)])
        assert rc == 0, "offline sim of the warm-up failed"
        # the live simulator's receive rule (the offline sim never decodes a frame): so
        # that the host fills the guest's numba cache with it and forked simulators
        # start with it loaded (compiled in the guest, it took the drive's warnings)
        from sim.live import warm_up as sim_live_warm_up

        sim_live_warm_up()
        t2 = time.monotonic()
        # the whole j-turn through the service's chain: service.onboard.warmup.warm_up leaves the
        # model-
        # based TTR (service.estimation.ttr.predict_ttr) uncompiled, and its first use near rollover
        # would otherwise compile it in the middle of a drive (minutes in the guest)
        from service.chain.replay import replay_results
        from service.onboard.runtime import ServiceConfig
        from service.vehicle.params import load_vehicle

        frames = [(f.t, f.can_id, f.data, True) for f in read_candump(log)]
        deadline = ServiceConfig().deadline_s
        levels = {
            int(r.warning.level)
            for r in replay_results(frames, load_vehicle(), deadline_s=deadline)
        }
        assert 3 in levels, f"the warm-up j-turn never reached Critical: {levels}"
        import can
        import can.interfaces.socketcan  # noqa: F401
        import cantools  # noqa: F401

        _WARM = True
        print(
            f"warm-up: service kernels {t1 - t0:.1f} s, simulator {t2 - t1:.1f} s, "
            f"a j-turn through the chain {time.monotonic() - t2:.1f} s"
        )
    return time.monotonic() - t0


@dataclass
class Proc:
    """A process of a test (forked or exec'd), with its output in files."""

    name: str
    pid: int
    out: Path
    err: Path
    popen: subprocess.Popen[bytes] | None = None
    returncode: int | None = None
    started: float = field(default_factory=time.monotonic)

    def poll(self) -> int | None:
        if self.returncode is not None:
            return self.returncode
        if self.popen is not None:
            self.returncode = self.popen.poll()
            return self.returncode
        try:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
        except ChildProcessError:
            self.returncode = -999
            return self.returncode
        if pid == 0:
            return None
        self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout_s: float) -> int:
        """The exit status (negative: killed by that signal); kills the process and raises
        TimeoutError if it is still running after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            rc = self.poll()
            if rc is not None:
                return rc
            time.sleep(0.05)
        self.kill()
        raise TimeoutError(f"{self.name} (pid {self.pid}) still running after {timeout_s:.0f} s")

    def signal(self, sig: int) -> None:
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def kill(self) -> None:
        self.signal(signal.SIGKILL)
        for _ in range(100):
            if self.poll() is not None:
                return
            time.sleep(0.02)

    @property
    def stdout(self) -> str:
        return self.out.read_text(errors="replace") if self.out.exists() else ""

    @property
    def stderr(self) -> str:
        return self.err.read_text(errors="replace") if self.err.exists() else ""

    def cpu_s(self) -> float:
        """utime + stime of the process so far [s] (``/proc/PID/stat``)."""
        fields_ = Path(f"/proc/{self.pid}/stat").read_text().rsplit(")", 1)[1].split()
        ticks = os.sysconf("SC_CLK_TCK")
        return (int(fields_[11]) + int(fields_[12])) / ticks  # fields 14, 15 of stat(5)

    def describe(self) -> str:
        return (
            f"{self.name} pid {self.pid} rc {self.returncode}\n--- stdout\n{self.stdout[-3000:]}"
            f"\n--- stderr\n{self.stderr[-6000:]}"
        )


def _fork_main(argv: Sequence[str], out: Path, err: Path) -> int:
    """Fork a child that runs ``rollover ARGV`` (service.cli.main) and exits with its code."""

    def run() -> int:
        from service.cli import main

        return main(list(argv))

    return _fork(run, out, err)


def _fork(fn: Callable[[], int], out: Path, err: Path) -> int:
    """Fork a child that runs ``fn`` with its stdout/stderr in files and exits with its code."""
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid != 0:
        return pid
    code = 1
    try:
        os.setpgid(0, 0)
        null = os.open(os.devnull, os.O_RDONLY)
        fo = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        fe = os.open(err, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(null, 0)
        os.dup2(fo, 1)
        os.dup2(fe, 2)
        sys.stdin = open(0, closefd=False)  # noqa: SIM115
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        for s in (signal.SIGTERM, signal.SIGINT, signal.SIGPIPE, signal.SIGALRM):
            signal.signal(s, signal.SIG_DFL)
        root = logging.getLogger()
        for h in list(root.handlers):  # pytest's capture handlers: the child logs to its stderr
            root.removeHandler(h)
        root.setLevel(logging.WARNING)
        code = fn()
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


class Spawner:
    """Starts and finally kills the processes of one test."""

    def __init__(self, workdir: Path, mode: str | None = None) -> None:
        self.workdir = workdir
        self.mode = mode or default_spawn_mode()
        self.procs: list[Proc] = []

    def rollover(self, name: str, argv: Sequence[str], *, mode: str | None = None) -> Proc:
        """``rollover ARGV`` as its own process (``mode``: exec or fork, see the module)."""
        out, err = self.workdir / f"{name}.out", self.workdir / f"{name}.err"
        if (mode or self.mode) == "fork":
            proc = Proc(name, _fork_main(argv, out, err), out, err)
        else:
            with out.open("wb") as fo, err.open("wb") as fe:
                popen = subprocess.Popen(
                    [str(console_script()), *argv],
                    stdin=subprocess.DEVNULL,
                    stdout=fo,
                    stderr=fe,
                    start_new_session=True,
                )
            proc = Proc(name, popen.pid, out, err, popen=popen)
        self.procs.append(proc)
        return proc

    def function(self, name: str, fn: Callable[[], int]) -> Proc:
        """``fn`` in a forked child process (helpers such as an unfiltered reader)."""
        out, err = self.workdir / f"{name}.out", self.workdir / f"{name}.err"
        proc = Proc(name, _fork(fn, out, err), out, err)
        self.procs.append(proc)
        return proc

    def tool(self, name: str, argv: Sequence[str]) -> Proc:
        """A long-running can-utils (or other) command, its output in files."""
        exe = shutil.which(argv[0])
        assert exe is not None, f"{argv[0]} not found (apt-get install can-utils)"
        out, err = self.workdir / f"{name}.out", self.workdir / f"{name}.err"
        with out.open("wb") as fo, err.open("wb") as fe:
            popen = subprocess.Popen(
                [exe, *argv[1:]],
                stdin=subprocess.DEVNULL,
                stdout=fo,
                stderr=fe,
                start_new_session=True,
            )
        proc = Proc(name, popen.pid, out, err, popen=popen)
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for p in self.procs:
            p.kill()


def run_tool(argv: Sequence[str], timeout_s: float = 30.0, **kwargs: Any) -> str:
    """Run a short command to completion (bounded); its stdout; raises on failure."""
    res = subprocess.run(
        list(argv), capture_output=True, text=True, timeout=timeout_s, check=False, **kwargs
    )
    assert res.returncode == 0, f"{argv} exited {res.returncode}: {res.stderr[-2000:]}"
    return res.stdout


def wait_for(
    what: str, check: Callable[[], bool], timeout_s: float, procs: Sequence[Proc] = ()
) -> None:
    """Poll ``check`` until true; fails after ``timeout_s`` or when a process has died."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if check():
            return
        for p in procs:
            if p.poll() is not None:
                raise AssertionError(f"{what}: {p.name} exited early\n{p.describe()}")
        time.sleep(0.1)
    detail = "\n".join(p.describe() for p in procs)
    raise AssertionError(f"{what}: not within {timeout_s:.0f} s\n{detail}")


# -- candump -L logs -----------------------------------------------------------------------


@dataclass(frozen=True)
class LogFrame:
    t: float
    can_id: int
    data: bytes


def read_candump(path: Path) -> list[LogFrame]:
    """The frames of a ``candump -L`` log (``(t) iface ID#DATA``); extended IDs only
    matter here, error frames and remote frames are skipped."""
    frames = []
    if not path.exists():
        return frames
    for line in path.read_text(errors="replace").splitlines():
        parts = line.split()
        if len(parts) < 3 or "#" not in parts[2]:
            continue
        ident, _, payload = parts[2].partition("#")
        if payload.startswith("R") or payload.startswith("#"):
            continue
        try:
            frames.append(
                LogFrame(float(parts[0].strip("()")), int(ident, 16), bytes.fromhex(payload))
            )
        except ValueError:
            continue  # a line being written
    return frames


def pgn(can_id: int) -> int:
    """The J1939 PGN of a 29-bit identifier (PDU1: PS masked)."""
    pf = (can_id >> 16) & 0xFF
    p = (can_id >> 8) & 0x3FFFF
    return p & 0x3FF00 if pf < 0xF0 else p


def from_service(frames: Sequence[LogFrame], pgn_: int) -> list[LogFrame]:
    return [f for f in frames if f.can_id & 0xFF == SERVICE_SA and pgn(f.can_id) == pgn_]


def decode(frames: Sequence[LogFrame], message: str) -> list[tuple[float, dict[str, Any]]]:
    """Decode the service's frames of ``message`` with cantools (the DBC), in order."""
    import cantools

    db = cantools.database.load_file(str(DBC))
    msg = db.get_message_by_name(message)
    out = []
    for f in from_service(frames, pgn(msg.frame_id)):
        out.append((f.t, msg.decode(f.data, decode_choices=False, scaling=True)))
    return out


def cantools_cli_decode(log: Path, timeout_s: float) -> list[tuple[int, dict[str, float]]]:
    """``python -m cantools decode --single-line DBC`` on a candump log: the decoded
    messages as (frame id, {signal: value}) in order (the CLI as a user runs it)."""
    text = run_tool(
        [
            sys.executable,
            "-m",
            "cantools",
            "decode",
            "--single-line",
            "--no-strict",
            "--no-decode-choices",
            str(DBC),
        ],
        timeout_s=timeout_s,
        input=log.read_text(errors="replace"),
    )
    rows = []
    for line in text.splitlines():
        # "(t) vcan0 08FF202A#... :: RolloverWarning(Crc: 12, Counter: 3, WarningLevel: 2, ...)"
        if "::" not in line or "(" not in line.split("::", 1)[1]:
            continue
        head, body = line.split("::", 1)
        ident = int(head.split()[2].split("#")[0], 16)
        inner = body.strip()
        sigs = inner[inner.index("(") + 1 : inner.rindex(")")]
        values: dict[str, float] = {}
        for part in sigs.split(", "):
            k, _, v = part.partition(": ")
            try:
                values[k.strip()] = float(v.split()[0])
            except (ValueError, IndexError):
                continue
        rows.append((ident, {"_name": inner[: inner.index("(")], **values}))  # type: ignore[dict-item]
    return rows


def count_all_frames(channel: str, quiet_s: float, limit_s: float) -> int:
    """A python-can reader without filters: receive every frame on ``channel`` until
    ``quiet_s`` without a foreign one (not from the service, whose status frames go on;
    or ``limit_s``); prints the count and its own CPU time (utime + stime from
    ``/proc/self/stat``) [s]; exit 0."""
    import can

    n = 0
    end = time.monotonic() + limit_s
    last_foreign = None
    with can.Bus(channel=channel, interface="socketcan") as bus:
        print("ready", flush=True)
        while time.monotonic() < end:
            msg = bus.recv(quiet_s)
            now = time.monotonic()
            if msg is not None:
                n += 1
                if msg.arbitration_id & 0xFF != SERVICE_SA:
                    last_foreign = now
            if last_foreign is not None and now - last_foreign > quiet_s:
                break  # the flood is over (the service's own status frames go on)
    fields_ = Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()
    cpu = (int(fields_[11]) + int(fields_[12])) / os.sysconf("SC_CLK_TCK")
    print(f"{n} {cpu:.3f}", flush=True)
    return 0
