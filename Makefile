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

demo: setup
	@mkdir -p $(OUT)
	@for proto in gen2 fsk analog; do \
	  cap=captures/$${proto}_demo.sigmf-meta; \
	  if [ -f $$cap ]; then \
	    echo "== sdr-reader process $$cap --protocol $$proto --out $(OUT)/$${proto}_reads.jsonl"; \
	    $(VENV)/bin/sdr-reader process $$cap --protocol $$proto --out $(OUT)/$${proto}_reads.jsonl || exit $$?; \
	  fi; \
	done
	@echo "== sdr-reader simulate channel + info (foundation check)"
	@$(VENV)/bin/sdr-reader simulate channel --out $(OUT)/channel --duration 0.05 --quiet
	@$(VENV)/bin/sdr-reader info $(OUT)/channel.sigmf-meta

test: setup
	$(PY) -m pytest -q -p no:cacheprovider tests

bench: setup
	@for b in benchmarks/*.py; do echo "== $$b --quick"; $(PY) $$b --quick || exit $$?; done

clean:
	rm -rf $(VENV) $(OUT) .pytest_cache
