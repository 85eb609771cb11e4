"""The vcan hardware-in-the-loop suite: where it runs and how its results come back.

Three modes, decided once per pytest session (:func:`hil_mode`):

* **direct**: this kernel has a live ``vcan0`` (inside the qemu guest, or a Linux
  machine with CAN where ``vcan0`` is up or can be added: root/CAP_NET_ADMIN). The
  tests run here, against real SocketCAN.
* **guest**: no CAN in this kernel, but ``deploy/hil/run.sh`` can boot the qemu TCG
  guest (shared/docs/HIL.md). Each HIL test item is replaced by a proxy; the first
  proxy that runs boots the guest **once** with ``python -m pytest --inside-guest``
  over every selected HIL test, and each proxy then reports its test's outcome
  from the guest's JSON report (failures with the guest's traceback).
* **skip**: neither works (or ``ROLLOVER_HIL=0``): every HIL test is skipped with
  the reason.

``ROLLOVER_HIL=guest`` forces the guest even where vcan exists natively;
``ROLLOVER_HIL_TIMEOUT`` is the guest's hard limit [s] (default 570);
``ROLLOVER_HIL_SPEEDUP`` the drives' sensor seconds per wall second (default 1 natively,
0.1 in the guest; hil_support.SPEEDUP). Before the guest boots, the host compiles the
kernels into the guest's numba cache for a ``generic`` CPU (GUEST_NUMBA_CPU), so the
guest loads them instead of compiling them under TCG (about 220 s).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from hil_support import IFACE, Spawner, warm_up

HERE = Path(__file__).resolve().parent
TOP = HERE.parent.parent
RUNNER = TOP / "deploy" / "hil" / "run.sh"
PREPARE = TOP / "deploy" / "hil" / "prepare.sh"
REALTIME_SKIP = (
    "needs the service's 10 ms cycle at the drive's pace: the qemu TCG guest runs it at "
    "about 25 cycles/s on this machine, so drives there need ROLLOVER_HIL_SPEEDUP <= 0.2 "
    "(ROLLOVER_HIL_REALTIME=1 runs it anyway)"
)
GUEST_TOOLS = ("qemu-system-x86_64", "cpio", "depmod", "dpkg", "timeout", "candump", "cansend")
"""What the guest mode needs on the host (the guest runs the host's own binaries)."""


def cache_dir() -> Path:
    """The HIL cache folder (kernel, initramfs, numba cache, reports)."""
    env = os.environ.get("ROLLOVER_HIL_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "rollover-hil"


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("hil", "vcan hardware-in-the-loop suite")
    group.addoption(
        "--inside-guest",
        action="store_true",
        default=False,
        help="run the HIL tests here (set by the guest runner; vcan0 must be up)",
    )
    group.addoption("--hil-report", default=None, help="write the HIL outcomes to this JSON file")


def _option(config: pytest.Config, name: str) -> Any:
    try:
        return config.getoption(name)
    except ValueError:  # this conftest was not an initial one: its options are unknown
        return None


def _native_vcan() -> tuple[bool, str]:
    """Whether vcan0 is (or can be made) live here; the reason when not."""
    net = Path("/sys/class/net/vcan0")
    ip = shutil.which("ip")
    if net.exists():
        if ip is not None:
            subprocess.run([ip, "link", "set", "up", "vcan0"], capture_output=True, timeout=10)
        flags = int((net / "flags").read_text().strip(), 16)
        return (True, "vcan0 is up") if flags & 1 else (False, "vcan0 exists but is down")
    if ip is None:
        return False, "no 'ip' command"
    subprocess.run(["modprobe", "vcan"], capture_output=True, timeout=20)
    add = subprocess.run(
        [ip, "link", "add", "dev", "vcan0", "type", "vcan"], capture_output=True, timeout=10
    )
    if add.returncode != 0:
        return False, "this kernel cannot add a vcan device: " + add.stderr.decode().strip()
    subprocess.run([ip, "link", "set", "up", "vcan0"], capture_output=True, timeout=10)
    os.environ["ROLLOVER_HIL_ADDED_VCAN"] = "1"
    return True, "vcan0 added"


def _guest_possible() -> tuple[bool, str]:
    missing = [t for t in GUEST_TOOLS if shutil.which(t) is None]
    if not any(Path(b).is_file() for b in ("/bin/busybox", "/usr/bin/busybox")):
        missing.append("busybox (busybox-static)")
    ready = list(cache_dir().glob("ready-*"))
    if not ready and shutil.which("apt-get") is None:
        missing.append("apt-get (to fetch Debian's kernel)")
    if missing:
        return False, "no CAN in this kernel and the qemu guest needs: " + ", ".join(missing)
    return True, "qemu guest"


def hil_mode(config: pytest.Config) -> tuple[str, str]:
    """("direct" | "guest" | "skip", reason), decided once per session."""
    cached = getattr(config, "_hil_mode", None)
    if cached is not None:
        return cached
    want = os.environ.get("ROLLOVER_HIL", "").strip().lower()
    if _option(config, "--inside-guest") or os.environ.get("ROLLOVER_HIL_GUEST") == "1":
        mode = ("direct", "inside the qemu guest")
    elif want in ("0", "no", "off", "skip"):
        mode = ("skip", "HIL suite disabled by ROLLOVER_HIL=" + want)
    else:
        native, why = (False, "forced guest") if want == "guest" else _native_vcan()
        if native:
            mode = ("direct", why)
        else:
            ok, reason = _guest_possible()
            mode = ("guest", reason) if ok else ("skip", f"{why}; {reason}")
    config._hil_mode = mode  # type: ignore[attr-defined]
    return mode


def _is_hil(item: pytest.Item) -> bool:
    return HERE in Path(str(item.path)).resolve().parents


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "hil: a vcan hardware-in-the-loop test")
    config.addinivalue_line(
        "markers", "realtime: needs the service's 10 ms cycle at the drive's pace (SPEEDUP)"
    )
    config._hil_outcomes = {}  # type: ignore[attr-defined]


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    hil = [i for i in items if _is_hil(i)]
    if not hil:
        return
    for item in hil:  # a qemu guest boots: `-m "not slow"` leaves the suite out
        item.add_marker(pytest.mark.slow)
    mode, reason = hil_mode(config)
    if mode == "skip":
        for item in hil:
            item.add_marker(pytest.mark.skip(reason=f"HIL: {reason}"))
        return
    if mode == "direct":
        from hil_support import REALTIME_OK

        if not REALTIME_OK:
            for item in hil:
                if item.get_closest_marker("realtime") is not None:
                    item.add_marker(pytest.mark.skip(reason=REALTIME_SKIP))
        return
    guest = GuestRun(config, [])
    config._hil_guest = guest  # type: ignore[attr-defined]
    for k, item in enumerate(items):
        if _is_hil(item):
            proxy = GuestProxy.from_parent(item.parent, name=item.name, guest=guest)
            proxy.own_markers.extend(item.own_markers)
            proxy.keywords.update(item.keywords)
            items[k] = proxy


# -- guest mode: one guest boot for the whole selection -----------------------------------


class GuestRun:
    """The single guest run of the selected HIL tests (started by the first proxy)."""

    def __init__(self, config: pytest.Config, nodeids: list[str]) -> None:
        self.config = config
        self.nodeids = nodeids
        self.results: dict[str, dict[str, Any]] | None = None
        self.error = ""
        self.output = ""
        self.wall_s = 0.0
        self.boot_s: float | None = None
        self.prewarm_s: float | None = None

    def run(self, session: pytest.Session) -> dict[str, dict[str, Any]]:
        if self.results is not None:
            return self.results
        # the proxies left after deselection (-k, -m, ...), in order
        self.nodeids = [i.nodeid for i in session.items if isinstance(i, GuestProxy)]
        cache = cache_dir()
        # a folder of this run's own: two suites started at once on one machine share
        # nothing but the numba cache (a fresh clone's run once lost its link-down test
        # to a second suite's files in a shared "last-run")
        run_dir = cache / "runs" / f"{os.getpid()}-{time.time_ns()}"
        run_dir.mkdir(parents=True)
        for old in sorted(run_dir.parent.iterdir(), key=lambda d: d.stat().st_mtime)[:-20]:
            shutil.rmtree(old, ignore_errors=True)  # the latest 20 runs' outputs are kept
        report = run_dir / "report.json"
        limit = float(os.environ.get("ROLLOVER_HIL_TIMEOUT", "570"))
        rootdir = self.config.rootpath
        numba = cache / "numba-guest"
        numba.mkdir(parents=True, exist_ok=True)
        self.prewarm_s = prewarm_guest_cache(numba, run_dir / "prewarm", limit / 2)
        cmd = [
            str(RUNNER),
            "--guest",
            "--timeout",
            str(int(limit)),
            "--",
            "env",
            f"NUMBA_CACHE_DIR={numba}",
            f"NUMBA_CPU_NAME={GUEST_NUMBA_CPU}",
            f"ROLLOVER_HIL_BOOTED_AT={time.time():.3f}",
            f"ROLLOVER_HIL_REALTIME={os.environ.get('ROLLOVER_HIL_REALTIME', '')}",
            f"ROLLOVER_HIL_SPEEDUP={os.environ.get('ROLLOVER_HIL_SPEEDUP', '')}",
            f"ROLLOVER_HIL_SPAWN={os.environ.get('ROLLOVER_HIL_SPAWN', '')}",
            sys.executable,
            "-m",
            "pytest",
            "-p",
            "no:cacheprovider",
            "-q",
            "-rA",
            "--durations=0",
            "-o",
            "addopts=",
            "--inside-guest",
            f"--hil-report={report}",
            f"--basetemp={run_dir / 'tmp'}",
            *self.nodeids,
        ]
        t0 = time.monotonic()
        try:
            proc = subprocess.run(
                cmd, cwd=rootdir, capture_output=True, text=True, timeout=limit + 60
            )
            self.output = proc.stdout + proc.stderr
            rc = proc.returncode
        except subprocess.TimeoutExpired as exc:
            self.output = str(exc.stdout or "") + str(exc.stderr or "")
            rc = 124
        self.wall_s = time.monotonic() - t0
        (run_dir / "guest-output.txt").write_text(self.output)
        (cache / "last-guest-output.txt").write_text(self.output)  # for a person to read
        self.results = {}
        if report.exists():
            data = json.loads(report.read_text())
            self.results = data.get("tests", {})
            self.boot_s = data.get("guest_started_after_s")
        shutil.rmtree(run_dir / "tmp", ignore_errors=True)
        shutil.rmtree(run_dir / "prewarm", ignore_errors=True)
        if not self.results:
            self.error = f"the guest run gave no results (exit {rc}); its output ends:\n" + (
                "\n".join(self.output.splitlines()[-40:])
            )
        return self.results


GUEST_NUMBA_CPU = "generic"
"""The CPU the guest's numba kernels are compiled for. numba keys its on-disk cache by
the CPU name and features; the guest's emulated ``-cpu max`` is not the host's CPU, so
the guest would compile every kernel itself (about 220 s under TCG). Compiled for
``generic`` x86-64 on both sides, the host fills the guest's cache in seconds and the
guest only loads it."""


def prewarm_guest_cache(numba: Path, work: Path, limit_s: float) -> float | None:
    """Compile the kernels of the service and the simulator on the host into the guest's
    numba cache (``generic`` CPU); the seconds it took, None if it failed (the guest
    then compiles them itself)."""
    work.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "NUMBA_CACHE_DIR": str(numba), "NUMBA_CPU_NAME": GUEST_NUMBA_CPU}
    code = (
        f"import sys, pathlib; sys.path.insert(0, {str(HERE)!r}); import hil_support; "
        f"hil_support.warm_up(pathlib.Path({str(work)!r}))"
    )
    t0 = time.monotonic()
    try:
        res = subprocess.run(
            [sys.executable, "-c", code],
            cwd=TOP,
            env=env,
            capture_output=True,
            text=True,
            timeout=limit_s,
        )
    except subprocess.TimeoutExpired:
        return None
    return time.monotonic() - t0 if res.returncode == 0 else None


class GuestFailure(Exception):
    """A HIL test failed inside the guest (the message is the guest's report)."""


class GuestProxy(pytest.Item):
    """Stands for one HIL test on a host without CAN; its outcome comes from the guest."""

    def __init__(self, *, guest: GuestRun, **kwargs: Any) -> None:
        super().__init__(**kwargs)
        self.guest = guest

    def runtest(self) -> None:
        results = self.guest.run(self.session)
        res = results.get(self.nodeid)
        if res is None:
            raise GuestFailure(self.guest.error or "no result from the guest for this test")
        self.user_properties.append(("guest_duration_s", res.get("duration", 0.0)))
        if res["outcome"] == "skipped":
            pytest.skip(f"(in the guest) {res.get('longrepr', '')}")
        if res["outcome"] == "incomplete":
            raise GuestFailure(
                "the test did not finish in the guest (its time limit?); the guest's output "
                "ends:\n" + "\n".join(self.guest.output.splitlines()[-30:])
            )
        if res["outcome"] != "passed":
            raise GuestFailure(res.get("longrepr", "failed in the guest"))

    def repr_failure(self, excinfo: pytest.ExceptionInfo[BaseException], style: Any = None) -> str:
        if isinstance(excinfo.value, GuestFailure):
            return f"[in the qemu guest]\n{excinfo.value}"
        return str(super().repr_failure(excinfo))

    def reportinfo(self) -> tuple[Path, int, str]:
        return self.path, 0, f"{self.name} (qemu guest)"


# -- direct mode: the report the host reads ------------------------------------------------


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    outcome = yield
    report: pytest.TestReport = outcome.get_result()
    if not _is_hil(item) or isinstance(item, GuestProxy):
        return
    outcomes: dict[str, dict[str, Any]] = item.config._hil_outcomes  # type: ignore[attr-defined]
    entry = outcomes.setdefault(report.nodeid, {"outcome": "incomplete", "duration": 0.0})
    entry["duration"] += report.duration
    if report.when == "call" and report.passed and entry["outcome"] == "incomplete":
        entry["outcome"] = "passed"
    if report.skipped and report.when in ("setup", "call"):
        entry["outcome"] = "skipped"
        lr = report.longrepr
        entry["longrepr"] = lr[2] if isinstance(lr, tuple) else str(lr)
    elif report.failed:
        entry["outcome"] = "failed"
        entry["longrepr"] = entry.get("longrepr", "") + f"[{report.when}] {report.longreprtext}\n"
    _write_report(item.config)


def _write_report(config: pytest.Config) -> None:
    path = _option(config, "--hil-report")
    if not path:
        return
    booted = os.environ.get("ROLLOVER_HIL_BOOTED_AT")
    data = {
        "tests": config._hil_outcomes,  # type: ignore[attr-defined]
        "guest_started_after_s": None if booted is None else config._hil_started - float(booted),  # type: ignore[attr-defined]
    }
    tmp = Path(path + ".tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)


def pytest_sessionstart(session: pytest.Session) -> None:
    session.config._hil_started = time.time()  # type: ignore[attr-defined]


def pytest_sessionfinish(session: pytest.Session) -> None:
    if os.environ.pop("ROLLOVER_HIL_ADDED_VCAN", None) == "1":
        subprocess.run(["ip", "link", "del", "vcan0"], capture_output=True, timeout=10)


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    guest: GuestRun | None = getattr(config, "_hil_guest", None)
    mode = getattr(config, "_hil_mode", None)
    if mode is None:
        return
    tr = terminalreporter
    tr.section("vcan HIL suite")
    tr.write_line(f"mode: {mode[0]} ({mode[1]})")
    if guest is None or guest.results is None:
        return
    boot = "?" if guest.boot_s is None else f"{guest.boot_s:.1f} s"
    pre = "failed" if guest.prewarm_s is None else f"{guest.prewarm_s:.1f} s"
    tr.write_line(f"guest's numba cache filled on the host ({GUEST_NUMBA_CPU} CPU): {pre}")
    tr.write_line(f"guest run: {guest.wall_s:.1f} s wall, pytest started in the guest after {boot}")
    for nodeid, res in guest.results.items():
        tr.write_line(f"  {res['duration']:7.1f} s  {res['outcome']:7s} {nodeid}")


# -- fixtures of the HIL tests (direct mode) -------------------------------------------------


@pytest.fixture(scope="session")
def vcan() -> str:
    """The live interface (the suite's precondition: the runner brought it up)."""
    flags = Path(f"/sys/class/net/{IFACE}/flags")
    assert flags.exists(), f"{IFACE} does not exist: the HIL runner did not bring it up"
    assert int(flags.read_text().strip(), 16) & 1, f"{IFACE} is down"
    return IFACE


@pytest.fixture(scope="session")
def warm(tmp_path_factory: pytest.TempPathFactory, vcan: str) -> float:
    """The CLI imported and every kernel compiled in this process (and NUMBA_CACHE_DIR
    filled for exec'd processes), once per session; the seconds it took."""
    return warm_up(tmp_path_factory.mktemp("warm"))


@pytest.fixture
def spawn(tmp_path: Path, warm: float) -> Iterator[Spawner]:
    s = Spawner(tmp_path)
    yield s
    s.close()


@pytest.fixture(scope="session")
def offline_logs(tmp_path_factory: pytest.TempPathFactory, warm: float) -> dict[str, Path]:
    """candump logs written by the offline ``rollover sim --candump`` (seed 0): j-turn
    (to rollover, 3.4 s) and the first 3 s of a lane change (no warning)."""
    from service.cli import main

    out = tmp_path_factory.mktemp("offline")
    logs = {}
    for name, duration in (("j-turn", None), ("lane-change", 3.0)):
        path = out / f"{name}.log"
        argv = ["sim", "--scenario", name, "--candump", str(path)]
        if duration is not None:
            argv += ["--duration", str(duration)]
        assert main(argv) == 0, f"rollover sim --scenario {name} failed"
        logs[name] = path
    return logs
