# Two entry points on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test install bench clean check-debian check-deploy

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'   # test = every role's extras + pytest
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/covfleet demo

# the deploy tests (install.sh twice, the operator's page on namespaces: about 7 min) run in
# check-deploy, so make test stays within its 15 min on two cores
test: $(STAMP)
	$(PY) -m pytest -q -m "not deploy"

check-deploy: $(STAMP)
	$(PY) -m pytest -q -m deploy

bench: $(STAMP)
	$(PY) bench/planner_step.py

# The camera computer's Debian path (Debian's OpenCV/numpy in a venv with system site
# packages) on this machine; not part of `make test` (apt-get, a shapely build). deploy/README.md
check-debian:
	deploy/check-debian.sh

clean:
	rm -rf $(VENV) build *.egg-info
