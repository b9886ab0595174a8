# Two entry points on a fresh machine: `make demo` and `make test`.
PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed

.PHONY: demo test install bench clean check-debian

$(PY):
	$(PYTHON) -m venv $(VENV)

$(STAMP): pyproject.toml | $(PY)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e '.[test]'   # test = every role's extras + pytest
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/covfleet demo

test: $(STAMP)
	$(PY) -m pytest -q

bench: $(STAMP)
	$(PY) bench/planner_step.py

# The camera computer's Debian path (Debian's OpenCV/numpy in a venv with system site
# packages) on this machine; not part of `make test` (apt-get, a shapely build). deploy/README.md
check-debian:
	deploy/check-debian.sh

clean:
	rm -rf $(VENV) build *.egg-info
