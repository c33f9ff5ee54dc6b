# `make test` and `make demo` create .venv when it is missing and install everything first.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.te-label-installed

.PHONY: test demo env schemas clean bench-lift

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

clean:
	rm -rf demo_out .pytest_cache
