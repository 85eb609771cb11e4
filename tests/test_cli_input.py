"""Hostile input to the ``rollover`` command line, as real subprocesses (issue 18,
items 12 and 13): devices, FIFOs and deeply nested TOML as ``--config`` and
``--vehicle`` files, ``--speedup`` at and beyond its range, malformed option values.

Every subprocess runs with a timeout (a FIFO is opened only by the child, so a
child that blocks on it cannot block the tests) and under an address-space limit,
so that a reader without a bound fails its test instead of exhausting the machine.
"""

import os
import queue
import resource
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from service.cli.options import SPEEDUP
from service.config import MAX_NESTING

ROLLOVER = [sys.executable, "-m", "service.cli"]
TIMEOUT_S = 120.0
"""Upper bound of one subprocess [s] (a cold numba cache on a loaded 2-core machine)."""
MEMORY_LIMIT_B = 3 << 30
"""Address-space limit of a child [bytes]: numba and NumPy need about 1.5 GB of it;
an unbounded read of /dev/zero reached 12.9 GB in 20 s."""


def _limit_memory() -> None:
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT_B, MEMORY_LIMIT_B))


def rollover(*args: object, cwd: Path | None = None) -> subprocess.CompletedProcess[str]:
    """One bounded run of the console script (time and memory)."""
    return subprocess.run(
        [*ROLLOVER, *map(str, args)],
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        preexec_fn=_limit_memory,
        cwd=cwd,
    )


def _one_error_line(r: subprocess.CompletedProcess[str], *needles: str) -> str:
    """Exit 2 with one stderr line holding every needle; returns the line."""
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1, (r.returncode, r.stderr[-2000:])
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


@pytest.fixture
def fifo(tmp_path: Path) -> Path:
    """A FIFO nobody writes to: an open() for reading blocks until a writer comes."""
    path = tmp_path / "input.toml"
    os.mkfifo(path)
    return path


def _nested(tmp_path: Path, key: str, opener: str, closer: str, depth: int = 5000) -> Path:
    path = tmp_path / f"nested-{depth}.toml"
    inner = "1" if opener == "{a=" else ""
    path.write_text(f"{key} = {opener * depth}{inner}{closer * depth}\n", encoding="utf-8")
    return path


# ------------------------------------------------------------ config and vehicle files


@pytest.mark.parametrize("option", ["--config", "--vehicle"])
@pytest.mark.parametrize("device", ["/dev/zero", "/dev/urandom"])
def test_a_device_is_refused_at_once(option: str, device: str) -> None:
    """Before: --config /dev/zero read without bound (12.9 GB RSS in 20 s)."""
    if not Path(device).exists():
        pytest.skip(f"no {device}")
    _one_error_line(rollover("params", option, device), device, "not a regular file")


@pytest.mark.parametrize("option", ["--config", "--vehicle"])
def test_a_fifo_is_refused_not_waited_for(option: str, fifo: Path) -> None:
    """Before: the open() of a FIFO without a writer hung for ever."""
    _one_error_line(rollover("params", option, fifo), str(fifo), "not a regular file")


def test_a_directory_is_refused(tmp_path: Path) -> None:
    _one_error_line(rollover("params", "--config", tmp_path), str(tmp_path), "not a regular file")


def test_a_huge_config_file_is_refused(tmp_path: Path) -> None:
    big = tmp_path / "big.toml"
    big.write_bytes(b"# padding\n" * 200_000)  # 2 MB of valid TOML
    _one_error_line(rollover("params", "--config", big), str(big), "larger than")


@pytest.mark.parametrize("option", ["--config", "--vehicle"])
@pytest.mark.parametrize(("opener", "closer"), [("[", "]"), ("{a=", "}")], ids=["array", "table"])
def test_deeply_nested_toml_is_one_line_not_a_recursion_error(
    tmp_path: Path, option: str, opener: str, closer: str
) -> None:
    """Before: a 3 000-line RecursionError traceback and exit 1."""
    path = _nested(tmp_path, "seed" if option == "--config" else "g", opener, closer)
    line = _one_error_line(rollover("params", option, path), str(path), "nested deeper than")
    assert "line 1" in line


def test_nesting_up_to_the_limit_is_parsed(tmp_path: Path) -> None:
    """At MAX_NESTING the file is read (and then refused for its value, not its shape);
    brackets inside strings and comments do not count."""
    path = _nested(tmp_path, "seed", "[", "]", MAX_NESTING)
    with path.open("a", encoding="utf-8") as fh:
        fh.write(f'# {"[" * 100}\nout = "{"[" * 100}"\n')
    _one_error_line(rollover("sim", "--config", path), str(path), "'seed'", "number or a string")


# ------------------------------------------------------------------------ --speedup

RUN = ("run", "--interface", "virtual", "--channel")
SIM_LIVE = ("sim", "--live", "--interface", "virtual", "--scenario", "j-turn", "--channel")
STOP_S = 10.0
"""Longest accepted time from SIGTERM (or the end of --duration) to the exit [s]: at the
slowest speedup the loop waits 0.5 s; the rest is margin for a loaded machine."""


@pytest.mark.parametrize("value", ["1e-300", "1e-9", "0.05", "1000", "1e300"])
@pytest.mark.parametrize("command", ["run", "sim", "demo"])
def test_a_speedup_outside_its_range_exits_2(command: str, value: str, tmp_path: Path) -> None:
    """Before: 1e-9 blocked the service's receive for 1.6 years (no --duration, no
    SIGTERM), 1e300 overflowed its clock to inf, 1e-300 made the simulator's deadlines
    inf; each was accepted."""
    args = {
        "run": (*RUN, "speedup-bad", "--duration", "1"),
        "sim": (*SIM_LIVE, "speedup-bad", "--duration", "1"),
        "demo": ("demo", "--bus", "virtual", "--duration", "1", "--out", tmp_path),
    }[command]
    r = rollover(*args, "--speedup", value, cwd=tmp_path)
    _one_error_line(r, "--speedup", f"speedup must be in {SPEEDUP}", repr(value))


def test_a_speedup_in_a_config_file_is_checked_too(tmp_path: Path) -> None:
    cfg = tmp_path / "run.toml"
    cfg.write_text("speedup = 1e-9\n", encoding="utf-8")
    r = rollover(*RUN, "speedup-cfg", "--duration", "1", "--config", cfg)
    _one_error_line(r, str(cfg), "'speedup'", f"speedup must be in {SPEEDUP}")


class _Child:
    """A console-script child whose stderr lines are read by a thread (so that waiting
    for a line never blocks the test beyond its timeout)."""

    def __init__(self, *args: object) -> None:
        self.proc = subprocess.Popen(
            [*ROLLOVER, *map(str, args)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            preexec_fn=_limit_memory,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        assert self.proc.stderr is not None
        stream = self.proc.stderr
        threading.Thread(target=lambda: [self.lines.put(x) for x in stream], daemon=True).start()

    def wait_for(self, text: str) -> float:
        """Monotonic time [s] when a stderr line holding ``text`` was read."""
        deadline = time.monotonic() + TIMEOUT_S
        seen = []
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=1.0)
            except queue.Empty:
                assert self.proc.poll() is None, ("exited early", seen[-20:])
                continue
            seen.append(line)
            if text in line:
                return time.monotonic()
        raise AssertionError(f"no line with {text!r} within {TIMEOUT_S} s: {seen[-20:]}")

    def exit_time(self) -> float:
        """Waits for the exit (rc 0 asserted); the monotonic time [s] it was seen."""
        try:
            rc = self.proc.wait(timeout=TIMEOUT_S)
        finally:
            self.proc.kill()
        assert rc == 0, rc
        return time.monotonic()


@pytest.mark.parametrize("value", [SPEEDUP.lo, SPEEDUP.hi])
def test_the_service_honours_sigterm_at_the_range_ends(value: float) -> None:
    child = _Child(*RUN, f"speedup-term-{value:g}", "--speedup", value)
    child.wait_for("J1939 claiming address 0x2a")
    time.sleep(0.5)  # into the loop's waits
    sent = time.monotonic()
    child.proc.send_signal(signal.SIGTERM)
    assert child.exit_time() - sent < STOP_S


@pytest.mark.parametrize("value", [SPEEDUP.lo, SPEEDUP.hi])
def test_the_service_honours_duration_at_the_range_ends(value: float) -> None:
    """--duration is wall time [s]: the run ends about that long after it started."""
    duration_s = 2.0
    child = _Child(*RUN, f"speedup-dur-{value:g}", "--speedup", value, "--duration", duration_s)
    # the claim starts the loop; it settles 250 ms of sensor time later (2.5 s at 0.1)
    started = child.wait_for("J1939 claiming address 0x2a")
    assert child.exit_time() - started < duration_s + STOP_S


@pytest.mark.parametrize("value", [SPEEDUP.lo, SPEEDUP.hi])
def test_the_live_simulator_honours_sigterm_at_the_range_ends(value: float) -> None:
    """At 100x the j-turn may be played before the signal: the exit is then its own."""
    child = _Child(*SIM_LIVE, f"speedup-sim-{value:g}", "--speedup", value)
    child.wait_for("playing at")
    sent = time.monotonic()
    child.proc.send_signal(signal.SIGTERM)
    assert child.exit_time() - sent < STOP_S


# ------------------------------------------------------------ option values in words


@pytest.mark.parametrize(
    ("args", "says"),
    [
        (("--foxglove", ""), "is not [HOST:]PORT"),  # before: '' was taken as "off"
        (("--foxglove", "0", "--foxglove-origin", "localhost,"), "an empty entry"),
    ],
)
def test_foxglove_values_are_checked(args: tuple[str, ...], says: str) -> None:
    r = rollover(*RUN, "fox-values", "--duration", "30", *args)
    _one_error_line(r, "--foxglove", says)
