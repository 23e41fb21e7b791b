"""Server assembly: gRPC server with the planner, health and reflection services; warm-up; graceful shutdown."""

from __future__ import annotations

import ipaddress
import logging
import pathlib
import signal
import threading
from concurrent import futures
from dataclasses import dataclass

import grpc
import torch
from gacgn_client.pb import grasp_planner_pb2 as pb
from gacgn_client.pb import grasp_planner_pb2_grpc as pb_grpc
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from gacgn.core.errors import InvalidInput
from gacgn.core.neighbours import set_query_threads
from gacgn.nets.runtime import resolve_device
from gacgn.nets.weights import ModelIntegrityError
from gacgn.planning.backends import MissingModel, Registry
from gacgn_server.calls import LocalRunner, Runner, registry_for
from gacgn_server.config import ServerConfig, parse_args
from gacgn_server.servicer import GraspPlannerServicer
from gacgn_server.workers import WorkerPool, available_cores

log = logging.getLogger("gacgn.server")
SERVICE_NAME = pb.DESCRIPTOR.services_by_name["GraspPlannerService"].full_name


@dataclass
class RunningServer:
    """A started server: `port` is the bound port (useful with port 0)."""

    server: grpc.Server
    port: int
    servicer: GraspPlannerServicer
    health: health.HealthServicer

    def set_serving(self, serving: bool) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in ("", SERVICE_NAME):
            self.health.set(name, status)

    def stop(self, grace_s: float) -> threading.Event:
        """Report NOT_SERVING, refuse new calls and let in-flight ones finish within grace_s; then the planner's
        worker processes (if any) exit."""
        self.health.enter_graceful_shutdown()
        done = self.server.stop(grace_s)
        closed = threading.Event()

        def close_runner() -> None:
            done.wait()
            self.servicer.runner.close()
            closed.set()

        threading.Thread(target=close_runner, name="gacgn-stop", daemon=True).start()
        return closed


def make_runner(config: ServerConfig, registry: Registry | None = None) -> Runner:
    """Where the server runs its planner calls: with config.processes 1, in its own process (registry, default:
    gacgn_server.calls.registry_for the config), its torch threads set to config.threads (0: the cores); else a
    gacgn_server.workers.WorkerPool of that many processes, each loading the registry the config names."""
    resolve_device(config.device)  # a device that is not here fails before any worker starts
    if config.processes > 1:
        if registry is not None:
            raise ValueError("a registry given to the server runs in its own process: use processes=1 with it")
        return WorkerPool(config, config.processes, config.threads)
    if registry is None:
        registry = registry_for(config)
    torch.set_num_threads(config.threads or available_cores())
    set_query_threads(config.knn_threads)
    return LocalRunner(registry)


def server_credentials(config: ServerConfig) -> grpc.ServerCredentials | None:
    """TLS credentials from config.tls_cert / tls_key (and tls_client_ca: mutual TLS), or None to serve plaintext."""
    if not (config.tls_cert or config.tls_key or config.tls_client_ca):
        return None
    if not (config.tls_cert and config.tls_key):
        raise ValueError("TLS needs both --tls-cert and --tls-key")
    read = lambda path: pathlib.Path(path).read_bytes()  # noqa: E731
    ca = read(config.tls_client_ca) if config.tls_client_ca else None
    return grpc.ssl_server_credentials([(read(config.tls_key), read(config.tls_cert))], root_certificates=ca,
                                       require_client_auth=ca is not None)


def is_loopback(host: str) -> bool:
    """Whether `host` (a name or an IPv4/IPv6 address, as given to --host) only reaches this machine."""
    name = host.strip("[]")
    if name == "localhost":
        return True
    try:
        return ipaddress.ip_address(name).is_loopback
    except ValueError:
        return False


def create_server(config: ServerConfig, registry: Registry | None = None, ready: bool = True) -> RunningServer:
    """Build and start a server on config.host:config.port.

    registry: backends and checkers (default: gacgn_server.calls.registry_for(config)); only
    with config.processes 1 (make_runner).
    ready: warm up (when config.warmup) and report SERVING before returning; with False the
    caller does that via `mark_ready`.
    """
    runner = make_runner(config, registry)
    try:
        return _serve(config, runner, ready)
    except BaseException:
        runner.close()
        raise


def _serve(config: ServerConfig, runner: Runner, ready: bool) -> RunningServer:
    servicer = GraspPlannerServicer(runner, config)
    server = grpc.server(
        futures.ThreadPoolExecutor(max_workers=config.workers, thread_name_prefix="gacgn-rpc"),
        options=[
            ("grpc.max_receive_message_length", config.max_message_bytes),
            ("grpc.max_send_message_length", config.max_message_bytes),
            ("grpc.so_reuseport", 0),  # a second server on a taken port fails to bind instead of sharing it
        ],
        maximum_concurrent_rpcs=config.max_concurrent_calls,
    )
    pb_grpc.add_GraspPlannerServiceServicer_to_server(servicer, server)
    health_servicer = health.HealthServicer(experimental_non_blocking=True)
    health_pb2_grpc.add_HealthServicer_to_server(health_servicer, server)
    if config.reflection:
        reflection.enable_server_reflection(
            (SERVICE_NAME, health_pb2.DESCRIPTOR.services_by_name["Health"].full_name, reflection.SERVICE_NAME), server
        )
    credentials, address = server_credentials(config), f"{config.host}:{config.port}"
    port = server.add_secure_port(address, credentials) if credentials else server.add_insecure_port(address)
    if port == 0:
        raise RuntimeError(f"could not bind {config.host}:{config.port}")
    if not credentials and not config.auth_token_file and not is_loopback(config.host):
        log.warning("serving %s:%d in plaintext to any caller: on a shared network use --tls-cert/--tls-key and "
                    "--auth-token-file, or bind --host 127.0.0.1", config.host, port)
    running = RunningServer(server, port, servicer, health_servicer)
    running.set_serving(False)
    server.start()
    if ready:
        mark_ready(running, config)
    return running


def mark_ready(running: RunningServer, config: ServerConfig) -> None:
    """Warm up when configured, then accept planner calls and report SERVING."""
    if config.warmup:
        running.servicer.runner.warm_up()
    running.servicer.ready.set()
    running.set_serving(True)


def main(argv: list[str] | None = None) -> int:
    """Console entry point `gacgn-server`."""
    config = parse_args(argv)
    logging.basicConfig(level=config.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s %(message)s")
    try:
        running = create_server(config, ready=False)
    except (MissingModel, ModelIntegrityError, InvalidInput, RuntimeError, ValueError, OSError) as e:  # WorkerStartFailed is a RuntimeError
        log.error("not starting: %s", e)
        return 2
    info = running.servicer.runner.info
    log.info("listening on %s:%d (backend=%s, checker=%s, processes=%d)", config.host, running.port, info.default_backend,
             info.default_checker, config.processes)
    stopped = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("received %s: draining in-flight calls for up to %.1f s", signal.Signals(signum).name, config.grace_s)
        running.stop(config.grace_s).wait()
        stopped.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    mark_ready(running, config)
    log.info("SERVING")
    while not stopped.wait(0.5):
        pass
    log.info("stopped")
    return 0
