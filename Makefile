# Two commands on a fresh clone: `make reproduce` and `make test`. Either creates .venv and
# installs the project into it on first use (a stamp keyed on pyproject.toml), and is quick
# once the environment exists. `make install` does only the installation.

PYTHON ?= python3
VENV   ?= .venv
OUT    ?= results/reproduce
# Extra arguments: make test PYTEST_ARGS="tests/test_figures.py -x"; make reproduce ARGS="--set simulation.duration=5"
PYTEST_ARGS ?=
ARGS ?=

STAMP := $(VENV)/.installed-pyproject

.PHONY: install reproduce test clean-venv

install: $(STAMP)

# Reinstalled whenever pyproject.toml changes (dependencies); the code itself is an editable
# install, so editing it needs no reinstall.
$(STAMP): pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "make: $(PYTHON): not found, expected Python >= 3.11 (apt-get install python3 python3-venv)" >&2; exit 1; }
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "make: $(PYTHON) is Python $$($(PYTHON) -c 'import sys; print(sys.version.split()[0])'), expected >= 3.11 (make PYTHON=python3.11 ...)" >&2; exit 1; }
	@command -v gcc >/dev/null || echo "make: warning: gcc not found; the plant FMU is compiled on first use (apt-get install gcc)" >&2
	@echo "make: creating $(VENV) and installing wmr-cosim with its test dependencies (first use only, see README)"
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[test]'
	@rm -f $(VENV)/.installed-*
	@touch $@

reproduce: $(STAMP)
	$(VENV)/bin/wmr-cosim reproduce --out $(OUT) $(ARGS)

test: $(STAMP)
	$(VENV)/bin/python -m pytest -q $(PYTEST_ARGS)

clean-venv:
	rm -rf $(VENV)
