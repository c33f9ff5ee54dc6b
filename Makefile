# `make test` and `make demo` create .venv when it is missing and install everything first.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.te-label-installed

.PHONY: test demo env schemas clean bench bench-run bench-lift bench-detect bench-cluster bench-gpu

$(STAMP): pyproject.toml constraints.txt scripts/setup_env.sh
	bash scripts/setup_env.sh $(VENV)
	touch $(STAMP)

env: $(STAMP)

test: $(STAMP)
	$(PY) -m pytest -q -ra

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
	$(PY) -m pytest -q -ra tests/test_reliability.py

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
	$(PY) benchmarks/bench_run.py --frames 2000 --rss-frames 200,2000 --out bench_out/run

# every benchmark (minutes; not part of `make test`)
bench: bench-run bench-lift bench-detect
