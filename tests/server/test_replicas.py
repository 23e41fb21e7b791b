"""Replicas behind one address: a round_robin client spreads its calls over two servers and rides out one's
SIGTERM; the Kubernetes manifest (deploy/kubernetes/gacgn.yaml) is valid and agrees with the image."""

from __future__ import annotations

import pathlib
import re

import kubernetes_validate
import numpy as np
import pytest
import yaml
from gacgn_client import GraspPlannerClient

from gacgn_server.launch import serve_until_ready
from tests.conftest import camera_frame_request

ROOT = pathlib.Path(__file__).resolve().parents[2]
MANIFEST = ROOT / "deploy" / "kubernetes" / "gacgn.yaml"
KUBERNETES_VERSION = "1.31"
LIGHT = ("--processes", "1", "--backend", "geometric", "--collision-checker", "pointcloud", "--no-warmup")
"""Replicas that start in a second: the balancing is what is under test, not the models."""


def _answered(log: pathlib.Path) -> int:
    return len(re.findall(r"CheckCollision request_id=\S+ code=OK", log.read_text()))


def test_round_robin_spreads_calls_and_survives_a_replica_stopping(table_scene, tmp_path):
    logs = [tmp_path / "a.log", tmp_path / "b.log"]
    replicas = []
    try:
        for log in logs:
            with open(log, "w") as out:
                replicas.append(serve_until_ready(*LIGHT, "--grace-s", "2", log_level="INFO", stdout=out))
        ports = [target.rsplit(":", 1)[1] for _, target in replicas]
        kwargs = camera_frame_request(table_scene)
        poses = np.repeat(np.eye(4)[None], 4, axis=0)
        poses[:, 2, 3] = 0.3
        with GraspPlannerClient(f"ipv4:127.0.0.1:{ports[0]},127.0.0.1:{ports[1]}", round_robin=True, timeout=30.0, retries=3) as client:
            client.wait_until_ready()
            for _ in range(12):
                client.check_collision(kwargs["points"], poses, camera_pose=kwargs["camera_pose"])
            counts = [_answered(log) for log in logs]
            assert sum(counts) == 12 and min(counts) >= 4, counts
            stopping, _ = replicas[0]
            stopping.terminate()  # SIGTERM: NOT_SERVING, drain, exit
            assert stopping.wait(30) == 0
            for _ in range(10):
                assert len(client.check_collision(kwargs["points"], poses, camera_pose=kwargs["camera_pose"]).in_collision) == 4
            assert _answered(logs[1]) == counts[1] + 10
    finally:
        for proc, _ in replicas:
            if proc.poll() is None:
                proc.terminate()
                proc.wait(30)


@pytest.fixture(scope="module")
def manifest() -> dict[str, dict]:
    return {doc["kind"]: doc for doc in yaml.safe_load_all(MANIFEST.read_text())}


def test_the_manifest_is_valid_kubernetes(manifest):
    assert set(manifest) == {"Deployment", "Service", "PodDisruptionBudget"}
    for doc in manifest.values():
        kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)


def test_the_manifest_agrees_with_the_image_and_the_server(manifest):
    deployment, service = manifest["Deployment"], manifest["Service"]
    pod = deployment["spec"]["template"]
    container = pod["spec"]["containers"][0]
    assert service["spec"]["clusterIP"] == "None", "headless: clients balance over the pods"
    assert service["spec"]["selector"].items() <= pod["metadata"]["labels"].items()
    port = container["ports"][0]["containerPort"]
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert f"GACGN_PORT={port}" in dockerfile and f"EXPOSE {port}" in dockerfile
    assert f"--uid {pod['spec']['securityContext']['runAsUser']}" in dockerfile
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert container[probe]["grpc"]["port"] == port
    env = {e["name"]: e["value"] for e in container["env"]}
    assert pod["spec"]["terminationGracePeriodSeconds"] > float(env["GACGN_GRACE_S"])
    startup = container["startupProbe"]
    assert startup["periodSeconds"] * startup["failureThreshold"] >= 60, "time to load and warm up two planner processes"
