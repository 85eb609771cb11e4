"""The deployment files in deploy/: systemd unit, networkd link, example config, install script.

The unit is checked with the real ``systemd-analyze`` (verify, and the offline
security score of DEPLOY.md: exposure ≤ 2.0); the .network keys against the
table of the installed ``systemd-networkd`` binary. On these build machines
systemd is not PID 1, so nothing is started.
"""

import json
import os
import re
import shutil
import stat
import subprocess
import tomllib
from pathlib import Path

import pytest

from service.cli import build_parser
from service.onboard.scheduling import UNIT_NICE

DEPLOY = Path(__file__).resolve().parent.parent / "deploy"
UNIT = DEPLOY / "rollover.service"
NETWORK = DEPLOY / "80-can0.network"
CONFIG = DEPLOY / "rollover.toml"
INSTALL = DEPLOY / "install.sh"

MAX_EXPOSURE = 2.0
INSTALLED_EXE = "/opt/rollover/bin/rollover"

# The long options of `rollover run` (shared/docs/CLI.md, plus --config and --warm-up of
# the service brief). TODO(service author): replace by the options of the run parser,
# e.g. [a.dest for a in service.cli.build_parser()... "run"]._actions].
RUN_OPTIONS = frozenset(
    opt[2:]
    for action in build_parser()[1]["run"]._actions
    for opt in action.option_strings
    if opt.startswith("--") and opt != "--help"
)
"""The long options of ``rollover run``, from its own parser."""
# Keys that make sense in the config file (all run options but --config itself).
CONFIG_KEYS = RUN_OPTIONS - {"config", "warm-up", "json", "duration", "speedup"}

SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
needs_systemd_analyze = pytest.mark.skipif(
    SYSTEMD_ANALYZE is None,
    reason="systemd-analyze not installed (apt-get install systemd; .ci/run does)",
)


def parse_systemd_ini(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) of a systemd unit/.network file, in order, repeats kept.

    Handles comments (``#``, ``;``) and backslash line continuations.
    """
    entries: list[tuple[str, str, str]] = []
    section = ""
    pending = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not pending and (not line or line[0] in "#;"):
            continue
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        line, pending = pending + line, ""
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        assert sep, f"not KEY=VALUE: {raw!r}"
        assert section, f"{key} outside a section"
        entries.append((section, key.strip(), value.strip()))
    return entries


def values(entries: list[tuple[str, str, str]], section: str, key: str) -> list[str]:
    return [v for s, k, v in entries if s == section and k == key]


def one(entries: list[tuple[str, str, str]], section: str, key: str) -> str:
    found = values(entries, section, key)
    assert len(found) == 1, f"[{section}] {key}= given {len(found)} times: {found}"
    return found[0]


def long_options(command: str) -> list[str]:
    return re.findall(r"--([a-z][a-z0-9-]*)", command)


def runnable_copy(tmp_path: Path) -> Path:
    """The unit with its executable rewritten to a real one (verify checks that it exists).

    On the build machine /opt/rollover does not exist; the copy points at an
    executable stub in tmp_path and is otherwise byte-identical.
    """
    stub = tmp_path / "bin" / "rollover"
    stub.parent.mkdir()
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    text = UNIT.read_text()
    assert text.count(INSTALLED_EXE) == 2, "ExecStartPre= and ExecStart= run the installed CLI"
    copy = tmp_path / "rollover.service"
    copy.write_text(text.replace(INSTALLED_EXE, str(stub)))
    return copy


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(args, capture_output=True, text=True, timeout=60, check=False)


# ---- the unit ----


def test_unit_has_the_settings_of_deploy_md() -> None:
    entries = parse_systemd_ini(UNIT.read_text())
    svc = "Service"
    assert one(entries, svc, "Type") == "notify"
    assert one(entries, svc, "NotifyAccess") == "main"
    assert one(entries, svc, "Restart") == "on-failure"
    assert one(entries, svc, "DynamicUser") == "yes"
    assert one(entries, svc, "StateDirectory") == "rollover"
    assert one(entries, svc, "CacheDirectory") == "rollover"
    assert "NUMBA_CACHE_DIR=%C/rollover" in values(entries, svc, "Environment")
    watchdog = one(entries, svc, "WatchdogSec")
    start_timeout = one(entries, svc, "TimeoutStartSec")
    assert watchdog == "2s"
    # the start-up (numba compile on a gateway) is covered by the start timeout
    assert int(start_timeout.removesuffix("s")) >= 60
    assert one(entries, svc, "CapabilityBoundingSet") == ""
    assert one(entries, svc, "RestrictAddressFamilies").split() == [
        "AF_CAN",
        "AF_UNIX",
        "AF_NETLINK",
    ]
    assert one(entries, svc, "IPAddressDeny") == "any"
    assert one(entries, svc, "UMask") == "0077"
    assert "@system-service" in values(entries, svc, "SystemCallFilter")
    # not usable with numba: must not be set, and the unit must say why
    assert not values(entries, svc, "MemoryDenyWriteExecute")
    assert re.search(r"#.*MemoryDenyWriteExecute=yes cannot be used: numba", UNIT.read_text())
    assert one(entries, "Unit", "BindsTo") == "sys-subsystem-net-devices-can0.device"
    assert "sys-subsystem-net-devices-can0.device" in " ".join(values(entries, "Unit", "After"))
    # the loop's CPU priority is the one the bench measures, and not a real-time policy
    assert int(one(entries, svc, "Nice")) == UNIT_NICE < 0
    assert not values(entries, svc, "CPUSchedulingPolicy")


def test_unit_commands_use_only_run_options() -> None:
    entries = parse_systemd_ini(UNIT.read_text())
    start = one(entries, "Service", "ExecStart")
    pre = one(entries, "Service", "ExecStartPre")
    assert start.split()[:2] == [INSTALLED_EXE, "run"]
    assert pre.split() == [INSTALLED_EXE, "run", "--warm-up"]
    options = long_options(start)
    assert set(options) <= RUN_OPTIONS, set(options) - RUN_OPTIONS
    argv = start.split()
    assert argv[argv.index("--interface") + 1] == "socketcan"
    assert argv[argv.index("--channel") + 1] == "can0"
    assert argv[argv.index("--record") + 1] == "%S/rollover"  # the StateDirectory
    assert argv[argv.index("--config") + 1] == "/etc/rollover/rollover.toml"


@needs_systemd_analyze
def test_unit_verifies(tmp_path: Path) -> None:
    """``systemd-analyze verify`` exits 0 and says nothing about the unit (warnings included)."""
    copy = runnable_copy(tmp_path)
    result = run(str(SYSTEMD_ANALYZE), "verify", "--man=no", str(copy))
    complaints = [
        line for line in (result.stdout + result.stderr).splitlines() if "rollover" in line
    ]
    assert result.returncode == 0, result.stderr
    assert not complaints, "\n".join(complaints)


@needs_systemd_analyze
def test_verify_catches_a_broken_unit(tmp_path: Path) -> None:
    """The check above can fail: a misspelt key and a missing binary are reported."""
    copy = runnable_copy(tmp_path)
    copy.write_text(copy.read_text().replace("NoNewPrivileges=", "NoNewPrivilege="))
    result = run(str(SYSTEMD_ANALYZE), "verify", "--man=no", str(copy))
    assert "NoNewPrivilege" in result.stderr
    result = run(str(SYSTEMD_ANALYZE), "verify", "--man=no", str(UNIT))
    assert result.returncode != 0
    assert INSTALLED_EXE in result.stderr


def exposure(unit: Path) -> tuple[float, str]:
    result = run(str(SYSTEMD_ANALYZE), "security", "--offline=true", "--no-pager", str(unit))
    assert result.returncode == 0, result.stderr
    match = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", result.stdout)
    assert match, result.stdout
    return float(match[1]), result.stdout


@needs_systemd_analyze
def test_unit_exposure_at_most_2(tmp_path: Path) -> None:
    score, report = exposure(runnable_copy(tmp_path))
    assert score <= MAX_EXPOSURE, report


@needs_systemd_analyze
def test_every_open_item_of_the_security_report_is_explained(tmp_path: Path) -> None:
    """Each setting that the report marks open is named in a comment of the unit."""
    result = run(
        str(SYSTEMD_ANALYZE),
        "security",
        "--offline=true",
        "--json=short",
        str(runnable_copy(tmp_path)),
    )
    if result.returncode != 0 and "json" in result.stderr.lower():
        pytest.skip(f"this systemd-analyze has no --json for security: {result.stderr.strip()}")
    items = json.loads(result.stdout)
    comments = "\n".join(
        line for line in UNIT.read_text().splitlines() if line.lstrip().startswith("#")
    )
    open_items = [i["name"] for i in items if not i["set"] or float(i["exposure"] or 0) > 0]
    unexplained = []
    for name in open_items:
        setting = name.split("=")[0].split("/")[0]  # "RootDirectory=/RootImage=" -> RootDirectory
        family = re.search(r"AF_[A-Z0-9]+", name)
        token = family[0] if family else setting
        if name == "RestrictAddressFamilies=~…":
            token = '"exotic"'
        if token not in comments:
            unexplained.append(name)
    assert not unexplained, f"open in the security report, no comment in the unit: {unexplained}"


@needs_systemd_analyze
def test_an_unhardened_unit_scores_above_the_bound(tmp_path: Path) -> None:
    """The score parser and the bound mean something: a bare unit is far above 2.0."""
    bare = tmp_path / "bare.service"
    bare.write_text("[Service]\nExecStart=/bin/true\n")
    score, _ = exposure(bare)
    assert score > 9.0


# ---- the network ----

NETWORKD = next(
    (
        p
        for p in ("/usr/lib/systemd/systemd-networkd", "/lib/systemd/systemd-networkd")
        if os.path.exists(p)
    ),
    None,
)


def bits_per_s(text: str) -> int:
    """systemd.network's BitRate= value: a number with an optional K/M (base 1000) prefix."""
    match = re.fullmatch(r"(\d+(?:\.\d+)?)([KM]?)", text)
    assert match, f"bad BitRate={text!r}"
    return round(float(match[1]) * {"": 1, "K": 1000, "M": 1_000_000}[match[2]])


def seconds(text: str) -> float:
    match = re.fullmatch(r"(\d+(?:\.\d+)?)(us|ms|s)?", text)
    assert match, f"bad time span {text!r}"
    return float(match[1]) * {"us": 1e-6, "ms": 1e-3, "s": 1.0, None: 1.0}[match[2]]


def test_network_sets_can0_500k_with_bus_off_restart() -> None:
    entries = parse_systemd_ini(NETWORK.read_text())
    assert one(entries, "Match", "Name") == "can0"
    assert bits_per_s(one(entries, "CAN", "BitRate")) == 500_000
    assert 0 < seconds(one(entries, "CAN", "RestartSec")) <= 1.0


@pytest.mark.skipif(NETWORKD is None, reason="systemd-networkd not installed (package systemd)")
def test_network_keys_are_known_to_networkd() -> None:
    """Every Section.Key is in networkd's own key table (its gperf strings)."""
    assert NETWORKD is not None
    table = set(re.findall(rb"[A-Z][A-Za-z]+\.[A-Z][A-Za-z0-9]+", Path(NETWORKD).read_bytes()))
    assert b"CAN.RestartSec" in table and b"CAN.BitRate" in table
    keys = {f"{s}.{k}".encode() for s, k, _ in parse_systemd_ini(NETWORK.read_text())}
    assert keys <= table, sorted(keys - table)
    assert b"CAN.Bitrate" not in table  # the check is case-sensitive, as networkd is


# ---- the example config ----


def test_config_keys_are_run_options() -> None:
    text = CONFIG.read_text()
    config = tomllib.loads(text)
    commented = set(re.findall(r"^#\s*([a-z][a-z0-9_-]*)\s*=", text, flags=re.M))
    assert set(config) <= CONFIG_KEYS, set(config) - CONFIG_KEYS
    assert commented <= CONFIG_KEYS, commented - CONFIG_KEYS
    assert set(config) | commented == CONFIG_KEYS  # every option is shown
    assert config["interface"] == "socketcan"
    assert isinstance(config["bitrate"], int)


def test_config_agrees_with_unit_and_network() -> None:
    config = tomllib.loads(CONFIG.read_text())
    net = parse_systemd_ini(NETWORK.read_text())
    unit = parse_systemd_ini(UNIT.read_text())
    assert config["channel"] == one(net, "Match", "Name")
    assert config["bitrate"] == bits_per_s(one(net, "CAN", "BitRate"))
    assert config["channel"] in one(unit, "Unit", "BindsTo")
    assert config["record"] == "/var/lib/rollover"  # = %S/rollover of a system unit


# ---- scripts ----


@pytest.mark.parametrize("script", ["install.sh", "vcan.sh"])
def test_scripts_parse(script: str) -> None:
    result = run("bash", "-n", str(DEPLOY / script))
    assert result.returncode == 0, result.stderr


def test_install_into_an_image_root(tmp_path: Path) -> None:
    root = tmp_path / "image"
    result = run("bash", str(INSTALL), "--root", str(root))
    assert result.returncode == 0, result.stderr
    unit = root / "etc/systemd/system/rollover.service"
    assert unit.read_bytes() == UNIT.read_bytes()
    assert stat.S_IMODE(unit.stat().st_mode) == 0o644
    assert (root / "etc/systemd/network/80-can0.network").read_bytes() == NETWORK.read_bytes()
    config = root / "etc/rollover/rollover.toml"
    config.write_text('channel = "can1"\n')
    result = run("bash", str(INSTALL), "--root", str(root))
    assert result.returncode == 0, result.stderr
    assert config.read_text() == 'channel = "can1"\n', "an edited config is kept"
    result = run("bash", str(INSTALL), "--bogus")
    assert result.returncode == 2
    assert "--bogus" in result.stderr
