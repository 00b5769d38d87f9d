# Two commands do all set-up on a fresh machine:
#   make demo   — build .venv, install, run the built-in demo
#   make test   — build .venv, install with test extras, lint, type-check, run the whole test suite
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: demo test fuzz bench lint clean docs deps soak

$(STAMP): pyproject.toml
	@$(PYTHON) -c 'import sys; sys.exit(0 if sys.version_info >= (3, 11) else "Python 3.11+ is needed (set PYTHON=...)")'
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install --quiet --upgrade pip
	$(BIN)/pip install --quiet -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/stream-filter demo

lint: $(STAMP)
	$(BIN)/ruff check stream_filter protocols tests bench
	$(BIN)/mypy
	@if [ -x $(BIN)/hadolint ]; then $(BIN)/hadolint Dockerfile; fi

# what the tests need from the system: a Mosquitto binary (the tests start private brokers) and Debian's
# chromium (the operator-page tests drive it headless); apt-get as root, or through sudo
SUDO := $(shell [ "$$(id -u)" = 0 ] || echo sudo)
deps:
	@need=""; \
	command -v mosquitto >/dev/null 2>&1 || [ -x /usr/sbin/mosquitto ] || need="$$need mosquitto"; \
	command -v chromium >/dev/null 2>&1 || need="$$need chromium"; \
	if [ -n "$$need" ]; then echo "installing$$need"; \
	    ($(SUDO) apt-get update -qq && DEBIAN_FRONTEND=noninteractive $(SUDO) apt-get install -y -qq $$need) >/dev/null; fi

test: lint deps
	$(BIN)/pytest

# 10 minutes: 8 performers and 4 subscribers; memory slope and frames in = frames out (not part of make test)
soak: $(STAMP)
	$(BIN)/python tests/soak.py --minutes 10

# every decoder under hypothesis for many more examples than `make test` runs (tests/conftest.py's `fuzz`
# profile); --hypothesis-show-statistics prints examples and run time per property
fuzz: $(STAMP)
	HYPOTHESIS_PROFILE=fuzz $(BIN)/pytest tests/test_fuzz.py --timeout=1800 -q \
	    --hypothesis-show-statistics

bench: $(STAMP)
	$(BIN)/stream-filter bench --json bench-results.json

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache .hypothesis

# regenerate the generated blocks of the docs (the tests fail when they drift) and the filmstrips (PNG, with
# the docs extra: matplotlib)
docs: $(STAMP)
	@$(BIN)/python -c 'import matplotlib' 2>/dev/null || $(BIN)/pip install --quiet -e '.[docs]'
	$(BIN)/python -m stream_filter.docgen.parameters --write docs/FILTERS.md
	$(BIN)/python -m stream_filter.docgen.quality --write docs/QUALITY.md
	$(BIN)/python -m stream_filter.docgen.filmstrip --write docs/filmstrips
