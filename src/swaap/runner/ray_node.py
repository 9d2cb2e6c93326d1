"""A Ray node of a cluster that stays on this machine's loopback interface.

``ray start`` serves a one-machine cluster badly where traffic must stay on 127.0.0.1 (a shared
workstation, a sandbox, the tests): in Ray's cluster mode (the default on Linux) it replaces
``--node-ip-address 127.0.0.1`` with the machine's network address and its GCS listens on every
interface; with cluster mode off (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``) every server listens
on 127.0.0.1 only, but ``ray start --address`` then refuses to add a second node. This command
is ``ray start`` with cluster mode off and that refusal lifted, so a head and any number of
worker nodes on one machine all listen on loopback::

    python -m swaap.runner.ray_node start --head --port 6390 --num-cpus 2
    python -m swaap.runner.ray_node start --address 127.0.0.1:6390 --num-cpus 2   # more nodes
    swaap run configs/main-cpu.yaml --sweep --address 127.0.0.1:6390 --root ~/swaap-work/main
    ray stop            # or Ctrl-C / SIGTERM of a node started with --block

``--node-ip-address 127.0.0.1`` is added when not given; another address is refused (use
``ray start`` for a cluster across machines). Every other argument goes to ``ray start``.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
LOOPBACK = "127.0.0.1"


def node_args(argv: list[str]) -> list[str]:
    """``ray start`` arguments with the node on loopback (a one-line error for another IP)."""
    if not argv or argv[0] != "start":
        raise SystemExit("usage: python -m swaap.runner.ray_node start [ray start options]")
    args = list(argv)
    for i, a in enumerate(args):
        value = None
        if a == "--node-ip-address" and i + 1 < len(args):
            value = args[i + 1]
        elif a.startswith("--node-ip-address="):
            value = a.split("=", 1)[1]
        if value is not None and value != LOOPBACK:
            raise SystemExit(
                f"error: --node-ip-address {value}: this command runs nodes on {LOOPBACK} only; "
                "use `ray start` for a cluster across machines"
            )
    if not any(a == "--node-ip-address" or a.startswith("--node-ip-address=") for a in args):
        args += ["--node-ip-address", LOOPBACK]
    return args


def ensure_auth_token(args: list[str], env: dict[str, str] | None = None) -> Path | None:
    """Before a head node starts: Ray ≥ 2.61 enables token authentication on every cluster and
    ``ray start`` refuses to run without a token, which a fresh machine does not have (only a bare
    ``ray.init()`` makes one). When token mode is on, no token is given (``RAY_AUTH_TOKEN``,
    ``RAY_AUTH_TOKEN_PATH``) and ``~/.ray/auth_token`` is missing, generate it there (Ray's own
    ``ray get-auth-token --generate``, a user-only file); every node and client on this machine
    reads the same file. Returns the path generated, or ``None`` when nothing was needed."""
    env = dict(os.environ if env is None else env)
    if "--head" not in args or env.get("RAY_AUTH_MODE", "token").lower() == "disabled":
        return None
    if env.get("RAY_AUTH_TOKEN") or env.get("RAY_AUTH_TOKEN_PATH"):
        return None
    path = Path(env.get("HOME") or Path.home()) / ".ray" / "auth_token"
    if path.exists():
        return None
    try:
        import ray  # noqa: F401  (versions before token auth have no such command)
    except ImportError:
        return None
    r = subprocess.run(
        [sys.executable, "-m", "ray.scripts.scripts", "get-auth-token", "--generate"],
        env=env,
        stdout=subprocess.DEVNULL,  # the command prints the token: keep it off the terminal
        stderr=subprocess.PIPE,
        text=True,
    )
    if r.returncode != 0 and "No such command" not in r.stderr:
        raise SystemExit(f"error: could not generate a Ray auth token: {r.stderr.strip()[-300:]}")
    if not path.exists():
        return None  # a Ray without token authentication
    print(f"ray_node: generated a Ray auth token at {path} (token authentication is on)",
          file=sys.stderr)  # fmt: skip
    return path


def main(argv: list[str] | None = None) -> int:
    args = node_args(sys.argv[1:] if argv is None else argv)
    ensure_auth_token(args)
    os.environ[ENV] = "0"  # cluster mode off: Ray reads it at import, every server on loopback
    import ray._private.ray_constants as ray_constants
    import ray._private.services as services
    from ray.scripts.scripts import main as ray_main

    def loopback(address=None) -> str:
        return LOOPBACK

    services.get_node_ip_address = loopback  # the node's IP, whatever mode is read below
    ray_constants.ENABLE_RAY_CLUSTER = True  # lets `start --address` add this node
    sys.argv = ["ray", *args]
    return ray_main()


if __name__ == "__main__":
    sys.exit(main())
