"""A real two-node Ray cluster on this machine (``python -m swaap.runner.ray_node start``: a head
and a worker node, both on loopback), `swaap run --sweep --address` on it, and the worker node
killed mid-trial: Ray resubmits the trial, which resumes from its finished stages, and the grid
completes with every row. Every socket the cluster listens on is on 127.0.0.1."""

from __future__ import annotations

import os
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pytest

pytest.importorskip("ray", reason="the sweep runs on Ray: pip install 'swaap[sweep]'")
pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
LOOPBACK = {"127.0.0.1", "::1", "::ffff:127.0.0.1"}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _node(args: list[str], log: Path) -> subprocess.Popen:
    """A ``ray_node start --block`` in its own session (stopping it stops its node)."""
    return subprocess.Popen(
        [sys.executable, "-m", "swaap.runner.ray_node", "start", "--block", *args],
        stdout=open(log, "w"),  # noqa: SIM115 (closed with the process)
        stderr=subprocess.STDOUT,
        start_new_session=True,
        cwd=ROOT,
    )


def _stop(p: subprocess.Popen) -> None:
    for sig, wait in ((signal.SIGTERM, 30), (signal.SIGKILL, 10)):
        try:
            os.killpg(p.pid, sig)
            p.wait(wait)
            return
        except ProcessLookupError:
            return
        except subprocess.TimeoutExpired:
            continue


def _session_pids(sid: int) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
            except OSError:
                continue
            fields = stat.rsplit(")", 1)[1].split()
            if int(fields[3]) == sid:  # the session id, after state, ppid, pgrp
                pids.append(int(d.name))
    return pids


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _listening(pids: list[int]) -> list[tuple[int, str]]:
    """(pid, local address) of every listening TCP socket of ``pids`` (from /proc)."""
    inodes: dict[str, int] = {}
    for pid in pids:
        try:
            for fd in Path(f"/proc/{pid}/fd").iterdir():
                target = os.readlink(fd)
                if target.startswith("socket:["):
                    inodes[target[8:-1]] = pid
        except OSError:
            continue
    out = []
    for table, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        for line in Path(table).read_text().splitlines()[1:]:
            parts = line.split()
            if parts[3] != "0A" or parts[9] not in inodes:  # 0A: LISTEN
                continue
            raw = bytes.fromhex(parts[1].split(":")[0])
            if v6:
                words = [raw[i : i + 4][::-1] for i in range(0, 16, 4)]
                addr = socket.inet_ntop(socket.AF_INET6, b"".join(words))
            else:
                addr = socket.inet_ntop(socket.AF_INET, raw[::-1])
            out.append((inodes[parts[9]], addr))
    return out


def _wait(what: str, cond, timeout: float, procs=()) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return
        for p in procs:
            assert p.poll() is None, f"{p.args[:5]} exited while waiting for {what}"
        time.sleep(1.0)
    raise AssertionError(f"timed out waiting for {what}")


def test_sweep_on_a_two_node_cluster_survives_a_killed_worker_node(tmp_path):
    port = _free_port()
    temp = tempfile.mkdtemp(prefix="swr", dir="/tmp")  # short: Ray's socket paths
    root = tmp_path / "root"
    head = _node(
        ["--head", "--port", str(port), "--num-cpus", "1", "--include-dashboard=false",
         "--disable-usage-stats", "--temp-dir", temp],
        tmp_path / "head.log",
    )  # fmt: skip
    worker = sweep = None
    try:
        _wait("the head", lambda: "Ray runtime started" in (tmp_path / "head.log").read_text(),
              120, [head])  # fmt: skip
        worker = _node(
            ["--address", f"127.0.0.1:{port}", "--num-cpus", "1", "--disable-usage-stats"],
            tmp_path / "worker.log",
        )
        _wait("the worker node",
              lambda: "Ray runtime started" in (tmp_path / "worker.log").read_text(), 120,
              [head, worker])  # fmt: skip
        sweep = subprocess.Popen(
            [sys.executable, "-m", "swaap.cli", "--threads", "1", "run", "configs/tiny.yaml",
             "--sweep", "--address", f"127.0.0.1:{port}", "--root", str(root),
             "--set", "sweep.seeds=[0, 1]"],
            cwd=ROOT, stdout=open(tmp_path / "sweep.log", "w"),  # noqa: SIM115
            stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip

        def trials_on(p):
            return [q for q in _session_pids(p.pid) if "ray::_run_one" in _cmdline(q)]

        _wait("a trial on each node", lambda: trials_on(head) and trials_on(worker), 240,
              [head, worker, sweep])  # fmt: skip
        cluster = _session_pids(head.pid) + _session_pids(worker.pid) + _session_pids(sweep.pid)
        wide = [(pid, addr, _cmdline(pid)[:60]) for pid, addr in _listening(cluster)
                if addr not in LOOPBACK]  # fmt: skip
        assert not wide, f"cluster sockets beyond loopback: {wide}"
        # mid-trial: the worker node's trial has begun its stages; then the node dies
        _wait("the first stage", lambda: any(root.glob("*/*/config.json")), 240, [sweep])
        os.killpg(worker.pid, signal.SIGKILL)
        worker.wait(30)
        assert sweep.wait(timeout=1200) == 0, (tmp_path / "sweep.log").read_text()[-3000:]
    finally:
        for p in (sweep, worker, head):
            if p is not None:
                _stop(p)
    log = (tmp_path / "sweep.log").read_text()
    assert '"trials": 2' in log and '"ok": 2' in log, log[-2000:]
    with sqlite3.connect(root / "results.sqlite") as db:
        seeds = {r[0] for r in db.execute("SELECT DISTINCT seed FROM results")}
    assert seeds == {0, 1}
