"""The committed stubs are what scripts/gen_proto.py makes from proto/ now."""

import importlib.util
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_stubs_are_fresh(tmp_path):
    spec = importlib.util.spec_from_file_location("gen_proto", ROOT / "scripts" / "gen_proto.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    gen.generate(tmp_path)
    committed = ROOT / "client" / "gacgn_client" / "pb"
    stale = [p.name for p in tmp_path.iterdir() if p.read_text() != (committed / p.name).read_text()]
    assert not stale, f"stale generated stubs {stale}: run `make proto`"
