# colonypick: the two commands of the quick start, and the set-up they share.
#   make demo   set up (once) and run the simulated demo
#   make test   set up (once) and run every test
# Set-up installs the Debian packages (with sudo when not root), a venv in .venv and the project.

SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
APT_PACKAGES := gcc-avr avr-libc arduino-core-avr simavr libsimavr-dev libelf-dev pkg-config make gcc libc6-dev openssl iproute2 tmux chromium
# the peer counter bench/vision.py measures ours against (`make bench-vision` only, not the tests)
APT_BENCH := opencfu
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
STAMP := $(VENV)/.installed

.PHONY: setup apt demo test test-slow lint bench bench-vision mutants clean

setup: $(STAMP)

apt:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
		echo "installing Debian packages:$$missing"; \
		$(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq $$missing; \
	fi

$(STAMP): pyproject.toml constraints.txt
	@$(MAKE) --no-print-directory apt
	@[ -x $(BIN)/python ] || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	# constraints.txt pins torch to the CPU build (pyproject.toml names a range); -e keeps the
	# checkout live.
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[dev]'
	@touch $(STAMP)

demo: setup
	$(BIN)/colonypick demo

test: setup
	$(BIN)/python -m pytest -q

test-slow: setup
	# the few long tests whose path CI covers another way (the demo: .ci/wheel-demo)
	$(BIN)/python -m pytest -q -m slow

lint: setup
	# ruff, and mypy over the installed layout (tests/common/test_lint.py builds it)
	$(BIN)/python -m pytest -q tests/common/test_lint.py

bench: setup
	$(BIN)/python bench/bus.py

# the vision figures on the real plates, OpenCFU 4.0 beside ours (docs/benchmarks.md, Vision)
bench-vision: setup
	@dpkg -s $(APT_BENCH) >/dev/null 2>&1 || { $(SUDO) apt-get update -qq && \
		DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq $(APT_BENCH); }
	$(BIN)/python bench/vision.py --only-real --opencfu-modes inv --opencfu-scale 0.25

# mutation testing of the safety code (cosmic-ray, the `mutants` extra) and the firmware's checks,
# in temporary copies of the checkout; the last stdout line is the JSON summary (tools/mutants/)
mutants: setup
	@$(BIN)/python -c 'import cosmic_ray' 2>/dev/null || \
		$(BIN)/python -m pip install -q -c constraints.txt -e '.[mutants]'
	$(BIN)/python tools/mutants/run.py

clean:
	rm -rf $(VENV) build firmware/build runs .pytest_cache .mypy_cache .ruff_cache
