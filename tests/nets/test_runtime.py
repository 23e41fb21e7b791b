"""The networks' runtimes (gacgn.nets.runtime): the projected and the compiled occupancy decoder give the eager
decoder's occupancies, and the compiled grasp encoder the eager encoder's features, on the bundled weights; a
compiled package is cached and reused, and a failed compile is an error when asked for and a logged fall back to
eager under auto."""

from __future__ import annotations

import logging

import numpy as np
import pytest
import torch

from gacgn.nets.runtime import (
    COMPILE_LOCK,
    CompiledDecoder,
    EagerDecoder,
    ProjectedDecoder,
    device_name,
    make_decoder,
    project_planes,
    resolve_device,
)
from gacgn.nets.weights import bundled_weights, load_occupancy_network, sha256_of
from gacgn.planning.backends import OCCUPANCY_WEIGHTS


@pytest.fixture(scope="module")
def bundled():
    path = bundled_weights(OCCUPANCY_WEIGHTS)
    model, _ = load_occupancy_network(path)
    rng = np.random.default_rng(0)
    with torch.inference_mode():
        planes = model.encode(torch.from_numpy(rng.uniform(-0.8, 0.8, (1, 4000, 3)).astype(np.float32)))
    queries = rng.uniform(-1.1, 1.1, (5000, 3)).astype(np.float32)  # some outside the cube: the border clamp
    return model, sha256_of(path), planes, queries


@pytest.fixture(scope="module")
def grasp_input():
    """The bundled grasp model and a real input of it: the learned backend's prepare on a synthetic scene."""
    from gacgn.data import synthetic
    from gacgn.planning.learned import LearnedGraspGenerator
    from gacgn.planning.planner import Scene

    generator = LearnedGraspGenerator(bundled_weights("gacgn_grasp"), runtime="eager")
    sc = synthetic.table_scene(seed=0, resolution=(120, 90))
    net_input = generator.prepare(Scene(sc.points_world, sc.T_world_camera[:3, 3], sc.mask(0)), np.random.default_rng(0))
    return generator._model, net_input


@pytest.fixture(scope="module")
def compiled(bundled):
    model, sha, _, _ = bundled
    return CompiledDecoder(model, sha)  # the cache the server and the rest of the suite use: compiled once per machine


def test_the_projected_decoder_is_the_eager_decoder(bundled):
    model, _, planes, queries = bundled
    eager = EagerDecoder(model)
    expected = eager.occupancy(eager.prepare(planes), queries)
    with torch.inference_mode():
        projected = ProjectedDecoder(model).eval()(project_planes(model, planes), torch.from_numpy(queries)).numpy()
    np.testing.assert_allclose(projected, expected, atol=1e-5)


def test_the_compiled_decoder_is_the_eager_decoder_for_any_number_of_queries(bundled, compiled):
    model, _, planes, queries = bundled
    eager = EagerDecoder(model)
    prepared = compiled.prepare(planes)
    for n in (0, 1, 2, 37, len(queries)):
        expected = eager.occupancy(eager.prepare(planes), queries[:n])
        got = compiled.occupancy(prepared, queries[:n])
        assert got.shape == (n,) and got.dtype == np.float32
        np.testing.assert_allclose(got, expected, atol=1e-5)


def test_a_compiled_package_is_reused_and_a_failed_compile_is_reported(bundled, compiled, monkeypatch, caplog, tmp_path):
    model, sha, planes, queries = bundled
    def refuse(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", refuse)
    again = make_decoder(model, "compiled", sha, compiled.path.parent)  # the cached package: nothing to compile
    assert again.name == "compiled" and again.path == compiled.path
    np.testing.assert_allclose(again.occupancy(again.prepare(planes), queries[:50]),
                               compiled.occupancy(compiled.prepare(planes), queries[:50]))
    folder = tmp_path / "cache"  # nothing compiled here
    with pytest.raises(RuntimeError, match="could not compile the occupancy decoder.*no C.. compiler"):
        make_decoder(model, "compiled", sha, folder)
    with caplog.at_level(logging.WARNING, logger="gacgn.nets.runtime"):
        fallback = make_decoder(model, "auto", sha, folder)
    assert fallback.name == "eager" and "no C++ compiler" in caplog.text
    assert not [p for p in folder.glob("*") if p.name != COMPILE_LOCK]  # the failed compile left nothing behind
    with pytest.raises(ValueError, match="'fast'"):
        make_decoder(model, "fast", sha)


def test_the_compiled_grasp_encoder_is_the_eager_encoder(grasp_input):
    """On a real input of the bundled model (the learned backend's prepare on a synthetic scene); another shape (two
    scenes in one batch) runs eager."""
    from gacgn.nets.runtime import CompiledEncoder, EagerEncoder, make_encoder

    model, net_input = grasp_input
    compiled = make_encoder(model, "compiled", sha256_of(bundled_weights("gacgn_grasp")))
    assert isinstance(compiled, CompiledEncoder)
    xyz = torch.from_numpy(net_input.xyz)[None]
    with torch.inference_mode():
        expected = EagerEncoder(model).encode(xyz, net_input.grouping)
        got = compiled.encode(xyz, net_input.grouping)
        for e, g in zip(expected, got, strict=True):
            assert e.shape == g.shape
            np.testing.assert_allclose(g.numpy(), e.numpy(), atol=1e-4)
        two = type(net_input.grouping)([torch.cat([c, c]) for c in net_input.grouping.centres],
                                       [torch.cat([g, g]) for g in net_input.grouping.groups])
        batch = compiled.encode(torch.cat([xyz, xyz]), two)  # not the compiled shape: eager, the same features twice
        np.testing.assert_allclose(batch[1][1].numpy(), expected[1][0].numpy(), atol=1e-4)


def test_the_device_is_resolved_or_refused_by_name():
    assert resolve_device("cpu") == "cpu"
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="device 'tpu': expected one of auto, cpu, cuda"):
        resolve_device("tpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="device 'cuda': torch sees no CUDA device"):
            resolve_device("cuda")


def test_the_registry_names_its_device():
    from gacgn.planning.backends import default_registry

    registry = default_registry(runtime="eager", device="cpu")
    assert "(encoder: eager, heads: eager on cpu; up to 768 prediction points on the target)" in registry.backend("gacgn").description
    assert "(encoder: eager, decoder: eager on cpu)" in registry.checker("occupancy").description


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_on_a_cuda_device_the_networks_answer_as_on_the_cpu(table_scene):
    from gacgn.core.grippers import PRESETS
    from gacgn.planning.backends import default_registry
    from gacgn.planning.planner import PlanOptions, Scene, plan_grasps

    scene = Scene.create(table_scene.points_world, table_scene.mask(0), table_scene.T_world_camera[:3, 3])
    plans = []
    for device in ("cpu", "cuda"):
        registry = default_registry(runtime="eager", device=device)
        assert f"on {device_name(device)}" in registry.checker("occupancy").description
        plans.append(plan_grasps(scene, np.eye(4), PRESETS["panda"], registry.backend("gacgn"), registry.checker("occupancy"),
                                 PlanOptions(max_grasps=10)))
    cpu, cuda = plans
    assert len(cpu.grasps) > 0 and abs(len(cpu.grasps) - len(cuda.grasps)) <= 2
    np.testing.assert_allclose(cuda.grasps.scores[:3], cpu.grasps.scores[:3], atol=1e-3)


def test_a_package_run_through_its_c_interface_answers_as_torchs_loader(bundled, compiled):
    """ReleasedPackage (the interpreter lock released for the call) gives the outputs of torch's own loader bit for bit,
    from several threads at once, and refuses a wrong number of inputs by name."""
    from concurrent.futures import ThreadPoolExecutor

    from torch._inductor.package import load_package

    from gacgn.nets.runtime import ReleasedPackage

    model, _, planes, queries = bundled
    prepared = compiled.prepare(planes)
    q = torch.from_numpy(queries)
    with torch.inference_mode():
        expected = load_package(str(compiled.path))(prepared, q).numpy()
    released = ReleasedPackage(compiled.path, runners=2)
    assert released.library_path.exists() and (released.inputs, released.outputs) == (2, 1)
    with ThreadPoolExecutor(3) as pool:
        outs = list(pool.map(lambda _: released(prepared, q)[0].numpy(), range(6)))
    assert all(np.array_equal(out, expected) for out in outs)
    with pytest.raises(ValueError, match="takes 2 tensors, got 1"):
        released(prepared)


def test_the_compiled_occupancy_encoder_is_the_eager_encoder_for_any_cloud_size(bundled):
    """The checker's 10,000 input points, fewer (padded with repeats of the cloud's own points: the same planes as the
    eager encoder on the cloud as it is), one point, and more than it was compiled for (eager)."""
    from gacgn.nets.runtime import CompiledSceneEncoder, EagerSceneEncoder, make_scene_encoder

    model, sha, _, _ = bundled
    compiled = make_scene_encoder(model, 10_000, "compiled", sha)  # the cache the checker uses
    assert isinstance(compiled, CompiledSceneEncoder)
    eager = EagerSceneEncoder(model)
    rng = np.random.default_rng(1)
    for n in (10_000, 3_333, 1, 12_000):
        points = torch.from_numpy(rng.uniform(-0.9, 0.9, (1, n, 3)).astype(np.float32))
        expected, got = eager.encode(points), compiled.encode(points)
        assert got.shape == expected.shape == (3 * model.config.resolution ** 2, model.config.channels)
        np.testing.assert_allclose(got.numpy(), expected.numpy(), atol=1e-5)
    assert make_scene_encoder(model, 0, "auto", sha).name == "eager"  # clouds of any size: eager


def test_the_compiled_grasp_heads_are_the_eager_heads(grasp_input):
    """On a real input of the bundled model: the heads' outputs for the selected prediction points within 1e-4 of eager,
    for several counts of selected points (the export's dynamic dimension), and eager below 2."""
    from gacgn.nets.runtime import CompiledHeads, make_heads

    model, net_input = grasp_input
    heads = make_heads(model, "compiled", sha256_of(bundled_weights("gacgn_grasp")))
    assert isinstance(heads, CompiledHeads)
    x = torch.from_numpy(net_input.xyz)[None]
    with torch.inference_mode():
        contacts, feat = model.encode(x, net_input.grouping)
        one = model.stage_one(feat)
        for n in (1, 2, 37, len(net_input.on_target)):
            sel = net_input.on_target[:n]
            select = torch.from_numpy(sel)[None]
            axis = torch.nn.functional.normalize(one[0, sel, 1:4], dim=1)[None]
            expected = model.grasp_heads(x, contacts, feat, axis, select, trees=[net_input.tree])
            got = model.grasp_heads(x, contacts, feat, axis, select, trees=[net_input.tree], stage_two=heads)
            assert set(got) == set(expected)
            for key in expected:
                np.testing.assert_allclose(got[key].numpy(), expected[key].numpy(), atol=1e-4, err_msg=key)


def test_a_folders_package_for_this_cpu_comes_before_its_portable_one(tmp_path, monkeypatch):
    """package_path: this CPU's package where the folder has it, else a portable one where this CPU runs it, else the
    name of this CPU's package (to compile); within portable_packages() always the portable name."""
    import gacgn.nets.runtime as runtime

    stem = "net_0123"
    base = f"{stem}_torch{torch.__version__}"
    native = tmp_path / f"{base}_{torch.backends.cpu.get_cpu_capability()}.pt2"
    portable = tmp_path / f"{base}_{runtime.PORTABLE_TARGET}.pt2"
    monkeypatch.setattr(runtime, "runs_portable", lambda: True)
    assert runtime.package_path(tmp_path, stem) == native  # nothing there: compile for this CPU
    assert runtime.package_path(tmp_path, stem, portable=True) == portable
    portable.touch()
    assert runtime.package_path(tmp_path, stem) == portable
    monkeypatch.setattr(runtime, "runs_portable", lambda: False)  # a CPU without the portable target's instructions
    assert runtime.package_path(tmp_path, stem) == native
    monkeypatch.setattr(runtime, "runs_portable", lambda: True)
    native.touch()
    assert runtime.package_path(tmp_path, stem) == native


def test_a_cpu_runs_portable_packages_when_its_flags_have_every_instruction_they_use(tmp_path, monkeypatch):
    import gacgn.nets.runtime as runtime

    monkeypatch.setattr(runtime.platform, "machine", lambda: "x86_64")
    full, short = tmp_path / "full", tmp_path / "short"
    full.write_text("processor\t: 0\nflags\t\t: fpu sse2 " + " ".join(runtime.PORTABLE_FLAGS) + " sha_ni\n")
    short.write_text("processor\t: 0\nflags\t\t: fpu sse2 avx fma\n")  # an AVX CPU without AVX2
    assert runtime.runs_portable(full) and not runtime.runs_portable(short)
    assert not runtime.runs_portable(tmp_path / "missing")
    monkeypatch.setattr(runtime.platform, "machine", lambda: "aarch64")
    assert not runtime.runs_portable(full)
    with pytest.raises(ValueError, match="aarch64"):
        with runtime.portable_packages():
            pass


@pytest.mark.skipif(not __import__("gacgn.nets.runtime", fromlist=["runs_portable"]).runs_portable(),
                    reason="this CPU does not run the portable target's code")
def test_a_portable_package_is_compiled_for_the_portable_target_and_then_loaded_without_a_compiler(tmp_path, monkeypatch):
    """Within portable_packages() the compiler is asked for PORTABLE_TARGET and 256-bit vectors; afterwards a process
    without a compiler loads that package (the image's case) and it answers as the module does."""
    import gacgn.nets.runtime as runtime

    module = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.ReLU(), torch.nn.Linear(8, 2)).eval()
    x = torch.randn(5, 3)
    asked = []
    compile_ = torch._inductor.aoti_compile_and_package

    def spy(*args, **kwargs):
        asked.append((torch._inductor.config.cpp.march, torch._inductor.config.cpp.simdlen))
        return compile_(*args, **kwargs)

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", spy)
    with runtime.portable_packages():
        _, path = runtime.compiled_package(module, (x,), None, "tiny_net", tmp_path)
    assert asked == [(runtime.PORTABLE_TARGET, 256)] and path.name.endswith(f"_{runtime.PORTABLE_TARGET}.pt2")
    assert torch._inductor.config.cpp.march != runtime.PORTABLE_TARGET  # the settings end with the block

    def refuse(*args, **kwargs):
        raise RuntimeError("no C++ compiler")

    monkeypatch.setattr(torch._inductor, "aoti_compile_and_package", refuse)
    loaded, again = runtime.compiled_package(module, (x,), None, "tiny_net", tmp_path)
    assert again == path
    with torch.inference_mode():
        np.testing.assert_allclose(loaded(x)[0].numpy(), module(x).numpy(), atol=1e-6)
