VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
export PREFECT_SERVER_ANALYTICS_ENABLED := false
export DO_NOT_TRACK := 1

.PHONY: install demo test test-fast bench clean constraints

$(VENV)/.installed: pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install --quiet --upgrade pip
	# torch first and pinned: pip takes the CPU wheel that lies on this machine's disk
	$(PIP) install --quiet torch==2.13.0
	$(PIP) install --quiet -c constraints.txt -e '.[test]'
	touch $@

install: $(VENV)/.installed

demo: install
	$(VENV)/bin/harvest demo

test: install
	$(PY) -m pytest -q

# The minute after an edit: unit tests only, no model, no server, no browser (pyproject's markers).
test-fast: install
	$(PY) -m pytest -q -m "not slow and not model and not server and not browser"

bench: install
	$(VENV)/bin/harvest bench ps --json

# Refresh constraints.txt: resolve pyproject.toml's ranges afresh in a scratch venv and pin what it got
# (the project itself and pip left out, torch's +cpu label dropped so any torch 2.13.0 wheel satisfies it).
LOCK_VENV ?= /tmp/harvest-lock-venv
CONSTRAINTS ?= constraints.txt
constraints:
	rm -rf $(LOCK_VENV) && python3 -m venv $(LOCK_VENV)
	$(LOCK_VENV)/bin/pip install --quiet --upgrade pip
	$(LOCK_VENV)/bin/pip install --quiet torch==2.13.0
	$(LOCK_VENV)/bin/pip install --quiet -e '.[test]'
	{ sed -n '/^#/p' constraints.txt; \
	  $(LOCK_VENV)/bin/pip freeze --all --exclude-editable --exclude pip | sed -E 's/\+[[:alnum:].]+$$//'; } > $(CONSTRAINTS).new
	mv $(CONSTRAINTS).new $(CONSTRAINTS)
	rm -rf $(LOCK_VENV)

clean:
	rm -rf $(VENV) .pytest_cache
