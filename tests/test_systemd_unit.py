"""The systemd unit: systemd itself accepts it, and it fits the daemon and the example configs.

`systemd-analyze` is required: the test installs the `systemd` package with apt when it is missing and
it can (root, apt-get), and fails with a message saying what to install otherwise. It never skips:
a unit nobody verified is the kind of file that breaks on the drone.
"""

import os
import re
import shutil
import subprocess
from pathlib import Path

import pytest

from companion.config import load_config

ROOT = Path(__file__).resolve().parent.parent
UNIT = ROOT / "systemd" / "safer-splat.service"
SYSUSERS = ROOT / "systemd" / "safer-splat.sysusers.conf"
EXEC_START = "/usr/local/bin/safer-splat run --config /etc/safer-splat/config.yaml"


def _tool(name: str) -> str:
    path = shutil.which(name)
    if path is None and os.geteuid() == 0 and shutil.which("apt-get"):
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        subprocess.run(["apt-get", "install", "-y", "--no-install-recommends", "systemd"], env=env,
                       capture_output=True, timeout=600, check=False)
        path = shutil.which(name)
    if path is None:
        pytest.fail(f"{name} is not installed and could not be installed here: install the Debian/Ubuntu "
                    f"package `systemd` (apt-get install -y systemd) to verify the unit file")
    return path


def _directives() -> list[tuple[str, str, str]]:
    """(section, key, value) of every assignment, repeated keys kept (configparser drops them)."""
    out, section = [], ""
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.append((section, key.strip(), value.strip()))
    return out


def _get(key: str, section: str = "Service") -> list[str]:
    return [v for s, k, v in _directives() if s == section and k == key]


@pytest.fixture
def system_root(tmp_path):
    """A root with the host's system units, the unit installed, and a stand-in for the program, so that
    `--root` verification checks the installed layout (ExecStart must exist and be executable)."""
    units = next((p for p in (Path("/usr/lib/systemd/system"), Path("/lib/systemd/system")) if p.is_dir()), None)
    if units is None:
        pytest.fail("no system unit directory (/usr/lib/systemd/system): install the `systemd` package")
    shutil.copytree(units, tmp_path / "usr/lib/systemd/system", symlinks=True)
    (tmp_path / "etc/systemd/system").mkdir(parents=True)
    shutil.copy(UNIT, tmp_path / "etc/systemd/system" / UNIT.name)
    exe = tmp_path / EXEC_START.split()[0].lstrip("/")
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    return tmp_path


def test_systemd_analyze_verify_accepts_the_unit_without_a_warning(system_root):
    tool = _tool("systemd-analyze")
    res = subprocess.run([tool, "verify", f"--root={system_root}", UNIT.name], capture_output=True, text=True,
                         timeout=60)
    # verify exits 0 on unknown keys and bad values (it only warns): any output about the unit is a failure.
    complaints = [ln for ln in (res.stdout + res.stderr).splitlines() if ln.strip()]
    assert res.returncode == 0 and not complaints, "\n".join(complaints)


def test_the_sandbox_scores_ok_in_systemd_analyze_security(system_root):
    tool = _tool("systemd-analyze")
    res = subprocess.run([tool, "security", "--offline=true", f"--root={system_root}", UNIT.name],
                         capture_output=True, text=True, timeout=60)
    if "offline" in res.stderr and "unrecognized" in res.stderr:
        pytest.skip("this systemd-analyze has no --offline (systemd < 250); verify still ran above")
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", res.stdout)
    assert m, res.stdout + res.stderr
    assert float(m.group(1)) <= 3.0, res.stdout


def test_sysusers_entry_creates_the_unit_user_in_dialout(tmp_path):
    tool = _tool("systemd-sysusers")
    (tmp_path / "etc").mkdir()
    res = subprocess.run([tool, f"--root={tmp_path}", str(SYSUSERS)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    (user,) = _get("User")
    passwd = {ln.split(":")[0]: ln.split(":") for ln in (tmp_path / "etc/passwd").read_text().splitlines()}
    assert user in passwd and passwd[user][6].endswith("nologin")
    groups = {ln.split(":")[0]: ln.split(":")[3].split(",") for ln in (tmp_path / "etc/group").read_text().splitlines()}
    for group in _get("SupplementaryGroups")[0].split():
        assert user in groups[group]


def test_unit_is_a_watchdogged_notify_service_that_restarts():
    assert _get("Type") == ["notify"] and _get("NotifyAccess") == ["main"]
    assert _get("ExecStart") == [EXEC_START]
    assert _get("WatchdogSec") == ["2"]
    assert _get("Restart") == ["on-failure"] and _get("RestartSec") == ["1"]
    # check-config and run exit 2 on a config error: restarting cannot fix that.
    assert _get("RestartPreventExitStatus") == ["2"]
    assert _get("WantedBy", "Install") == ["multi-user.target"]


def test_unit_runs_sandboxed_as_a_dedicated_user():
    assert _get("User") == ["safer-splat"] and _get("Group") == ["safer-splat"]
    for key, value in [("ProtectSystem", "strict"), ("ProtectHome", "yes"), ("PrivateTmp", "yes"),
                       ("NoNewPrivileges", "yes"), ("DevicePolicy", "closed")]:
        assert _get(key) == [value], key
    # AF_UNIX carries $NOTIFY_SOCKET: without it READY=1 never arrives and systemd kills the start.
    assert set(_get("RestrictAddressFamilies")[0].split()) == {"AF_UNIX", "AF_INET", "AF_INET6"}
    # PrivateDevices=yes would hide the serial port to PX4.
    assert _get("PrivateDevices") in ([], ["no"])


def _device_group(device: str) -> str:
    return "char-" + re.sub(r"\d+$", "", device.rsplit("/", 1)[-1])


@pytest.mark.parametrize("example", ["serial-px4.yaml", "ground-station.yaml"])
def test_the_serial_ports_of_the_examples_are_allowed(example):
    url = load_config(ROOT / "config" / example).vehicle.url
    allowed = {v.split()[0] for v in _get("DeviceAllow") if v.split()[1:] == ["rw"]}
    assert {"char-ttyACM", "char-ttyUSB", "char-ttyS"} <= allowed
    assert _device_group(url.device) in allowed
    assert "dialout" in _get("SupplementaryGroups")[0].split()


@pytest.mark.parametrize("example", ["serial-px4.yaml", "ground-station.yaml"])
def test_the_examples_write_only_where_the_sandbox_lets_them(example):
    cfg = load_config(ROOT / "config" / example)
    writable = [Path(p) for v in _get("ReadWritePaths") for p in v.split()]
    writable += [Path("/var/lib") / d for d in _get("StateDirectory")]
    writable += [Path("/var/log") / d for d in _get("LogsDirectory")]
    for path in filter(None, [cfg.telemetry.tlog_path]):
        assert any(Path(path).is_relative_to(w) for w in writable), path
    assert Path("/var/lib/safer-splat") in writable and Path("/var/log/safer-splat") in writable


def test_readme_documents_the_paths_the_unit_uses():
    readme = (ROOT / "systemd" / "README.md").read_text()
    for needle in ["/etc/safer-splat/config.yaml", "/usr/local/bin/safer-splat", "useradd", "systemctl enable",
                   "journalctl", "/var/lib/safer-splat", "/var/log/safer-splat", SYSUSERS.name]:
        assert needle in readme, needle
