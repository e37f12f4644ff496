# Two entry points for people: `make demo` (the main job) and `make test`.
PYTHON ?= python3
VENV ?= .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: install demo test test-fast lint bench bundle clean fuzz

$(STAMP): pyproject.toml
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	# CPU build that lies on disk; any other torch spec downloads a multi-GB CUDA build.
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -e '.[all]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/vertiakd demo

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .
	$(VENV)/bin/mypy
	$(VENV)/bin/lint-imports

# pytest exits 5 when it collected nothing: that is a failure, said plainly.
test: $(STAMP) lint
	$(PY) -m pytest -q; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "pytest collected no tests" >&2; exit 1; fi; exit $$rc

# The fast tier for the edit-test loop: no multi-process (system) and no slow test (each over about a
# second here, or a module whose fixtures train or collect). `make test` stays the one full command.
# The tiny test library is copied from .pytest_cache while sim/ and vertiakd/ are unchanged (tests/tiny.py).
test-fast: $(STAMP)
	$(PY) -m pytest -q -m "not slow and not system"

bench: $(STAMP)
	$(PY) -m bench

# Schemathesis against the server's OpenAPI with an admin and a vehicle key (issue 29): a live server on
# loopback over a throwaway registry; writes bench/results/fuzz.json, fails on any 5xx or violation.
FUZZ_STAMP := $(VENV)/.installed-fuzz
$(FUZZ_STAMP): $(STAMP) pyproject.toml
	$(PY) -m pip install -q -e '.[fuzz]'
	touch $(FUZZ_STAMP)

fuzz: $(FUZZ_STAMP)
	OMP_NUM_THREADS=1 $(PY) -m bench.fuzz_api

# Rebuild the committed quick library from scratch on this simulator: collection, every training stage.
# One torch thread: on a shared 2-core machine OpenMP threads stall each other.
bundle: $(STAMP)
	rm -rf runs/quick
	OMP_NUM_THREADS=1 $(VENV)/bin/vertiakd train --preset quick --seed 0 --data runs/quick/data --out runs/quick
	rm -rf bundles/quick && cp -r runs/quick/bundle bundles/quick

clean:
	rm -rf $(VENV) runs
