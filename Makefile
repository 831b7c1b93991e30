# Two entry points: `make demo` and `make test`. Each sets up everything on a fresh
# Debian machine (root, Python 3.11): system libraries, .venv, the project itself.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
SYSLIBS := libusb-1.0-0 libvulkan1 mesa-vulkan-drivers
TESTLIBS := chromium slurm-wlm munge
DEMO    := examples/demo

.PHONY: demo test lint clean-demo syslibs testlibs

# Debian packages the Python wheels need (SYSLIBS); for the tests (TESTLIBS): the report
# test's browser and the single-node SLURM cluster of tests/integration/test_slurm.py
syslibs testlibs: PKGS = $(if $(filter testlibs,$@),$(TESTLIBS),$(SYSLIBS))
syslibs testlibs:
	@missing=""; for p in $(PKGS); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing system libraries:$$missing"; \
	  if [ "$$(id -u)" = 0 ]; then SUDO=""; else SUDO=sudo; fi; \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing >/dev/null; \
	fi

$(STAMP): pyproject.toml
	$(MAKE) syslibs
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

# The bundled example: a 5-fish stereo recording of 600 frames, generated
# deterministically (seed 1) instead of committing video files.
$(DEMO)/experiment.yaml: | $(STAMP)
	$(BIN)/zf3d synth $(DEMO) --fish 5 --frames 600 --seed 1

demo: $(STAMP) $(DEMO)/experiment.yaml
	PATH=$(CURDIR)/$(BIN):$$PATH $(BIN)/snakemake --cores 2 --config experiments=$(DEMO) results=results
	$(BIN)/zf3d evaluate results/demo/tracks3d.csv $(DEMO)/gt/tracks3d.csv --threshold 10

test: $(STAMP) testlibs
	PATH=$(CURDIR)/$(BIN):$$PATH $(BIN)/pytest -q

lint: $(STAMP)
	$(BIN)/ruff check . && $(BIN)/ruff format --check .
	PATH=$(CURDIR)/$(BIN):$$PATH $(BIN)/snakemake --lint --config experiments=tests/data/none

clean-demo:
	rm -rf $(DEMO) results/demo
