"""`gacgn-healthcheck`: exit 0 when the server's gRPC health service reports SERVING, else 1.

For container HEALTHCHECKs and Kubernetes exec probes. Address: --address, else GACGN_HEALTH_ADDRESS,
else localhost:$GACGN_PORT (default 50051). Service: "" (the whole server) unless --service is given. A server
on TLS: --tls-ca (and for mutual TLS --tls-cert, --tls-key), or GACGN_HEALTH_TLS_CA / _CERT / _KEY. The health
service needs no token.
"""

from __future__ import annotations

import argparse
import os
import sys

import grpc
from gacgn_client.client import open_channel
from grpc_health.v1 import health_pb2, health_pb2_grpc


def check(address: str, service: str = "", timeout: float = 3.0, tls_ca: str = "", tls_cert: str = "", tls_key: str = "") -> str:
    """The health status name (SERVING, NOT_SERVING, ...) of `service` at `address`, or the gRPC error code name."""
    with open_channel(address, tls_ca=tls_ca or None, tls_cert=tls_cert or None, tls_key=tls_key or None) as channel:
        try:
            reply = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service=service), timeout=timeout)
        except grpc.RpcError as err:
            return err.code().name
    return health_pb2.HealthCheckResponse.ServingStatus.Name(reply.status)


def main(argv: list[str] | None = None) -> int:
    default = os.environ.get("GACGN_HEALTH_ADDRESS") or f"localhost:{os.environ.get('GACGN_PORT', '50051')}"
    parser = argparse.ArgumentParser(prog="gacgn-healthcheck", description=__doc__.splitlines()[0])
    parser.add_argument("--address", default=default, help=f"host:port (default {default})")
    parser.add_argument("--service", default="", help="service name; empty = the whole server")
    parser.add_argument("--timeout", type=float, default=3.0, help="seconds")
    for name in ("tls_ca", "tls_cert", "tls_key"):
        env = f"GACGN_HEALTH_{name.upper()}"
        parser.add_argument("--" + name.replace("_", "-"), default=os.environ.get(env, ""), help=f"PEM file for TLS (env {env})")
    args = parser.parse_args(argv)
    status = check(args.address, args.service, args.timeout, args.tls_ca, args.tls_cert, args.tls_key)
    print(f"{args.address} {args.service or '(server)'}: {status}")
    return 0 if status == "SERVING" else 1


if __name__ == "__main__":
    sys.exit(main())
