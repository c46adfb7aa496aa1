# Two commands: `make demo` and `make test`. Both set up .venv first.
PYTHON ?= python3.11
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.scant-installed
DEMO_OUT ?= demo_project

# Libraries bpy links (X11/GL), Mesa EGL for EEVEE, exiftool for camera metadata, Chromium (the
# report's rendering test);
# see docs/dependencies.md.
SYSTEM_PACKAGES := libx11-6 libxrender1 libxfixes3 libxi6 libxkbcommon0 libsm6 libice6 \
                   libgl1 libxext6 libxcb1 libegl1 libegl-mesa0 libgl1-mesa-dri libimage-exiftool-perl \
                   chromium

.PHONY: demo demo-quick test test-all benchmarks addon system-packages clean

demo: $(STAMP)
	$(BIN)/scant demo --out $(DEMO_OUT) --overwrite $(DEMO_FLAGS)

demo-quick: $(STAMP)
	$(BIN)/scant demo --quick --out $(DEMO_OUT) --overwrite

test: $(STAMP)
	$(BIN)/python -m pytest -q

# The slow, benchmark-sized tests as well.
test-all: $(STAMP)
	SCANT_SLOW=1 $(BIN)/python -m pytest -q

# The Blender extension zip (add-on + scant_core + dependency wheels for Linux x86-64) in dist/;
# install it in Blender with Edit > Preferences > Get Extensions > Install from Disk.
addon: $(STAMP)
	$(BIN)/python tools/build_addon.py --out dist

benchmarks: $(STAMP)
	$(BIN)/python benchmarks/bench_synthetic_render.py
	$(BIN)/python benchmarks/scan_overhead.py

$(STAMP): pyproject.toml
	@$(MAKE) --no-print-directory system-packages
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found; install Python 3.11 (Debian: apt-get install python3.11 python3.11-venv)"; exit 2; }
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[blender,flir,test]'
	touch $(STAMP)

system-packages:
	@if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then \
	  missing=$$(for p in $(SYSTEM_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	  if ! $(PYTHON) -c 'import venv, ensurepip' >/dev/null 2>&1; then missing="$$missing python3-venv"; fi; \
	  if [ -n "$$missing" ]; then \
	    echo "installing system packages:" $$missing; \
	    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	  fi; \
	else \
	  echo "not root: make sure these Debian packages are installed: $(SYSTEM_PACKAGES)"; \
	fi

clean:
	rm -rf $(DEMO_OUT) .pytest_cache
