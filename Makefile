# The two set-up commands of the README. Each one installs what it needs on its own.
VENV ?= .venv
WORKERS ?= 2

.PHONY: demo test env

env:
	@bash .ci/ensure-env

demo: env
	$(VENV)/bin/bevclassic demo --out runs/demo

test: env
	$(VENV)/bin/python -m pytest -q -n $(WORKERS) tests
