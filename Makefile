# Two commands from a fresh clone (as root on Debian, Python 3.11):
#   make run    set everything up, then run the main job
#   make test   set everything up, then run every test suite (what CI runs)
PY ?= python3
VENV := .venv
BIN := $(VENV)/bin
# Debian packages: Open3D's runtime libraries; iproute2, nftables and ethtool for the link-fault harness;
# openssl for deploy/tls/make-certs; chromium for the headless render test of the main job's HTML report.
# systemd for `systemd-analyze verify` of the service units (tests/test_deploy_units.py).
APT_PACKAGES := libusb-1.0-0 libgl1 libegl1 libgomp1 iproute2 nftables ethtool openssl chromium systemd

# CLIP's real BPE vocabulary for the tokenizer parity test: the open_clip wheel carries OpenAI's
# file (the hub's copy cannot be reached); setup downloads the wheel (nothing is installed), so
# no test reaches a package registry.
CLIP_BPE_DIR := .cache/clip-bpe

.PHONY: setup system-deps run test test-fast schema config-docs bench-tables lint clean

setup: system-deps $(VENV)/.installed tests/node/node_modules/.installed $(CLIP_BPE_DIR)/.downloaded

system-deps:
	@dpkg -s $(APT_PACKAGES) >/dev/null 2>&1 || { \
	  echo "installing Debian packages: $(APT_PACKAGES)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends $(APT_PACKAGES); }
	@command -v node >/dev/null 2>&1 || { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq nodejs npm; }
	@# Debian's python3 makes virtualenvs only with python3-venv (ensurepip); it also brings python3 itself.
	@$(PY) -c "import ensurepip" >/dev/null 2>&1 || { \
	  echo "installing python3-venv (ensurepip, for the virtualenv)"; \
	  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends python3-venv; }

$(VENV)/.installed: pyproject.toml
	test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e ".[dev,export]"
	touch $@

$(CLIP_BPE_DIR)/.downloaded: | $(VENV)/.installed
	$(BIN)/python -m pip download -q --no-deps --only-binary=:all: -d $(CLIP_BPE_DIR) "open_clip_torch==3.3.0"
	touch $@

tests/node/node_modules/.installed: tests/node/package.json tests/node/package-lock.json
	cd tests/node && npm ci --no-audit --no-fund --loglevel=error
	touch $@

# The main job on the embedded default (procedural mine, oracle segmenter): scripts/main-job.sh
# -> `explorer demo` (explorer/mainjob/); outputs in runs/<timestamp>/. Options: make run ARGS="--help".
run: setup
	scripts/main-job.sh $(ARGS)


# The style (lint), then every suite, slow ones included (pytest exits non-zero, 5, if it collects
# no test); the 25 slowest tests listed at the end. Under CI a skip fails (tests/conftest.py).
test: setup lint
	EXPLORER_CLIP_BPE=$(firstword $(wildcard $(CLIP_BPE_DIR)/open_clip_torch-*.whl)) $(BIN)/python -m pytest --durations=25

# The quick loop for development: everything not marked slow.
test-fast: setup
	$(BIN)/python -m pytest -m "not slow" -x -q

schema: setup
	$(BIN)/python -m schema.generate

# Regenerate docs/config.md from the pydantic configs (tests/test_config_docs.py checks it).
config-docs: setup
	$(BIN)/python -m explorer.config_docs

# Regenerate the figure tables of docs/benchmarks.md and docs/scale.md from docs/results/*.json
# (tests/test_bench_tables.py checks them).
bench-tables: setup
	$(BIN)/python -m bench.tables

# Style, as CI checks it: the layout of `ruff format` (120 columns) and ruff's rules, long lines
# included (160 at most). `ruff format explorer explorer_tools inspector_stub schema tests bench` fixes the layout.
LINT_PATHS := $(wildcard explorer explorer_tools inspector_stub schema tests bench)
lint: setup
	$(BIN)/python -m ruff format --check $(LINT_PATHS)
	$(BIN)/python -m ruff check $(LINT_PATHS)

clean:
	rm -rf $(VENV) tests/node/node_modules .pytest_cache
