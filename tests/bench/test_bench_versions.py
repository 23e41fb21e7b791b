"""bench/bench_versions.py's checkouts: a commit's tree in a temporary worktree, removed afterwards."""

import subprocess
import sys

from gacgn.nets.weights import WEIGHTS_DIR


def test_a_checkout_is_the_commits_tree_and_goes_away():
    sys.path.insert(0, str(WEIGHTS_DIR.parents[1] / "bench"))
    import bench_versions

    head = subprocess.run(["git", "-C", str(bench_versions.REPO), "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    with bench_versions.checkout("HEAD") as (folder, commit):
        assert commit == head and folder != bench_versions.REPO
        assert (folder / "gacgn" / "planning" / "planner.py").is_file()
        listed = subprocess.run(["git", "-C", str(bench_versions.REPO), "worktree", "list"], capture_output=True, text=True, check=True).stdout
        assert str(folder) in listed
    assert not folder.exists()
    with bench_versions.checkout(None) as (folder, commit):
        assert folder == bench_versions.REPO and commit.startswith(head)
