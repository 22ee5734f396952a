# The front door: `make demo` and `make test` on a fresh machine, each setting up what it
# needs (a virtual environment in .venv with spn-viz and its extras; Debian's chromium for
# the browser tests) the first time.
#
# torch: pyproject pins torch>=2.4,<2.14. On a machine without an NVIDIA GPU (no nvidia-smi)
# setup adds PyTorch's CPU index, so pip takes the CPU build (2.13.0+cpu sorts above PyPI's
# multi-GB CUDA 2.13.0) instead of pulling CUDA; where that index cannot be reached (an
# offline mirror) pip uses what it is configured with. TORCH_INDEX= turns this off, e.g.
#   make setup TORCH_INDEX=

PYTHON ?= python3
VENV ?= .venv
PIP_EXTRA ?=
CPU_INDEX := https://download.pytorch.org/whl/cpu
TORCH_INDEX ?= $(shell ! command -v nvidia-smi >/dev/null 2>&1 && \
  $(PYTHON) -c "import socket; socket.getaddrinfo('download.pytorch.org', 443)" >/dev/null 2>&1 \
  && echo $(CPU_INDEX))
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
	$(BIN)/pip install -e ".[dev,ray,onnx]" $(if $(TORCH_INDEX),--extra-index-url $(TORCH_INDEX)) $(PIP_EXTRA)
	-$(BIN)/rerun analytics disable >/dev/null 2>&1
	touch $@

# Debian's chromium for the browser tests (Playwright drives /usr/bin/chromium); without
# it those tests are skipped, with a line saying so
chromium:
	@if [ ! -x /usr/bin/chromium ]; then \
	  (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium) >/dev/null \
	    || echo "chromium could not be installed: the browser tests will be skipped"; \
	fi
