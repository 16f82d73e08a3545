# Two entry points for a fresh machine (see README "Quick start"):
#   make demo   set up .venv and decode the bundled captures (the main job)
#   make test   set up .venv and run the test suite
# PYTHON may name another interpreter >= 3.9; a venv made with --system-site-packages also
# sees distro packages (python3-soapysdr, python3-uhd, numpy/scipy from apt).

PYTHON ?= python3
VENV   ?= .venv
PY      = $(VENV)/bin/python
OUT    ?= out
EXTRAS ?= test,sigmf,mavlink,plot

# The oldest supported stack (Ubuntu 22.04 / the Odroid's distro packages): Python 3.9,
# numpy 1.21, scipy 1.8. `make test-min` runs the suite on it when python3.9 exists.
# First interpreter that really is 3.9 (a pyenv shim without that version selected is not).
ifndef PYTHON_MIN
PYTHON_MIN := $(shell for p in python3.9 /usr/bin/python3.9 $$HOME/.pyenv/versions/3.9*/bin/python3.9; do \
                $$p -c 'import sys; assert sys.version_info[:2] == (3, 9)' >/dev/null 2>&1 && { echo $$p; break; }; done)
endif
VENV_MIN   ?= .venv-min

.PHONY: demo test test-min bench setup native clean

# the optional compiled kernels (dsp/native/src/*.c, built by setup.py; see dsp/native)
NATIVE_SRC = setup.py $(wildcard dsp/native/src/*.c)

$(VENV)/.installed: pyproject.toml $(NATIVE_SRC)
	$(PYTHON) -m venv --system-site-packages $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[$(EXTRAS)]"
	touch $@

setup: $(VENV)/.installed

# rebuild the compiled kernels in place after editing dsp/native/src/*.c (an editable install
# builds them once; dsp.native ignores a library older than its source)
native: setup
	$(PY) setup.py --quiet build_ext --inplace --force

SDR = $(VENV)/bin/sdr-reader

demo: setup
	@mkdir -p $(OUT)
	@echo "== Gen2: decode the bundled reader/tag capture (link parameters from the reader's Query)"
	$(SDR) info captures/gen2_demo.sigmf-meta
	$(SDR) process captures/gen2_demo.sigmf-meta --protocol gen2 --out $(OUT)/gen2_reads.jsonl
	@echo "== FSK sensor tags (fsk-v1, bistatic)"
	$(SDR) process captures/fsk_demo.sigmf-meta --protocol fsk --out $(OUT)/fsk_reads.jsonl
	@echo "== Analog 555 soil-moisture tags (bistatic), calibrated through the deployment"
	$(SDR) process captures/analog_demo.sigmf-meta --protocol analog \
	    --deployment captures/analog_demo.truth.json --out $(OUT)/analog_reads.jsonl
	@echo "records in $(OUT)/"

test: setup
	$(PY) -m pytest -q -p no:cacheprovider tests

$(VENV_MIN)/.installed: pyproject.toml $(NATIVE_SRC)
	$(PYTHON_MIN) -m venv $(VENV_MIN)
	$(VENV_MIN)/bin/python -m pip install --quiet "numpy==1.21.6" "scipy==1.8.1"
	$(VENV_MIN)/bin/python -m pip install --quiet -e ".[test]"
	touch $@

test-min:
	@if [ -n "$(PYTHON_MIN)" ]; then \
	  $(MAKE) --no-print-directory $(VENV_MIN)/.installed && \
	  $(VENV_MIN)/bin/python -m pytest -q -p no:cacheprovider tests; \
	else echo "test-min: no Python 3.9 interpreter found, skipped"; fi

bench: setup
	@# the scripts (helpers imported by them, such as gen2_windows.py, have no __main__)
	@for b in $$(grep -l '__name__ == "__main__"' benchmarks/*.py); do echo "== $$b --quick"; $(PY) $$b --quick || exit $$?; done

clean:
	rm -f dsp/native/_*.so
	rm -rf $(VENV) $(VENV_MIN) $(OUT) .pytest_cache
