# nmcompile — `make demo` and `make test` work on a fresh machine: both set up
# .venv/ (and the Debian packages OCP and headless EGL need) when needed.

PYTHON ?= python3
VENV   := .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed
OUT    := out
NODE_STAMP := tools/node/node_modules/.installed
KERNELS := $(VENV)/.kernels-compiled
# Debian packages: OCP links libGL/libX11 bits; headless EGL for the previewer;
# GLX, Xvfb and xdotool for the --window test (tests/test_window.py).
DEB_PACKAGES := libgl1 libegl1 libegl-mesa0 libgl1-mesa-dri libglib2.0-0 libxrender1 libxext6 libsm6 \
                libglx-mesa0 xvfb xdotool

.PHONY: setup node test test-all demo samples bench clean

setup: $(STAMP) $(NODE_STAMP) $(KERNELS)

$(STAMP): pyproject.toml
	@bash tools/ensure_debs.sh $(DEB_PACKAGES)
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e '.[test]'
	@touch $(STAMP)

# The compiled kernels (the previewer's tessellation, the compiler's stages):
# numba compiles them into its on-disk cache here, once per change of a
# kernels file (about 3 minutes on one core), not in the first frame or
# compile nor in every test worker at once.
$(KERNELS): $(STAMP) preview/tessellate_kernels.py $(wildcard pipeline/*_kernels.py) tools/warm_kernels.py
	@echo "compiling the numba kernels (once, about 3 minutes)"
	$(PY) tools/warm_kernels.py
	@touch $(KERNELS)

# Node tools of the glTF export tests (tools/node/package-lock.json pins them):
# the Khronos glTF-Validator and three.js, and Debian's chromium for the browser check.
node: $(NODE_STAMP)

$(NODE_STAMP): tools/node/package.json tools/node/package-lock.json
	@command -v npm >/dev/null || bash tools/ensure_debs.sh nodejs npm
	@bash tools/ensure_debs.sh chromium
	npm ci --prefix tools/node --no-audit --no-fund --loglevel=error
	@touch $(NODE_STAMP)

# Both cores: test files are spread over workers (a file stays on one, so its
# module fixtures are built once); `-n 0` in PYTEST_ARGS runs in one process.
PYTEST_ARGS ?= -n auto --dist loadfile

test: $(STAMP) $(NODE_STAMP) $(KERNELS)
	$(PY) -m pytest -q -m "not slow" $(PYTEST_ARGS)

test-all: $(STAMP) $(NODE_STAMP) $(KERNELS)
	$(PY) -m pytest -q $(PYTEST_ARGS)

demo: $(STAMP) $(KERNELS)
	@mkdir -p $(OUT)
	$(VENV)/bin/nmcompile sample_models/wheel_rim.step -o $(OUT)/wheel_rim.nmpack -M $(OUT)/wheel_rim.d
	$(VENV)/bin/nmcompile info $(OUT)/wheel_rim.nmpack
	$(VENV)/bin/nmcompile check $(OUT)/wheel_rim.nmpack --max-free-edges 0
	$(VENV)/bin/nmpreview $(OUT)/wheel_rim.nmpack -o $(OUT)/wheel_rim.png --shading envmap

# Regenerate the bundled sample models (byte-stable) and check them on read-back.
samples: $(STAMP)
	$(PY) sample_models/make_all.py

bench: $(STAMP)
	$(PY) bench/bench_read.py
	$(PY) bench/bench_nurbs.py
	$(PY) bench/bench_normalmaps.py
	$(PY) bench/bench_trimming.py
	$(PY) bench/bench_compile.py
	$(PY) bench/bench_compile.py --scaling
	$(PY) bench/bench_compile.py --incremental
	$(PY) bench/bench_preview.py
	$(PY) bench/bench_lod.py
	$(PY) bench/bench_export.py

clean:
	rm -rf $(OUT) .pytest_cache
