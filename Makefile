# Two commands on a fresh clone: `make reproduce` and `make test`. Either creates .venv and
# installs the project into it on first use (a stamp keyed on pyproject.toml), and is quick
# once the environment exists. `make install` does only the installation.
#
# A deployed machine installs for its role instead (docs/deployment.md §1): `make install-controller`
# (the controller host: `pip install .`) or `make install-plant` (a plant machine: `pip install
# '.[bench]'`), with a Python other users can run: make install-controller PYTHON=/usr/bin/python3.

PYTHON ?= python3
VENV   ?= .venv
OUT    ?= results/reproduce
# Extra arguments: make test PYTEST_ARGS="tests/test_figures.py -x"; make reproduce ARGS="--set simulation.duration=5"
PYTEST_ARGS ?=
ARGS ?=

STAMP := $(VENV)/.installed-pyproject

.PHONY: install install-controller install-plant check-python reproduce test clean-venv

# A Python >= 3.11 named by $(PYTHON), or a message saying what to do.
define python_found
	@command -v $(PYTHON) >/dev/null || { echo "make: $(PYTHON): not found, expected Python >= 3.11 (apt-get install python3 python3-venv)" >&2; exit 1; }
	@$(PYTHON) -c 'import sys; sys.exit(sys.version_info < (3, 11))' || { echo "make: $(PYTHON) is Python $$($(PYTHON) -c 'import sys; print(sys.version.split()[0])'), expected >= 3.11 (make PYTHON=python3.11 ...)" >&2; exit 1; }
endef

install: $(STAMP)

# Reinstalled whenever pyproject.toml changes (dependencies); the code itself is an editable
# install, so editing it needs no reinstall.
$(STAMP): pyproject.toml
	$(python_found)
	@command -v gcc >/dev/null || echo "make: warning: gcc not found; the plant FMU is compiled on first use (apt-get install gcc)" >&2
	@echo "make: creating $(VENV) and installing wmr-cosim with its test dependencies (first use only, see README)"
	$(PYTHON) -m venv $(VENV)
	$(VENV)/bin/python -m pip install --quiet --upgrade pip
	$(VENV)/bin/python -m pip install --quiet -e '.[test]'
	@rm -f $(VENV)/.installed-*
	@touch $@

# A production install: the package itself copied into $(VENV) (not editable), no test
# dependencies. Run again after `git pull`: it reinstalls the code every time. It removes the
# developer install's stamp, so a later `make install` or `make test` reinstalls that one.
install-controller: PACKAGE := .
install-controller: COMMANDS := wmr-controller and wmr-health
install-plant: PACKAGE := .[bench]
install-plant: COMMANDS := wmr-cosim, wmr-health and wmr-controller
install-controller install-plant: check-python
	umask 022 && { test -x $(VENV)/bin/python || $(PYTHON) -m venv $(VENV); }
	@$(VENV)/bin/python deploy/check-python.py $(VENV)/bin/python "the environment was made by another Python: make clean-venv, then make $@ PYTHON=/usr/bin/python3"
	umask 022 && $(VENV)/bin/python -m pip install --quiet --upgrade pip
	umask 022 && $(VENV)/bin/python -m pip install --quiet '$(PACKAGE)'
	@rm -f $(VENV)/.installed-*
	@echo "make: $(VENV)/bin holds $(COMMANDS) (docs/deployment.md §1)"

# Refuses a Python that is missing, older than 3.11, or where other users cannot run it (a pyenv
# Python under /root): the service's user and a plant machine's run user must.
check-python:
	$(python_found)
	@$(PYTHON) deploy/check-python.py $(PYTHON)

reproduce: $(STAMP)
	$(VENV)/bin/wmr-cosim reproduce --out $(OUT) $(ARGS)

# Two parts: the tests that neither run real time nor hold anything to a time, on two workers
# (pytest-xdist), then the `serial` ones alone on the machine. A part that PYTEST_ARGS leaves
# empty (pytest's exit 5) is not a failure; both parts always run.
test: $(STAMP)
	@$(VENV)/bin/python -m pytest -q -n 2 -m "not serial" $(PYTEST_ARGS); parallel=$$?; \
	$(VENV)/bin/python -m pytest -q -m serial $(PYTEST_ARGS); serial=$$?; \
	echo "make test: the parallel part exited $$parallel, the serial part $$serial (5: no test selected)"; \
	[ $$parallel -eq 0 -o $$parallel -eq 5 ] && [ $$serial -eq 0 -o $$serial -eq 5 ] && \
	[ $$parallel -eq 0 -o $$serial -eq 0 ]

clean-venv:
	rm -rf $(VENV)
