# `make test` and `make demo` create .venv when it is missing and install everything first.
#
# The dev loop (CI, .ci/run, runs lint, typecheck and test):
#   make lint        ruff check, ruff format --check, import-linter's layer contracts
#   make typecheck   mypy, with the files and strictness of [tool.mypy] in pyproject.toml
#   make test-fast   every test but the @pytest.mark.slow ones (detector training, Ray, the sentence encoder)
#   make test        the whole suite
#
# The core profile: te-label's core (foundation, io, lift, size-prior depth, pipeline, aggregation,
# consumers without torch) installed without the models/pointcloud/readers/ray extras, for a fast
# loop; the tests that need an extra skip, saying which:
#   make test-fast VENV=/tmp/core-venv PROFILE=core
# (PROFILE=core makes the environment with TE_LABEL_PROFILE=core scripts/setup_env.sh, i.e.
# `pip install -e '.[dev]'`; a venv made that way by hand works too.)
VENV ?= .venv
PROFILE ?= full
PY := $(VENV)/bin/python
STAMP := $(VENV)/.te-label-installed$(if $(filter core,$(PROFILE)),-core,)
PYTEST_ARGS ?=

.PHONY: test test-fast lint typecheck demo env schemas clean bench bench-run bench-lift bench-detect bench-cluster bench-gpu bench-aggregate quality

$(STAMP): pyproject.toml constraints.txt scripts/setup_env.sh
	TE_LABEL_PROFILE=$(PROFILE) bash scripts/setup_env.sh $(VENV)
	touch $(STAMP)

env: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -ra $(PYTEST_ARGS)

# test-fast runs its tests in FAST_WORKERS processes (pytest-xdist; 2 = this project's machines' cores)
FAST_WORKERS ?= 2
test-fast: $(STAMP)
	$(PY) -m pytest -q -ra -m "not slow" -n $(FAST_WORKERS) $(PYTEST_ARGS)

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/lint-imports

typecheck: $(STAMP)
	$(PY) -m mypy

demo: $(STAMP)
	VENV=$(VENV) bash scripts/demo.sh

schemas: $(STAMP)
	$(VENV)/bin/te-label schema schemas

# lift throughput against a plain per-box reference (not part of `make test`); JSON in bench_out/
bench-lift: $(STAMP)
	$(PY) benchmarks/bench_lift.py --json bench_out/bench_lift.json

# detect throughput: pipelined stage vs a bare model.predict loop (not part of `make test`); JSON in bench_out/
bench-detect: $(STAMP)
	$(PY) benchmarks/bench_detect.py --letterbox-ab --json bench_out/bench_detect.json

# reliability suite: the probe of issue 19 replayed (bad inputs, reruns, concurrent runs, corrupt shards, full disk)
.PHONY: test-reliability
test-reliability: $(STAMP)
	$(PY) -m pytest -q -ra tests/test_reliability.py tests/test_reliability_adapters.py tests/test_image_check.py

# aggregation of one scene of 1,000,000 elements (in one frame; over 2,000 steps): time and peak RSS; JSON in bench_out/
bench-aggregate: $(STAMP)
	$(PY) benchmarks/bench_aggregate.py --elements 1000000 --json bench_out/bench_aggregate.json
	$(PY) benchmarks/bench_aggregate.py --elements 500 --steps 2000 --long-log --json bench_out/bench_aggregate_long_log.json

# lidar-cluster's DBSCAN: the own (scipy) one vs open3d's cluster_dbscan, same clusters and speed; JSON in bench_out/
bench-cluster: $(STAMP)
	$(PY) benchmarks/bench_cluster.py --json bench_out/bench_cluster.json

# the model path on a GPU: batched detect -> depth -> lift vs a bare sequential loop (skips without CUDA); JSON in bench_out/
bench-gpu: $(STAMP)
	$(PY) benchmarks/bench_gpu.py --json bench_out/bench_gpu.json

clean:
	rm -rf demo_out .pytest_cache

# end-to-end: `te-label lift` with 1 and 2 workers vs a plain sequential loop, peak RSS at 200 / 2,000 frames
bench-run: $(STAMP)
	$(PY) benchmarks/bench_run.py --frames 2000 --rss-frames 200,2000 --repeat 2 --out bench_out/run

# label quality on a fresh realistic sample (seed 30 x 800 frames, resumable under quality_out/; ~3 minutes):
# robust against the reference and lidar-median rules, tails per group, calibration of the 90% bound
quality: $(STAMP)
	$(PY) scripts/quality_report.py quality_out --seeds 30 --frames 800 --json quality_out/report.json --markdown quality_out/report.md

# every benchmark (minutes; not part of `make test`)
bench: bench-run bench-lift bench-detect
