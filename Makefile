# Set-up and entry points. `make demo` and `make test` do all set-up on a fresh machine with Python 3.12.
SHELL := /bin/bash
VENV := .venv
PY := $(VENV)/bin/python
# python3.12 from PATH, else pyenv's 3.12 build.
PYTHON312 ?= $(shell for p in python3.12 $$HOME/.pyenv/versions/3.12*/bin/python3.12 /usr/local/bin/python3.12 /usr/bin/python3.12; do \
	if command -v $$p >/dev/null 2>&1 && $$p -c 'import sys; assert sys.version_info[:2] == (3, 12)' >/dev/null 2>&1; then echo $$p; break; fi; done)
export HF_HUB_OFFLINE := 1
export PYTHONWARNINGS := ignore::DeprecationWarning
# FFmpeg 5.1 libraries let torchcodec load (LeRobot otherwise falls back to PyAV after a long warning).
FFMPEG_LIBS := libavcodec59 libavformat59 libavutil57 libswscale6 libswresample4 libavdevice59 libavfilter8

.PHONY: demo test lint test-slow bench install install-test sysdeps clean

# The main job needs drive alone; the suite adds the test extra (pytest, Ray, ruff, mypy: about 240 MB).
# PYTHONWARNINGS=ignore for pip: setuptools' multi-line notice on editable installs says nothing to act on.
$(VENV)/.installed: pyproject.toml
	@test -n "$(PYTHON312)" || { echo "Python 3.12 not found: install python3.12 or set PYTHON312=/path/to/python3.12"; exit 1; }
	@test -x $(PY) || $(PYTHON312) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip 2>&1 | grep -v '^WARNING: Location' || true
	set -o pipefail; PYTHONWARNINGS=ignore $(PY) -m pip install -q -e . 2>&1 | { grep -v '^WARNING: Location' || true; }
	touch $@

$(VENV)/.installed-test: $(VENV)/.installed
	set -o pipefail; PYTHONWARNINGS=ignore $(PY) -m pip install -q -e '.[test]' 2>&1 | { grep -v '^WARNING: Location' || true; }
	touch $@

sysdeps:
	@if ! ldconfig -p | grep -q 'libavcodec.so.59'; then \
		if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
			apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $(FFMPEG_LIBS) >/dev/null; \
		else echo "note: FFmpeg 5.1 libraries missing ($(FFMPEG_LIBS)); LeRobot falls back to PyAV"; fi; \
	fi

install: sysdeps $(VENV)/.installed

install-test: install $(VENV)/.installed-test

demo: install
	HF_HUB_OFFLINE=1 $(VENV)/bin/drive pipeline --config configs/quick.toml

# Format, lint and types first: they take seconds and keep the habits in CI.
lint: install-test
	$(PY) -m ruff format --check drive tests tools
	$(PY) -m ruff check drive tests tools
	$(PY) -m mypy

# Two workers, one test file each at a time (module fixtures are built once): most tests drive one process.
test: lint
	$(PY) -m pytest -q -n 2 --dist loadfile

test-slow: install-test
	$(PY) -m pytest -q -m slow

bench: install
	$(PY) tools/bench/experts.py
	$(PY) tools/bench/eval_cost.py
	$(PY) tools/bench/engine.py
	$(PY) tools/bench/sim.py
	$(PY) tools/bench/threads.py
	$(PY) tools/bench/batch.py
	$(PY) tools/bench/batch_images.py
	$(PY) tools/bench/batch_exact.py --driver rule --episodes 200

clean:
	rm -rf $(VENV) .pytest_cache
