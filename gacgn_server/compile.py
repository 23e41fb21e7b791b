"""`gacgn-compile`: compile the networks the server runs into a folder of packages, ahead of its starts.

The server compiles its networks with AOTInductor at its first start where a C++ compiler is found (about two
minutes on 2 cores, gacgn.nets.runtime) and runs them eager where none is. A container image has no compiler in its
final stage, so its build stage runs this command: the packages are compiled for gacgn.nets.runtime.PORTABLE_TARGET
(any x86-64 CPU with AVX2; `--native` compiles for this CPU only), made readable by every user, and the image's
server loads them from the folder ($GACGN_CACHE_DIR) at every start without writing to it.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import pathlib
import sys
import time
import warnings

from gacgn_server.config import ENV_PREFIX


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="gacgn-compile", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=pathlib.Path, required=True,
                        help="folder of the packages (the server's GACGN_CACHE_DIR); packages already there are kept")
    parser.add_argument("--weights", default="", help="folder of model weights (default: bundled), as gacgn-server's --weights")
    parser.add_argument("--native", action="store_true",
                        help="compile for this CPU (its -march=native and vector width) instead of the portable target")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message=".*LeafSpec.*", category=FutureWarning)  # torch.export's, once per layer
    os.environ[ENV_PREFIX + "CACHE_DIR"] = str(args.out.resolve())  # where gacgn.nets.runtime.cache_dir() looks

    from gacgn.nets.runtime import portable_packages
    from gacgn.planning.backends import default_registry

    t0 = time.perf_counter()
    with contextlib.ExitStack() as build:
        if not args.native:
            try:
                build.enter_context(portable_packages())
            except ValueError as e:  # not an x86-64 CPU
                parser.error(f"{e}; --native compiles for this CPU")
        registry = default_registry(weights_dir=args.weights, runtime="compiled")
    for path in args.out.iterdir():  # packages are written private to their writer; the server may run as another user
        if path.is_file():
            path.chmod(0o644)
    described = [f"{name}: {b.description}" for name, b in registry.backends.items()]
    described += [f"{name}: {c.description}" for name, c in registry.checkers.items()]
    packages = sorted(p for p in args.out.glob("*.pt2"))
    print("\n".join(described))
    print(f"{len(packages)} packages in {args.out} ({sum(p.stat().st_size for p in args.out.iterdir()) / 1e6:.1f} MB), "
          f"{time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
