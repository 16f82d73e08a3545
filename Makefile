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

.PHONY: demo test bench setup clean

$(VENV)/.installed: pyproject.toml
	$(PYTHON) -m venv --system-site-packages $(VENV)
	$(PY) -m pip install --quiet --upgrade pip
	$(PY) -m pip install --quiet -e ".[$(EXTRAS)]"
	touch $@

setup: $(VENV)/.installed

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

bench: setup
	@for b in benchmarks/*.py; do echo "== $$b --quick"; $(PY) $$b --quick || exit $$?; done

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
