# Two entry points for a fresh machine: `make demo` (the main job) and `make test`.
# Both create the project-local virtual environment .venv on first use; re-running is a no-op.
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed-$(shell cksum pyproject.toml | cut -d' ' -f1)

.PHONY: demo test lint bench install

$(STAMP): pyproject.toml
	@test -x $(VENV)/bin/python || $(PY) -m venv $(VENV)
	$(VENV)/bin/pip install -q --upgrade pip
	$(VENV)/bin/pip install -q -e '.[test]'
	@rm -f $(VENV)/.installed-*; touch $@

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/teleop demo

# Two pytest workers, each running whole test files (module fixtures such as the lockstep matrix run
# once): most tests wait on real time (browsers, containers, restarts), so two of them share the
# 2 cores here; serial, the suite took 937 s where two workers took 620 s (docs/testing.md).
PYTEST_WORKERS ?= 2

test: $(STAMP)
	bash scripts/system-deps.sh
	$(VENV)/bin/ruff check .
	$(VENV)/bin/pytest -n $(PYTEST_WORKERS) --dist loadfile

bench: $(STAMP)
	$(VENV)/bin/python bench/realtime_factor.py
	$(VENV)/bin/python bench/services_cpu.py
