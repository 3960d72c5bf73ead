# The whole set-up on a fresh machine is `make demo` or `make test`.
# torch is installed first and pinned: a plain `torch` requirement pulls a multi-GB CUDA build.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
OUT    ?= runs

.PHONY: install demo test check test-integration lint format bench chromium tmux clean

$(STAMP): pyproject.toml constraints.txt
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q torch==2.13.0
	$(PY) -m pip install -q -c constraints.txt -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/rig session --mock --demo-stop --experiments 2 --duration 10 --out $(OUT) --truth $(OUT)/truth-demo.h5 --plot --display

lint: $(STAMP)
	$(VENV)/bin/ruff check .
	$(VENV)/bin/ruff format --check .

format: $(STAMP)
	$(VENV)/bin/ruff format .
	$(VENV)/bin/ruff check --fix .

# The display test drives Debian's headless Chromium; install it when missing (root on CI and dev machines).
chromium:
	@command -v chromium >/dev/null 2>&1 || { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q chromium; }

# The `rig jog` test types into the terminal UI through tmux; likewise installed when missing.
tmux:
	@command -v tmux >/dev/null 2>&1 || { apt-get update -q && DEBIAN_FRONTEND=noninteractive apt-get install -y -q tmux; }

test: $(STAMP) lint chromium tmux
	$(VENV)/bin/python -m pytest -q

# The tiers (docs/testing.md): tests/conftest.py marks every test that starts a process or a
# session (integration), drives Chromium (browser) or trains or exports a model (training).
# `make check` is the rest (its budget: 3 minutes); `make test-integration` is what it leaves out.
# `make test` above runs everything, serially, after the lint.
FAST_TIER := not integration and not browser and not training

# The fast tier takes ~4 CPU-minutes, so it runs on 2 workers (pytest-xdist, a file per worker
# so module fixtures run once); its timing tests then run alone, not beside the other worker.
check: $(STAMP)
	@rc=0; \
	$(VENV)/bin/python -m pytest -q -n 2 --dist loadfile -m "($(FAST_TIER)) and not timing" || rc=$$?; \
	$(VENV)/bin/python -m pytest -q -m "($(FAST_TIER)) and timing" || rc=$$?; \
	exit $$rc

test-integration: $(STAMP) chromium tmux
	$(VENV)/bin/python -m pytest -q -m "not ($(FAST_TIER))"

bench: $(STAMP)
	$(VENV)/bin/rig bench all --write

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
