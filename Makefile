# Two entry points (see README): `make demo` runs the main job, `make test` runs the tests.
# Each creates the virtual environment when it is missing. The environment lives outside the clone,
# keyed by the hash of pyproject.toml and constraints.txt (the exact versions the tests pass with), so a
# change of dependencies or of a tested version always gets a fresh one.

SHELL := /bin/bash
# The first Python 3.12 that actually runs (a pyenv shim may exist but refuse to run).
PYTHON312 ?= $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12; do \
  "$$p" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null && { command -v "$$p"; break; }; done)
VENV_KEY := $(shell cat pyproject.toml constraints.txt | sha256sum | cut -c1-16)
VENV ?= $(HOME)/.cache/lerobot-egoavflow/venv-$(VENV_KEY)
PY := $(VENV)/bin/python
# torchcodec needs FFmpeg's shared libraries; the venv step installs them (Debian) when missing.
export PIP_DISABLE_PIP_VERSION_CHECK := 1
export HF_HUB_OFFLINE := 1
export HF_DATASETS_OFFLINE := 1
export TOKENIZERS_PARALLELISM := false

.PHONY: venv demo test test-fast lint bench ffmpeg print-venv constraints

# The key already changes with pyproject.toml, so no timestamp prerequisite (a touch must not rebuild).
$(VENV)/.complete:
	@test -n "$(PYTHON312)" || { echo "error: Python 3.12 not found (set PYTHON312=/path/to/python3.12)"; exit 1; }
	@$(MAKE) --no-print-directory ffmpeg
	rm -rf "$(VENV)"
	"$(PYTHON312)" -m venv "$(VENV)"
	"$(PY)" -m pip install -q --upgrade pip
	"$(PY)" -m pip install -q -c constraints.txt ".[test]"
	touch "$@"

# Point the venv at this checkout (editable, no dependency resolution: seconds).
venv: $(VENV)/.complete
	@$(MAKE) --no-print-directory ffmpeg
	@"$(PY)" -m pip install -q --no-deps --no-build-isolation -e . >"$(VENV)/editable-install.log" 2>&1 \
	  || { cat "$(VENV)/editable-install.log"; exit 1; }

ffmpeg:
	@if ! ldconfig -p 2>/dev/null | grep -q 'libavutil\.so'; then \
	  if command -v apt-get >/dev/null && [ "$$(id -u)" = 0 ]; then \
	    echo "installing FFmpeg shared libraries (torchcodec needs them)"; \
	    (apt-get -qq update && DEBIAN_FRONTEND=noninteractive apt-get -qq install -y --no-install-recommends ffmpeg) >/dev/null; \
	  else \
	    echo "warning: FFmpeg shared libraries not found; install FFmpeg (e.g. 'apt-get install ffmpeg') for torchcodec"; \
	  fi; \
	fi

demo: venv
	"$(PY)" -m lerobot_egoavflow.experiments.demo

test: venv
	@"$(PY)" -m pytest -q -p no:cacheprovider tests; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests"; exit 1; fi; exit $$rc

# The tests without those marked slow (under 2 minutes on 2 cores): it leaves out the end-to-end runs
# (demo pipeline, benchmark, lerobot-train / lerobot-eval), subprocess tests (CLI processes, converter
# workers and signals, the trossen_arm_sim simulator, the RealSense recorder), MuJoCo task episodes and
# renders, conversions with video, and any test over ~3 s. `make test` (CI) runs them all.
test-fast: venv
	@"$(PY)" -m pytest -q -p no:cacheprovider -m "not slow" tests; rc=$$?; \
	if [ $$rc -eq 5 ]; then echo "error: pytest collected no tests"; exit 1; fi; exit $$rc

# Record the venv's versions as the tested ones (after `make test` passed on a new resolution).
constraints: venv
	@{ sed -n '/^#/p;/^#/!q' constraints.txt; \
	  "$(PY)" -m pip freeze --exclude-editable --exclude lerobot_policy_egoavflow; } > constraints.txt.new
	@mv constraints.txt.new constraints.txt

print-venv:
	@echo "$(VENV)"

lint: venv
	"$(VENV)/bin/ruff" check . && "$(VENV)/bin/ruff" format --check .

bench: venv
	@for b in benchmarks/bench_*.py; do echo "== $$b"; "$(PY)" "$$b" || exit 1; done
