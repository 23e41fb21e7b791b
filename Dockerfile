# GACGN grasp-planning server: `docker build -t gacgn-server .` then `docker run -p 50051:50051 gacgn-server`.
# Build arguments choose where wheels come from, so the same file builds anywhere:
#   PIP_INDEX_URL        the main index (default PyPI)
#   PIP_EXTRA_INDEX_URL  where CPU torch comes from (default the PyTorch CPU index; empty to skip it)
#   PIP_FIND_LINKS       a folder of local wheels mounted into the build (e.g. a CPU torch wheel)
ARG PYTHON_IMAGE=python:3.11-slim

FROM ${PYTHON_IMAGE} AS build
ARG PIP_INDEX_URL=https://pypi.org/simple
ARG PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu
ARG PIP_FIND_LINKS=
ENV PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PIP_INDEX_URL=${PIP_INDEX_URL} \
    PIP_EXTRA_INDEX_URL=${PIP_EXTRA_INDEX_URL} \
    PIP_FIND_LINKS=${PIP_FIND_LINKS}
# A C++ compiler for the wheels PyPI ships only as sources (fpsample); the final stage has none.
# hadolint ignore=DL3008
RUN apt-get update \
    && apt-get install -y --no-install-recommends g++ \
    && rm -rf /var/lib/apt/lists/*
RUN python -m venv /opt/venv && /opt/venv/bin/pip install --quiet pip==26.3
WORKDIR /src
# The tested pins (requirements.txt) constrain the server's own, smaller dependency set (pyproject.toml).
COPY requirements.txt pyproject.toml ./
COPY client ./client
COPY gacgn ./gacgn
COPY gacgn_server ./gacgn_server
COPY gacgn_sim_eval ./gacgn_sim_eval
# The check below also compiles numba's kernels (the observed-point test, the free-space cull) into NUMBA_CACHE_DIR,
# which the final stage gives to its user (numba caches only where it can write): a start loads them, not compiles
# (with a read-only root file system, as deploy/kubernetes runs it, each start compiles them, about 2 s).
ENV NUMBA_CACHE_DIR=/opt/numba-cache
RUN /opt/venv/bin/pip install --quiet --constraint requirements.txt ./client . \
    && /opt/venv/bin/python -c "import gacgn.planning.backends as b; r = b.default_registry(runtime='eager'); print('backends', sorted(r.backends), 'checkers', sorted(r.checkers))" \
    && /opt/venv/bin/python -c "import numpy as np; from gacgn.core.box_points import VoxelBuckets, count_in_boxes; from gacgn.core.pointcloud import DepthBuffer; p = np.random.default_rng(0).random((500, 3)); print('kernels', count_in_boxes(VoxelBuckets.create(p), np.eye(4)[None], np.array([[[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]]), np.zeros((1, 1))), DepthBuffer(p, np.array([0.5, 0.5, -1.0]), np.eye(3)).is_free(p).sum())"
# The networks compiled ahead of time by AOTInductor (`gacgn-compile`, about 90 s on 2 cores), for any x86-64 CPU
# with AVX2 (x86-64-v3): the final stage has no compiler and loads these packages at each start, without writing to
# their folder. Elsewhere (another architecture) the folder stays empty and the networks run eager.
RUN mkdir -p /opt/gacgn-packages \
    && if [ "$(uname -m)" = x86_64 ]; then /opt/venv/bin/gacgn-compile --out /opt/gacgn-packages; fi

FROM ${PYTHON_IMAGE}
LABEL org.opencontainers.image.title="gacgn-server" \
      org.opencontainers.image.description="Gripper-Aware GraspNet grasp planning over gRPC (CPU)"
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin gacgn
COPY --from=build /opt/venv /opt/venv
COPY --from=build --chown=10001:10001 /opt/numba-cache /opt/numba-cache
COPY --from=build /opt/gacgn-packages /opt/gacgn-packages
# Configuration: any GACGN_* variable of `gacgn-server --help` (GACGN_BACKEND, GACGN_COLLISION_CHECKER,
# GACGN_WORKERS, GACGN_PROCESSES, GACGN_THREADS, GACGN_MAX_POINTS, GACGN_LOG_LEVEL, ...): GACGN_PROCESSES=2 (the
# default) holds the models twice (about 1.6 GB), GACGN_PROCESSES=1 once; GACGN_THREADS caps torch's threads.
# The networks run from the packages compiled above (GACGN_RUNTIME=auto); on a CPU without AVX2, or with weights of
# your own (GACGN_WEIGHTS), there is no package for them and no compiler here, so they run eager, saying why in the log
# (GACGN_RUNTIME=eager skips the packages).
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    NUMBA_CACHE_DIR=/opt/numba-cache \
    GACGN_CACHE_DIR=/opt/gacgn-packages \
    GACGN_RUNTIME=auto \
    GACGN_HOST=0.0.0.0 \
    GACGN_PORT=50051 \
    OMP_NUM_THREADS=2
USER 10001
WORKDIR /home/gacgn
EXPOSE 50051
HEALTHCHECK --interval=15s --timeout=5s --start-period=60s --retries=3 CMD ["gacgn-healthcheck"]
ENTRYPOINT ["gacgn-server"]
