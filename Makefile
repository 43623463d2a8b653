# Two commands do everything on a fresh machine (both create or reuse .venv/):
#   make demo   set up, then run the main job on the embedded default
#   make test   set up (incl. system test tools), then run the whole test suite
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed

.PHONY: demo demo-live test system-deps lint bench mutants lock

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -c constraints.txt -e '.[all,intel]' --group dev
	touch $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/cpi-cl demo --service

# the live variant: a simulated acquisition, previews refreshed block by block (prints the page)
demo-live: $(STAMP)
	$(VENV)/bin/cpi-cl demo --live --hold 60

system-deps:
	@bash .ci/system-deps.sh

test: $(STAMP) system-deps
	@$(PY) -m pytest; rc=$$?; if [ $$rc -eq 5 ]; then echo "pytest: no tests collected"; exit 0; fi; exit $$rc

lint: $(STAMP)
	$(VENV)/bin/ruff check .

bench: $(STAMP)
	$(PY) benchmarks/run.py

# One-line mutants of the numerical core and the service store, each run against its fast test
# subset in a private copy of HEAD (not part of `make test`; ~15 min on 2 cores). MUTANTS_ARGS:
# e.g. --max 20, --worktree, --files server/tus.py, --list.
mutants: $(STAMP)
	$(PY) tools/mutants.py $(MUTANTS_ARGS)

# constraints.txt: the versions make and CI install, refreshed from a fresh unconstrained install
# (then run make test before committing it); pinned for this Python's version only
lock:
	rm -rf .lock-venv && $(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install --quiet --upgrade pip
	.lock-venv/bin/python -m pip install --quiet '.[all,intel]' --group dev
	v=$$($(PYTHON) -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")'); \
	{ echo "# Versions that make and CI install (pip -c): the set the test suite last passed with, on CPython $$v"; \
	  echo "# (lines for other Pythons apply nothing: pip then resolves as pyproject.toml allows)."; \
	  echo "# Refresh: make lock (a fresh venv, unconstrained install, pip freeze), then make test."; \
	  .lock-venv/bin/python -m pip freeze --exclude-editable | grep -v '^cpi-cl' \
	    | sed "s/$$/ ; python_version == \"$$v\"/"; } > constraints.txt
	rm -rf .lock-venv
