# The front door: `make demo` and `make test` on a fresh machine, each setting up what it
# needs (a virtual environment in .venv with spn-viz and its extras; Debian's chromium for
# the browser tests) the first time.
#
# torch: pyproject pins torch>=2.4,<2.14. Where pip finds no CPU wheel locally it would pull
# the multi-GB CUDA build from PyPI; for the CPU build give its index:
#   make test PIP_EXTRA="--extra-index-url https://download.pytorch.org/whl/cpu"

PYTHON ?= python3
VENV ?= .venv
PIP_EXTRA ?=
BIN := $(VENV)/bin

.PHONY: demo test setup chromium

demo: setup
	$(BIN)/spn-viz demo

test: setup chromium
	$(BIN)/ruff check .
	$(BIN)/pytest

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --upgrade pip >/dev/null
	$(BIN)/pip install -e ".[dev,ray,onnx]" $(PIP_EXTRA)
	-$(BIN)/rerun analytics disable >/dev/null 2>&1
	touch $@

# Debian's chromium for the browser tests (Playwright drives /usr/bin/chromium); without
# it those tests are skipped, with a line saying so
chromium:
	@if [ ! -x /usr/bin/chromium ]; then \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null \
	    || echo "chromium could not be installed: the browser tests will be skipped"; \
	fi
