"""``flock deploy up|down|status FLEET``: start, stop and inspect a fleet over SSH.

Each host is reached through a :class:`Runner`: :class:`SshRunner` (OpenSSH's ``ssh`` in
batch mode: no password prompts, a connect timeout, the host's ``ssh_options``) or, for
``runner = "local"``, :class:`LocalRunner` (the same shell commands on this machine). Every
command has a deadline. OpenSSH rather than a Python SSH library: it is on every lab machine,
uses the user's own keys, agent and ``known_hosts``, and adds no dependency.

``up`` per host: make the state directory (mode 0700), copy the fleet file and exactly the
keys that host needs (:func:`deploy.keys.host_files`: its robots' secrets, its agent's
secret, the administrator's public key; secrets written 0600), start the host agent detached
(``launcher = "process"``) or through its systemd unit (``launcher = "systemd"``), then wait
for the agent's status file to show it alive. The administrator's host also gets the
administrator, when the fleet names its ``command``. ``down`` asks each agent to stop
(SIGTERM: every worker stops its robot) and waits. ``status`` reads each agent's status file.
Every host at once (a thread each): no host waits for another's round trips and agent start.
"""

from __future__ import annotations

import json
import shlex
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from deploy.fleet.plan import Fleet, HostSpec, plan
from deploy.keys import host_files
from shared.errors import ConfigError, DeadlineError, HardwareError

UNIT_DIR = Path(__file__).resolve().parents[1] / "systemd"


@dataclass(frozen=True)
class Result:
    code: int
    out: str
    err: str


class Runner(Protocol):
    def run(self, command: str, stdin: bytes | None = None, timeout_s: float = 30.0) -> Result: ...

    def argv(self, command: str) -> list[str]:
        """The argv that runs ``command`` on the host (for a command that streams)."""
        ...


def _run(argv: list[str], stdin: bytes | None, timeout_s: float, what: str) -> Result:
    try:
        p = subprocess.run(argv, input=stdin if stdin is not None else b"", capture_output=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise DeadlineError(f"{what}: no answer within {timeout_s:g} s") from None
    except OSError as exc:
        raise HardwareError(f"{what}: {exc}") from None
    return Result(p.returncode, p.stdout.decode(errors="replace"), p.stderr.decode(errors="replace"))


class LocalRunner:
    """Runs the commands with ``bash -c`` on this machine (``runner = "local"``)."""

    def __init__(self, host: HostSpec) -> None:
        self.host = host

    def argv(self, command: str) -> list[str]:
        return ["bash", "-c", command]

    def run(self, command: str, stdin: bytes | None = None, timeout_s: float = 30.0) -> Result:
        return _run(self.argv(command), stdin, timeout_s, f"host {self.host.name} (local)")


class SshRunner:
    """Runs the commands through OpenSSH on ``host.address``."""

    def __init__(self, host: HostSpec, ssh: str = "ssh") -> None:
        self.host = host
        self.ssh = ssh

    def argv(self, command: str) -> list[str]:
        h = self.host
        target = f"{h.ssh_user}@{h.address}" if h.ssh_user else h.address
        return [
            self.ssh,
            "-o",
            "BatchMode=yes",
            "-o",
            "ConnectTimeout=5",
            "-o",
            "ServerAliveInterval=5",
            "-p",
            str(h.ssh_port),
            *h.ssh_options,
            target,
            "--",
            command,
        ]

    def run(self, command: str, stdin: bytes | None = None, timeout_s: float = 30.0) -> Result:
        r = _run(self.argv(command), stdin, timeout_s, f"host {self.host.name} ({self.host.address})")
        if r.code == 255:  # ssh's own failure (unreachable, refused, authentication)
            raise HardwareError(f"host {self.host.name} ({self.host.address}): ssh failed: {r.err.strip()[-300:]}")
        return r


def runner_for(host: HostSpec) -> Runner:
    return LocalRunner(host) if host.runner == "local" else SshRunner(host)


def shell_join(*parts: str) -> str:
    """``parts`` as one shell command line, each quoted (``shlex.quote``)."""
    return " ".join(shlex.quote(p) for p in parts)


def _flock(host: HostSpec, *args: str) -> str:
    # host.python may carry an environment prefix ("env PYTHONPATH=... /venv/bin/python"):
    # it is the fleet owner's text, split as a shell would.
    return " ".join([*(shlex.quote(p) for p in shlex.split(host.python)), "-m", "deploy.cli", shell_join(*args)])


def _check(r: Result, what: str) -> Result:
    if r.code != 0:
        raise HardwareError(f"{what}: exit {r.code}: {(r.err or r.out).strip()[-400:]}")
    return r


def render_unit(name: str, host: HostSpec, args: str = "") -> str:
    text = (UNIT_DIR / name).read_text(encoding="utf-8")
    return text.replace("{python}", host.python).replace("{state}", host.state_dir).replace("{args}", args)


def admin_args(fleet: Fleet, host: HostSpec) -> list[str]:
    st = host.state_dir
    return [
        a.replace("{fleet}", f"{st}/fleet.toml").replace("{keys}", f"{st}/keys").replace("{state}", st)
        for a in fleet.administrator.command
    ]


def _copy(runner: Runner, host: HostSpec, path: str, data: bytes, mode: int) -> None:
    cmd = (
        f"umask 077 && cat > {shlex.quote(path)}.tmp && chmod {mode:o} {shlex.quote(path)}.tmp && "
        f"mv -f {shlex.quote(path)}.tmp {shlex.quote(path)}"
    )
    _check(runner.run(cmd, stdin=data), f"host {host.name}: copy {path}")


def host_up(fleet: Fleet, fleet_text: bytes, host: HostSpec, runner: Runner, timeout_s: float = 30.0) -> dict:
    robots = [p.robot for p in plan(fleet).on_host(host.name)]
    st = host.state_dir
    _check(
        runner.run(
            f"umask 077 && mkdir -p {shell_join(st)}/keys {shell_join(st)}/logs && chmod 700 {shell_join(st)} {shell_join(st)}/keys"
        ),
        f"host {host.name}: state directory",
    )
    _copy(runner, host, f"{st}/fleet.toml", fleet_text, 0o644)
    keys = fleet.keys_dir
    if fleet.curve:
        for name in host_files(fleet, host.name, robots):
            src = keys / name
            if not src.exists():
                raise ConfigError(f"key {src}: missing (run flock deploy keys)")
            _copy(runner, host, f"{st}/keys/{name}", src.read_bytes(), 0o600 if name.endswith("_secret") else 0o644)
    agent = ["host", f"{st}/fleet.toml", "--name", host.name, "--state-dir", st, "--keys", f"{st}/keys"]
    started = []
    if host.launcher == "systemd":
        units = [("visflock-host@.service", "")]
        if host.name == fleet.administrator.host and fleet.administrator.command:
            units.append(("visflock-admin.service", shell_join(*admin_args(fleet, host))))
        for unit, args in units:
            _copy(runner, host, f"/etc/systemd/system/{unit}", render_unit(unit, host, args).encode(), 0o644)
        cmd = "systemctl daemon-reload && systemctl enable --now " + shell_join(f"visflock-host@{host.name}")
        if len(units) > 1:
            cmd += " visflock-admin.service"
        _check(runner.run(cmd), f"host {host.name}: systemctl")
        started.append("systemd")
    else:
        if host.name == fleet.administrator.host and fleet.administrator.command:
            cmd = (
                f"cd {shell_join(st)} && (setsid nohup {_flock(host, *admin_args(fleet, host))} "
                f"> {shell_join(st)}/logs/admin.log 2>&1 < /dev/null & echo $! > {shell_join(st)}/admin.pid)"
            )
            _check(runner.run(cmd), f"host {host.name}: start the administrator")
            started.append("administrator")
        status = _host_status(host, runner)
        if status.get("alive"):
            return {
                "host": host.name,
                "started": [],
                "note": f"agent already running (pid {status.get('pid')})",
                "robots": robots,
            }
        cmd = (
            f"cd {shell_join(st)} && (setsid nohup {_flock(host, *agent)} > {shell_join(st)}/logs/agent.log 2>&1 "
            f"< /dev/null &)"
        )
        _check(runner.run(cmd), f"host {host.name}: start the agent")
        started.append("agent")
    deadline = time.monotonic() + timeout_s
    while True:
        status = _host_status(host, runner)
        if status.get("alive"):
            return {"host": host.name, "started": started, "pid": status.get("pid"), "robots": robots}
        if time.monotonic() >= deadline:
            log = runner.run(f"tail -n 20 {shell_join(st)}/logs/agent.log").out
            raise DeadlineError(f"host {host.name}: agent not up within {timeout_s:g} s; its log ends:\n{log}")
        time.sleep(0.2)


def _host_status(host: HostSpec, runner: Runner) -> dict:
    st = host.state_dir
    r = runner.run(
        _flock(host, "host", f"{st}/fleet.toml", "--name", host.name, "--state-dir", st, "--status", "--json")
    )
    if r.code != 0:
        return {"host": host.name, "alive": False, "note": (r.err or r.out).strip()[-300:]}
    try:
        return json.loads(r.out)
    except json.JSONDecodeError:
        return {"host": host.name, "alive": False, "note": f"unreadable status: {r.out[:200]!r}"}


def host_down(fleet: Fleet, host: HostSpec, runner: Runner) -> dict:
    st = host.state_dir
    if host.launcher == "systemd":
        cmd = "systemctl stop " + shell_join(f"visflock-host@{host.name}")
        if host.name == fleet.administrator.host and fleet.administrator.command:
            cmd += " visflock-admin.service"
        _check(runner.run(cmd, timeout_s=60), f"host {host.name}: systemctl stop")
        return {"host": host.name, "stopped": True}
    r = runner.run(
        _flock(host, "host", f"{st}/fleet.toml", "--name", host.name, "--state-dir", st, "--stop", "--json"),
        timeout_s=60,
    )
    _check(r, f"host {host.name}: stop")
    out = json.loads(r.out)
    if host.name == fleet.administrator.host and fleet.administrator.command:
        r2 = runner.run(
            f"test -f {shell_join(st)}/admin.pid && kill -TERM $(cat {shell_join(st)}/admin.pid) 2>/dev/null; "
            f"rm -f {shell_join(st)}/admin.pid; true"
        )
        out["administrator"] = "signalled" if r2.code == 0 else r2.err.strip()
    return out


def fleet_op(
    fleet: Fleet, fleet_path: Path, op: str, hosts: list[str] | None = None, runner_factory=runner_for
) -> list[dict]:
    """``up``, ``down`` or ``status`` on every host (or the named ones), all at once; one
    report each, in the fleet's order of hosts. A host that fails is reported (``error``) and
    the others still run. A fleet of the emulated world's robots (an adapter's ``relay =
    "world"``) has no host agents to start: refused."""
    if op == "up" and fleet.on_world:
        raise ConfigError(
            f"deploy up {fleet_path}: its robots are the emulated world's (relay = 'world'): flock run "
            "--fleet runs it as the emulated rig, with no host agents"
        )
    chosen = [fleet.host(h) for h in hosts] if hosts else list(fleet.hosts)
    text = fleet_path.read_bytes()

    def one(h: HostSpec) -> dict:
        runner = runner_factory(h)
        try:
            if op == "up":
                return host_up(fleet, text, h, runner)
            if op == "down":
                return host_down(fleet, h, runner)
            if op == "status":
                return _host_status(h, runner)
            raise ConfigError(f"deploy {op!r}: expected up, down or status")
        except (HardwareError, DeadlineError, ConfigError) as exc:
            return {"host": h.name, "error": str(exc)}

    if len(chosen) <= 1:
        return [one(h) for h in chosen]
    with ThreadPoolExecutor(len(chosen), thread_name_prefix="deploy") as pool:
        return list(pool.map(one, chosen))
