# `make test` and `make demo` create .venv when it is missing and install everything first.
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.te-label-installed

.PHONY: test demo env schemas clean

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

clean:
	rm -rf demo_out .pytest_cache
