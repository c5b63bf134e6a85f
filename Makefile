# make demo: set up .venv and ruin the bundled sample town (out/town.ruin.usda + a contact sheet)
# make test: set up .venv and run the whole test suite
# make city: generate a 200-building city into out/city/ (samples/city/make_city.py)
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed-stamp

.PHONY: demo test bench interop city system-deps clean

$(STAMP): pyproject.toml constraints.txt
	$(MAKE) system-deps
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e ".[dev]"
	touch $(STAMP)

# Headless OpenGL (EGL + Mesa llvmpipe) for previews, ffmpeg-free: Debian packages, installed
# only when missing and only when we can (root with apt-get).
system-deps:
	@missing=""; for p in libegl1 libgl1-mesa-dri libgl1; do \
	  dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ] && command -v apt-get >/dev/null; then \
	    echo "installing$$missing"; apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing >/dev/null; \
	  else echo "warning: missing system packages:$$missing (previews need them)"; fi; \
	fi

# Interoperability: Blender 5.0 as a Python module (bpy, GPL-3: a test tool in its own venv,
# never a ruinkit dependency) plays the tiny test ruin and, when present, out/town.ruin.usda.
BLENDER_VENV := .venv-blender
PYTHON311 ?= python3.11

$(BLENDER_VENV)/.installed-stamp:
	$(PYTHON311) -m venv $(BLENDER_VENV)
	$(BLENDER_VENV)/bin/python -m pip install -q bpy==5.0.1 "numpy<2"
	touch $@

demo: $(STAMP)
	$(BIN)/ruinkit apply samples/town/town.usda -o out/town.ruin.usda --jobs 2
	$(BIN)/ruinkit inspect out/town.ruin.usda
	$(BIN)/ruinkit render out/town.ruin.usda --frames 0,10,25,50 -o out/town.contact.png

# A 200-building city (streets, blocks, the town's building types, Kenney kit buildings, trees,
# props) for the scale work: out/city/city.usda, not committed.
city: $(STAMP)
	$(BIN)/python samples/city/make_city.py --buildings 200 --seed 1 -o out/city

# The suite includes the Blender interoperability test, so its venv is part of the set-up.
test: $(STAMP) $(BLENDER_VENV)/.installed-stamp
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	for f in benchmarks/bench_*.py; do $(BIN)/python $$f || exit 1; done

interop: $(STAMP) $(BLENDER_VENV)/.installed-stamp
	RUINKIT_INTEROP_RUIN=$$( [ -f out/town.ruin.usda ] && echo out/town.ruin.usda ) \
	  $(BIN)/python -m pytest -q -m interop tests/test_interop_blender.py

clean:
	rm -rf $(VENV) out
