# GACGN grasp-planning service. `make serve` and `make test` work on a fresh machine with Python 3.11.
PYTHON ?= python3.11
VENV ?= .venv
PY := $(VENV)/bin/python
PORT ?= 50051
STAMP := $(VENV)/.installed

.PHONY: venv serve test bench fuzz soak proto proto-lint lint image clean

venv: $(STAMP)

$(STAMP): requirements.txt pyproject.toml client/pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -r requirements.txt
	$(PY) -m pip install --quiet --no-deps -e ./client -e .
	touch $(STAMP)

serve: $(STAMP)
	$(VENV)/bin/gacgn-server --port $(PORT)

test: $(STAMP)
	$(PY) -m ruff check .
	$(VENV)/bin/hadolint Dockerfile
	$(PY) -m pytest -q

# The long fuzz: 20,000 decoded requests of each kind and 1,000 planned (make test runs 2,000 and 150).
fuzz: $(STAMP)
	GACGN_FUZZ=long $(PY) -m pytest -q tests/server/test_fuzz.py

# 8 clients on the default backend for 10 minutes: latency, throughput, errors, the server's memory.
soak: $(STAMP)
	$(PY) bench/soak.py --clients 8 --seconds 600 --out runs/bench/soak.json

bench: $(STAMP)
	$(PY) bench/bench_service.py --out runs/bench/service.json
	$(PY) bench/bench_processes.py --out runs/bench/processes.json
	$(PY) bench/bench_service.py --gripper panda_large --backend gacgn,geometric --repeats 6 --out runs/bench/service_panda_large.json
	$(PY) bench/bench_service.py --move 0,0,0 --backend gacgn,geometric --repeats 10 --out runs/bench/service_grasp_only.json
	$(PY) bench/bench_collision.py --out runs/bench/collision.json
	$(PY) bench/bench_runtime.py --out runs/bench/runtime.json
	$(PY) bench/bench_reach.py --out runs/bench/reach.json
	$(PY) bench/bench_many.py --out runs/bench/many.json
	$(PY) bench/many_bound.py --out runs/bench/many_bound.json
	$(PY) bench/bench_neighbours.py --out runs/bench/neighbours.json

proto: $(STAMP)
	$(PY) scripts/gen_proto.py

# buf lint and the breaking-change check against the released API (proto/released/gacgn-v1.binpb).
proto-lint:
	test -d node_modules || npm ci --no-audit --no-fund
	npx buf lint proto
	npx buf breaking proto --against proto/released/gacgn-v1.binpb

lint: $(STAMP)
	$(PY) -m ruff check .
	$(VENV)/bin/hadolint Dockerfile

# Build the gacgn-server image (podman, or docker), run it, wait for SERVING, get grasps from it, stop it.
image: $(STAMP)
	scripts/image_check.sh

clean:
	rm -rf $(VENV) .pytest_cache
