# e2t developer tasks. A fresh machine needs only: `make demo` and `make test`.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
DEMO   ?= demo

.PHONY: setup build demo test rust-check py-test py313-test stubs docs bench clean

$(VENV)/.deps: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip "maturin>=1.8,<2"
	touch $@

setup: $(VENV)/.deps  ## a venv with maturin; Debian's OSMesa for `e2t render` (offscreen MuJoCo on the CPU)
	@dpkg -s libosmesa6 >/dev/null 2>&1 || (apt-get update && DEBIAN_FRONTEND=noninteractive apt-get install -y libosmesa6)

build: setup  ## the extension in release mode, installed editable into the venv with its dependencies
	$(VENV)/bin/maturin develop --release -q --extras test,plot

demo: build  ## synthesise a small emg2pose-format dataset and convert it into an e2t store
	$(VENV)/bin/e2t synth $(DEMO)/source --sessions 6 --seconds 20 --seed 0
	$(VENV)/bin/e2t inspect $(DEMO)/source
	$(VENV)/bin/e2t convert $(DEMO)/source $(DEMO)/emg2tendon.zarr
	$(VENV)/bin/e2t validate $(DEMO)/emg2tendon.zarr
	$(VENV)/bin/e2t info $(DEMO)/emg2tendon.zarr
	$(VENV)/bin/e2t plot $(DEMO)/emg2tendon.zarr --summary -o $(DEMO)/summary.png

rust-check:
	cargo fmt --all --check
	cargo clippy --workspace --all-targets --locked -- -D warnings
	cargo test -p e2t-core --locked  # e2t-py (the bindings) has no Rust tests; pytest tests it through Python

stubs: build  ## the hand-kept e2t/_core.pyi agrees with the compiled module
	$(PY) -m mypy.stubtest e2t._core

# The `models` extra (PyTorch, ~4 GB with its CUDA wheels, Lightning, diffusers) for the
# DataLoader, training, benchmark and CLDM tests: e2t's data side never needs it. The
# packages are read from pyproject.toml's extra (one list). Skipped, and those tests
# with it, when the disk has under 12 GB free or pip fails.
MODELS_EXTRA = $(PY) -c "import tomllib; print(' '.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['optional-dependencies']['models']))"
$(VENV)/.torch: $(VENV)/.deps pyproject.toml
	@if df -Pk $(VENV) | awk 'NR == 2 { exit !($$4 > 12 * 1024 * 1024) }'; then \
	  ($(PY) -m pip install -q $$($(MODELS_EXTRA)) && $(PY) -c "import torch, lightning, diffusers") \
	  || (echo "the models extra could not be installed: the model tests will skip"); \
	else echo "under 12 GB free: the models extra not installed, the model tests will skip"; fi
	touch $@

# The `stream` extra (pylsl with its liblsl, onnx, onnxruntime; ~70 MB) for the LSL and
# ONNX tests of e2t.stream; they skip, saying so, where it could not be installed.
STREAM_EXTRA = $(PY) -c "import tomllib; print(' '.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['optional-dependencies']['stream']))"
$(VENV)/.stream: $(VENV)/.deps pyproject.toml
	@($(PY) -m pip install -q $$($(STREAM_EXTRA)) && $(PY) -c "import pylsl, onnx, onnxruntime; pylsl.local_clock()") \
	  || (echo "the stream extra could not be installed: the LSL and ONNX tests will skip")
	touch $@

# The `view` extra (rerun-sdk with its catalog reader, ~150 MB) for `e2t view` and its tests,
# which skip, saying so, where it could not be installed.
VIEW_EXTRA = $(PY) -c "import tomllib; print(' '.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['optional-dependencies']['view']))"
$(VENV)/.view: $(VENV)/.deps pyproject.toml
	@($(PY) -m pip install -q $$($(VIEW_EXTRA)) && $(PY) -c "import rerun, datafusion") \
	  || (echo "the view extra could not be installed: the e2t view tests will skip")
	touch $@

# The `docs` extra (mkdocs, mkdocs-material, mkdocstrings-python; ~15 MB) for the site. `make docs`
# builds it in strict mode (a warning, a broken link or anchor, a page left out of the nav:
# an error) into site/; it reads the API from the source, so it needs no build. Skipped,
# saying so, where the extra could not be installed.
DOCS_EXTRA = $(PY) -c "import tomllib; print(' '.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['optional-dependencies']['docs']))"
$(VENV)/.docs: $(VENV)/.deps pyproject.toml
	@($(PY) -m pip install -q $$($(DOCS_EXTRA)) && $(PY) -c "import mkdocs, material, mkdocstrings_handlers.python") \
	  || (echo "the docs extra could not be installed: the docs site will not be built")
	touch $@

docs: $(VENV)/.docs  ## the documentation site, built with warnings as errors, into site/
	@if $(PY) -c "import mkdocs, material, mkdocstrings_handlers.python" 2>/dev/null; then \
	  NO_MKDOCS_2_WARNING=1 PYTHONPATH=python $(PY) -m mkdocs build --strict --quiet && echo "docs: site/ built"; \
	else echo "no docs extra (mkdocs): the docs site is not built"; fi

# pytest-xdist: one worker per core, at most 4; a test file's tests stay in one worker (its module fixtures built once)
PYTEST_WORKERS ?= $(shell n=$$(nproc 2>/dev/null || echo 1); [ $$n -gt 4 ] && n=4; echo $$n)
# emg2pose's own code as a test oracle (CC BY-NC-SA, never copied into e2t): its UmeTrack
# hand model for the calibration and fingertip-loss tests, where ../shared has it.
E2T_EMG2POSE ?= $(if $(wildcard ../shared/emg2pose/emg2pose/UmeTrack),$(abspath ../shared/emg2pose),)
py-test: build $(VENV)/.torch $(VENV)/.stream $(VENV)/.view
	$(if $(E2T_EMG2POSE),,@echo "no ../shared/emg2pose: the tests against emg2pose's code skip")
	E2T_EMG2POSE=$(E2T_EMG2POSE) $(PY) -m pytest -q -n $(PYTEST_WORKERS) --dist loadfile

# Python 3.13 with today's releases (pip picks numpy 2.5, zarr 3.4, numcodecs 0.17,
# scipy 1.18 there, which Python 3.11 can never install): the data side's tests in a venv
# of their own, the golden conversion among them (the same bits as on 3.11). Skipped,
# saying so, where no Python 3.13 is found (pyenv's or on PATH).
PYTHON313 ?= $(shell for p in $$HOME/.pyenv/versions/3.13*/bin/python3.13 $$(command -v python3.13 2>/dev/null); do [ -x "$$p" ] && "$$p" -c "" 2>/dev/null && { echo "$$p"; break; }; done)
VENV313   ?= .venv313
DATA_TESTS = tests/test_source.py tests/test_store.py tests/test_store_faults.py tests/test_loader.py \
             tests/test_loader_faults.py tests/test_convert.py tests/test_resume.py tests/test_determinism.py \
             tests/test_golden.py tests/test_window.py tests/test_resample.py tests/test_docs.py \
             tests/test_nothing_lost.py tests/test_store_lock.py tests/test_store_properties.py
py313-test:
	@if [ -z "$(PYTHON313)" ]; then echo "no Python 3.13 found: the data side's tests on 3.13 are skipped"; else \
	  ( [ -x $(VENV313)/bin/maturin ] || ($(PYTHON313) -m venv $(VENV313) && $(VENV313)/bin/python -m pip install -q --upgrade pip "maturin>=1.8,<2") ) && \
	  VIRTUAL_ENV=$(abspath $(VENV313)) $(VENV313)/bin/maturin develop --release -q --extras test,plot && \
	  $(VENV313)/bin/python -c "import numpy, zarr, numcodecs, scipy, mujoco; print('Python 3.13:', ', '.join(f'{m.__name__} {m.__version__}' for m in (numpy, zarr, numcodecs, scipy, mujoco)))" && \
	  $(VENV313)/bin/python -m pytest -q -n $(PYTEST_WORKERS) --dist loadfile -p no:cacheprovider $(DATA_TESTS); fi

test: rust-check stubs py-test py313-test docs  ## everything CI runs

bench: build
	$(PY) bench/run_all.py

clean:
	rm -rf $(VENV) $(VENV313) target $(DEMO) site
