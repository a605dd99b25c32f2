# stepsight: `make demo` sets everything up and runs the main job; `make test` runs the tests.
PY      ?= python3
VENV    ?= .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
OUT     ?= out

.PHONY: setup system-deps demo test bench clean

# Debian packages: libusb for open3d's import, Xvfb and Mesa so the rerun viewer renders headless.
system-deps:
	@if command -v apt-get >/dev/null 2>&1 && [ "$$(id -u)" = 0 ]; then \
	  need=""; for p in libusb-1.0-0 libgl1 libgomp1 xvfb xauth mesa-vulkan-drivers; do \
	    dpkg -s $$p >/dev/null 2>&1 || need="$$need $$p"; done; \
	  $(PY) -c 'import ensurepip, venv' 2>/dev/null || need="$$need python3-venv"; \
	  if [ -n "$$need" ]; then apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$need; fi; \
	else echo "system-deps: not root on Debian; make sure libusb-1.0-0 is installed"; fi

$(STAMP): pyproject.toml
	$(MAKE) system-deps
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

setup: $(STAMP)

demo: $(STAMP)
	$(BIN)/python tools/demo.py --out $(OUT)

test: $(STAMP)
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	$(BIN)/stepsight bench

clean:
	rm -rf $(OUT) .pytest_cache
