"""The client installs and imports on its own: grpcio, protobuf and numpy only."""

import pathlib
import subprocess
import sys
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_client_declares_only_three_dependencies():
    meta = tomllib.loads((ROOT / "client" / "pyproject.toml").read_text())
    names = sorted(d.split(">")[0].split("=")[0].split("<")[0].strip() for d in meta["project"]["dependencies"])
    assert names == ["grpcio", "numpy", "protobuf"]


def test_client_import_pulls_in_no_heavy_dependency():
    code = (
        "import sys, gacgn_client\n"
        "heavy = [m for m in ('torch', 'trimesh', 'pybullet', 'scipy', 'gacgn', 'grpc_status') if m in sys.modules]\n"
        "print(heavy); sys.exit(1 if heavy else 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd="/")
    assert out.returncode == 0, out.stdout + out.stderr
