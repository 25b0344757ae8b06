# `make run` and `make test` set up .venv on first use (about 2.5 minutes), then run.
VENV ?= .venv
PYTHON := $(VENV)/bin/python
ARGS ?=

.PHONY: run test perf clean-venv

$(VENV)/.installed: pyproject.toml constraints.txt
	python3 -m venv $(VENV)
	$(VENV)/bin/pip install --quiet --upgrade pip
	$(VENV)/bin/pip install --quiet -c constraints.txt -e '.[test]'
	touch $@

run: $(VENV)/.installed
	$(PYTHON) -m bench model=afa data=minimal $(ARGS)

test: $(VENV)/.installed
	$(PYTHON) -m pytest $(ARGS)

perf: $(VENV)/.installed
	$(PYTHON) -m bench.perf $(ARGS)

clean-venv:
	rm -rf $(VENV)
