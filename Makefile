# The whole set-up on a fresh machine is `make demo` or `make test`.
# torch is installed first and pinned: a plain `torch` requirement pulls a multi-GB CUDA build.
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
OUT    ?= runs

.PHONY: install demo test lint format bench chromium clean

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

test: $(STAMP) lint chromium
	$(VENV)/bin/python -m pytest -q

bench: $(STAMP)
	$(VENV)/bin/rig bench all --write

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache
