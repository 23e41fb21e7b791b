"""TLS, mutual TLS and bearer tokens, with certificates made on the fly (the `cryptography` package)."""

from __future__ import annotations

import dataclasses
import datetime
import ipaddress

import grpc
import pytest
from cryptography import x509
from cryptography.hazmat.primitives import hashes, serialization
from cryptography.hazmat.primitives.asymmetric import ec
from cryptography.x509.oid import NameOID
from gacgn_client import GraspPlannerClient, GraspPlannerError

from gacgn_server.app import create_server
from gacgn_server.healthcheck import check
from tests.server.test_errors import box_cloud


def _certificate(subject: str, issuer_key, issuer_name, key, ca: bool = False, server: bool = False) -> x509.Certificate:
    now = datetime.datetime.now(datetime.UTC)
    builder = (x509.CertificateBuilder()
               .subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
               .issuer_name(issuer_name or x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, subject)]))
               .public_key(key.public_key()).serial_number(x509.random_serial_number())
               .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=1))
               .add_extension(x509.BasicConstraints(ca=ca, path_length=None), critical=True))
    if server:
        builder = builder.add_extension(x509.SubjectAlternativeName([x509.DNSName("localhost"),
                                                                     x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), critical=False)
    return builder.sign(issuer_key, hashes.SHA256())


def _pem(cert: x509.Certificate) -> bytes:
    return cert.public_bytes(serialization.Encoding.PEM)


def _key_pem(key) -> bytes:
    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A CA, a server certificate for 127.0.0.1 / localhost, and a client certificate, as PEM files."""
    folder = tmp_path_factory.mktemp("pki")
    ca_key = ec.generate_private_key(ec.SECP256R1())
    ca = _certificate("gacgn test CA", ca_key, None, ca_key, ca=True)
    files = {"ca.pem": _pem(ca)}
    for name, server in (("server", True), ("client", False)):
        key = ec.generate_private_key(ec.SECP256R1())
        files[f"{name}.pem"] = _pem(_certificate(f"gacgn {name}", ca_key, ca.subject, key, server=server))
        files[f"{name}.key"] = _key_pem(key)
    for name, data in files.items():
        (folder / name).write_bytes(data)
    return folder


def _propose(client: GraspPlannerClient) -> int:
    points, mask = box_cloud()
    return len(client.propose_grasps(points, mask, gripper="panda", backend="geometric", max_grasps=2))


def test_tls_server_answers_tls_clients_only(server_config, pki):
    running = create_server(dataclasses.replace(server_config, port=0, tls_cert=str(pki / "server.pem"),
                                                tls_key=str(pki / "server.key")))
    target = f"127.0.0.1:{running.port}"
    try:
        with GraspPlannerClient(target, retries=0, tls_ca=str(pki / "ca.pem")) as client:
            assert _propose(client) >= 0
        with GraspPlannerClient(target, retries=0, timeout=5) as plain, pytest.raises(GraspPlannerError) as e:
            _propose(plain)
        assert e.value.code == grpc.StatusCode.UNAVAILABLE
        assert check(target, tls_ca=str(pki / "ca.pem")) == "SERVING"
        assert check(target) != "SERVING"
    finally:
        running.stop(0).wait()


def test_mutual_tls_needs_a_client_certificate(server_config, pki):
    running = create_server(dataclasses.replace(server_config, port=0, tls_cert=str(pki / "server.pem"),
                                                tls_key=str(pki / "server.key"), tls_client_ca=str(pki / "ca.pem")))
    target = f"127.0.0.1:{running.port}"
    try:
        with GraspPlannerClient(target, retries=0, tls_ca=str(pki / "ca.pem"), tls_cert=str(pki / "client.pem"),
                                tls_key=str(pki / "client.key")) as client:
            assert _propose(client) >= 0
        with GraspPlannerClient(target, retries=0, timeout=5, tls_ca=str(pki / "ca.pem")) as anonymous, pytest.raises(GraspPlannerError):
            _propose(anonymous)
        assert check(target, tls_ca=str(pki / "ca.pem"), tls_cert=str(pki / "client.pem"), tls_key=str(pki / "client.key")) == "SERVING"
    finally:
        running.stop(0).wait()


def test_bearer_tokens_guard_the_planner_not_the_probes(server_config, tmp_path):
    tokens = tmp_path / "tokens"
    tokens.write_text("# robot cell 3\ns3cret-one\n\nsecond-token\n")
    running = create_server(dataclasses.replace(server_config, port=0, auth_token_file=str(tokens)))
    target = f"127.0.0.1:{running.port}"
    try:
        for token, code in ((None, grpc.StatusCode.UNAUTHENTICATED), ("wrong", grpc.StatusCode.PERMISSION_DENIED)):
            with GraspPlannerClient(target, retries=0, token=token) as client, pytest.raises(GraspPlannerError) as e:
                _propose(client)
            assert e.value.code == code and e.value.reason == code.name
        for token in ("s3cret-one", "second-token"):
            with GraspPlannerClient(target, retries=0, token=token) as client:
                assert _propose(client) >= 0 and client.server_info().version
        assert check(target) == "SERVING", "the health service needs no token"
    finally:
        running.stop(0).wait()


def test_half_a_tls_configuration_refuses_to_start(server_config, pki, tmp_path):
    with pytest.raises(ValueError, match="tls-key"):
        create_server(dataclasses.replace(server_config, port=0, tls_cert=str(pki / "server.pem")), ready=False)
    (tmp_path / "empty").write_text("\n# nothing\n")
    with pytest.raises(ValueError, match="no token"):
        create_server(dataclasses.replace(server_config, port=0, auth_token_file=str(tmp_path / "empty")), ready=False)


def test_node_example_speaks_mutual_tls_and_tokens(server_config, pki, tmp_path):
    """examples/node/client.js against a server with mutual TLS and a token file (GACGN_TLS_* and GACGN_TOKEN)."""
    import os
    import subprocess

    from tests.test_examples import ROOT, _npm_ci, _require_node

    _require_node()
    folder = ROOT / "examples" / "node"
    _npm_ci(folder)
    tokens = tmp_path / "tokens"
    tokens.write_text("node-token\n")
    running = create_server(dataclasses.replace(server_config, port=0, tls_cert=str(pki / "server.pem"), tls_key=str(pki / "server.key"),
                                                tls_client_ca=str(pki / "ca.pem"), auth_token_file=str(tokens)))
    try:
        env = {**os.environ, "GACGN_TARGET": f"localhost:{running.port}", "GACGN_TLS_CA": str(pki / "ca.pem"),
               "GACGN_TLS_CERT": str(pki / "client.pem"), "GACGN_TLS_KEY": str(pki / "client.key")}
        out = subprocess.run(["node", "client.js"], cwd=folder, capture_output=True, text=True, env=env, timeout=120)
        assert out.returncode != 0 and "UNAUTHENTICATED" in out.stderr, "no token: refused"
        out = subprocess.run(["node", "client.js"], cwd=folder, capture_output=True, text=True, env={**env, "GACGN_TOKEN": "node-token"},
                             timeout=120)
        assert out.returncode == 0, out.stderr
        assert out.stdout.startswith("panda: ") and "best gripper: " in out.stdout
    finally:
        running.stop(0).wait()


def test_reflection_can_be_turned_off_and_an_open_bind_is_warned_of(server_config, caplog):
    """Reflection lists the services unless --no-reflection; binding every interface in plaintext without tokens
    logs a warning naming the flags that close it, while loopback or TLS binds do not."""
    import logging

    from grpc_reflection.v1alpha.proto_reflection_descriptor_database import ProtoReflectionDescriptorDatabase

    from gacgn_server.app import is_loopback
    from gacgn_server.config import parse_args

    assert parse_args(["--no-reflection"]).reflection is False and parse_args([]).reflection is True
    assert is_loopback("127.0.0.1") and is_loopback("localhost") and is_loopback("[::1]")
    assert not is_loopback("0.0.0.0") and not is_loopback("::") and not is_loopback("robot-cell.local")
    for enabled in (True, False):
        with caplog.at_level(logging.WARNING, logger="gacgn.server"):
            caplog.clear()
            running = create_server(dataclasses.replace(server_config, host="0.0.0.0", port=0, reflection=enabled))
        try:
            assert "plaintext to any caller" in caplog.text and "--auth-token-file" in caplog.text
            with grpc.insecure_channel(f"127.0.0.1:{running.port}") as channel:
                database = ProtoReflectionDescriptorDatabase(channel)
                if enabled:
                    assert "gacgn.v1.GraspPlannerService" in database.get_services()
                else:
                    with pytest.raises(grpc.RpcError) as e:
                        database.get_services()
                    assert e.value.code() == grpc.StatusCode.UNIMPLEMENTED
                assert check(f"127.0.0.1:{running.port}") == "SERVING", "health answers either way"
        finally:
            running.stop(0).wait()
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="gacgn.server"):
        running = create_server(dataclasses.replace(server_config, host="127.0.0.1", port=0))
    running.stop(0).wait()
    assert "plaintext" not in caplog.text
