"""The Ray Serve application across two Ray nodes on this machine (issue 8's multi-node test).

A head and a second node (``ray start``, one CPU each, loopback addresses, temp dirs), the application
deployed across both by ``piano-serve --ray`` (one ingress and one PIANO-layer replica per node), results in
a shared S3-compatible bucket (moto). Checks: requests through each node's proxy succeed and results posted
through one are fetched through the other; replicas on both nodes serve requests (``X-Piano-Node``,
``X-Piano-Model-Node``); killing the second node mid-load leaves no request unanswered (each gets its
result or an HTTP error), and the service keeps answering through the head. Everything is torn down by the
fixtures; the whole module takes about two minutes on two cores.
"""

from __future__ import annotations

import os
import threading
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field

import httpx
import pytest

pytestmark = pytest.mark.ray

if os.environ.get("CI"):  # CI installs the scale extra: a missing package is a failure there, not a skip
    import moto  # noqa: F401
    import ray  # noqa: F401
else:
    pytest.importorskip("ray", reason="needs the scale extra (ray[serve])")
    pytest.importorskip("moto", reason="needs moto[server] (dev extra)")

from tests.service.moto_server import moto_server, s3_settings_env  # noqa: E402
from tests.service.ray_cluster import ROOT, LocalRayCluster, RayNode  # noqa: E402

BUCKET = "piano-ray-test"
DEPLOY_TIMEOUT_S = 300  # two replicas per deployment loading the PIANO model on a busy 2-core machine


def serve_config(head: RayNode, settings: dict) -> dict:
    """One ingress and one layer replica per node (max_replicas_per_node=1 spreads them), fast health checks."""

    def deployment(name: str, **options) -> dict:
        return {
            "name": name,
            "num_replicas": 2,
            "max_replicas_per_node": 1,
            "ray_actor_options": {"num_cpus": 0.5},
            "health_check_period_s": 1,
            "health_check_timeout_s": 10,
            "graceful_shutdown_timeout_s": 5,
            "max_ongoing_requests": 64,
            **options,
        }

    return {
        "proxy_location": "EveryNode",
        "http_options": {"host": "127.0.0.1", "port": head.proxy_port, "keep_alive_timeout_s": 5},
        "applications": [
            {
                "name": "piano",
                "route_prefix": "/",
                "import_path": "service.scale.ray_app:build",
                "args": {"models": ["piano_layer"], "settings": settings},
                "deployments": [
                    deployment("PianoIngress"),
                    deployment("model_piano_layer", user_config={"max_batch_size": 32, "batch_wait_timeout_s": 0.002}),
                ],
            }
        ],
    }


@dataclass
class Deployed:
    cluster: LocalRayCluster
    head: RayNode
    worker: RayNode
    node_ids: dict[str, str] = field(default_factory=dict)

    def short(self, name: str) -> str:
        return self.node_ids[name][:16]


@pytest.fixture(scope="module")
def deployed(tmp_path_factory) -> Iterator[Deployed]:
    base = tmp_path_factory.mktemp("ray")
    with moto_server(base) as s3:
        env = {k: v for k, v in s3_settings_env(s3, BUCKET).items()}
        settings = {key.removeprefix("PIANO_SERVE_").lower(): value for key, value in env.items()} | {
            "model_path": os.environ["PIANO_MODEL"],
            "layer_onnx": str(ROOT / "artifacts" / "piano_layer.onnx"),
            "worker_threads": 2,
            "max_concurrent_jobs": 4,
        }
        cluster = LocalRayCluster(
            env={
                "PIANO_MODEL": os.environ["PIANO_MODEL"],
                # Proxies normally prefer replicas on their own node; off, the head's proxy sends requests to
                # both ingress replicas, so losing the second node hits requests in flight there too.
                "RAY_SERVE_PROXY_PREFER_LOCAL_NODE_ROUTING": "0",
            }
        )
        try:
            head = cluster.start_head(num_cpus=1)
            worker = cluster.add_node(num_cpus=1)
            config = cluster.write_config(serve_config(head, settings))
            cluster.deploy(config, head.proxy_port)
            cluster.wait_ready([head.proxy_url, worker.proxy_url], DEPLOY_TIMEOUT_S)
            yield Deployed(cluster, head, worker, cluster.node_ids())
        finally:
            cluster.shutdown()


def layer_body(i: int) -> dict:
    theta = [[0.05 + 0.01 * ((i + j) % 5), 0.02, -0.03] for j in range(20)]
    return {"beta": [0.1 * (i % 7)] + [0.0] * 9, "theta": theta, "side": "left" if i % 2 else "right"}


def test_requests_through_each_node_and_results_shared(deployed: Deployed):
    head, worker = deployed.head, deployed.worker
    with httpx.Client(timeout=60) as client:
        for post_via, get_via in ((head, worker), (worker, head)):
            posted = client.post(f"{post_via.proxy_url}/v1/layer", json=layer_body(3))
            assert posted.status_code == 200, posted.text
            doc = posted.json()
            fetched = client.get(f"{get_via.proxy_url}/v1/results/{doc['id']}")
            assert fetched.status_code == 200, fetched.text
            assert fetched.json()["hands"][0]["joints"] == doc["hands"][0]["joints"]
            mesh = client.get(f"{get_via.proxy_url}{doc['hands'][0]['mesh_url']}")
            assert mesh.status_code == 200 and mesh.content[:4] == b"glTF"
        ready = client.get(f"{worker.proxy_url}/readyz").json()
        assert ready["ready"] and "piano_layer" in ready["models"]


PHOTO = ROOT.parent / "shared" / "hand_photos" / "photo1.jpg"


def test_async_job_status_is_visible_through_every_node(deployed: Deployed):
    """``?async=true`` through one node, polled through the other: 202 with progress, then the result."""
    head, worker = deployed.head, deployed.worker
    with httpx.Client(timeout=60) as client:
        unavailable = client.get(f"{head.proxy_url}/readyz").json()["models"].get("unavailable", {})
        if "rgb" not in unavailable and PHOTO.is_file():  # a photo job runs for seconds: polls see it running
            files = {"file": (PHOTO.name, PHOTO.read_bytes(), "image/jpeg")}
            accepted = client.post(f"{worker.proxy_url}/v1/rgb?async=true", files=files)
        else:
            accepted = client.post(f"{worker.proxy_url}/v1/layer?async=true", json=layer_body(1))
        assert accepted.status_code == 202, accepted.text
        status_url = accepted.json()["status_url"]
        seen = []
        deadline = time.monotonic() + 120
        while True:
            polled = client.get(f"{head.proxy_url}{status_url}")
            seen.append(polled.status_code)
            if polled.status_code == 200:
                break
            assert polled.status_code == 202, (polled.status_code, polled.text)  # never 404 while running
            assert time.monotonic() < deadline
            time.sleep(0.2)
        assert polled.json()["id"] == accepted.json()["id"]
        print("polled statuses:", Counter(seen))


def test_replicas_on_both_nodes_serve_requests(deployed: Deployed):
    ingress_nodes: Counter[str] = Counter()
    model_nodes: Counter[str] = Counter()
    with httpx.Client(timeout=60) as client:
        for i in range(24):
            node = (deployed.head, deployed.worker)[i % 2]
            response = client.post(f"{node.proxy_url}/v1/layer", json=layer_body(i))
            assert response.status_code == 200, response.text
            ingress_nodes[response.headers["x-piano-node"]] += 1
            for model_node in response.headers["x-piano-model-node"].split(","):
                model_nodes[model_node] += 1
    both = {deployed.short("head"), deployed.short(deployed.worker.name)}
    assert set(ingress_nodes) == both, (ingress_nodes, deployed.node_ids)
    assert set(model_nodes) == both, (model_nodes, deployed.node_ids)


def test_losing_a_node_mid_load_loses_no_request(deployed: Deployed):
    """Four clients load the head's proxy; the second node is killed (SIGKILL, every process) mid-load."""
    url = f"{deployed.head.proxy_url}/v1/layer"
    # (time sent, "ok" | "http <status>" | "lost <exception>", ingress node, model nodes)
    outcomes: list[tuple[float, str, str, str]] = []
    lock = threading.Lock()
    stop = threading.Event()
    kill_at: list[float] = []

    def client_loop(seed: int) -> None:
        with httpx.Client(timeout=30) as client:
            i = seed
            while not stop.is_set():
                i += 4
                started = time.monotonic()
                try:
                    response = client.post(url, json=layer_body(i))
                    outcome = "ok" if response.status_code == 200 else f"http {response.status_code}"
                    node = response.headers.get("x-piano-node", "")
                    models = response.headers.get("x-piano-model-node", "")
                except httpx.HTTPError as exc:  # no answer at all: a lost request
                    outcome, node, models = f"lost {type(exc).__name__}", "", ""
                with lock:
                    outcomes.append((started, outcome, node, models))

    threads = [threading.Thread(target=client_loop, args=(k,), daemon=True) for k in range(4)]
    for thread in threads:
        thread.start()
    time.sleep(4.0)
    kill_at.append(time.monotonic())
    deployed.worker.kill()
    time.sleep(12.0)
    stop.set()
    for thread in threads:
        thread.join(40)
    assert not any(t.is_alive() for t in threads), "a client hung past its timeout"

    tally = Counter(o[1] for o in outcomes)
    before = [o for o in outcomes if o[0] < kill_at[0]]
    after = [o for o in outcomes if o[0] >= kill_at[0]]
    print("outcomes:", dict(tally), "before kill:", len(before), "after:", len(after))
    assert not [o for o in outcomes if o[1].startswith("lost")], tally  # every request was answered
    assert all(o[1] == "ok" or o[1].split()[1].startswith("5") for o in outcomes), tally  # errors are 5xx
    # Before the kill both nodes' ingress and model replicas were serving the head's proxy: the kill hit work.
    both = {deployed.short("head"), deployed.short(deployed.worker.name)}
    assert {o[2] for o in before if o[1] == "ok"} == both, tally
    assert {m for o in before if o[1] == "ok" for m in o[3].split(",")} == both, tally
    assert sum(1 for o in after if o[1] == "ok") > 0, "no request succeeded after the node was lost"

    # And then the head alone answers every request.
    head_id = deployed.short("head")
    with httpx.Client(timeout=30) as client:
        deadline = time.monotonic() + 60
        streak = 0
        while streak < 5:
            assert time.monotonic() < deadline, "the head did not recover within 60 s"
            response = client.post(url, json=layer_body(streak))
            streak = streak + 1 if response.status_code == 200 else 0
        for i in range(10):
            response = client.post(url, json=layer_body(i))
            assert response.status_code == 200, response.text
            assert response.headers["x-piano-node"] == head_id
            assert response.headers["x-piano-model-node"] == head_id
            fetched = client.get(f"{deployed.head.proxy_url}/v1/results/{response.json()['id']}")
            assert fetched.status_code == 200
