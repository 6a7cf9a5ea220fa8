# Two entry points for a fresh machine: `make demo` (the main job) and `make test` (the test suite).
# Both create the virtualenv with Python 3.12 (LeRobot 0.6.1 needs it) if it is missing.

VENV ?= .venv
# The first interpreter that really is Python 3.12: a bare `python3.12` may be a pyenv shim that fails.
PYTHON312 ?= $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do \
	$$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1 && { echo $$p; break; }; done)
PY := $(VENV)/bin/python
STAMP := $(VENV)/.installed
PYTEST_ARGS ?=

.PHONY: demo test test-quick install clean

$(STAMP): pyproject.toml
	@test -n "$(PYTHON312)" || { echo "Python 3.12 not found (LeRobot 0.6.1 needs it); set PYTHON312=/path/to/python3.12"; exit 1; }
	test -x $(PY) || $(PYTHON312) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	touch $(STAMP)

install: $(STAMP)

# The main job: scripted-expert demos -> lerobot-train onestep_flow -> evaluate at 1 and 10 NFE.
demo: $(STAMP)
	HF_HUB_OFFLINE=1 $(VENV)/bin/lerobot-onestep demo

# The whole suite, slow end-to-end tests included (CI runs exactly this).
test: $(STAMP)
	HF_HUB_OFFLINE=1 $(PY) -m pytest -q $(PYTEST_ARGS)

# The quick subset: everything but the end-to-end CLI runs.
test-quick: $(STAMP)
	HF_HUB_OFFLINE=1 $(PY) -m pytest -q -m "not slow" $(PYTEST_ARGS)

clean:
	rm -rf $(VENV) outputs
