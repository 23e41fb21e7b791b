"""Server configuration: a frozen dataclass filled from the command line, falling back to GACGN_* environment variables."""

from __future__ import annotations

import argparse
import os
from dataclasses import dataclass

ENV_PREFIX = "GACGN_"


@dataclass(frozen=True)
class ServerConfig:
    """Everything `gacgn-server` can be told. Environment variable = GACGN_ + upper-case field name."""

    host: str = "0.0.0.0"
    """Interface to bind."""
    port: int = 50051
    """TCP port; 0 picks a free one (tests)."""
    workers: int = 4
    """gRPC worker threads (concurrent calls)."""
    processes: int = 2
    """Planner processes: N > 1 runs each call in one of N worker processes, each holding its own models (N times
    the memory), so that concurrent calls use more cores (gacgn_server.workers); 1 runs every call in the server's
    own process, where concurrent calls share one interpreter lock (on 2 cores, 4 clients then get no more requests
    per second than one: `python bench/bench_service.py --processes 1`)."""
    threads: int = 0
    """Torch intra-op threads, shared by the calls that run at once (with processes > 1 a call gets threads / calls
    running, at least 1); 0: the cores this process may use."""
    knn_threads: int = 1
    """OpenMP threads per k-nearest query (pykdtree; gacgn.core.neighbours.set_query_threads). The planner's queries
    are small, and threads that wait on each other cost more than they save while anything else runs on the cores."""
    max_message_mb: int = 64
    """Largest request or response message, MiB."""
    max_points: int = 300_000
    """Most points in a cloud."""
    max_poses: int = 20_000
    """Most poses per CheckCollision."""
    max_grasps: int = 500
    """Most grasps per ProposeGrasps (per gripper and target)."""
    max_grippers: int = 8
    """Most grippers per ProposeGrasps (ProposeGraspsRequest.grippers)."""
    max_targets: int = 16
    """Most targets per ProposeGrasps (ProposeGraspsRequest.targets)."""
    max_concurrent_calls: int = 16
    """Most calls in flight (running on the workers or queued for one, health and reflection included); one
    more is refused at once with RESOURCE_EXHAUSTED instead of queueing without bound."""
    workspace_radius: float = 10.0
    """Metres: points farther than this from the camera are left out of a request (stray returns of a depth camera,
    an outlier 1,000 km away), counted in the response's cropped_points."""
    max_call_s: float = 0.0
    """Server-side time budget of a planner call, seconds: it stops with DEADLINE_EXCEEDED once the budget or the
    client's own deadline, whichever is sooner, has passed; 0: the client's deadline only."""
    backend: str = ""
    """Default planner backend; empty: `gacgn` when its weights are found, else `geometric`."""
    collision_checker: str = ""
    """Default collision checker; empty: `occupancy` when its weights are found, else `pointcloud`."""
    weights: str = ""
    """Folder with model weights for the learned backends; empty = the weights bundled in the package."""
    runtime: str = "auto"
    """Where the grasp networks' encoders and heads and the occupancy checker's encoder and decoder run
    (gacgn.nets.runtime): eager torch, compiled by AOTInductor (once per weights, torch version and CPU, cached under
    $GACGN_CACHE_DIR or ~/.cache/gacgn; needs a C++ compiler the first time), or auto: compiled where it can be, else
    eager."""
    target_contacts: int = 0
    """Prediction points on the target of the learned backends (gacgn.planning.learned.LearnedGraspGenerator
    .target_contacts): fewer make a call cheaper and offer fewer grasps per target; 0: the backends' own (768)."""
    device: str = "auto"
    """Where the networks run (gacgn.nets.runtime.DEVICES): a CUDA device (eager there), the CPU, or auto: the first
    CUDA device torch sees, else the CPU. The collision checks' geometry stays on the CPU."""
    grace_s: float = 10.0
    """Seconds SIGTERM waits for in-flight calls."""
    log_level: str = "INFO"
    """Python logging level."""
    warmup: bool = True
    """Run one request per backend before reporting SERVING."""
    reflection: bool = True
    """Serve gRPC server reflection (grpcurl and other tools list and call the services without the proto files);
    off, a client needs the proto (or the released descriptor) to call."""
    tls_cert: str = ""
    """PEM certificate chain of the server; with tls_key the server speaks TLS only."""
    tls_key: str = ""
    """PEM private key of tls_cert."""
    tls_client_ca: str = ""
    """PEM CA bundle: with it, clients must present a certificate it signed (mutual TLS)."""
    auth_token_file: str = ""
    """A file of bearer tokens, one per line: planner calls must carry `authorization: Bearer <token>` metadata with
    one of them (health and reflection stay open for probes)."""
    allow_fallback: bool = False
    """Serve without a default model whose weights are missing (the geometric backend, the point-cloud checker)
    instead of refusing to start."""

    @property
    def max_message_bytes(self) -> int:
        return self.max_message_mb * 1024 * 1024


def _env_default(name: str, default: object) -> object:
    raw = os.environ.get(ENV_PREFIX + name.upper())
    if raw is None:
        return default
    if isinstance(default, bool):
        return raw.strip().lower() in ("1", "true", "yes", "on")
    return type(default)(raw)


def parse_args(argv: list[str] | None = None) -> ServerConfig:
    """Parse `gacgn-server` arguments; each flag defaults to its GACGN_* variable, then to ServerConfig."""
    base = ServerConfig()
    parser = argparse.ArgumentParser(prog="gacgn-server", description="GACGN grasp-planning gRPC server")
    for name, help_text in (
        ("host", "interface to bind"),
        ("port", "TCP port (0 = any free port)"),
        ("workers", "worker threads"),
        ("processes", "planner processes (1: calls run in the server's process; N: in N worker processes, N x the memory)"),
        ("threads", "torch intra-op threads shared by the calls running at once (0 = the cores)"),
        ("knn_threads", "OpenMP threads per k-nearest query (pykdtree)"),
        ("max_message_mb", "largest message in MiB"),
        ("max_points", "most points per cloud"),
        ("max_poses", "most poses per CheckCollision"),
        ("max_grasps", "most grasps per ProposeGrasps"),
        ("max_grippers", "most grippers per ProposeGrasps"),
        ("max_targets", "most targets per ProposeGrasps"),
        ("max_concurrent_calls", "most calls in flight; more get RESOURCE_EXHAUSTED"),
        ("workspace_radius", "metres from the camera beyond which points are cropped"),
        ("tls_cert", "PEM certificate chain: serve TLS (with --tls-key)"),
        ("tls_key", "PEM private key of --tls-cert"),
        ("tls_client_ca", "PEM CA bundle: require client certificates it signed (mutual TLS)"),
        ("auth_token_file", "file of bearer tokens, one per line, required on planner calls"),
        ("max_call_s", "server-side time budget per planner call in seconds (0 = the client's deadline only)"),
        ("backend", "default planner backend"),
        ("collision_checker", "default collision checker"),
        ("weights", "folder of model weights (default: bundled)"),
        ("runtime", "how the networks run on the CPU: auto, eager or compiled (AOTInductor, cached)"),
        ("device", "where the networks run: auto (CUDA when torch sees a device), cpu or cuda"),
        ("target_contacts", "prediction points on the target of the learned backends (0 = their own, 768)"),
        ("grace_s", "SIGTERM grace period in seconds"),
        ("log_level", "logging level"),
    ):
        default = getattr(base, name)
        parser.add_argument(
            "--" + name.replace("_", "-"),
            type=type(default),
            default=_env_default(name, default),
            help=f"{help_text} (env {ENV_PREFIX}{name.upper()}, default {default!r})",
        )
    for flag, name, help_text in (
        ("--no-warmup", "warmup", "skip the warm-up request"),
        ("--no-reflection", "reflection", "do not serve gRPC server reflection"),
    ):
        parser.add_argument(flag, dest=name, action="store_false", default=_env_default(name, True),
                            help=f"{help_text} (env {ENV_PREFIX}{name.upper()}=0)")
    parser.add_argument(
        "--allow-fallback",
        action="store_true",
        default=_env_default("allow_fallback", False),
        help=f"serve without a default model whose weights are missing instead of refusing to start (env {ENV_PREFIX}ALLOW_FALLBACK=1)",
    )
    args = parser.parse_args(argv)
    from gacgn.nets.runtime import DEVICES, RUNTIMES

    if args.runtime not in RUNTIMES:
        parser.error(f"--runtime {args.runtime!r}: expected one of {', '.join(RUNTIMES)}")
    if args.device not in DEVICES:
        parser.error(f"--device {args.device!r}: expected one of {', '.join(DEVICES)}")
    for name in ("processes", "workers", "knn_threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} {getattr(args, name)}: must be at least 1")
    if args.threads < 0:
        parser.error(f"--threads {args.threads}: must be at least 0 (0 = the cores)")
    if args.target_contacts < 0:
        parser.error(f"--target-contacts {args.target_contacts}: must be at least 0 (0 = the backends' own)")
    return ServerConfig(**vars(args))
