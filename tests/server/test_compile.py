"""`gacgn-compile` (gacgn_server.compile): the packages the server would compile at its first start, compiled ahead of
it for the portable target into a folder any user may read; a second run keeps them."""

import shutil
import stat

import pytest

from gacgn.nets.runtime import PORTABLE_TARGET, runs_portable
from gacgn.nets.weights import bundled_weights
from gacgn.planning.backends import OCCUPANCY_WEIGHTS
from gacgn_server.compile import main


@pytest.mark.skipif(not runs_portable(), reason="this CPU does not run the portable target's code")
def test_the_servers_packages_are_compiled_ahead_for_the_portable_target(tmp_path, capsys):
    weights = tmp_path / "weights"  # the occupancy checker only: two packages (the grasp networks' four take a minute more)
    weights.mkdir()
    shutil.copy(bundled_weights(OCCUPANCY_WEIGHTS), weights)
    out = tmp_path / "packages"
    assert main(["--out", str(out), "--weights", str(weights)]) == 0
    packages = sorted(p.name for p in out.glob("*.pt2"))
    assert len(packages) == 2 and all(name.endswith(f"_{PORTABLE_TARGET}.pt2") for name in packages), packages
    assert {n.split("_")[1] for n in packages} == {"decoder", "encoder"}
    assert all(p.stat().st_mode & stat.S_IROTH for p in out.iterdir())  # the image's server runs as another user
    printed = capsys.readouterr().out
    assert "occupancy: " in printed and "decoder: compiled" in printed and "2 packages" in printed
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    assert main(["--out", str(out), "--weights", str(weights)]) == 0  # nothing to compile again
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before


def test_portable_packages_are_refused_by_name_on_another_architecture(tmp_path, monkeypatch, capsys):
    import gacgn.nets.runtime as runtime

    monkeypatch.setattr(runtime.platform, "machine", lambda: "aarch64")
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path / "packages")])
    err = capsys.readouterr().err
    assert "aarch64" in err and "--native compiles for this CPU" in err
    assert not (tmp_path / "packages").exists() or not list((tmp_path / "packages").glob("*.pt2"))
