"""A small multi-node Ray cluster on this machine, for the Ray Serve tests and benchmark.

Each node is a ``ray start --block`` process on its own loopback address (127.0.0.2 for the head, 127.0.0.3, ...;
Ray rewrites 127.0.0.1 to the machine's outward address, the others it keeps), with one CPU by default, token
authentication with a fresh token, no dashboard, and its own Serve proxy port
(``RAY_SERVE_WORKER_PROXY_HTTP_PORT``). Everything lives in one short temporary directory, and every process
a node started is killed by process id (its process tree, walked through /proc) when the node is stopped:
nothing here calls ``ray stop``, which would end every Ray process on the machine.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import httpx
import yaml

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as sock:
        sock.bind((host, 0))
        return sock.getsockname()[1]


def _children() -> dict[int, list[int]]:
    tree: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rsplit(")", 1)[1].split()[1])
        tree.setdefault(ppid, []).append(int(entry))
    return tree


def process_tree(pid: int) -> list[int]:
    """``pid`` and all its descendants (Ray workers run in process groups of their own, so killpg misses them)."""
    tree, out, todo = _children(), [], [pid]
    while todo:
        current = todo.pop()
        out.append(current)
        todo.extend(tree.get(current, []))
    return out


def kill_tree(pids: list[int], sig: int = signal.SIGKILL) -> None:
    for pid in pids:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, sig)


@dataclass
class RayNode:
    """One ``ray start --block`` process and what it serves on."""

    name: str
    ip: str
    proxy_port: int
    proc: subprocess.Popen
    log_path: Path
    killed: bool = False

    @property
    def proxy_url(self) -> str:
        return f"http://127.0.0.1:{self.proxy_port}"

    def kill(self) -> None:
        """Abrupt node loss: SIGKILL to every process the node started (once: pids are never reused here)."""
        if self.killed:
            return
        self.killed = True
        if self.proc.poll() is None:
            kill_tree(process_tree(self.proc.pid))  # the tree is walked before anything dies
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(10)

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None


class LocalRayCluster:
    """Start with :meth:`start_head`, grow with :meth:`add_node`, always end with :meth:`shutdown`."""

    def __init__(self, env: dict[str, str] | None = None) -> None:
        # Short path: Ray puts Unix sockets under it (107-byte limit).
        self.base = Path(tempfile.mkdtemp(prefix="pr", dir="/tmp"))
        self.token = secrets.token_hex(32)
        self.env = {
            **os.environ,
            "RAY_AUTH_TOKEN": self.token,
            "RAY_USAGE_STATS_ENABLED": "0",
            "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
            "OMP_NUM_THREADS": "1",
            **(env or {}),
        }
        self.nodes: list[RayNode] = []
        self.gcs_port = 0
        self.serve_procs: list[subprocess.Popen] = []

    @property
    def address(self) -> str:
        return f"127.0.0.2:{self.gcs_port}"

    def _start(self, name: str, ip: str, args: list[str], extra_env: dict[str, str], proxy_port: int) -> RayNode:
        log_path = self.base / f"{name}.log"
        command = [str(BIN / "ray"), "start", "--block", f"--node-ip-address={ip}", "--disable-usage-stats", *args]
        proc = subprocess.Popen(
            command,
            env={**self.env, **extra_env},
            stdout=log_path.open("wb"),
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        node = RayNode(name, ip, proxy_port, proc, log_path)
        self.nodes.append(node)
        return node

    def start_head(self, num_cpus: int = 1, serve_port: int | None = None, timeout_s: float = 90) -> RayNode:
        self.gcs_port = free_port()
        port = serve_port or free_port()
        node = self._start(
            "head",
            "127.0.0.2",
            [
                "--head",
                f"--port={self.gcs_port}",
                f"--num-cpus={num_cpus}",
                "--include-dashboard=false",
                f"--temp-dir={self.base}",
                f"--ray-client-server-port={free_port()}",
                f"--dashboard-agent-listen-port={free_port()}",
                "--object-store-memory=80000000",
            ],
            {},
            port,
        )
        self.wait_nodes(1, timeout_s)
        return node

    def add_node(self, num_cpus: int = 1, timeout_s: float = 90) -> RayNode:
        index = len(self.nodes) + 2
        port = free_port()
        node = self._start(
            f"node{index - 1}",
            f"127.0.0.{index}",
            [
                f"--address={self.address}",
                f"--num-cpus={num_cpus}",
                f"--dashboard-agent-listen-port={free_port()}",
                "--object-store-memory=80000000",
            ],
            {"RAY_SERVE_WORKER_PROXY_HTTP_PORT": str(port)},
            port,
        )
        self.wait_nodes(len([n for n in self.nodes if n.alive]), timeout_s)
        return node

    def query_nodes(self) -> list[dict]:
        """``ray.nodes()`` from a short-lived driver process: NodeID, NodeManagerAddress, Alive."""
        program = (
            f"import json, ray; ray.init(address={self.address!r}, log_to_driver=False, logging_level='ERROR');"
            "print('NODES=' + json.dumps([{k: n[k] for k in ('NodeID', 'NodeManagerAddress', 'Alive')}"
            " for n in ray.nodes()]))"
        )
        result = subprocess.run(
            [sys.executable, "-c", program], env=self.env, capture_output=True, text=True, timeout=60
        )
        for line in result.stdout.splitlines():
            if line.startswith("NODES="):
                return json.loads(line[len("NODES=") :])
        raise RuntimeError(f"cannot list Ray nodes: {result.stdout[-2000:]} {result.stderr[-2000:]}")

    def node_ids(self) -> dict[str, str]:
        """Node name (head, node1, ...) -> Ray node id, for the alive nodes."""
        by_ip = {n["NodeManagerAddress"]: n["NodeID"] for n in self.query_nodes() if n["Alive"]}
        return {node.name: by_ip[node.ip] for node in self.nodes if node.ip in by_ip}

    def wait_nodes(self, count: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while True:
            for node in self.nodes:
                if not node.alive and not node.killed:
                    raise RuntimeError(f"ray node {node.name} exited:\n{node.log_path.read_text()[-3000:]}")
            try:
                alive = [n for n in self.query_nodes() if n["Alive"]]
                if len(alive) >= count:
                    return
            except (RuntimeError, subprocess.TimeoutExpired):
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"{count} Ray nodes not up within {timeout_s} s")
            time.sleep(1.0)

    # -- the application ---------------------------------------------------------------------------------------

    def write_config(self, config: dict) -> Path:
        path = self.base / "serve_config.yaml"
        path.write_text(yaml.safe_dump(config, sort_keys=False))
        return path

    def deploy(self, config_path: Path, head_port: int) -> subprocess.Popen:
        """``piano-serve --ray`` against this cluster (it runs ``serve run`` and stays in the foreground)."""
        log = (self.base / "piano-serve-ray.log").open("wb")
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "service.main",
                "--ray",
                "--ray-config",
                str(config_path),
                "--ray-address",
                self.address,
                "--host",
                "127.0.0.1",
                "--port",
                str(head_port),
            ],
            cwd=ROOT,
            env=self.env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.serve_procs.append(proc)
        return proc

    def wait_ready(self, urls: list[str], timeout_s: float, settle: int = 3) -> None:
        """Until ``/readyz`` answers 200 ``settle`` times in a row through every URL."""
        deadline = time.monotonic() + timeout_s
        streak = dict.fromkeys(urls, 0)
        while True:
            for url in urls:
                try:
                    ok = httpx.get(f"{url}/readyz", timeout=5).status_code == 200
                except httpx.HTTPError:
                    ok = False
                streak[url] = streak[url] + 1 if ok else 0
            if all(v >= settle for v in streak.values()):
                return
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"the Serve application did not become ready within {timeout_s} s: {streak}\n" + self.logs_tail()
                )
            time.sleep(0.5)

    def logs_tail(self, chars: int = 4000) -> str:
        parts = []
        for path in sorted(self.base.glob("*.log")):
            parts.append(f"--- {path.name}\n{path.read_text(errors='replace')[-chars:]}")
        serve_logs = sorted(self.base.glob("session_latest/logs/serve/*.log"))
        for path in serve_logs[-6:]:
            parts.append(f"--- {path.name}\n{path.read_text(errors='replace')[-chars:]}")
        return "\n".join(parts)

    def shutdown(self) -> None:
        """Kill every process this cluster started (serve run, then the nodes' trees) and remove the temp dir."""
        for proc in self.serve_procs:
            if proc.poll() is None:
                # piano-serve --ray passes SIGTERM on to `serve run` as SIGINT: Serve shuts down and the
                # temporary config is removed. Bounded: whatever is left after 20 s is killed.
                proc.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(20)
            kill_tree(process_tree(proc.pid) if proc.poll() is None else [])
        for node in reversed(self.nodes):
            node.kill()
        shutil.rmtree(self.base, ignore_errors=True)
